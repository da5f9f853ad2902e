"""What one system's policies train on: the learned models of the family (fitted or found), their
data views (u_r estimated from each model) and the states of D; shared by the study's jobs and the
batched training of seeds (:mod:`.replicates`)."""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Sequence

import numpy as np

from ..policy_training import PolicyConfig
from ..data import Dataset
from ..dynamics import DynamicsConfig, family_configs, verifiable_config
from .._io import write_json
from ..equilibrium import EquilibriumEstimate, data_view
from ..methods import CONTRACTION_RATE, PolicyMethod
from .config import StudyConfig
from .folder import VERIFIABLE, RunFolder
from .stages import Context, DynamicsStage, PolicyStage, TeacherStage, key_of


@dataclasses.dataclass(frozen=True)
class PolicyInputs:
    """What the policies of one system train on: learned models of the family by member index (and the
    verifiable model, :data:`~.folder.VERIFIABLE`, where a method trains on it), their stage keys and data
    views (u_r estimated from each), and the states of D."""

    ds: Dataset
    data_key: str
    models: dict[int | str, Any]
    dyn_reports: dict[int | str, dict[str, Any]]
    dyn_keys: dict[int | str, str]
    views: dict[int | str, Any]
    estimates: dict[int | str, Any]
    states: np.ndarray
    #: member index -> (the MPC teacher on that model, its stage key), where the study has one
    teachers: dict[int, tuple[Any, str]] = dataclasses.field(default_factory=dict)

    @staticmethod
    def model_index(method: PolicyMethod, i: int) -> int | str:
        """Which learned model ``method``'s policy for member ``i`` trains on."""
        return VERIFIABLE if method.verifiable_model else i

    def stage(self, method: PolicyMethod, i: int, config: StudyConfig, run: RunFolder) -> PolicyStage:
        sizes = {k: v for k, v in (("batch_size", config.policy_batch), ("n_starts", config.policy_starts)) if v}
        if config.teacher_weight:
            sizes["teacher_weight"] = config.teacher_weight
        args = dict(method.config_args)
        if config.metric_gamma is not None and method.objective.uses_metric and not args.get("metric_constant"):
            sizes["gamma"] = config.metric_gamma
        objective = method.objective
        if config.rate_margin is not None and method.name == CONTRACTION_RATE.name:  # the verifiable preset keeps its own
            objective = dataclasses.replace(objective, margin=config.rate_margin)
        j = self.model_index(method, i)
        cfg = PolicyConfig(objective=objective, steps=config.policy_steps * method.steps_factor, seed=config.seed,
                           tracking=config.tracking_of(self.views[j].name), **sizes, **args)
        teacher, teacher_key = self.teachers.get(j, (None, None))
        return PolicyStage(self.views[j], method, cfg, self.models[j], self.dyn_keys[j], self.states, run, i,
                           teacher, teacher_key, model_index=j)


def dynamics_stages(system, config: StudyConfig, run: RunFolder) -> list[DynamicsStage]:
    """The stages of one system's learned models: model 0, and the rest of the graded family."""
    ds, data_key = run.load_dataset(system), run.stage_key(run.data)
    sizes = {"batch_size": config.dynamics_batch} if config.dynamics_batch else {}
    base = DynamicsConfig(steps=config.dynamics_steps, seed=config.seed, **sizes)
    n_models = config.family_size_of(system.name)
    dyn_cfgs = family_configs(base, n_models, shared_network=config.family_shared_network) if n_models > 1 else [base]
    return [DynamicsStage(system, ds, data_key, cfg, run, i, len(dyn_cfgs)) for i, cfg in enumerate(dyn_cfgs)]


def verifiable_stage(first: DynamicsStage, run: RunFolder) -> DynamicsStage:
    """The stage of the verifiable learned model: model 0's (``first``) data and settings, with
    :func:`~contractlearn.dynamics.verifiable_config`'s network and steps."""
    return DynamicsStage(first.system, first.ds, first.data_key, verifiable_config(first.config), run, VERIFIABLE, 1)


def data_view_of(system, model, stage: DynamicsStage, seed: int):
    """:func:`~contractlearn.equilibrium.data_view` of ``stage``'s model, its u_r estimate kept beside the
    model (``equilibrium.json``): every job on the model needs it, and each estimate costs two
    compilations and some hundred L-BFGS steps (about a second here)."""
    path = stage.folder / "equilibrium.json"
    key = key_of(stage.key, seed, {k: v for k, v in system.describe().items() if k in ("x_ref", "control_box", "u_ref")})
    try:
        doc = json.loads(path.read_text())
        if doc.get("key") == key:
            return data_view(system, model, seed=seed, estimate=EquilibriumEstimate.from_json(doc["estimate"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass  # missing or unreadable: estimated again, and the file rewritten
    view, estimate = data_view(system, model, seed=seed)
    write_json(path, {"key": key, "estimate": estimate.to_json()})
    return view, estimate


def policy_inputs(system, config: StudyConfig, ctx: Context, members: Sequence[int] | None = None, *,
                  fitted: bool = False) -> PolicyInputs:
    """Fit (or load) the family ``members`` of one system (all by default), and build the data views
    the policies see. With ``fitted`` the members are ones another job has fitted: only loaded."""
    dyn_stages = dynamics_stages(system, config, ctx.folder)
    members = range(len(dyn_stages)) if members is None else members
    ds, data_key, base = dyn_stages[0].ds, dyn_stages[0].data_key, dyn_stages[0].config
    stages: dict[int | str, DynamicsStage] = {i: dyn_stages[i] for i in members}
    if 0 in members and config.fits_verifiable_model:
        stages[VERIFIABLE] = verifiable_stage(dyn_stages[0], ctx.folder)
    got = {i: stage.finished() if fitted else stage.get(ctx) for i, stage in stages.items()}
    models = {i: model for i, (model, _) in got.items()}
    # what training and MPC see of the system: its card, and u_r estimated from each learned model
    viewed = {i: data_view_of(system, model, stages[i], config.seed) for i, model in models.items()}
    # the states of D: in dataset-only mode only the training episodes, since the evaluation starts are
    # the first states of the held-out ones
    states = ds.states if system.has_true_dynamics else ds.split(seed=base.split_seed)[0].states
    teachers = {}
    if config.teacher_weight:
        for i in members:
            stage = TeacherStage(viewed[i][0], models[i], dyn_stages[i].key, config.mpc, config.seed, ctx.folder, i)
            # model 0's teacher is made by the job that fits it, before the policy jobs that read it; the
            # family's members have one job, which makes theirs
            teachers[i] = (stage.finished() if fitted and i == 0 else stage.get(ctx), stage.key)
    return PolicyInputs(ds, data_key, models, {i: r for i, (_, r) in got.items()},
                        {i: stage.key for i, stage in stages.items()}, {i: v for i, (v, _) in viewed.items()},
                        {i: e for i, (_, e) in viewed.items()}, states, teachers)


def planned_policies(config: StudyConfig, n_models: int) -> list[tuple[PolicyMethod, int]]:
    """Every (method, model index) whose policy the study trains."""
    return [(m, 0) for m in config.policies] + [(m, i) for i in range(1, n_models) for m in config.policies
                                                if m.in_family]
