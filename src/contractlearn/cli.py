"""The ``contractlearn`` command line. User errors print one line and exit with status 2."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .console import SYSTEM_HELP, console, print_certificate, progress_bar as _progress, run_app, system_option
from .methods import BC, CONTRACTION, CONTRACTION_CEGIS, CQL, LOSSES, POLICIES
from .export.command import export as export_command
from .options import ACCEPT_REFERENCE, MIN_KEPT, TRACKING, DataFormat, Tracking, load_dataset as _load_dataset
from .reproduce_command import reproduce as reproduce_command
from .verify.command import verify as verify_command

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Learn contraction policies, with honest certificates, from offline robot data.")


def _print_version(value: bool) -> None:
    if value:
        from . import __version__

        print(f"contractlearn {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """Learn contraction policies, with honest certificates, from offline robot data."""


def _fmt(info: dict) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in info.items())


@app.command()
def data(
    system: str = typer.Option(..., help=SYSTEM_HELP),
    episodes: int = typer.Option(200, min=1, help="number of iLQR episodes"),
    seed: int = typer.Option(0, help="seed of the initial states"),
    out: Path = typer.Option(..., help="output folder; writes dataset.npz and dataset.json"),
    min_kept: float = MIN_KEPT,
):
    """Generate offline data with batched iLQR on the true dynamics."""
    from .data.generate import ILQRDataConfig, generate_dataset

    sys_ = system_option(system)
    with _progress() as bar:
        task = bar.add_task(f"iLQR {system}", total=episodes, info="")
        ds = generate_dataset(sys_, ILQRDataConfig(episodes=episodes, seed=seed, min_kept=min_kept), checkpoint_dir=out,
                              progress=lambda done, total: bar.update(task, completed=done))
    from .systems.custom import portable_spec

    ds = type(ds)(**{**ds.__dict__, "system_name": portable_spec(system), "info": {**ds.info, "system_card": sys_.describe()}})
    ds.save(out)
    i = ds.info
    if i["episodes"] < episodes:
        console.print(f"[yellow]warning:[/yellow] kept {i['episodes']} of the {episodes} episodes asked for: "
                      f"{i['episodes_rejected_outside_box']} solves left X and were dropped")
    console.print(f"wrote {out / 'dataset.npz'}: {i['episodes']} episodes, reached {i['reached_fraction']:.1%} "
                  f"(tolerance {i['reach_tolerance']}), {i['solves_per_s']:.2f} solves/s, {i['wall_time_s']:.1f} s")


@app.command()
def convert(
    data: Path = typer.Option(..., help="dataset.npz, its folder, or a Minari dataset folder"),
    out: Path = typer.Option(..., help="output folder"),
    to: DataFormat = typer.Option("minari", help="the format written: Minari (HDF5; the minari extra) or our npz"),
    system: Optional[str] = typer.Option(None, help="system, to check dimensions and set the spaces (default: from the card)"),
    dataset_id: Optional[str] = typer.Option(None, help="Minari dataset id (default: SYSTEM-contractlearn-v0)"),
):
    """Convert a data set between the npz format and Minari (HDF5)."""

    ds, sys_ = _load_dataset(data, system, required=False, accept_reference=True)  # x_r unused here
    if to == "minari":
        ds.to_minari(out, dataset_id=dataset_id, system=sys_)
    else:
        ds.save(out)
    console.print(f"wrote {out} ({to.value}): {ds.num_episodes} episodes, {len(ds)} transitions")


@app.command("fit-dynamics")
def fit_dynamics_cmd(
    data: Path = typer.Option(..., help="dataset.npz (or its folder)"),
    out: Path = typer.Option(..., help="output folder"),
    system: Optional[str] = typer.Option(None, help="system (default: from the data-set card)"),
    family: int = typer.Option(0, min=0, max=6, help="also train a graded family of this many models"),
    steps: Optional[int] = typer.Option(None, min=1, help="Adam steps (default from the config)"),
    checkpoint_every: int = typer.Option(500, min=1, help="steps between checkpoints (a rerun resumes from the last)"),
    seed: int = typer.Option(0, help="seed of the network's weights and the data split's batches"),
):
    """Train the learned dynamics f'(x,u) with the discounted multi-step loss."""
    from ._io import write_json
    from .dynamics import DynamicsConfig, family_configs, fit_dynamics

    ds, sys_ = _load_dataset(data, system, accept_reference=True)  # the model does not depend on x_r
    base = DynamicsConfig(seed=seed, checkpoint_every=checkpoint_every)
    if steps is not None:
        base = base.replace(steps=steps)
    configs = family_configs(base, family) if family else [base]
    reports = []
    for i, cfg in enumerate(configs):
        folder = out if not family else out / f"model_{i}"
        with _progress() as bar:
            task = bar.add_task(f"dynamics {i}", total=cfg.steps, info="")
            model, report = fit_dynamics(ds, angle_indices=sys_.angle_indices, config=cfg, checkpoint_dir=folder,
                                         progress=lambda s, t, l: bar.update(task, completed=s, info=_fmt(l)))
        model.save(folder / "model", system=sys_.name)
        write_json(folder / "dynamics.json", report.to_json())
        reports.append(report)
        from .report import rollout_error_text

        console.print(f"model {i}: one-step test MSE {report.test_mse:.3g}, {rollout_error_text(report.to_json())}, "
                      f"{report.train_time_s:.1f} s")
    if family:
        write_json(out / "family.json", [r.to_json() for r in reports])


@app.command()
def train(
    method: str = typer.Option(CONTRACTION.name, help=f"a policy method ({', '.join(POLICIES)}), {BC.name} or {CQL.name}"),
    loss: Optional[str] = typer.Option(None, help=f"with --method {CONTRACTION.name}: one of {', '.join(LOSSES)} "
                                                  f"(the same as --method {', '.join(m.name for m in LOSSES.values())})"),
    dynamics: Optional[Path] = typer.Option(None, help=f"folder holding a dynamics checkpoint (not for {BC.name} or {CQL.name})"),
    data: Path = typer.Option(..., help="dataset.npz (or a Minari folder) whose states form D"),
    out: Path = typer.Option(..., help="output folder"),
    system: Optional[str] = typer.Option(None, help=SYSTEM_HELP + " (default: from the data set's card)"),
    steps: Optional[int] = typer.Option(None, min=1, help="Adam steps (default: the method's config)"),
    checkpoint_every: int = typer.Option(500, min=1, help="steps between checkpoints (a rerun resumes from the last)"),
    tracking: Optional[Tracking] = TRACKING,
    seed: int = typer.Option(0, help="seed of the networks' weights and of the starts drawn each step"),
    accept_reference: bool = ACCEPT_REFERENCE,
    verifier_every: Optional[int] = typer.Option(
        None, min=1, help="with a rate method: every this many steps, run the verifier on the learned closed loop "
                          "over X0 and add the rate hinge at the centres of the boxes it could not verify"),
    verifier_boxes: int = typer.Option(2048, min=1, help="with --verifier-every: boxes bounded per round (a work "
                                                         "budget: the same rounds on any machine)"),
    config: Optional[Path] = typer.Option(None, help="a JSON object of the policy's settings (PolicyConfig's fields: "
                                          "lambda_, alpha, k, policy_width, metric_constant, ...; \"objective\": "
                                          "{\"margin\": ...} for the loss's own), such as a run's config.json; --steps "
                                          "and --tracking override it (docs/byo.md)"),
):
    """Train a policy: Algorithm 1, its ablations (all on a frozen learned model), behaviour cloning or CQL."""
    from ._io import write_json
    from .errors import InputError
    from .methods import OfflineRLMethod, PolicyMethod, from_cli

    try:
        chosen = from_cli(method, loss)
    except InputError as exc:
        raise typer.BadParameter(exc.problem, param_hint=exc.source) from None
    if isinstance(chosen, OfflineRLMethod):
        from .offline_rl import OfflineRLConfig, require_extra, save_offline, train_offline

        require_extra()  # a missing extra is reported before any work
        ds, sys_ = _load_dataset(data, system, accept_reference=accept_reference)
        cfg = OfflineRLConfig.member(chosen.algorithm)(seed=seed, checkpoint_every=checkpoint_every)
        if steps is not None:
            cfg = cfg.replace(steps=steps)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", cfg.to_json())
        with _progress() as bar:
            task = bar.add_task(chosen.label, total=cfg.steps, info="")
            res = train_offline(ds, sys_, cfg, checkpoint_dir=out,
                                progress=lambda s, t, i: bar.update(task, completed=s, info=_fmt(i)))
        path = save_offline(out / chosen.name, res.algo, sys_, cfg, {"data": str(data)})
        console.print(f"wrote {path} ({res.train_time_s:.1f} s, {res.steps_per_s:.1f} steps/s)")
        return
    if not isinstance(chosen, PolicyMethod):
        raise typer.BadParameter(f"{chosen.name} needs no training; expected a policy method, bc or cql",
                                 param_hint="--method")
    from .contraction import default_tracking
    from .policy_training import PolicyConfig, train_policy
    from .dynamics import LearnedDynamics
    from .policy import save_policy

    if dynamics is None:
        raise typer.BadParameter(f"--method {chosen.name} trains on a learned model; pass its folder",
                                 param_hint="--dynamics")
    ds, sys_ = _load_dataset(data, system, accept_reference=accept_reference)
    model = LearnedDynamics.load(Path(dynamics) / "model", n=sys_.n, m=sys_.m)
    cfg = PolicyConfig(objective=chosen.objective, seed=seed, checkpoint_every=checkpoint_every,
                       tracking=tracking.value if tracking else default_tracking(sys_.name), **dict(chosen.config_args))
    cfg = cfg.replace(steps=cfg.steps * chosen.steps_factor)
    if config is not None:
        cfg = _settings_file(config, cfg, tracking=tracking.value if tracking else None)
    if steps is not None:
        cfg = cfg.replace(steps=steps)
    if verifier_every is not None:
        from .contraction import RateLoss

        if not isinstance(cfg.objective, RateLoss):
            raise typer.BadParameter(f"the verifier feeds the rate hinge; {chosen.name} has none (try "
                                     f"{CONTRACTION_CEGIS.name})", param_hint="--verifier-every")
        if verifier_every >= cfg.steps:
            raise typer.BadParameter(f"{verifier_every} leaves no round boundary before the last of {cfg.steps} "
                                     "steps; expected fewer steps a round", param_hint="--verifier-every")
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", cfg.to_json())
    from .equilibrium import data_view

    view, estimate = data_view(sys_, model, seed=seed)  # the card and u_r from the model, nothing true
    console.print(f"u_r from the learned model: {[round(u, 4) for u in estimate.u_ref]} "
                  f"(residual {estimate.residual:.3g})")
    refocus, rounds = None, []
    if verifier_every is not None:
        from .verify.feedback import verifier_focus

        refocus = verifier_focus(view, model, boxes=verifier_boxes, seed=seed, reports=rounds)
    with _progress() as bar:
        task = bar.add_task(f"{chosen.name} policy", total=cfg.steps, info="")
        res = train_policy(view, model, ds.states, cfg, checkpoint_dir=out,
                           progress=lambda s, t, i: bar.update(task, completed=s, info=_fmt(i)),
                           refocus=refocus, refocus_every=verifier_every or 500)
    extra = {"verifier_every": verifier_every, "verifier_boxes": verifier_boxes} if refocus else {}
    save_policy(out / "policy", res.policy, res.metric, sys_, {"config": res.config.to_json(), "dynamics": str(dynamics),
                                                               **extra})
    if rounds:
        import dataclasses

        write_json(out / "verifier_rounds.json", [dataclasses.asdict(r) for r in rounds])
        for r in rounds:
            console.print(f"verifier round: {r.boxes} boxes, {r.falsified} falsified, {r.undecided} undecided, "
                          f"{100 * r.verified_fraction:.2f}% of X0 verified ({r.time_s:.1f} s)")
    console.print(f"wrote {out / 'policy.eqx'} ({res.train_time_s:.1f} s)")


def _settings_file(path: Path, cfg, **given):
    """``cfg`` with the settings of a JSON file (a PolicyConfig's fields), then the options given on the
    command line (those not ``None``; ``--steps`` comes after). The loss stays the method's; the file may
    set its fields. The file's seed and checkpoint interval, where it names them, win over the options'
    defaults."""
    from ._io import read_json_object
    from .errors import InputError

    doc = read_json_object(path, what="a JSON object of PolicyConfig's fields")
    fields = set(type(cfg).__dataclass_fields__)
    unknown = sorted(set(doc) - fields)
    if unknown:
        raise InputError(path, unknown[0], f"not a setting of the policy; expected among {sorted(fields)}")
    objective = doc.pop("objective", None) or {}
    if not isinstance(objective, dict):
        raise InputError(path, "objective", "expected a JSON object of the loss's fields")
    kind = objective.pop("kind", cfg.objective.kind)
    if kind != cfg.objective.kind:
        raise InputError(path, "objective", f"is a {kind!r} loss, while the method trains a {cfg.objective.kind!r} "
                                            "one; drop its kind or pick the matching --method")
    merged = {**cfg.to_json(), **doc, "objective": {**cfg.objective.to_json(), **objective}}
    merged.update({k: v for k, v in given.items() if v is not None})
    return type(cfg).from_json(merged, source=str(path))


@app.command()
def certify(
    run: Path = typer.Option(..., help="a system folder of `reproduce` (holding data/, dynamics_0/, policy_*_0/)"),
    policy: Optional[list[str]] = typer.Option(None, "--method", "--policy", help="a contraction policy of the "
                                               "folder; repeat for several (default: every policy with a metric "
                                               "that the folder holds)"),
    quick: bool = typer.Option(False, help="smaller samples, for a first look"),
    seed: int = typer.Option(0, help="seed of the samples"),
):
    """Certify trained contraction policies: Lipschitz estimates, Lemma 1's epsilon, Proposition 2, exact rates."""
    from ._io import write_json
    from .certify import CertifyConfig, certify_policy
    from .lipschitz import CHOICES
    from .study import RunFolder

    folder = RunFolder(run)
    if policy:
        for name in policy:
            folder.require_policy(name, "certify", with_metric=True)
    else:
        folder.default_policy("certify", with_metric=True)  # an error that lists the folder's policies
        policy = list(folder.policies(with_metric=True))
    run_sys = folder.load_system()
    if run_sys is None:
        ds, sys_ = _load_dataset(folder.dataset_file, None, accept_reference=True)  # the run's own choice
    else:
        ds, sys_ = folder.load_dataset(run_sys), run_sys
    cfg = CertifyConfig(seed=seed)
    if quick:
        cfg = cfg.replace(coverage_samples=10000, state_samples=2048, data_points=1024, displacements=8)
    doc = json.loads(folder.certificate.read_text()) if folder.certificate.exists() else {}
    for name in policy:
        pol, met, header = folder.load_policy(name, sys_)
        index = folder.model_of(name)  # each policy is certified on the model it was trained on
        model = folder.load_dynamics(sys_, index)
        train, held = folder.dynamics_split(ds, index)
        cfg_n = cfg.replace(lambda_=float(header.get("config", {}).get("lambda_", cfg.lambda_)))
        with _progress() as bar:
            task = bar.add_task(f"certify {name}", total=6, info="")
            cert = certify_policy(sys_, model, pol, met, train, held, cfg_n,
                               progress=lambda msg: bar.update(task, advance=1, info=msg))
        doc[name] = cert.to_json()
        write_json(folder.certificate, doc)
        print_certificate(name, cert, [c.kind for c in CHOICES])
    console.print(f"wrote {folder.certificate}. Its rates are sampled; `contractlearn verify --run {run}` bounds "
                  "rho soundly over boxes")


app.command("reproduce")(reproduce_command)
app.command("verify")(verify_command)
app.command("export")(export_command)


def main() -> None:
    from .compile_cache import enable

    enable()
    run_app(app)


if __name__ == "__main__":
    main()
