"""The study's jobs for the d3rlpy baselines (BC, CQL): training beside the JAX stages, then their
evaluation, nominally and under every scenario, from the same starts as every method. Both run in the
job's worker, which has torch loaded already; the summary only gathers what the job hands back."""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

from ..errors import MissingExtra
from ..evaluation import evaluate
from ..methods import OfflineRLMethod
from ..results import MethodResult, Skipped
from .evaluations import evaluation_setup, scenario_stage, scenarios_of
from .stages import EvaluationStage, OfflineStage, curves_of, key_of


@dataclasses.dataclass(frozen=True)
class OfflineOutput:
    """What an offline baseline's job hands to the summary (plain values: it crosses processes)."""

    train_time_s: float
    config: dict[str, Any]
    #: the job's time: training (or finding it) and the nominal evaluation
    stage_time_s: float
    summary: dict[str, Any]
    curves: dict[str, Any]
    #: scenario name -> the summary under it
    robustness: dict[str, dict[str, Any]]
    robustness_time_s: float


def job_name(name: str, method: OfflineRLMethod) -> str:
    return f"{name} {method.label}"


def offline_job(ref, config_json, folder, force, method_name: str) -> OfflineOutput | Skipped:
    """Train one d3rlpy baseline (or find it cached) and evaluate it; :class:`Skipped` says why it was not."""
    from .jobs import _context

    system, config, ctx = _context(ref, config_json, folder, force)
    method = next(m for m in config.offline_methods if m.name == method_name)
    t = time.perf_counter()
    try:
        from ..offline_rl import require_extra

        require_extra()
    except MissingExtra as exc:
        ctx.advance(2 + len(scenarios_of(system, config)))  # its training, evaluation and scenarios
        return Skipped(method.name, str(exc))
    from ..offline_rl import OfflineController, load_offline

    run = ctx.folder
    cfg = config.offline_config(method)
    ds, data_key = run.load_dataset(system), run.stage_key(run.data)
    stage = OfflineStage(system, ds, data_key, method, cfg, run)
    train_time = stage.get(ctx)

    # dataset-only: on learned model 0, which the models job has fitted (this job runs after it there)
    setup = evaluation_setup(system, config, ds, data_key,
                             None if system.has_true_dynamics else run.load_dynamics(system))
    criterion, key = setup.criterion, key_of(stage.key, setup.id)
    folder = run.offline(method.name)
    # loaded once, when first needed (a cached evaluation needs none); it holds no state between rollouts
    controller = functools.cache(lambda: OfflineController(load_offline(folder / method.name, system), system))

    def go():
        ev, traj = evaluate(system, controller(), criterion=criterion, **setup.kwargs)
        return ev.summary(), curves_of(ev, traj)

    summary, curves = EvaluationStage(folder / "evaluation", key, f"{system.name}: evaluating {method.label}",
                                      go).get(ctx)
    stage_time = time.perf_counter() - t
    t = time.perf_counter()
    robustness = {sc.name: scenario_stage(system, config, criterion, folder, key, f"{system.name}: {method.label}",
                                          sc, controller).get(ctx)[0] for sc in scenarios_of(system, config)}
    return OfflineOutput(train_time, cfg.to_json(), stage_time, summary, curves, robustness,
                         time.perf_counter() - t)


def gather_offline(system, config, results: dict[str, Any], methods: dict, curves: dict, robustness: dict,
                   timings: dict, skipped: list) -> None:
    """Put each offline baseline's job output (in ``results``) into the summary's parts."""
    for method in config.offline_methods:
        out = results.get(job_name(system.name, method))
        if out is None:
            continue
        if isinstance(out, Skipped):
            skipped.append(out)
            continue
        methods[method.name] = MethodResult(**out.summary, train_time_s=out.train_time_s, config=out.config)
        curves[method.name] = out.curves
        timings[method.name] = out.stage_time_s
        for sc, summary in out.robustness.items():
            robustness.setdefault(sc, {})[method.name] = MethodResult(**summary)
        if out.robustness:
            timings["robustness"] = timings.get("robustness", 0.0) + out.robustness_time_s
