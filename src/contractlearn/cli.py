"""The ``contractlearn`` command line. User errors print one line and exit with status 2."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, get_args

import typer
from rich.console import Console
from rich.markup import escape

from .console import (SYSTEM_HELP, choices, console, print_certificate, progress_bar as _progress, results_table, run_app,
                      system_option)
from .methods import CONTRACTION, CONTRACTION_CEGIS, CONTRACTION_RATE, CQL, LOSSES, POLICIES, Tracking as TrackingForm
from .export.command import export as export_command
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


ACCEPT_REFERENCE = typer.Option(False, "--accept-reference", help="with --data and no system card: run on the "
                                "inferred reference even where its check against the data fails")



MIN_KEPT = typer.Option(0.5, min=0.0, max=1.0, help="iLQR data: stop with an error when fewer than this fraction "
                        "of the episodes asked for stay inside X (0: keep whatever stayed)")


# typer's choice of L_tr's forms, from the one definition (methods.Tracking)
Tracking = choices("Tracking", *get_args(TrackingForm))
DataFormat = choices("DataFormat", "minari", "npz")
Executor = choices("Executor", "local", "ray")


TRACKING = typer.Option(None, help="what the contraction policies' L_tr measures of each k-step rollout: "
                        "final (its last error, the paper's) or mean (its mean error: steadier training; see "
                        "docs/results.md, real-robot data). Default: final on the paper's systems (car, drone, "
                        "pendulum), mean on any other")


def _load_dataset(data: Path, system: Optional[str], *, required: bool = True, data_only: bool = False,
                  accept_reference: bool = False):
    """The data set and its system (:func:`contractlearn.data.resolve.open_dataset`), its notes printed."""
    from .data.resolve import open_dataset

    checked = open_dataset(data, system, system_option, required=required, data_only=data_only,
                           accept_reference=accept_reference)
    for note in checked.notes:
        console.print(f"[yellow]note:[/yellow] {escape(note)}")
    for warning in checked.warnings:
        console.print(f"[yellow]warning:[/yellow] {escape(warning)}")
    return checked.dataset, checked.system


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
    method: str = typer.Option(CONTRACTION.name, help=f"a policy method ({', '.join(POLICIES)}) or {CQL.name}"),
    loss: Optional[str] = typer.Option(None, help=f"with --method {CONTRACTION.name}: one of {', '.join(LOSSES)} "
                                                  f"(the same as --method {', '.join(m.name for m in LOSSES.values())})"),
    dynamics: Optional[Path] = typer.Option(None, help="folder holding a dynamics checkpoint (not for cql)"),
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
    verifier_budget_s: float = typer.Option(20.0, min=0.0, help="with --verifier-every: seconds of branch and "
                                                                "bound per round (its compile comes on top)"),
    config: Optional[Path] = typer.Option(None, help="a JSON object of the policy's settings (PolicyConfig's fields: "
                                          "lambda_, alpha, k, policy_width, metric_constant, ...; \"objective\": "
                                          "{\"margin\": ...} for the loss's own), such as a run's config.json; --steps "
                                          "and --tracking override it (docs/byo.md)"),
):
    """Train a policy: Algorithm 1, the contraction-free ablation (both on a frozen learned model), or CQL."""
    from ._io import write_json
    from .errors import InputError
    from .methods import CQLMethod, PolicyMethod, from_cli

    try:
        chosen = from_cli(method, loss)
    except InputError as exc:
        raise typer.BadParameter(exc.problem, param_hint=exc.source) from None
    if isinstance(chosen, CQLMethod):
        from .cql import CQLConfig, require_extra, save_cql, train_cql

        require_extra()  # a missing extra is reported before any work
        ds, sys_ = _load_dataset(data, system, accept_reference=accept_reference)
        cfg = CQLConfig(seed=seed, checkpoint_every=checkpoint_every)
        if steps is not None:
            cfg = cfg.replace(steps=steps)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", cfg.to_json())
        with _progress() as bar:
            task = bar.add_task("CQL", total=cfg.steps, info="")
            res = train_cql(ds, sys_, cfg, checkpoint_dir=out,
                            progress=lambda s, t, i: bar.update(task, completed=s, info=_fmt(i)))
        path = save_cql(out / "cql", res.algo, sys_, cfg, {"data": str(data)})
        console.print(f"wrote {path} ({res.train_time_s:.1f} s, {res.steps_per_s:.1f} steps/s)")
        return
    if not isinstance(chosen, PolicyMethod):
        raise typer.BadParameter(f"{chosen.name} needs no training; expected a policy method or cql",
                                 param_hint="--method")
    from .contraction import PolicyConfig, default_tracking, train_policy
    from .dynamics import LearnedDynamics
    from .policy import save_policy

    if dynamics is None:
        raise typer.BadParameter(f"--method {chosen.name} trains on a learned model; pass its folder",
                                 param_hint="--dynamics")
    ds, sys_ = _load_dataset(data, system, accept_reference=accept_reference)
    model = LearnedDynamics.load(Path(dynamics) / "model", n=sys_.n, m=sys_.m)
    cfg = PolicyConfig(objective=chosen.objective, seed=seed, checkpoint_every=checkpoint_every,
                       tracking=tracking.value if tracking else default_tracking(sys_.name))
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

        refocus = verifier_focus(view, model, budget_s=verifier_budget_s, seed=seed, reports=rounds)
    with _progress() as bar:
        task = bar.add_task(f"{chosen.name} policy", total=cfg.steps, info="")
        res = train_policy(view, model, ds.states, cfg, checkpoint_dir=out,
                           progress=lambda s, t, i: bar.update(task, completed=s, info=_fmt(i)),
                           refocus=refocus, refocus_every=verifier_every or 500)
    extra = {"verifier_every": verifier_every, "verifier_budget_s": verifier_budget_s} if refocus else {}
    save_policy(out / "policy", res.policy, res.metric, sys_, {"config": res.config.to_json(), "dynamics": str(dynamics),
                                                               **extra})
    if rounds:
        import dataclasses

        write_json(out / "verifier_rounds.json", [dataclasses.asdict(r) for r in rounds])
        for r in rounds:
            console.print(f"verifier round: {r.boxes} boxes, {r.falsified} falsified, {r.undecided} undecided, "
                          f"{100 * r.verified_fraction:.2f}% of X0 verified ({r.time_s:.1f} s)")
    console.print(f"wrote {out / 'policy.eqx'} ({res.train_time_s:.1f} s)")


def _name_list(text: str, option: str, allowed, other: tuple[str, tuple] | None = None,
               none_ok: bool = True) -> tuple[str, ...]:
    """A comma-separated list of names among ``allowed``; ``none`` or nothing is the empty list where
    ``none_ok``. A name that belongs in the ``other`` option says so. Method names take a hyphen for an
    underscore (``no-contraction``), as :func:`contractlearn.methods.from_cli` does."""
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if other is not None:
        names = tuple(n.replace("-", "_") for n in names)
    expected = f"expected names among {', '.join(allowed)}" + (", or none" if none_ok else "")
    if none_ok and names in ((), ("none",)):
        return ()
    for name in names or ("",):
        if other is not None and name in other[1]:
            raise typer.BadParameter(f"{name} goes in {other[0]}, not here; {expected}", param_hint=option)
        if name not in allowed:
            raise typer.BadParameter(f"unknown name {name!r}; {expected}", param_hint=option)
    return names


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
    model = folder.load_dynamics(sys_)
    train, held = folder.dynamics_split(ds)
    cfg = CertifyConfig(seed=seed)
    if quick:
        cfg = cfg.replace(coverage_samples=10000, state_samples=2048, data_points=1024, displacements=8)
    doc = json.loads(folder.certificate.read_text()) if folder.certificate.exists() else {}
    for name in policy:
        pol, met, header = folder.load_policy(name, sys_)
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


@app.command()
def reproduce(
    system: Optional[str] = typer.Option(None, help=SYSTEM_HELP + ", or all (the three built-in systems); "
                                                    "default car, or with --data the data card's system"),
    data: Optional[Path] = typer.Option(None, help="start from these trajectories (.npz, .csv or a Minari folder) "
                                                   "instead of generating iLQR data"),
    data_only: bool = typer.Option(False, "--data-only", help="with --data: ignore any true dynamics; evaluate on "
                                                              "the learned model and held-out episodes"),
    accept_reference: bool = ACCEPT_REFERENCE,
    quick: bool = typer.Option(False, help="a small, fast variant for a first look"),
    smoke: bool = typer.Option(False, hidden=True, help="a tiny study whose numbers mean nothing (for tests)"),
    out: Path = typer.Option(Path("study"), help="output folder"),
    force: bool = typer.Option(False, help="redo every stage, ignoring the cache"),
    family: bool = typer.Option(True, help="train the graded model family (the drone's model-mismatch study)"),
    methods: Optional[str] = typer.Option(None, help="comma-separated policies, contraction among them (default: "
                                                     "all three; with --quick, no contraction_rate)"),
    baselines: Optional[str] = typer.Option(None, help="comma-separated baselines: mpc, cql, or none "
                                                       "(default: both; with --quick, mpc)"),
    scenarios: Optional[str] = typer.Option(None, help="comma-separated perturbation scenarios: noise, shift, gain, "
                                                       "delay, wide, or none (default: all; with --quick, "
                                                       "delay); see docs/robustness.md"),
    tracking: Optional[Tracking] = TRACKING,
    seed: int = typer.Option(0, help="seed of the data, the networks and the evaluation starts"),
    min_kept: float = MIN_KEPT,
    seeds: int = typer.Option(1, min=1, help="full replicates, seeds SEED onwards, each in OUT/seed_S; the claims "
                                             "become paired tests across them (OUT/report.md)"),
    workers: Optional[int] = typer.Option(None, min=1, help="processes running independent stages side by side "
                                                            "(default: 2 on a CPU with 2 or more cores, 1 on a GPU; "
                                                            "with --executor ray: at most this many tasks at once)"),
    executor: Executor = typer.Option("local", help="local (this machine's processes) or ray (a Ray cluster; the ray extra)"),
    address: Optional[str] = typer.Option(None, help="with --executor ray: the cluster's address (default: a local "
                                                     "Ray instance); the --out folder must be visible to every node"),
):
    """Run the whole study: data, dynamics (family), policies, baselines, evaluation and report."""
    from . import methods as registry
    from .errors import InputError
    from .study import StudyConfig, make_executor, run_study

    given = None
    if data is not None:
        if system == "all":
            raise typer.BadParameter("a data set belongs to one system; pass its spec or leave --system out",
                                     param_hint="--system")
        given, sys_ = _load_dataset(data, system, data_only=data_only, accept_reference=accept_reference)
        names = [sys_]
        spec = None if data_only or not sys_.has_true_dynamics else (system or given.system_name)
    else:
        if data_only:
            raise typer.BadParameter("--data-only needs --data", param_hint="--data-only")
        system = system or "car"
        names = ["car", "drone", "pendulum"] if system == "all" else [system]
        spec = None
        for n in names:
            system_option(n)
    executor = executor.value
    if address is not None and executor != "ray":
        raise typer.BadParameter("--address needs --executor ray", param_hint="--address")
    try:
        runner = make_executor(workers, kind=executor, address=address)
    except InputError as exc:
        raise typer.BadParameter(exc.problem, param_hint="--executor") from None
    cfg = StudyConfig.smoke(seed=seed) if smoke else StudyConfig.quick(seed=seed) if quick else StudyConfig(seed=seed)
    from .scenarios import SCENARIOS

    if not family:
        cfg = cfg.replace(family_systems=())
    cfg = cfg.replace(tracking=tracking.value if tracking else None, data_min_kept=min_kept)
    if methods is not None:
        picked = _name_list(methods, "--methods", registry.POLICIES, other=("--baselines", registry.BASELINES),
                            none_ok=False)
        if registry.CONTRACTION.name not in picked:
            raise typer.BadParameter(f"the study needs {registry.CONTRACTION.name} among them", param_hint="--methods")
        cfg = cfg.replace(methods=picked)
    if baselines is not None:
        cfg = cfg.replace(baselines=_name_list(baselines, "--baselines", registry.BASELINES,
                                               other=("--methods", registry.POLICIES)))
    if scenarios is not None:
        cfg = cfg.replace(scenarios=_name_list(scenarios, "--scenarios", SCENARIOS))
    with _progress() as bar:
        task = bar.add_task("study", total=None, info="")

        def show(p) -> None:
            bar.update(task, completed=p.done, total=p.total, description="study", info=p.message)

        if seeds > 1:
            from .study import run_replicates

            replicated = run_replicates(names, cfg, out, seeds, force=force, progress_fn=show, dataset=given,
                                        spec=spec, executor=runner)
            result = replicated.replicates[replicated.seeds[0]]
        else:
            result = run_study(names, cfg, out, force=force, progress_fn=show, dataset=given, spec=spec,
                               executor=runner)
    Console().print(results_table(result))
    console.print(f"report: {out / 'report.md'}")


app.command("verify")(verify_command)
app.command("export")(export_command)


def main() -> None:
    from .compile_cache import enable

    enable()
    run_app(app)


if __name__ == "__main__":
    main()
