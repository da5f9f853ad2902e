"""The study's jobs for one system, and the graph they form.

``data`` -> ``models`` (learned model 0) -> a ``policy`` job per method, and ``MPC``, on it, each
evaluated -> the rest of the graded ``family``, whose models ``family models`` fits beside them;
beside them too, after ``data``, the d3rlpy baselines, trained and evaluated (:mod:`.offline_jobs`); then
``summary`` (the figures and the :class:`SystemResult`) in the calling process. Where each method is
evaluated is :mod:`.evaluations`.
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
from ..dynamics import DTYPE
from ..evaluation import Criterion, evaluate, rollout
from ..methods import CONTRACTION, NO_CONTRACTION, PolicyMethod
from ..mpc import MPCController
from ..results import FamilyRow, MethodResult, Robustness, SystemResult
from ..policy_training import PolicyConfig
from .config import StudyConfig
from .executors import Job, emit
from .folder import RunFolder
from .evaluations import evaluation_setup, scenario_stage, scenarios_of
from .inputs import PolicyInputs, dynamics_stages, policy_inputs
from .offline_jobs import gather_offline, job_name, offline_job
from .stages import Context, DataStage, EvaluationStage, curves_of, key_of, rate_on_data


def _context(ref, config_json: dict, folder, force: bool):
    from ..systems import make_system

    system = make_system(ref) if isinstance(ref, str) else ref
    ctx = Context(RunFolder(folder), force, say=lambda msg: emit(("say", msg)), advance=lambda n=1: emit(("advance", n)))
    return system, StudyConfig.from_json(config_json), ctx


def stage_count(system, config: StudyConfig) -> int:
    """How many stages one system's study has (the progress bar's total)."""
    n_models = config.family_size_of(system.name)
    family_policies = [m for m in config.policies if m.in_family]
    per_extra_model = 2 * len(family_policies) + (config.mpc_method is not None and config.mpc_method.in_family)
    n_offline = len(config.offline_methods)
    per_scenario = len(config.policies) + (config.mpc_method is not None) + n_offline
    n_verifications = (1 + bool(system.has_true_dynamics)) if config.verify_boxes else 0
    n_teachers = n_models if config.teacher_weight else 0
    return (1 + n_models + config.fits_verifiable_model + n_teachers + 2 * len(config.policies) + (config.mpc_method is not None)
            + (n_models - 1) * per_extra_model + 2 * n_offline
            + len(scenarios_of(system, config)) * per_scenario + n_verifications)


def data_job(ref, config_json, folder, force, spec=None, given: Dataset | None = None) -> float:
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    DataStage(system, config, ctx.folder, spec, given).get(ctx)
    return time.perf_counter() - t


@dataclasses.dataclass(frozen=True)
class ModelsOutput:
    """What the ``models`` job (learned model 0) hands to the summary (plain values: it crosses processes)."""

    timings_s: dict[str, float]
    criterion: dict[str, Any]
    evaluated_on: str
    eval_id: str
    dynamics: dict[str, Any]
    equilibrium: dict[str, Any]


@dataclasses.dataclass(frozen=True)
class PartOutput:
    """What the ``policy``, ``MPC`` and ``family`` jobs hand to the summary: each fills its part."""

    timings_s: dict[str, float]
    methods: dict[str, MethodResult] = dataclasses.field(default_factory=dict)
    curves: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    #: scenario name -> method -> result, and method -> tube
    robustness: dict[str, dict[str, MethodResult]] = dataclasses.field(default_factory=dict)
    tubes: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    traces: dict[str, np.ndarray] | None = None
    #: the family's rows from member 1 on (member 0's is the nominal results)
    family: list[FamilyRow] = dataclasses.field(default_factory=list)


class _Evaluator:
    """Trains (or finds) each method on the learned models of ``inputs`` and evaluates it, for one job.

    Every job evaluates from the same starts, under the same criterion (``eval_id``), so an evaluation
    is cached by the same key whichever job runs it."""

    def __init__(self, system, config: StudyConfig, ctx: Context, inputs: PolicyInputs, model0):
        self.system, self.config, self.ctx, self.inputs = system, config, ctx, inputs
        setup = evaluation_setup(system, config, inputs.ds, inputs.data_key, model0)
        self.criterion, self.eval_kw, self.evaluated_on, self.eval_id = (setup.criterion, setup.kwargs,
                                                                          setup.evaluated_on, setup.id)
        self._trained: dict[tuple[str, int], Any] = {}
        self._mpc: dict[int, MPCController] = {}

    def _evaluate(self, ctrl):
        return evaluate(self.system, ctrl, criterion=self.criterion, **self.eval_kw)

    def policy(self, method: PolicyMethod, i: int):
        if (method.name, i) not in self._trained:
            self._trained[method.name, i] = self.inputs.stage(method, i, self.config, self.ctx.folder).get(self.ctx)
        return self._trained[method.name, i]

    def evaluate_policy(self, method: PolicyMethod, i: int) -> tuple[MethodResult, dict]:
        tp, name = self.policy(method, i), self.system.name
        with_rate = i == 0 and tp.metric is not None

        def go():
            ev, traj = self._evaluate(PolicyController(tp.policy))
            summary = ev.summary()
            if with_rate:
                model = self.inputs.models[self.inputs.model_index(method, i)]
                summary.update(rate_on_data(self.system, model, tp.policy, tp.metric,
                                            self.inputs.states, self.config.seed, lambda_=PolicyConfig().lambda_))
            return summary, curves_of(ev, traj)

        summary, curve = EvaluationStage(self.ctx.folder.evaluation(method.name, i), key_of(tp.key, self.eval_id),
                                         f"{name}: evaluating {method.name} on model {i + 1}", go).get(self.ctx)
        return MethodResult(**summary, train_time_s=tp.train_time_s), curve

    def mpc(self, i: int) -> MPCController:
        # one per model: the nominal run and every scenario share it (its terminal cost solves a Riccati recursion)
        if i not in self._mpc:
            self._mpc[i] = MPCController.for_system(self.inputs.views[i], self.inputs.models[i], self.config.mpc)
        return self._mpc[i]

    def mpc_key(self, i: int) -> str:
        return key_of(self.inputs.dyn_keys[i], self.inputs.views[i].describe(), self.config.mpc.to_json(),
                      self.eval_id)

    def evaluate_mpc(self, i: int) -> tuple[MethodResult, dict]:
        def go():
            ev, traj = self._evaluate(self.mpc(i))
            return {**ev.summary(), "config": self.config.mpc.to_json()}, curves_of(ev, traj)

        summary, curve = EvaluationStage(self.ctx.folder.mpc(i), self.mpc_key(i),
                                         f"{self.system.name}: MPC on model {i + 1}", go).get(self.ctx)
        return MethodResult(**summary), curve


def _model0(system, config: StudyConfig, ctx: Context):
    """Learned model 0 where evaluation runs on it (dataset-only mode), else None."""
    return None if system.has_true_dynamics else ctx.folder.load_dynamics(system)


def models_job(ref, config_json, folder, force) -> ModelsOutput:
    """Learned model 0, fitted (or found), and what every evaluation on the system shares."""
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    inputs = policy_inputs(system, config, ctx, [0])
    ev = _Evaluator(system, config, ctx, inputs, inputs.models[0])
    return ModelsOutput({"dynamics": time.perf_counter() - t}, ev.criterion.to_json(), ev.evaluated_on, ev.eval_id,
                        inputs.dyn_reports[0], inputs.estimates[0].to_json())


def policy_job(ref, config_json, folder, force, method_name: str) -> PartOutput:
    """One policy method on model 0, evaluated nominally and under every scenario (and, for the
    paper's contraction policy, the traces of the double-pendulum figure)."""
    system, config, ctx = _context(ref, config_json, folder, force)
    method = next(m for m in config.policies if m.name == method_name)
    inputs = policy_inputs(system, config, ctx, [0], fitted=True)
    ev = _Evaluator(system, config, ctx, inputs, inputs.models[0])
    t = time.perf_counter()
    result, curve = ev.evaluate_policy(method, 0)
    timings = {"policies_and_evaluation": time.perf_counter() - t}
    robustness: dict[str, dict[str, MethodResult]] = {}
    tubes: dict[str, dict[str, Any]] = {}
    t = time.perf_counter()
    tp = ev.policy(method, 0)
    for sc in scenarios_of(system, config):
        stage = scenario_stage(system, config, ev.criterion, ctx.folder.policy(method.name, 0),
                               key_of(tp.key, ev.eval_id), f"{system.name}: {method.name}", sc,
                               lambda: PolicyController(tp.policy),
                               None if tp.metric is None else lambda: (tp.policy, tp.metric))
        summary = dict(stage.get(ctx)[0])
        if "tube" in summary:
            tubes[method.name] = summary.pop("tube")
        robustness[sc.name] = {method.name: MethodResult(**summary)}
    if robustness:
        timings["robustness"] = time.perf_counter() - t
    traces = None
    if system.trace_groups and method.name == CONTRACTION.name:
        traces = _traces(system, inputs.models[0], tp.policy, config.seed)
    return PartOutput(timings, {method.name: result}, {method.name: curve}, robustness, tubes, traces)


def mpc_job(ref, config_json, folder, force) -> PartOutput:
    """MPC on model 0, evaluated nominally and under every scenario."""
    system, config, ctx = _context(ref, config_json, folder, force)
    inputs = policy_inputs(system, config, ctx, [0], fitted=True)
    ev = _Evaluator(system, config, ctx, inputs, inputs.models[0])
    name = config.mpc_method.name
    t = time.perf_counter()
    result, curve = ev.evaluate_mpc(0)
    timings = {"mpc": time.perf_counter() - t}
    robustness = {}
    t = time.perf_counter()
    for sc in scenarios_of(system, config):
        stage = scenario_stage(system, config, ev.criterion, ctx.folder.mpc(0), ev.mpc_key(0), f"{system.name}: MPC",
                               sc, lambda: ev.mpc(0))
        robustness[sc.name] = {name: MethodResult(**stage.get(ctx)[0])}
    if robustness:
        timings["robustness"] = time.perf_counter() - t
    return PartOutput(timings, {name: result}, {name: curve}, robustness)


def family_models_job(ref, config_json, folder, force) -> dict[str, float]:
    """The graded family's models from member 1 on, fitted (or found)."""
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    for stage in dynamics_stages(system, config, ctx.folder)[1:]:
        stage.get(ctx)
    return {"family": time.perf_counter() - t}


def family_job(ref, config_json, folder, force) -> PartOutput:
    """The graded family from member 1 on: the in-family methods on each model, evaluated."""
    system, config, ctx = _context(ref, config_json, folder, force)
    t = time.perf_counter()
    members = range(1, config.family_size_of(system.name))
    inputs = policy_inputs(system, config, ctx, members, fitted=True)
    ev = _Evaluator(system, config, ctx, inputs, _model0(system, config, ctx))
    mpc = config.mpc_method
    rows = []
    for i in members:
        row = {m.name: ev.evaluate_policy(m, i)[0].replace(train_time_s=None) for m in config.policies
               if m.in_family}
        if mpc is not None and mpc.in_family:
            row[mpc.name] = ev.evaluate_mpc(i)[0]
        rows.append(FamilyRow(inputs.dyn_reports[i]["test_mse"], row))
    return PartOutput({"family": time.perf_counter() - t}, family=rows)

def _traces(system, model, policy, seed) -> dict[str, np.ndarray]:
    """Two starts, the controlled learned model against the controlled true dynamics (paper Fig. 4)."""
    x0s = system.sample_initial(jax.random.PRNGKey(seed + 7), 2)
    ctrl = PolicyController(policy)
    true = rollout(system.step, ctrl, x0s, system.horizon).states
    learned = rollout(model, ctrl, x0s.astype(DTYPE), system.horizon).states
    return {"true": np.asarray(true), "learned": np.asarray(learned)}


def summary_job(ref, config_json, folder, force, results: dict[str, Any], tag: str = "") -> SystemResult:
    """Draw the figures and assemble the system's result, from the other jobs' results
    (named with ``tag``, :func:`system_jobs`)."""
    system, config, ctx = _context(ref, config_json, folder, force)
    run, name = ctx.folder, system.name
    results = {k[len(tag):]: v for k, v in results.items() if k.startswith(tag)}
    ds = run.load_dataset(system)
    core: ModelsOutput = results[f"{name} models"]
    # in the order of the report's tables: the policies as configured, then MPC
    parts: list[PartOutput] = [results[f"{name} {p}"] for p in [f"policy {m.name}" for m in config.policies]
                               + ["MPC", "family"] if f"{name} {p}" in results]
    timings = {"data": results[f"{name} data"], **core.timings_s, **results.get(f"{name} family models", {}),
               **results.get(f"{name} verification", {})}
    methods, curves, skipped = {}, {}, []
    robustness: dict[str, dict[str, MethodResult]] = {}
    tubes: dict[str, dict[str, Any]] = {}
    traces = None
    for part in parts:
        for k, v in part.timings_s.items():
            timings[k] = timings.get(k, 0.0) + v
        methods.update(part.methods)
        curves.update(part.curves)
        for sc, row in part.robustness.items():
            robustness.setdefault(sc, {}).update(row)
        tubes.update(part.tubes)
        traces = part.traces if part.traces is not None else traces
    model_family: list[FamilyRow] = []
    if config.family_size_of(name) > 1:
        mpc = config.mpc_method
        in_family = [m for m in config.policies if m.in_family] + ([mpc] if mpc is not None and mpc.in_family else [])
        model_family = [FamilyRow(core.dynamics["test_mse"], {m.name: methods[m.name] for m in in_family})]
        model_family += results[f"{name} family"].family
    gather_offline(system, config, results, methods, curves, robustness, timings, skipped)
    scenarios = scenarios_of(system, config)
    from ..figures import system_figures

    robust = (Robustness({s.name: s.describe(system) for s in scenarios}, robustness, tubes) if scenarios
              else None)
    figures = system_figures(run.figures, system, curves, model_family, traces,
                             Criterion.from_json(core.criterion), robustness=robust, nominal=methods)
    start_tests: tuple = ()
    if CONTRACTION.name in curves and NO_CONTRACTION.name in curves:
        from ..paired import start_claims

        start_tests = tuple(start_claims(curves[CONTRACTION.name], curves[NO_CONTRACTION.name],
                                         Criterion.from_json(core.criterion).ratio, seed=config.seed))
    return SystemResult(
        system=name, settings={**system.describe(), "tracking": config.tracking_of(name),
                                **{k: v for k in ("teacher_weight", "metric_gamma", "rate_margin") if (v := getattr(config, k))}},
        data={"episodes": ds.num_episodes, "transitions": len(ds),
              **{k: v for k, v in ds.info.items() if k not in ("generator_settings", "system_card")}},
        dynamics=core.dynamics, equilibrium=core.equilibrium, criterion=core.criterion, evaluated_on=core.evaluated_on,
        has_true_dynamics=bool(system.has_true_dynamics), methods=methods, model_family=model_family,
        figures=figures, notes=[], timings_s=timings, skipped=tuple(skipped), robustness=robust,
        start_tests=start_tests)


def system_jobs(ref, config: StudyConfig, folder: Path, force: bool, *, spec=None, given=None,
                results: dict[str, Any], tag: str = "") -> list[Job]:
    """The jobs of one system's study, each name prefixed by ``tag``; the summary reads the others'
    results from ``results``.

    Each policy method on model 0 and its MPC are separate jobs, and so is the rest of the family, so
    that two workers share one system's work instead of one worker running it in a chain. A job's ``cost`` is
    a rough estimate, in seconds, of the longest chain of work from its start to the summary (the
    measured stage times, docs/design.md), so that the jobs others wait on start first."""
    from ..systems import make_system

    system = make_system(ref) if isinstance(ref, str) else ref
    name, cfg, where = system.name, config.to_json(), str(folder)
    args = (ref, cfg, where, force)
    n_models = config.family_size_of(name)
    n_scenarios = len(scenarios_of(system, config))
    policy = (8 + 0.06 * config.policy_steps) * (1 + 0.1 * n_scenarios)
    policies = len(config.policies) * policy
    mpc = 10 + 0.05 * config.n_starts * (1 + n_scenarios) if config.mpc_method is not None else 0.0
    models = 5 + 0.025 * config.dynamics_steps
    family = (n_models - 1) * (10 + 0.3 * policies)
    family_models = (n_models - 1) * 0.7 * models
    data = f"{tag}{name} data"
    jobs = [Job(data, data_job, (ref, cfg, where, force, spec, given), cost=1e9, local=given is not None),
            Job(f"{tag}{name} models", models_job, args, after=(data,), cost=models + max(policy, mpc) + family),
            *(Job(f"{tag}{name} policy {m.name}", policy_job, args + (m.name,), after=(f"{tag}{name} models",),
                  cost=policy + family) for m in config.policies)]
    if config.mpc_method is not None:
        jobs.append(Job(f"{tag}{name} MPC", mpc_job, args, after=(f"{tag}{name} models",), cost=mpc + family))
    if n_models > 1:
        # its methods after model 0's: with the quick study's shared network the family runs their
        # compiled programs, which two jobs side by side would each compile
        after = tuple(j.name for j in jobs if j.name != data) + (f"{tag}{name} family models",)
        jobs += [Job(f"{tag}{name} family models", family_models_job, args, after=(data,), cost=family_models + family),
                 Job(f"{tag}{name} family", family_job, args, cost=family, after=after)]
    for m in config.offline_methods:
        # 0.16 s a CQL step beside another worker (5000 steps in 790 s in the full study), so that it
        # starts before the policy jobs rather than three of them making the study's tail; BC's step is
        # a regression, some ten times cheaper
        per_step = 0.15 if m.algorithm == "cql" else 0.015
        # dataset-only, it evaluates on learned model 0
        after = (data,) if system.has_true_dynamics else (data, f"{tag}{name} models")
        jobs.append(Job(f"{tag}{job_name(name, m)}", offline_job, args + (m.name,), after=after,
                        cost=config.offline_config(m).steps * per_step))
    if config.verify_boxes:
        from ..methods import CONTRACTION_VERIFIABLE
        from .verification import verification_job

        # compilation, then some 2 to 8 ms a box on the learned loop, per closed loop verified
        jobs.append(Job(f"{tag}{name} verification", verification_job, args,
                        after=(f"{tag}{name} policy {CONTRACTION_VERIFIABLE.name}",),
                        cost=(1 + bool(system.has_true_dynamics)) * (60 + 0.005 * config.verify_boxes)))
    jobs.append(Job(f"{tag}{name} summary", summary_job, (ref, cfg, where, force, results, tag),
                    after=tuple(j.name for j in jobs), local=True))
    return jobs
