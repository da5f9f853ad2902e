"""The ``contractlearn`` command line. User errors print one line and exit with status 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from .errors import ContractLearnError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Learn contraction policies, with honest certificates, from offline robot data.")
console = Console(stderr=True)


def _progress() -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False)


SYSTEM_HELP = "car, drone, pendulum, an import path pkg.module:name, a file robots.py:name, or a system card .json"


def _system(spec: str):
    from .systems import make_system
    try:
        return make_system(spec)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--system") from None


def _system_for_data(ds, spec: Optional[str], data: Path, data_only: bool = False):
    """The system of a data set: ``--system``, else the one its card names, else a card it carries, else
    boxes and reference inferred from the data (dataset-only mode)."""
    from .systems import DataSystem

    if spec:
        sys_ = _system(spec)
    elif ds.system_name and not data_only:
        sys_ = _system(ds.system_name)
    elif isinstance(ds.info.get("system_card"), dict):
        sys_ = DataSystem.from_card(ds.info["system_card"], f"{data}: system_card")
    else:
        sys_ = DataSystem.infer(ds, name=Path(data).stem if Path(data).suffix else Path(data).name,
                                **({"dt": ds.info["dt"]} if isinstance(ds.info.get("dt"), float) else {}))
        console.print(f"[yellow]note:[/yellow] {data}: no system given; boxes and reference inferred from the data "
                      f"(x_r = mean final state). Pass --system card.json to set them.")
    if data_only and sys_.has_true_dynamics:
        sys_ = DataSystem.from_card(sys_.describe(), "system card")
    return sys_


def _load_dataset(data: Path, system: Optional[str], *, required: bool = True, data_only: bool = False):
    """Load and validate a data set against its system, and report states and inputs outside the boxes."""
    from .data import Dataset
    from .data.dataset import check_dimensions

    ds = Dataset.load(data)  # loaded once; the system, named by the card or --system, is checked after
    if not required and not system and not ds.system_name:
        return ds, None
    sys_ = _system_for_data(ds, system, data, data_only)
    check_dimensions(ds.states, ds.controls, sys_, str(data))
    for label, entry in ds.box_report(sys_).items():
        if entry["outside"]:
            console.print(f"[yellow]warning:[/yellow] {data}: {entry['outside']} of {entry['total']} {label} lie outside "
                          f"the {sys_.name} box (worst excess {entry['worst_excess']:.3g} at row {entry['worst_index']})")
    return ds, sys_


def _run_system_of(run: Path):
    """The system a ``reproduce`` folder was run with (its ``system.json``), else the data card's."""
    from .errors import InputError
    from .systems import DataSystem

    path = run / "system.json"
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"not readable JSON ({exc})") from None
    card = doc.get("card") if isinstance(doc, dict) else None
    if not isinstance(card, dict):
        raise InputError(path, "card", "expected the system card this run was made with")
    if doc.get("spec") and card.get("has_true_dynamics", True):
        return _system(doc["spec"])
    return DataSystem.from_card(card, str(path))


def _fmt(info: dict) -> str:
    return " ".join(f"{k}={v:.3g}" for k, v in info.items())


@app.command()
def data(
    system: str = typer.Option(..., help=SYSTEM_HELP),
    episodes: int = typer.Option(200, min=1, help="number of iLQR episodes"),
    seed: int = typer.Option(0, help="seed of the initial states"),
    out: Path = typer.Option(..., help="output folder; writes dataset.npz and dataset.json"),
):
    """Generate offline data with batched iLQR on the true dynamics."""
    from .data.generate import ILQRDataConfig, generate_dataset

    sys_ = _system(system)
    with _progress() as bar:
        task = bar.add_task(f"iLQR {system}", total=episodes, info="")
        ds = generate_dataset(sys_, ILQRDataConfig(episodes=episodes, seed=seed), checkpoint_dir=out,
                              progress=lambda done, total: bar.update(task, completed=done))
    from .systems.custom import portable_spec

    ds = type(ds)(**{**ds.__dict__, "system_name": portable_spec(system), "info": {**ds.info, "system_card": sys_.describe()}})
    ds.save(out)
    i = ds.info
    console.print(f"wrote {out / 'dataset.npz'}: {i['episodes']} episodes, reached {i['reached_fraction']:.1%} "
                  f"(tolerance {i['reach_tolerance']}), {i['solves_per_s']:.2f} solves/s, {i['wall_time_s']:.1f} s")


@app.command()
def convert(
    data: Path = typer.Option(..., help="dataset.npz, its folder, or a Minari dataset folder"),
    out: Path = typer.Option(..., help="output folder"),
    to: str = typer.Option("minari", help="minari or npz"),
    system: Optional[str] = typer.Option(None, help="system, to check dimensions and set the spaces (default: from the card)"),
    dataset_id: Optional[str] = typer.Option(None, help="Minari dataset id (default: SYSTEM-contractlearn-v0)"),
):
    """Convert a data set between the npz format and Minari (HDF5)."""

    if to not in ("minari", "npz"):
        raise typer.BadParameter(f"expected minari or npz, got {to!r}", param_hint="--to")
    ds, sys_ = _load_dataset(data, system, required=False)
    if to == "minari":
        ds.to_minari(out, dataset_id=dataset_id, system=sys_)
    else:
        ds.save(out)
    console.print(f"wrote {out} ({to}): {ds.num_episodes} episodes, {len(ds)} transitions")


@app.command("fit-dynamics")
def fit_dynamics_cmd(
    data: Path = typer.Option(..., help="dataset.npz (or its folder)"),
    out: Path = typer.Option(..., help="output folder"),
    system: Optional[str] = typer.Option(None, help="system (default: from the data-set card)"),
    family: int = typer.Option(0, min=0, max=6, help="also train a graded family of this many models"),
    steps: Optional[int] = typer.Option(None, min=1, help="Adam steps (default from the config)"),
    checkpoint_every: int = typer.Option(500, min=1, help="steps between checkpoints (a rerun resumes from the last)"),
    seed: int = typer.Option(0),
):
    """Train the learned dynamics f'(x,u) with the discounted multi-step loss."""
    from ._io import write_json
    from .dynamics import DynamicsConfig, family_configs, fit_dynamics

    ds, sys_ = _load_dataset(data, system)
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
    method: str = typer.Option("contraction", help="contraction, no-contraction or cql"),
    loss: str = typer.Option("paper", help="paper, rate or ratio (contraction only)"),
    dynamics: Optional[Path] = typer.Option(None, help="folder holding a dynamics checkpoint (not for cql)"),
    data: Path = typer.Option(..., help="dataset.npz (or a Minari folder) whose states form D"),
    out: Path = typer.Option(..., help="output folder"),
    system: Optional[str] = typer.Option(None),
    steps: Optional[int] = typer.Option(None, min=1),
    checkpoint_every: int = typer.Option(500, min=1, help="steps between checkpoints (a rerun resumes from the last)"),
    seed: int = typer.Option(0),
):
    """Train a policy: Algorithm 1, the contraction-free ablation (both on a frozen learned model), or CQL."""
    from ._io import write_json

    if method not in ("contraction", "no-contraction", "cql"):
        raise typer.BadParameter(f"expected contraction, no-contraction or cql, got {method!r}", param_hint="--method")
    if loss not in ("paper", "rate", "ratio"):
        raise typer.BadParameter(f"expected paper, rate or ratio, got {loss!r}", param_hint="--loss")
    if method == "cql":
        from .cql import CQLConfig, require_extra, save_cql, train_cql

        require_extra()  # a missing extra is reported before any work
        ds, sys_ = _load_dataset(data, system)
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
        console.print(f"wrote {path} ({res.train_time_s:.1f} s, {res.steps_per_s:.1f} steps/s). "
                      "It is a pickle (d3rlpy's format): load it only from a trusted source.")
        return
    from .contraction import PolicyConfig, train_policy
    from .dynamics import LearnedDynamics
    from .policy import save_policy

    if dynamics is None:
        raise typer.BadParameter(f"--method {method} trains on a learned model; pass its folder", param_hint="--dynamics")
    ds, sys_ = _load_dataset(data, system)
    model = LearnedDynamics.load(Path(dynamics) / "model", n=sys_.n, m=sys_.m)
    cfg = PolicyConfig(method=method, loss=loss, seed=seed, checkpoint_every=checkpoint_every)  # type: ignore[arg-type]
    if steps is not None:
        cfg = cfg.replace(steps=steps)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", cfg.to_json())
    with _progress() as bar:
        task = bar.add_task(f"{method} policy", total=cfg.steps, info="")
        res = train_policy(sys_, model, ds.states, cfg, checkpoint_dir=out,
                           progress=lambda s, t, i: bar.update(task, completed=s, info=_fmt(i)))
    save_policy(out / "policy", res.policy, res.metric, sys_, {"config": cfg.to_json(), "dynamics": str(dynamics)})
    console.print(f"wrote {out / 'policy.eqx'} ({res.train_time_s:.1f} s)")


@app.command()
def certify(
    run: Path = typer.Option(..., help="a system folder of `reproduce` (holding data/, dynamics_0/, policy_*_0/)"),
    policy: list[str] = typer.Option(["contraction", "contraction_rate"], help="which contraction policies"),
    quick: bool = typer.Option(False, help="smaller samples, for a first look"),
    seed: int = typer.Option(0),
):
    """Certify trained contraction policies: Lipschitz estimates, Lemma 1's epsilon, Proposition 2, exact rates."""
    import dataclasses as _dc

    import numpy as np

    from ._io import write_json
    from .certify import CHOICES, CertifyConfig, certify as run_certify
    from .dynamics import LearnedDynamics
    from .errors import InputError
    from .policy import load_policy

    from .data import Dataset

    run_sys = _run_system_of(run)
    if run_sys is None:
        ds, sys_ = _load_dataset(run / "data" / "dataset.npz", None)
    else:
        ds, sys_ = Dataset.load(run / "data" / "dataset.npz", system=run_sys), run_sys
    dyn_dir = run / "dynamics_0"
    model = LearnedDynamics.load(dyn_dir / "model", n=sys_.n, m=sys_.m)
    try:
        dyn_cfg = json.loads((dyn_dir / "dynamics.json").read_text())["config"]
    except (OSError, KeyError, json.JSONDecodeError) as exc:
        raise InputError(dyn_dir / "dynamics.json", "config", f"needed for the model's data split ({exc})") from None
    train, val, test = ds.split(seed=int(dyn_cfg.get("split_seed", 0)))
    held = _dc.replace(val, **{k: np.concatenate([getattr(val, k), getattr(test, k)])
                               for k in ("states", "controls", "next_states", "episode_ids")})
    cfg = CertifyConfig(seed=seed)
    if quick:
        cfg = cfg.replace(coverage_samples=10000, state_samples=1024, data_points=1024, displacements=8)
    out_path = run / "certificate.json"
    doc = json.loads(out_path.read_text()) if out_path.exists() else {}
    for name in policy:
        folder = run / f"policy_{name}_0"
        pol, met, header = load_policy(folder / "policy", sys_)
        if met is None:
            raise InputError(folder / "policy.json", "metric", "this policy has no contraction metric to certify")
        cfg_n = cfg.replace(lambda_=float(header.get("config", {}).get("lambda_", cfg.lambda_)))
        with _progress() as bar:
            task = bar.add_task(f"certify {name}", total=6, info="")
            cert = run_certify(sys_, model, pol, met, train, held, cfg_n,
                               progress=lambda msg: bar.update(task, advance=1, info=msg))
        doc[name] = cert.to_json()
        write_json(out_path, doc)
        _print_certificate(name, cert, CHOICES)
    console.print(f"wrote {out_path}")


@app.command()
def export(
    run: Path = typer.Option(..., help="a system folder of `reproduce`, or a `train` output folder"),
    policy: str = typer.Option("contraction_rate", help="with a reproduce folder: contraction, contraction_rate or no_contraction"),
    format: str = typer.Option("numpy", help="numpy (dependency-free weights plus a NumPy forward function)"),
    out: Optional[Path] = typer.Option(None, help="output folder (default RUN/export/POLICY)"),
    system: Optional[str] = typer.Option(None, help=SYSTEM_HELP + " (default: the run's)"),
):
    """Export a trained policy (and its metric) for deployment without JAX or contractlearn."""
    import numpy as np
    import jax

    from .errors import InputError
    from .export import export_numpy, verify_numpy
    from .policy import load_policy
    from .checkpoint import read_header

    if format != "numpy":
        raise typer.BadParameter(f"expected numpy, got {format!r} (ONNX is not offered yet; see docs/export.md)",
                                 param_hint="--format")
    if (run / "policy.json").exists():
        path, label = run / "policy", run.name
    else:
        path, label = run / f"policy_{policy}_0" / "policy", policy
        if not path.with_suffix(".json").exists():
            raise InputError(run, None, f"holds neither policy.json (a `train` folder) nor policy_{policy}_0/ "
                                        "(a `reproduce` system folder)")
    sys_ = _system(system) if system else _run_system_of(run)
    if sys_ is None:
        name = read_header(path, kind="policy").get("system")
        if not name:
            raise typer.BadParameter("the policy names no system; pass one", param_hint="--system")
        sys_ = _system(name)
    pol, met, header = load_policy(path, sys_)
    folder = out or run / "export" / label
    export_numpy(pol, folder, met, info={"system": sys_.describe(), "source": str(path)})
    check = verify_numpy(folder, pol, met, np.asarray(sys_.state_box.sample(jax.random.PRNGKey(0), 1024)))
    console.print(f"wrote {folder / 'policy.npz'} and {folder / 'policy_numpy.py'}; on 1024 states of X the NumPy "
                  f"policy differs from the policy as contractlearn's controllers run it (float64) by "
                  f"{check['u_vs_float64_jax']:.2g}, and from its float32 training-time evaluation by "
                  f"{check['u_vs_float32_jax']:.2g} (float32 rounding)")


def _print_certificate(name, cert, choices) -> None:
    t = Table(title=f"certificate: {name} (box-scaled units)")
    t.add_column("quantity")
    for c in choices:
        t.add_column(c)
    lip = cert.lipschitz
    for key, label in (("f_minus_fprime", "L_{f-f'}"), ("fprime", "L_f'"), ("u", "L_u"), ("g", "L_f'(x,u(x))"), ("C", "L_C")):
        t.add_row(label, *[("n/a" if lip[key][f] is None else f"{lip[key][f]:.4g}")
                           for f in ("sampled_max", "evt_upper", "naive_bound")])
    t.add_row("tau", *[f"{cert.tau[c]:.4g}" for c in choices])
    t.add_row("epsilon", *["n/a" if cert.epsilon[c] is None else f"{cert.epsilon[c]:.4g}" for c in choices])
    t.add_row("zeta", *["n/a" if cert.zeta[c] is None else f"{cert.zeta[c]:.4g}" for c in choices])
    for c_key in ("lambda_eps_tau_Lg", "lambda_(eps_tau+n_gamma)_Lffp_(1+Lu)", "lhs", "margin",
                  "largest_passing_L_f_minus_fprime"):
        t.add_row(c_key, *[("n/a" if cert.proposition2[c].get(c_key) is None else f"{cert.proposition2[c][c_key]:.4g}")
                           for c in choices])
    t.add_row("Proposition 2", *[{True: "holds", False: "does not hold", None: "n/a"}[cert.proposition2[c].get("holds")]
                                 for c in choices])
    Console().print(t)
    d, u = cert.contraction["data"], cert.contraction["uniform_X"]
    Console().print(f"e_max train {cert.data_fit['e_max_train']:.3g}, held-out {cert.data_fit['e_max_held_out']:.3g}; "
                    f"D >= {cert.coverage['D']:.3g} (sampled lower bound); gamma {cert.gamma:.3g}")
    Console().print(f"data: E[C]<0 on {d['C_neg_fraction']:.1%} (max {d['C_max']:.3g}, p95 {d['C_p95']:.3g}); "
                    f"rho<1 on {d['rho_lt_1_fraction']:.1%} (max {d['rho_max']:.3g}, p95 {d['rho_p95']:.3g})")
    Console().print(f"uniform X: E[C]<0 on {u['C_neg_fraction']:.1%}; rho<1 on {u['rho_lt_1_fraction']:.1%} "
                    f"(max {u['rho_max']:.3g}); min sigma(Theta) {min(d['sigma_min_theta'], u['sigma_min_theta']):.3g}")
    for k, v in cert.verdict.items():
        Console().print(f"{k}: {v}")


@app.command()
def reproduce(
    system: Optional[str] = typer.Option(None, help=SYSTEM_HELP + ", or all (the three built-in systems); "
                                                    "default car, or with --data the data card's system"),
    data: Optional[Path] = typer.Option(None, help="start from these trajectories (.npz, .csv or a Minari folder) "
                                                   "instead of generating iLQR data"),
    data_only: bool = typer.Option(False, "--data-only", help="with --data: ignore any true dynamics; evaluate on "
                                                              "the learned model and held-out episodes"),
    quick: bool = typer.Option(False, help="a small, fast variant for a first look"),
    smoke: bool = typer.Option(False, hidden=True, help="a tiny study whose numbers mean nothing (for tests)"),
    out: Path = typer.Option(Path("study"), help="output folder"),
    force: bool = typer.Option(False, help="redo every stage, ignoring the cache"),
    family: bool = typer.Option(True, help="train the graded model family (the drone's model-mismatch study)"),
    baselines: str = typer.Option("mpc,cql", help="comma-separated baselines: mpc, cql (empty for none)"),
    seed: int = typer.Option(0),
    workers: Optional[int] = typer.Option(None, min=1, help="processes running independent stages side by side "
                                                            "(default: 2 on a CPU with 2 or more cores, 1 on a GPU)"),
):
    """Run the whole study: data, dynamics (family), policies, baselines, evaluation and report."""
    from .study import StudyConfig, run_study

    given = None
    if data is not None:
        if system == "all":
            raise typer.BadParameter("a data set belongs to one system; pass its spec or leave --system out",
                                     param_hint="--system")
        given, sys_ = _load_dataset(data, system, data_only=data_only)
        names = [sys_]
        spec = None if data_only or not sys_.has_true_dynamics else (system or given.system_name)
    else:
        if data_only:
            raise typer.BadParameter("--data-only needs --data", param_hint="--data-only")
        system = system or "car"
        names = ["car", "drone", "pendulum"] if system == "all" else [system]
        spec = None
        for n in names:
            _system(n)
    cfg = StudyConfig.smoke(seed=seed) if smoke else StudyConfig.quick(seed=seed) if quick else StudyConfig(seed=seed)
    chosen = tuple(b for b in (x.strip() for x in baselines.split(",")) if b)
    unknown = sorted(set(chosen) - {"mpc", "cql"})
    if unknown:
        raise typer.BadParameter(f"unknown baseline {unknown[0]!r}; expected mpc or cql", param_hint="--baselines")
    cfg = cfg.replace(baselines=chosen, **({} if family else {"family_systems": ()}))
    with _progress() as bar:
        result = run_study(names, cfg, out, force=force, progress=bar, dataset=given, spec=spec, workers=workers)
    table = Table(title="tracking-error RMSE (" + "; ".join(sorted({r.get("evaluated_on", "true dynamics") for r in result["systems"].values()})) + ")")
    for col in ("system", "method", "RMSE", "stabilised", "median converged"):
        table.add_column(col)
    for name, sysres in result["systems"].items():
        for meth, s in sysres["methods"].items():
            rmse = f"{s['rmse_mean']:.3f} ± {s['rmse_std']:.3f}" if s["stabilizing"] else "N/A"
            table.add_row(name, meth, rmse, f"{s['stabilized_fraction']:.0%}", f"{s['converged_error_median']:.3g}")
    Console().print(table)
    console.print(f"report: {out / 'report.md'}")


def main() -> None:
    try:
        app()
    except ContractLearnError as exc:
        # escape: rich would read "[cql]" in "pip install 'contractlearn[cql]'" as markup and drop it
        console.print(f"[red]error:[/red] {escape(str(exc))}", soft_wrap=True)
        sys.exit(2)
    except KeyboardInterrupt:
        console.print("interrupted; completed stages and checkpoints are kept")
        sys.exit(130)
    except OSError as exc:  # an unwritable folder, a full disk: the environment's fault, not a bug
        where = f" {exc.filename}" if exc.filename else ""
        console.print(f"[red]error:[/red] cannot write or read{escape(where)}: {escape(exc.strerror or str(exc))}. "
                      "Files written before this point are complete and kept; nothing half-written was left.",
                      soft_wrap=True)
        sys.exit(3)


if __name__ == "__main__":
    main()
