"""The ``contractlearn reproduce`` command (registered by :mod:`contractlearn.cli`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .console import SYSTEM_HELP, console, progress_bar as _progress, results_table, system_option
from .options import ACCEPT_REFERENCE, MIN_KEPT, TRACKING, Executor, Tracking, load_dataset as _load_dataset, name_list

#: boxes bounded by the verification of the learned loop with ``--verify`` (the true loop's in
#: ``verify``'s proportion, :func:`contractlearn.study.verification.loop_boxes`): the full study's
#: (``verify``'s own default), and the quick study's (a first look at the report's Verified section, its
#: verdicts from a small search)
VERIFY_BOXES = 1_000_000
QUICK_VERIFY_BOXES = 2500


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
    baselines: Optional[str] = typer.Option(None, help="comma-separated baselines: mpc, bc, cql, or none "
                                                       "(default: all three; with --quick, mpc and bc)"),
    scenarios: Optional[str] = typer.Option(None, help="comma-separated perturbation scenarios: noise, shift, gain, "
                                                       "delay, wide, or none (default: all; with --quick, "
                                                       "none); see docs/robustness.md"),
    tracking: Optional[Tracking] = TRACKING,
    verify: bool = typer.Option(False, "--verify", help="also train the verifiable policy (contraction_verifiable) and "
                                "verify it soundly on its learned closed loop, and the true one where there is one, "
                                "into the report's Verified section"),
    verify_boxes: Optional[int] = typer.Option(None, min=1, help="with --verify: boxes bounded by the learned loop's "
                                               f"verification (default {VERIFY_BOXES}; with --quick, "
                                               f"{QUICK_VERIFY_BOXES}); the true loop's gets a fifth"),
    teacher_weight: float = typer.Option(0.0, min=0.0, help="pull every policy toward MPC's closed loops on the "
                                         "learned model with this weight (for robots whose inputs saturate; "
                                         "0: none, the paper's method)"),
    policy_steps: Optional[int] = typer.Option(None, min=1, help="training steps of every policy, the ablations' "
                                               "alike (default 2000; with --quick, 200)"),
    metric_gamma: Optional[float] = typer.Option(None, help="the bound gamma of every "
                                                 "policy's state-dependent metric (default 1)"),
    rate_margin: Optional[float] = typer.Option(None, help="the rate variant's "
                                                "margin: its hinge is on rho above 1 - margin (default 0.02)"),
    seed: int = typer.Option(0, help="seed of the data, the networks and the evaluation starts"),
    min_kept: float = MIN_KEPT,
    seeds: int = typer.Option(1, min=1, help="full replicates, seeds SEED onwards, each in OUT/seed_S; the claims "
                                             "become paired tests across them (OUT/report.md)"),
    resample_data: bool = typer.Option(True, "--resample-data/--same-data",
                                       help="with --seeds and --data: each seed trains on its own bootstrap of the "
                                            "given episodes (default), or all on the same episodes"),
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
    cfg = cfg.replace(tracking=tracking.value if tracking else None, data_min_kept=min_kept,
                      teacher_weight=teacher_weight)
    if policy_steps is not None:
        cfg = cfg.replace(policy_steps=policy_steps)
    cfg = cfg.replace(metric_gamma=metric_gamma, rate_margin=rate_margin)
    if methods is not None:
        picked = name_list(methods, "--methods", registry.POLICIES, other=("--baselines", registry.BASELINES),
                            none_ok=False)
        if registry.CONTRACTION.name not in picked:
            raise typer.BadParameter(f"the study needs {registry.CONTRACTION.name} among them", param_hint="--methods")
        cfg = cfg.replace(methods=picked)
    if baselines is not None:
        cfg = cfg.replace(baselines=name_list(baselines, "--baselines", registry.BASELINES,
                                               other=("--methods", registry.POLICIES)))
    if scenarios is not None:
        cfg = cfg.replace(scenarios=name_list(scenarios, "--scenarios", SCENARIOS))
    if verify_boxes is not None and not verify:
        raise typer.BadParameter("--verify-boxes needs --verify", param_hint="--verify-boxes")
    if verify:
        verifiable = registry.CONTRACTION_VERIFIABLE.name
        boxes = verify_boxes or (QUICK_VERIFY_BOXES if quick or smoke else VERIFY_BOXES)
        cfg = cfg.replace(methods=cfg.methods + (verifiable,) * (verifiable not in cfg.methods), verify_boxes=boxes)
    with _progress() as bar:
        task = bar.add_task("study", total=None, info="")

        def show(p) -> None:
            bar.update(task, completed=p.done, total=p.total, description="study", info=p.message)

        if seeds > 1:
            from .study import run_replicates

            replicated = run_replicates(names, cfg, out, seeds, force=force, progress_fn=show, dataset=given,
                                        spec=spec, executor=runner, resample_data=resample_data)
            result = replicated.replicates[replicated.seeds[0]]
        else:
            result = run_study(names, cfg, out, force=force, progress_fn=show, dataset=given, spec=spec,
                               executor=runner)
    Console().print(results_table(result))
    console.print(f"report: {out / 'report.md'}")
