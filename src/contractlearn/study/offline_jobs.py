"""The study's jobs for the d3rlpy baselines (BC, CQL): training beside the JAX stages, and their
evaluation in the summary, nominally and under every scenario, from the same starts as every method."""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

from ..errors import MissingExtra
from ..evaluation import Criterion, evaluate
from ..methods import OfflineRLMethod
from ..results import MethodResult, Skipped
from .stages import EvaluationStage, OfflineStage, curves_of, key_of


@dataclasses.dataclass(frozen=True)
class OfflineOutput:
    """What an offline baseline's training job hands to the summary (plain values: it crosses processes)."""

    train_time_s: float
    config: dict[str, Any]
    stage_time_s: float
    key: str


def job_name(name: str, method: OfflineRLMethod) -> str:
    return f"{name} {method.label}"


def offline_job(ref, config_json, folder, force, method_name: str) -> OfflineOutput | Skipped:
    """Train one d3rlpy baseline (or find it cached); :class:`Skipped` says why it was not."""
    from .jobs import _context, scenarios_of

    system, config, ctx = _context(ref, config_json, folder, force)
    method = next(m for m in config.offline_methods if m.name == method_name)
    t = time.perf_counter()
    try:
        from ..offline_rl import require_extra

        require_extra()
    except MissingExtra as exc:
        ctx.advance(2 + len(scenarios_of(system, config)))  # its training, evaluation and scenarios
        return Skipped(method.name, str(exc))
    run = ctx.folder
    cfg = config.offline_config(method)
    stage = OfflineStage(system, run.load_dataset(system), run.stage_key(run.data), method, cfg, run)
    train_time = stage.get(ctx)
    return OfflineOutput(train_time, cfg.to_json(), time.perf_counter() - t, stage.key)


def evaluate_offline(system, config, ctx, ds, core, results: dict[str, Any], methods: dict, curves: dict,
                     robustness: dict, timings: dict, skipped: list) -> None:
    """Evaluate each trained offline baseline of ``results`` (its job's output) into the summary's parts."""
    from ..offline_rl import OfflineController, load_offline
    from .jobs import eval_setup, scenario_stage, scenarios_of

    run, name = ctx.folder, system.name
    criterion = Criterion.from_json(core.criterion)
    for method in config.offline_methods:
        out = results.get(job_name(name, method))
        if out is None:
            continue
        if isinstance(out, Skipped):
            skipped.append(out)
            continue
        folder = run.offline(method.name)
        # loaded once, when first needed (a cached evaluation needs none); it holds no state between rollouts
        controller = functools.cache(lambda folder=folder, name=method.name:
                                     OfflineController(load_offline(folder / name, system), system))
        t = time.perf_counter()

        def go(controller=controller):
            model0 = None if system.has_true_dynamics else run.load_dynamics(system)
            eval_kw, _ = eval_setup(system, config, ds, model0)
            ev, traj = evaluate(system, controller(), criterion=criterion, **eval_kw)
            return ev.summary(), curves_of(ev, traj)

        summary, curves[method.name] = EvaluationStage(folder / "evaluation", key_of(out.key, core.eval_id),
                                                       f"{name}: evaluating {method.label}", go).get(ctx)
        methods[method.name] = MethodResult(**summary, train_time_s=out.train_time_s, config=out.config)
        timings[method.name] = out.stage_time_s + time.perf_counter() - t
        scenarios = scenarios_of(system, config)
        t = time.perf_counter()
        for sc in scenarios:
            stage = scenario_stage(system, config, criterion, folder, key_of(out.key, core.eval_id),
                                   f"{name}: {method.label}", sc, controller)
            robustness.setdefault(sc.name, {})[method.name] = MethodResult(**stage.get(ctx)[0])
        if scenarios:
            timings["robustness"] = timings.get("robustness", 0.0) + time.perf_counter() - t
