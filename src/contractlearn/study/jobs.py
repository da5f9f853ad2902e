"""The study's jobs for one system, and the graph they form.

``data`` -> ``models`` (dynamics and family, the policies, MPC, each evaluated) and ``CQL`` side by
side -> ``summary`` (CQL's evaluation, the figures, the :class:`SystemResult`) in the calling process.
A job takes plain arguments (a system spec, the config as JSON, a folder) so that it runs unchanged
in this process, on a worker process or as a Ray task; it finds its inputs in the run folder.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..controllers import PolicyController
from ..data import Dataset
from ..dynamics import DTYPE, DynamicsConfig, family_configs
from ..equilibrium import data_view
from ..errors import MissingExtra
from ..evaluation import Criterion, evaluate, rollout
from ..methods import CONTRACTION, CQL, PolicyMethod
from ..mpc import MPCController
from ..results import FamilyRow, MethodResult, Robustness, Skipped, SystemResult
from ..contraction import PolicyConfig
from ..scenarios import ProcessNoise, Scenario, disturbance_of, evaluate_scenario, scenarios_for
from .config import StudyConfig
from .executors import Job, emit
from .folder import RunFolder
from .stages import (Context, CQLStage, DataStage, DynamicsStage, EvaluationStage, PolicyStage, curves_of, key_of,
                     rate_on_data)


def _context(ref, config_json: dict, folder, force: bool):
    from ..systems import make_system

    system = make_system(ref) if isinstance(ref, str) else ref
    ctx = Context(RunFolder(folder), force, say=lambda msg: emit(("say", msg)), advance=lambda n=1: emit(("advance", n)))
    return system, StudyConfig.from_json(config_json), ctx


def scenarios_of(system, config: StudyConfig) -> list[Scenario]:
    """The perturbation scenarios of the study: none where there are no true dynamics to perturb."""
    return scenarios_for(system, config.scenarios) if system.has_true_dynamics else []


def stage_count(system, config: StudyConfig) -> int:
    """How many stages one system's study has (the progress bar's total)."""
    n_models = config.family_size_of(system.name)
    family_policies = [m for m in config.policies if m.in_family]
    per_extra_model = 2 * len(family_policies) + (config.mpc_method is not None and config.mpc_method.in_family)
    per_scenario = len(config.policies) + (config.mpc_method is not None) + (config.cql_method is not None)
    return (1 + n_models + 2 * len(config.policies) + (config.mpc_method is not None)
            + (n_models - 1) * per_extra_model + 2 * (config.cql_method is not None)
            + len(scenarios_of(system, config)) * per_scenario)


def scenario_stage(system, config: StudyConfig, criterion: Criterion, folder: Path, key: str, label: str,
                   scenario: Scenario, make_controller, metric_of=None) -> EvaluationStage:
    """One method under one scenario, from the nominal evaluation's starts. With ``metric_of``, a
    function returning ``(policy, metric)``, the summary carries the contraction tube under noise."""

    def go():
        ev, traj = evaluate_scenario(system, make_controller(), scenario, n_starts=config.n_starts,
                                     seed=config.seed + 1000, criterion=criterion)
        summary = ev.summary()
        if metric_of is not None and isinstance(scenario, ProcessNoise):
            from ..tube import predict_tube

            w = disturbance_of(system, scenario, n_starts=config.n_starts, seed=config.seed + 1000)
            summary["tube"] = predict_tube(system, *metric_of(), traj.states, w, seed=config.seed).to_json()
        return summary, {"error": np.asarray(ev.error, np.float32)}

    return EvaluationStage(RunFolder.scenario(folder, scenario.name), key_of(key, scenario.to_json()),
                           f"{label} under {scenario.name}", go)


def data_job(ref, config_json, folder, force, spec=None, given: Dataset | None = None) -> float:
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    DataStage(system, config, ctx.folder, spec, given).get(ctx)
    return time.perf_counter() - t


def eval_setup(system, config: StudyConfig, ds: Dataset, model0) -> tuple[dict[str, Any], str]:
    """Where evaluation runs: the true dynamics from X0, or (dataset-only) the learned model."""
    if system.has_true_dynamics:
        return {"n_starts": config.n_starts, "seed": config.seed + 1000}, "true dynamics, starts drawn from X0"
    # the first states of episodes the model was not trained on
    _, val, test = ds.split(seed=DynamicsConfig().split_seed)
    firsts = np.stack([x[0] for d in (val, test) for x, _ in d.episodes()])
    return ({"x0s": jax.numpy.asarray(firsts, DTYPE), "step": model0},
            f"learned model 0, from the first states of the {len(firsts)} held-out episodes")


@dataclasses.dataclass(frozen=True)
class ModelsOutput:
    """What the ``models`` job hands to the summary (plain values: it crosses processes)."""

    timings_s: dict[str, float]
    criterion: dict[str, Any]
    evaluated_on: str
    eval_id: str
    dynamics: dict[str, Any]
    methods: dict[str, MethodResult]
    curves: dict[str, dict[str, Any]]
    model_family: list[FamilyRow]
    traces: dict[str, np.ndarray] | None
    equilibrium: dict[str, Any]
    #: scenario name -> method -> result (every method but CQL), and method -> tube
    robustness: dict[str, dict[str, MethodResult]]
    tubes: dict[str, dict[str, Any]]


@dataclasses.dataclass(frozen=True)
class PolicyInputs:
    """What the policies of one system train on: the learned models (the family), their stage keys and
    data views (u_r estimated from each), and the states of D."""

    ds: Dataset
    data_key: str
    models: list
    dyn_reports: list[dict[str, Any]]
    dyn_keys: list[str]
    views: list
    estimates: list
    states: np.ndarray

    def stage(self, method: PolicyMethod, i: int, config: StudyConfig, run: RunFolder) -> PolicyStage:
        sizes = {k: v for k, v in (("batch_size", config.policy_batch), ("n_starts", config.policy_starts)) if v}
        cfg = PolicyConfig(objective=method.objective, steps=config.policy_steps, seed=config.seed,
                           tracking=config.tracking_of(self.views[i].name), **sizes)
        return PolicyStage(self.views[i], method, cfg, self.models[i], self.dyn_keys[i], self.states, run, i)


def dynamics_stages(system, config: StudyConfig, run: RunFolder) -> list[DynamicsStage]:
    """The stages of one system's learned models: model 0, and the rest of the graded family."""
    ds, data_key = run.load_dataset(system), run.stage_key(run.data)
    sizes = {"batch_size": config.dynamics_batch} if config.dynamics_batch else {}
    base = DynamicsConfig(steps=config.dynamics_steps, seed=config.seed, **sizes)
    n_models = config.family_size_of(system.name)
    dyn_cfgs = family_configs(base, n_models, shared_network=config.family_shared_network) if n_models > 1 else [base]
    return [DynamicsStage(system, ds, data_key, cfg, run, i, len(dyn_cfgs)) for i, cfg in enumerate(dyn_cfgs)]


def policy_inputs(system, config: StudyConfig, ctx: Context) -> PolicyInputs:
    """Fit (or load) the dynamics models of one system, and build the data views the policies see."""
    dyn_stages = dynamics_stages(system, config, ctx.folder)
    ds, data_key, base = dyn_stages[0].ds, dyn_stages[0].data_key, dyn_stages[0].config
    fitted = [s.get(ctx) for s in dyn_stages]
    models = [m for m, _ in fitted]
    # what training and MPC see of the system: its card, and u_r estimated from each learned model
    views, estimates = zip(*(data_view(system, model, seed=config.seed) for model in models))
    # the states of D: in dataset-only mode only the training episodes, since the evaluation starts are
    # the first states of the held-out ones
    states = ds.states if system.has_true_dynamics else ds.split(seed=base.split_seed)[0].states
    return PolicyInputs(ds, data_key, models, [r for _, r in fitted], [s.key for s in dyn_stages], list(views),
                        list(estimates), states)


def planned_policies(config: StudyConfig, n_models: int) -> list[tuple[PolicyMethod, int]]:
    """Every (method, model index) whose policy the study trains."""
    return [(m, 0) for m in config.policies] + [(m, i) for i in range(1, n_models) for m in config.policies
                                                if m.in_family]


def models_job(ref, config_json, folder, force) -> ModelsOutput:
    """Dynamics (and family), the policies and MPC, each evaluated: everything but CQL."""
    system, config, ctx = _context(ref, config_json, folder, force)
    run = ctx.folder
    name, criterion, timings = system.name, Criterion(), {}
    t = time.perf_counter()
    inputs = policy_inputs(system, config, ctx)
    ds, data_key, models, dyn_reports, dyn_keys = (inputs.ds, inputs.data_key, inputs.models, inputs.dyn_reports,
                                                   inputs.dyn_keys)
    views, estimates, states = inputs.views, inputs.estimates, inputs.states
    timings["dynamics"] = time.perf_counter() - t
    eval_kw, evaluated_on = eval_setup(system, config, ds, models[0])
    eval_id = key_of(config.n_starts, config.seed, criterion.to_json(), evaluated_on, data_key)

    def run_eval(ctrl):
        return evaluate(system, ctrl, criterion=criterion, **eval_kw)

    trained: dict[tuple[str, int], Any] = {}

    policy_lambda = PolicyConfig().lambda_

    def policy(method: PolicyMethod, i: int):
        if (method.name, i) not in trained:
            trained[method.name, i] = inputs.stage(method, i, config, run).get(ctx)
        return trained[method.name, i]

    def evaluate_policy(method: PolicyMethod, i: int) -> tuple[MethodResult, dict]:
        tp = policy(method, i)
        with_rate = i == 0 and tp.metric is not None

        def go():
            ev, traj = run_eval(PolicyController(tp.policy))
            summary = ev.summary()
            if with_rate:
                summary.update(rate_on_data(system, models[i], tp.policy, tp.metric, states, config.seed,
                                            lambda_=policy_lambda))
            return summary, curves_of(ev, traj)

        summary, curve = EvaluationStage(run.evaluation(method.name, i), key_of(tp.key, eval_id),
                                         f"{name}: evaluating {method.name} on model {i + 1}", go).get(ctx)
        return MethodResult(**summary, train_time_s=tp.train_time_s), curve

    def evaluate_mpc(i: int) -> tuple[MethodResult, dict]:
        def go():
            ev, traj = run_eval(MPCController.for_system(views[i], models[i], config.mpc))
            return {**ev.summary(), "config": config.mpc.to_json()}, curves_of(ev, traj)

        summary, curve = EvaluationStage(run.mpc(i), key_of(dyn_keys[i], views[i].describe(), config.mpc.to_json(),
                                                            eval_id),
                                         f"{name}: MPC on model {i + 1}", go).get(ctx)
        return MethodResult(**summary), curve

    methods: dict[str, MethodResult] = {}
    curves: dict[str, dict] = {}
    t = time.perf_counter()
    for method in config.policies:
        methods[method.name], curves[method.name] = evaluate_policy(method, 0)
    timings["policies_and_evaluation"] = time.perf_counter() - t
    mpc = config.mpc_method
    if mpc is not None:
        t = time.perf_counter()
        methods[mpc.name], curves[mpc.name] = evaluate_mpc(0)
        timings["mpc"] = time.perf_counter() - t

    robustness: dict[str, dict[str, MethodResult]] = {}
    tubes: dict[str, dict[str, Any]] = {}
    scenarios = scenarios_of(system, config)
    if scenarios:
        t = time.perf_counter()
        for sc in scenarios:
            row = robustness.setdefault(sc.name, {})
            for method in config.policies:
                tp = policy(method, 0)
                stage = scenario_stage(system, config, criterion, run.policy(method.name, 0), key_of(tp.key, eval_id),
                                       f"{name}: {method.name}", sc, lambda tp=tp: PolicyController(tp.policy),
                                       None if tp.metric is None else lambda tp=tp: (tp.policy, tp.metric))
                summary = dict(stage.get(ctx)[0])
                if "tube" in summary:
                    tubes[method.name] = summary.pop("tube")
                row[method.name] = MethodResult(**summary)
            if mpc is not None:
                stage = scenario_stage(system, config, criterion, run.mpc(0),
                                       key_of(dyn_keys[0], views[0].describe(), config.mpc.to_json(), eval_id),
                                       f"{name}: MPC", sc,
                                       lambda: MPCController.for_system(views[0], models[0], config.mpc))
                row[mpc.name] = MethodResult(**stage.get(ctx)[0])
        timings["robustness"] = time.perf_counter() - t

    family: list[FamilyRow] = []
    if len(models) > 1:
        t = time.perf_counter()
        in_family = [m for m in config.policies if m.in_family] + ([mpc] if mpc is not None and mpc.in_family else [])
        for i in range(len(models)):
            row = {}
            for method in in_family:
                if i == 0:
                    row[method.name] = methods[method.name]
                elif isinstance(method, PolicyMethod):
                    row[method.name] = evaluate_policy(method, i)[0].replace(train_time_s=None)
                else:
                    row[method.name] = evaluate_mpc(i)[0]
            family.append(FamilyRow(dyn_reports[i]["test_mse"], row))
        timings["family"] = time.perf_counter() - t

    traces = None
    if system.trace_groups:
        traces = _traces(system, models[0], policy(CONTRACTION, 0).policy, config.seed)
    return ModelsOutput(timings, criterion.to_json(), evaluated_on, eval_id, dyn_reports[0], methods, curves, family,
                        traces, estimates[0].to_json(), robustness, tubes)


def _traces(system, model, policy, seed) -> dict[str, np.ndarray]:
    """Two starts, the controlled learned model against the controlled true dynamics (paper Fig. 4)."""
    x0s = system.sample_initial(jax.random.PRNGKey(seed + 7), 2)
    ctrl = PolicyController(policy)
    true = rollout(system.step, ctrl, x0s, system.horizon).states
    learned = rollout(model, ctrl, x0s.astype(DTYPE), system.horizon).states
    return {"true": np.asarray(true), "learned": np.asarray(learned)}


@dataclasses.dataclass(frozen=True)
class CQLOutput:
    train_time_s: float
    config: dict[str, Any]
    stage_time_s: float
    key: str


def cql_job(ref, config_json, folder, force) -> CQLOutput | Skipped:
    """Train CQL (or find it cached); :class:`Skipped` says why it was not."""
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    try:
        from ..cql import CQLConfig, require_extra

        require_extra()
    except MissingExtra as exc:
        ctx.advance(2 + len(scenarios_of(system, config)))  # its training, evaluation and scenarios
        return Skipped(CQL.name, str(exc))
    run = ctx.folder
    ds, data_key = run.load_dataset(system), run.stage_key(run.data)
    cfg = CQLConfig(steps=config.cql_steps, seed=config.seed)
    stage = CQLStage(system, ds, data_key, cfg, run)
    train_time = stage.get(ctx)
    return CQLOutput(train_time, cfg.to_json(), time.perf_counter() - t, stage.key)


def summary_job(ref, config_json, folder, force, results: dict[str, Any]) -> SystemResult:
    """Evaluate CQL, draw the figures and assemble the system's result, from the other jobs' results."""
    system, config, ctx = _context(ref, config_json, folder, force)
    run, name = ctx.folder, system.name
    ds = run.load_dataset(system)
    core: ModelsOutput = results[f"{name} models"]
    timings = {"data": results[f"{name} data"], **core.timings_s}
    methods, curves, skipped = dict(core.methods), dict(core.curves), []
    cql = results.get(f"{name} CQL")
    if isinstance(cql, Skipped):
        skipped.append(cql)
    elif cql is not None:
        t = time.perf_counter()

        def go():
            from ..cql import CQLController, load_cql

            model0 = None if system.has_true_dynamics else run.load_dynamics(system)
            eval_kw, _ = eval_setup(system, config, ds, model0)
            ev, traj = evaluate(system, CQLController(load_cql(run.cql / "cql", system), system),
                                criterion=Criterion.from_json(core.criterion), **eval_kw)
            return ev.summary(), curves_of(ev, traj)

        summary, curves[CQL.name] = EvaluationStage(run.cql / "evaluation", key_of(cql.key, core.eval_id),
                                                    f"{name}: evaluating CQL", go).get(ctx)
        methods[CQL.name] = MethodResult(**summary, train_time_s=cql.train_time_s, config=cql.config)
        timings["cql"] = cql.stage_time_s + time.perf_counter() - t
    scenarios = scenarios_of(system, config)
    robustness = {s: dict(row) for s, row in core.robustness.items()}
    if scenarios and cql is not None and not isinstance(cql, Skipped):
        from ..cql import CQLController, load_cql

        t = time.perf_counter()
        criterion = Criterion.from_json(core.criterion)
        for sc in scenarios:
            stage = scenario_stage(system, config, criterion, run.cql, key_of(cql.key, core.eval_id), f"{name}: CQL",
                                   sc, lambda: CQLController(load_cql(run.cql / "cql", system), system))
            robustness.setdefault(sc.name, {})[CQL.name] = MethodResult(**stage.get(ctx)[0])
        timings["robustness"] = timings.get("robustness", 0.0) + time.perf_counter() - t
    from ..report import system_figures

    robust = (Robustness({s.name: s.describe(system) for s in scenarios}, robustness, core.tubes) if scenarios
              else None)
    figures = system_figures(run.figures, system, curves, core.model_family, core.traces,
                             Criterion.from_json(core.criterion), robustness=robust, nominal=methods)
    return SystemResult(
        system=name, settings={**system.describe(), "tracking": config.tracking_of(name)},
        data={"episodes": ds.num_episodes, "transitions": len(ds),
              **{k: v for k, v in ds.info.items() if k not in ("generator_settings", "system_card")}},
        dynamics=core.dynamics, equilibrium=core.equilibrium, criterion=core.criterion, evaluated_on=core.evaluated_on,
        has_true_dynamics=bool(system.has_true_dynamics), methods=methods, model_family=core.model_family,
        figures=figures, notes=[], timings_s=timings, skipped=tuple(skipped), robustness=robust)


def system_jobs(ref, config: StudyConfig, folder: Path, force: bool, *, spec=None, given=None,
                results: dict[str, Any]) -> list[Job]:
    """The jobs of one system's study; the summary reads the others' results from ``results``."""
    from ..systems import make_system

    system = make_system(ref) if isinstance(ref, str) else ref
    name, cfg, where = system.name, config.to_json(), str(folder)
    n_models = config.family_size_of(name)
    jobs = [Job(f"{name} data", data_job, (ref, cfg, where, force, spec, given), cost=1e9, local=given is not None),
            # rough costs in seconds, so that the longest jobs start first
            Job(f"{name} models", models_job, (ref, cfg, where, force), after=(f"{name} data",),
                cost=config.policy_steps * (3 + 2 * (n_models - 1)) * 0.05)]
    after = (f"{name} data", f"{name} models")
    if config.cql_method is not None:
        jobs.append(Job(f"{name} CQL", cql_job, (ref, cfg, where, force), after=(f"{name} data",),
                        cost=config.cql_steps * 0.09))
        after += (f"{name} CQL",)
    jobs.append(Job(f"{name} summary", summary_job, (ref, cfg, where, force, results), after=after, local=True))
    return jobs
