"""The study's stages. A stage is an object with its inputs, a cache ``key``, ``run`` and ``load``.

:meth:`Stage.get` loads a stage whose folder holds a ``stage.json`` of the same key, and otherwise
runs it. The marker is written last when a stage is done and removed first when it is redone, so a
kill in between never leaves a marker vouching for files of another key.
"""

from __future__ import annotations

import abc
import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from .._io import write_json, write_npz
from ..contraction import closed_loop, contraction_rates, contraction_terms, sample_ball
from ..policy_training import OPTIMISER, PolicyConfig, train_policy
from ..data import Dataset
from ..data.generate import ILQRDataConfig, generate_dataset
from ..dynamics import DTYPE, DynamicsConfig, LearnedDynamics, fit_dynamics
from ..methods import PolicyMethod
from ..policy import load_policy, save_policy
from ..policy_seeds import train_policies
from ..scaling import StateScaling


def key_of(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclasses.dataclass
class Context:
    """What every stage of one system shares: its run folder, ``force``, and the progress hooks
    (``say(message)`` when a stage starts work, ``advance(n)`` when stages are done)."""

    folder: Any  # RunFolder
    force: bool = False
    say: Callable[[str], None] = lambda message: None
    advance: Callable[[int], None] = lambda n=1: None


class Stage(abc.ABC):
    """A cached step of the study, in its own folder."""

    folder: Path
    label: str

    @property
    @abc.abstractmethod
    def key(self) -> str:
        """A hash of every input: a change of any of them redoes the stage."""

    @abc.abstractmethod
    def run(self) -> tuple[Any, dict[str, Any]]:
        """Do the work and write the files; return the output and what ``stage.json`` records."""

    @abc.abstractmethod
    def load(self, info: dict[str, Any]) -> Any:
        """The output of a finished stage, from its files and what ``stage.json`` recorded."""

    @property
    def done(self) -> bool:
        """Whether the folder holds this stage's result (a marker of the same key)."""
        marker = self.folder / "stage.json"
        return marker.exists() and json.loads(marker.read_text()).get("key") == self.key

    def finished(self) -> Any:
        """The output of this stage, which another job has run: loaded, never run (``--force`` included),
        and not counted again in the progress."""
        marker = self.folder / "stage.json"
        doc = json.loads(marker.read_text()) if marker.exists() else {}
        if doc.get("key") != self.key:
            raise RuntimeError(f"{self.label}: expected its finished result in {self.folder}")
        return self.load(doc)

    def get(self, ctx: Context) -> Any:
        marker = self.folder / "stage.json"
        doc = json.loads(marker.read_text()) if marker.exists() else {}
        key = self.key
        if not ctx.force and doc.get("key") == key:
            out = self.load(doc)
        else:
            marker.unlink(missing_ok=True)
            ctx.say(self.label)
            out, info = self.run()
            write_json(marker, {"key": key, **info})
        ctx.advance(1)
        return out


def dataset_digest(ds: Dataset) -> str:
    h = hashlib.sha256()
    for k in ("states", "controls", "next_states", "episode_ids"):
        h.update(np.ascontiguousarray(getattr(ds, k)).tobytes())
    return h.hexdigest()[:16]


class DataStage(Stage):
    """iLQR data on the true dynamics, or the given trajectories."""

    def __init__(self, system, config, folder, spec: str | None, given: Dataset | None = None):
        self.system, self.config, self.spec, self.given = system, config, spec, given
        self.folder = folder.data
        self.label = (f"{system.name}: the given data" if given is not None else
                      f"{system.name}: iLQR data ({config.episodes} episodes)")
        self.data_config = ILQRDataConfig(episodes=config.episodes, seed=config.seed, max_iter=config.data_max_iter,
                                          min_kept=config.data_min_kept)

    @property
    def key(self) -> str:
        name = self.system.name
        if self.given is not None:
            return key_of(name, "given", dataset_digest(self.given), self.system.describe())
        return key_of(name if self.spec in (None, name) else self.spec, self.data_config.to_json())

    def _given(self) -> Dataset:
        return dataclasses.replace(self.given, system_name=self.spec,
                                   info={**self.given.info, "system_card": self.system.describe()})

    def run(self):
        if self.given is not None:
            ds = self._given()
        else:
            ds = generate_dataset(self.system, self.data_config, checkpoint_dir=self.folder)
            ds = dataclasses.replace(ds, system_name=self.spec or self.system.name)
        ds.save(self.folder)
        return ds, {}

    def load(self, info):
        if self.given is not None:
            return self._given()
        return Dataset.load(self.folder / "dataset.npz", system=self.system)


class DynamicsStage(Stage):
    """One learned model f' (member ``index`` of the family)."""

    def __init__(self, system, ds: Dataset, data_key: str, config: DynamicsConfig, folder, index: int, count: int):
        self.system, self.ds, self.data_key, self.config, self.index = system, ds, data_key, config, index
        self.folder = folder.dynamics(index)
        self.label = (f"{system.name}: dynamics model {index + 1}/{count}" if isinstance(index, int)
                      else f"{system.name}: the {index} dynamics model")

    @property
    def key(self) -> str:
        return key_of(self.data_key, self.config.to_json())

    def run(self):
        (self.folder / "equilibrium.json").unlink(missing_ok=True)  # the estimate on the model this replaces
        model, rep = fit_dynamics(self.ds, angle_indices=self.system.angle_indices, config=self.config,
                                  checkpoint_dir=self.folder)
        model.save(self.folder / "model", system=self.system.name)
        write_json(self.folder / "dynamics.json", rep.to_json())
        return (model, rep.to_json()), {}

    def load(self, info):
        model = LearnedDynamics.load(self.folder / "model", n=self.system.n, m=self.system.m)
        return model, json.loads((self.folder / "dynamics.json").read_text())


class TeacherStage(Stage):
    """MPC's closed loops on learned model ``index`` from starts in X0 (:func:`~contractlearn.teacher.mpc_teacher`),
    the teacher every policy of the study is pulled toward (``StudyConfig.teacher_weight``)."""

    def __init__(self, system, model, dyn_key: str, mpc_config, seed: int, folder, index: int):
        self.system, self.model, self.dyn_key, self.mpc_config, self.seed = system, model, dyn_key, mpc_config, seed
        self.folder = folder.path / f"teacher_{index}"
        self.label = f"{system.name}: MPC teacher on model {index + 1}"

    @property
    def key(self) -> str:
        # the system here is the data view: the boxes, x_r and u_r estimated from the model
        return key_of(self.dyn_key, self.system.describe(), self.mpc_config.to_json(), self.seed)

    def run(self):
        from ..teacher import mpc_teacher

        teacher = mpc_teacher(self.system, self.model, seed=self.seed, config=self.mpc_config)
        if not len(teacher.states):
            raise RuntimeError(f"{self.label}: no closed loop of MPC reached x_r, so there is nothing to teach; "
                               "train without the teacher (teacher_weight 0)")
        write_npz(self.folder / "teacher.npz", states=teacher.states, controls=teacher.controls)
        return teacher, {"converged": teacher.converged, "states": len(teacher.states)}

    def load(self, info):
        from ..teacher import Teacher

        with np.load(self.folder / "teacher.npz", allow_pickle=False) as f:
            return Teacher(f["states"], f["controls"], info["converged"])


@dataclasses.dataclass(frozen=True)
class TrainedPolicy:
    policy: Any
    metric: Any
    train_time_s: float
    key: str


class PolicyStage(Stage):
    """A policy of ``method`` for member ``index`` of the family, trained on learned model ``model_index``
    (``index`` itself, or :data:`~.folder.VERIFIABLE`), which its header records."""

    def __init__(self, system, method: PolicyMethod, config: PolicyConfig, model, dyn_key: str, states, folder,
                 index: int, teacher=None, teacher_key: str | None = None, model_index: int | str | None = None):
        self.system, self.method, self.config, self.model = system, method, config, model
        self.dyn_key, self.states, self.teacher, self.teacher_key = dyn_key, states, teacher, teacher_key
        self.folder = folder.policy(method.name, index)
        self.model_index = index if model_index is None else model_index
        on = f"model {index + 1}" if self.model_index == index else f"the {self.model_index} model"
        self.label = f"{system.name}: {method.name} policy on {on}"

    @property
    def key(self) -> str:
        # the system here is the data view: its u_r is the estimate from the model
        digest = hashlib.sha256(np.ascontiguousarray(self.states).tobytes()).hexdigest()[:16]
        parts = (self.dyn_key, self.system.describe(), self.config.to_json(), digest, OPTIMISER)
        return key_of(*parts, self.teacher_key) if self.teacher_key is not None else key_of(*parts)

    def run(self):
        res = train_policy(self.system, self.model, self.states, self.config, checkpoint_dir=self.folder,
                           teacher=self.teacher)
        save_policy(self.folder / "policy", res.policy, res.metric, self.system,
                    {"config": res.config.to_json(), "model": self.model_index})
        return TrainedPolicy(res.policy, res.metric, res.train_time_s, self.key), {"train_time_s": res.train_time_s}

    def load(self, info):
        pol, met, _ = load_policy(self.folder / "policy", self.system)
        return TrainedPolicy(pol, met, info["train_time_s"], self.key)


def _batch_to_run(stages: list, ctx: Context, what: str) -> list:
    """The stages not yet done, their markers removed, when two or more are left to run as one batch
    of seeds (the same settings apart from the seed); otherwise none (one trains in its own study)."""
    todo = [s for s in stages if not s.done]
    if len(todo) < 2:
        return []
    first = todo[0].config
    if any(s.config.replace(seed=first.seed) != first for s in todo):
        raise ValueError(f"a batch of seeds needs one {what} config, apart from the seed")
    for s in todo:
        (s.folder / "stage.json").unlink(missing_ok=True)
    ctx.say(f"{todo[0].label}: {len(todo)} seeds at once")
    return todo


def fit_together(stages: list[DynamicsStage], ctx: Context, checkpoint_dir: Path | None = None) -> int:
    """The dynamics stages not yet done (one per seed: the same settings, each its own seed and data)
    fitted as one batch of seeds (:func:`~contractlearn.dynamics_seeds.fit_dynamics_seeds`), each written as
    its own stage would write it. Returns how many were fitted."""
    from ..dynamics_seeds import fit_dynamics_seeds

    todo = _batch_to_run(stages, ctx, "dynamics")
    if not todo:
        return 0
    fitted = fit_dynamics_seeds([s.ds for s in todo], angle_indices=todo[0].system.angle_indices,
                                config=todo[0].config, seeds=[s.config.seed for s in todo],
                                checkpoint_dir=checkpoint_dir)
    for s, (model, rep) in zip(todo, fitted):
        model.save(s.folder / "model", system=s.system.name)
        write_json(s.folder / "dynamics.json", rep.to_json())
        write_json(s.folder / "stage.json", {"key": s.key, "trained_with_seeds": len(todo)})
    return len(todo)


def train_together(stages: list[PolicyStage], ctx: Context, checkpoint_dir: Path | None = None) -> int:
    """Train the stages not yet done (one per seed: the same method and settings, each its own seed,
    model and data) as one batch of seeds (:func:`~contractlearn.policy_seeds.train_policies`), and
    write each one's files and marker, so that each seed's study then finds its policy done.
    Returns how many were trained."""
    if any(s.teacher is not None for s in stages):
        raise ValueError("a batch of seeds trains without a teacher; train each seed's policies in its own study")
    todo = _batch_to_run(stages, ctx, "policy")
    if not todo:
        return 0
    results = train_policies([s.system for s in todo], [s.model for s in todo], [s.states for s in todo],
                             todo[0].config, seeds=[s.config.seed for s in todo], checkpoint_dir=checkpoint_dir)
    for s, res in zip(todo, results):
        save_policy(s.folder / "policy", res.policy, res.metric, s.system,
                    {"config": res.config.to_json(), "model": s.model_index})
        write_json(s.folder / "stage.json", {"key": s.key, "train_time_s": res.train_time_s,
                                             "trained_with_seeds": len(todo)})
    return len(todo)


class EvaluationStage(Stage):
    """``evaluate()``'s (summary, curves), cached: ``stage.json`` holds the summary, ``curves.npz`` the curves."""

    def __init__(self, folder: Path, key: str, label: str, evaluate: Callable[[], tuple[dict, dict]]):
        self.folder, self._key, self.label, self._evaluate = folder, key, label, evaluate

    @property
    def key(self) -> str:
        return self._key

    def run(self):
        summary, curves = self._evaluate()
        write_npz(self.folder / "curves.npz", **{k: v for k, v in curves.items() if v is not None})
        return (summary, curves), {"summary": summary}

    def load(self, info):
        with np.load(self.folder / "curves.npz", allow_pickle=False) as f:
            return info["summary"], {"position_error": None, **{k: f[k] for k in f.files}}


class OfflineStage(Stage):
    """A d3rlpy baseline (BC, CQL: the ``cql`` extra) trained on the data."""

    def __init__(self, system, ds: Dataset, data_key: str, method, config, folder):
        self.system, self.ds, self.data_key, self.method, self.config = system, ds, data_key, method, config
        self.folder = folder.offline(method.name)
        self.label = f"{system.name}: {method.label} ({config.steps} steps)"

    @property
    def key(self) -> str:
        return key_of(self.data_key, self.config.to_json())

    def run(self):
        from ..offline_rl import save_offline, train_offline

        res = train_offline(self.ds, self.system, self.config, checkpoint_dir=self.folder)
        save_offline(self.folder / self.method.name, res.algo, self.system, self.config)
        return res.train_time_s, {"train_time_s": res.train_time_s}

    def load(self, info):
        return info["train_time_s"]


def curves_of(ev, traj) -> dict[str, Any]:
    """What the figures need of one method's evaluation (plain arrays: they travel between processes)."""
    return {"error": np.asarray(ev.error), "initial": np.asarray(ev.initial_error),
            "converged": np.asarray(ev.converged_error),
            "position_error": None if ev.position_error is None else np.asarray(ev.position_error),
            "states": np.asarray(traj.states)}


def rate_on_data(system, model, policy, metric, states, seed, *, lambda_: float, n_points: int = 1024,
                 displacements: int = 16) -> dict[str, float]:
    """The exact rate rho on data points, and the paper's averaged criterion E_Delta[C] < 0 there: C's
    mean over ``displacements`` draws of Delta in the lambda-ball (``lambda_``, the policy's own)."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    xs = jnp.asarray(states[rng.choice(len(states), min(n_points, len(states)), replace=False)], DTYPE)
    scaling = StateScaling.from_box(system.state_box)
    g = closed_loop(model, policy)
    rho = np.asarray(jax.jit(lambda p: contraction_rates(metric, g, scaling, p))(xs))
    dz = sample_ball(jax.random.PRNGKey(seed), (xs.shape[0], displacements), system.n, lambda_)
    terms = jax.vmap(jax.vmap(lambda x, d: contraction_terms(metric, g, scaling, x, d), in_axes=(None, 0)))
    after, before = jax.jit(terms)(xs, dz)
    expected_c = np.mean(np.asarray(after) - np.asarray(before), axis=1)
    return {"rho_lt_1_fraction": float(np.mean(rho < 1.0)), "rho_median": float(np.median(rho)),
            "rho_max": float(np.max(rho)), "EC_neg_fraction": float(np.mean(expected_c < 0))}
