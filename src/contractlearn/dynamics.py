"""The learned dynamics model f'(x, u) and its discounted multi-step training (paper Section 6.1).

The network predicts the standardised increment ``(x_{t+1} - x_t - mu_d) / sigma_d`` from the
standardised features of ``(x_t, u_t)``, angles entering as (sin, cos). Training minimises the
discounted H-step open-loop prediction error along data windows (Venkatraman et al. 2015):

    L = sum_{h=1..H} gamma^(h-1) E || (x'_h - x_h) / sigma_d ||^2 / sum_h gamma^(h-1),

with ``x'_h`` the model rolled out from ``x_0`` under the recorded inputs.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from .angles import difference, wrap_angles
from .checkpoint import rebuild, save_checkpoint
from .config import FrozenConfig
from .data import Dataset
from .errors import InputError
from .networks import mlp, silu
from .training import run_training

ACTIVATIONS = {"silu": silu, "tanh": jnp.tanh, "relu": jax.nn.relu}
DTYPE = jnp.float32  # networks run in float32: about twice as fast as float64 here


def embed_state(x: Float[Array, "... n"], angle_indices: tuple[int, ...]) -> Float[Array, "... f"]:
    """Replace each angle by its (sin, cos); other states pass through."""
    if not angle_indices:
        return x
    idx = jnp.asarray(angle_indices)
    keep = [i for i in range(x.shape[-1]) if i not in angle_indices]
    ang = x[..., idx]
    return jnp.concatenate([x[..., jnp.asarray(keep, dtype=int)], jnp.sin(ang), jnp.cos(ang)], axis=-1)


class LearnedDynamics(eqx.Module):
    """f'(x, u) -> x_{t+1}: an MLP predicting the standardised increment, with its statistics."""

    mlp: eqx.nn.MLP
    feature_mean: Float[Array, " f"]
    feature_std: Float[Array, " f"]
    delta_mean: Float[Array, " n"]
    delta_std: Float[Array, " n"]
    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    angle_indices: tuple[int, ...] = eqx.field(static=True)
    width: int = eqx.field(static=True)
    depth: int = eqx.field(static=True)
    activation: str = eqx.field(static=True)

    def __init__(self, n, m, *, width=256, depth=3, activation="silu", angle_indices=(), key, stats=None):
        self.n, self.m = int(n), int(m)
        self.angle_indices = tuple(int(i) for i in angle_indices)
        self.width, self.depth, self.activation = int(width), int(depth), activation
        n_features = self.n + len(self.angle_indices) + self.m
        self.mlp = mlp(n_features, self.n, width, depth, activation=ACTIVATIONS[activation], key=key, dtype=DTYPE)
        stats = stats or {}
        self.feature_mean = jnp.asarray(stats.get("feature_mean", np.zeros(n_features)), DTYPE)
        self.feature_std = jnp.asarray(stats.get("feature_std", np.ones(n_features)), DTYPE)
        self.delta_mean = jnp.asarray(stats.get("delta_mean", np.zeros(self.n)), DTYPE)
        self.delta_std = jnp.asarray(stats.get("delta_std", np.ones(self.n)), DTYPE)

    def features(self, x, u):
        return jnp.concatenate([embed_state(x, self.angle_indices), u], axis=-1)

    def delta(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        z = (self.features(x.astype(DTYPE), u.astype(DTYPE)) - self.feature_mean) / self.feature_std
        return self.mlp(z) * self.delta_std + self.delta_mean

    def __call__(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        """One step of the learned model, ``x_{t+1} = x_t + delta(x_t, u_t)`` (single sample; vmap it), its
        angles wrapped into [-pi, pi) (:mod:`contractlearn.angles`)."""
        return wrap_angles(x + self.delta(x, u).astype(x.dtype), self.angle_indices)

    def architecture(self) -> dict[str, Any]:
        return {"n": self.n, "m": self.m, "width": self.width, "depth": self.depth,
                "activation": self.activation, "angle_indices": list(self.angle_indices)}

    def save(self, path, **extra) -> None:
        save_checkpoint(path, self, {"kind": "dynamics", **self.architecture(), **extra})

    @classmethod
    def load(cls, path, *, n: int | None = None, m: int | None = None) -> "LearnedDynamics":
        """Load a checkpoint; checks its format version and, if given, the system dimensions."""
        model, _ = rebuild(
            path, "dynamics",
            lambda h: cls(h["n"], h["m"], width=h["width"], depth=h["depth"], activation=h["activation"],
                          angle_indices=tuple(h["angle_indices"]), key=jax.random.PRNGKey(0)),
            n=n, m=m,
        )
        return model


@dataclasses.dataclass(frozen=True)
class DynamicsConfig(FrozenConfig):
    """Settings of :func:`fit_dynamics`. ``steps`` Adam steps on windows of ``horizon`` transitions."""

    width: int = 256
    depth: int = 3
    activation: str = "silu"
    horizon: int = 4
    discount: float = 0.8
    batch_size: int = 512
    steps: int = 6000
    learning_rate: float = 2e-3
    warmup_steps: int = 200
    weight_decay: float = 0.0
    #: Fraction of the training episodes used (the graded family uses less data).
    data_fraction: float = 1.0
    eval_every: int = 250
    #: Stop after this many evaluations without a validation improvement.
    patience: int = 8
    checkpoint_every: int = 500
    seed: int = 0
    split_seed: int = 0


@dataclasses.dataclass(frozen=True)
class DynamicsReport:
    """What :func:`fit_dynamics` measured (the contents of ``dynamics.json``)."""

    test_mse: float
    val_mse: float
    train_mse: float
    rollout_error: dict[str, float]
    train_time_s: float
    steps_run: int
    best_step: int
    samples_per_s: float
    config: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _windows(data: Dataset, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """All windows of ``horizon`` consecutive transitions: states [W, H+1, n], controls [W, H, m]."""
    xs, us = [], []
    for x, u in data.episodes():
        t = len(u)
        if t < horizon:
            continue
        idx = np.arange(t - horizon + 1)[:, None] + np.arange(horizon + 1)[None]
        xs.append(x[idx])
        us.append(u[idx[:, :-1]])
    if not xs:
        raise InputError("dataset", "episode_ids", f"no episode has {horizon} transitions for the multi-step loss")
    return np.concatenate(xs), np.concatenate(us)


def compute_stats(data: Dataset, angle_indices) -> dict[str, np.ndarray]:
    feats = np.asarray(jnp.concatenate([embed_state(jnp.asarray(data.states), tuple(angle_indices)),
                                        jnp.asarray(data.controls)], axis=-1))
    delta = difference(data.next_states, data.states, tuple(angle_indices))  # an angle's step across +-pi is small
    return {"feature_mean": feats.mean(0), "feature_std": feats.std(0) + 1e-6,
            "delta_mean": delta.mean(0), "delta_std": delta.std(0) + 1e-8}


def multistep_loss(model: LearnedDynamics, xs: Float[Array, "b h1 n"], us: Float[Array, "b h m"], discount: float,
                   weights=None):
    """The discounted multi-step prediction loss (module docstring), in standardised increments.
    ``weights`` (``[b]``, 0 or 1) leave out padding windows."""
    horizon = us.shape[1]

    def rollout(x0, u_seq):
        def body(x, u):
            x = model(x, u)
            return x, x
        return jax.lax.scan(body, x0, u_seq)[1]

    pred = jax.vmap(rollout)(xs[:, 0].astype(DTYPE), us.astype(DTYPE))
    err = difference(pred, xs[:, 1:].astype(DTYPE), model.angle_indices) / model.delta_std
    sq = jnp.sum(err**2, axis=-1)
    per_h = jnp.mean(sq, axis=0) if weights is None else (weights @ sq) / jnp.sum(weights)
    w = discount ** jnp.arange(horizon, dtype=DTYPE)
    return jnp.sum(w * per_h) / jnp.sum(w)


def one_step_mse(model: LearnedDynamics, data: Dataset) -> float:
    """Mean over transitions and states of (x_{t+1} - f'(x_t, u_t))^2, unnormalised (the paper's test loss)."""
    pred = jax.jit(jax.vmap(model))(jnp.asarray(data.states, DTYPE), jnp.asarray(data.controls, DTYPE))
    return float(np.mean(difference(np.asarray(pred, np.float64), data.next_states, model.angle_indices) ** 2))


def rollout_error(model: LearnedDynamics, data: Dataset, horizons=(10, 50, 100)) -> dict[str, float]:
    """Mean Euclidean error of the H-step open-loop prediction from each episode's start (NaN if too short)."""
    out = {}
    eps = list(data.episodes())
    roll = jax.jit(jax.vmap(lambda x0, us: jax.lax.scan(lambda x, u: (model(x, u),) * 2, x0, us)[1]))
    for h in horizons:
        sel = [(x, u) for x, u in eps if len(u) >= h]
        if not sel:
            out[str(h)] = float("nan")
            continue
        x0 = jnp.asarray(np.stack([x[0] for x, _ in sel]), DTYPE)
        us = jnp.asarray(np.stack([u[:h] for _, u in sel]), DTYPE)
        pred = np.asarray(roll(x0, us), np.float64)[:, -1]
        truth = np.stack([x[h] for x, _ in sel])
        out[str(h)] = float(np.mean(np.linalg.norm(difference(pred, truth, model.angle_indices), axis=-1)))
    return out


def _optimizer(config: DynamicsConfig):
    schedule = optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, config.warmup_steps, max(config.steps, config.warmup_steps + 1), config.learning_rate * 1e-2)
    return optax.adamw(schedule, weight_decay=config.weight_decay)


class _TrainState(eqx.Module):
    model: LearnedDynamics
    opt_state: Any
    best_model: LearnedDynamics
    step: jax.Array
    best_val: jax.Array
    best_step: jax.Array
    stale: jax.Array


def _setup(data: Dataset, angle_indices, config: DynamicsConfig):
    """The split, the untrained model (its statistics from the training split) and the windows."""
    train, val, test = data.split(seed=config.split_seed)
    if config.data_fraction < 1.0:
        keep = max(1, int(math.ceil(config.data_fraction * train.num_episodes)))
        train = train.select_episodes(np.arange(keep))
    stats = compute_stats(train, angle_indices)
    init_key, data_key = jax.random.split(jax.random.PRNGKey(config.seed))
    model = LearnedDynamics(data.n, data.m, width=config.width, depth=config.depth, activation=config.activation,
                            angle_indices=angle_indices, key=init_key, stats=stats)
    return (train, val, test), model, _windows(train, config.horizon), _windows(val, config.horizon), data_key


def _initial_train_state(model, opt) -> _TrainState:
    return _TrainState(model, opt.init(eqx.filter(model.mlp, eqx.is_array)), model, jnp.array(0),
                       jnp.array(jnp.inf, DTYPE), jnp.array(0), jnp.array(0))


def _chunk_function(config: DynamicsConfig, opt):
    """``chunk(state, xs, us, n_windows, vxs, vus, v_weights, data_key, n_steps) -> (state, train, val)``:
    ``n_steps`` Adam steps on windows drawn from the first ``n_windows``, then the validation loss and
    the best-model bookkeeping. A run whose validation loss has not improved for ``patience``
    evaluations is frozen, so that a batch of seeds (its ``vmap``) trains each as it trains alone."""
    params_filter = lambda mdl: mdl.mlp  # noqa: E731  (statistics stay frozen)

    def loss_fn(mlp, model, bx, bu):
        return multistep_loss(eqx.tree_at(params_filter, model, mlp), bx, bu, config.discount)

    def chunk(state: _TrainState, xs, us, n_windows, vxs, vus, v_weights, data_key, n_steps: int):
        dynamic, static = eqx.partition(state, eqx.is_array)
        active = state.stale < config.patience

        def body(dyn, _):
            st = eqx.combine(dyn, static)
            idx = jax.random.randint(jax.random.fold_in(data_key, st.step), (config.batch_size,), 0, n_windows)
            loss, grads = eqx.filter_value_and_grad(loss_fn)(st.model.mlp, st.model, xs[idx], us[idx])
            updates, opt_state = opt.update(grads, st.opt_state, eqx.filter(st.model.mlp, eqx.is_array))
            mlp = eqx.apply_updates(st.model.mlp, updates)
            new = dataclasses.replace(st, model=eqx.tree_at(params_filter, st.model, mlp), opt_state=opt_state,
                                      step=st.step + 1)
            new = jax.tree.map(lambda a, b: jnp.where(active, a, b), eqx.filter(new, eqx.is_array), dyn)
            return new, loss

        dynamic, losses = jax.lax.scan(body, dynamic, None, length=n_steps)
        state = eqx.combine(dynamic, static)
        val_loss = multistep_loss(state.model, vxs, vus, config.discount, v_weights)
        better = active & (val_loss < state.best_val)
        state = dataclasses.replace(
            state,
            best_model=eqx.combine(
                jax.tree.map(lambda a, b: jnp.where(better, a, b), eqx.filter(state.model, eqx.is_array),
                             eqx.filter(state.best_model, eqx.is_array)),
                eqx.filter(state.model, eqx.is_array, inverse=True)),
            best_val=jnp.where(better, val_loss, state.best_val),
            best_step=jnp.where(better, state.step, state.best_step),
            stale=jnp.where(better, 0, jnp.where(active, state.stale + 1, state.stale)),
        )
        return state, jnp.mean(losses), val_loss

    return chunk


def _report(best, splits, config: DynamicsConfig, steps_run: int, best_step: int, train_time: float) -> DynamicsReport:
    train, val, test = splits
    return DynamicsReport(
        test_mse=one_step_mse(best, test),
        val_mse=one_step_mse(best, val),
        train_mse=one_step_mse(best, train),
        rollout_error=rollout_error(best, test),
        train_time_s=train_time,
        steps_run=steps_run,
        best_step=best_step,
        samples_per_s=steps_run * config.batch_size * config.horizon / max(train_time, 1e-9),
        config=config.to_json(),
    )


def fit_dynamics(
    data: Dataset,
    *,
    angle_indices: tuple[int, ...] = (),
    config: DynamicsConfig = DynamicsConfig(),
    checkpoint_dir: str | Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> tuple[LearnedDynamics, DynamicsReport]:
    """Train f' on ``data`` (split by episode into train/val/test) and report its test figures.

    Early stopping and best-model selection use the validation split only. With ``checkpoint_dir``,
    the state is saved every ``config.checkpoint_every`` steps and a rerun resumes from it.
    ``progress(step, total, losses)`` is called at every evaluation.
    """
    splits, model, (xs_np, us_np), (vxs_np, vus_np), data_key = _setup(data, angle_indices, config)
    xs, us = jnp.asarray(xs_np, DTYPE), jnp.asarray(us_np, DTYPE)
    vxs, vus = jnp.asarray(vxs_np, DTYPE), jnp.asarray(vus_np, DTYPE)
    opt = _optimizer(config)
    run_chunk = eqx.filter_jit(_chunk_function(config, opt))

    def chunk(state, n):
        state, train_loss, val_loss = run_chunk(state, xs, us, xs.shape[0], vxs, vus, None, data_key, n)
        return state, {"train": train_loss, "val": val_loss}

    run = run_training(_initial_train_state(model, opt), chunk, name="dynamics", config_json=config.to_json(),
                       inputs=(xs, us, vxs, vus),
                       total=config.steps, chunk=config.eval_every, checkpoint_every=config.checkpoint_every,
                       checkpoint=Path(checkpoint_dir) / "dynamics_train" if checkpoint_dir is not None else None,
                       progress=progress, stop=lambda st: int(st.stale) >= config.patience)
    state = run.state
    return state.best_model, _report(state.best_model, splits, config, int(state.step), int(state.best_step),
                                     run.elapsed_s)


#: The learned model that ``verify`` can bound over boxes of X0's scale (docs/certificate.md, "A learned
#: model that can be verified"): two silu layers of 32 and weight decay, fitted four times as long as the
#: study's model, since it is a tenth of its cost a step. On the double pendulum its test MSE is within
#: 3 times the 256 x 3 model's, and its closed loop is bounded at a quarter of the cost a box.
VERIFIABLE_MODEL = dict(width=32, depth=2, weight_decay=0.1)


def verifiable_config(base: DynamicsConfig) -> DynamicsConfig:
    """``base`` (the study's model settings) with the verifiable model's network and four times its steps."""
    return base.replace(**VERIFIABLE_MODEL, steps=4 * base.steps)


def family_configs(base: DynamicsConfig, count: int = 5, *, shared_network: bool = False) -> list[DynamicsConfig]:
    """A graded family for the model-mismatch study: each member has less data, fewer steps and a
    smaller network than the one before (documented in docs/dynamics.md). With ``shared_network``
    every member keeps ``base``'s network and is graded by data and steps alone, so that the policies,
    MPC and rollouts on each member run the programs compiled for the first (the quick study's
    choice: there compilation, not training, is most of the cost)."""
    grades = [
        dict(),
        dict(width=128, depth=2, steps=base.steps // 2, data_fraction=0.5),
        dict(width=64, depth=2, steps=base.steps // 4, data_fraction=0.25),
        dict(width=32, depth=2, steps=base.steps // 8, data_fraction=0.12),
        dict(width=16, depth=1, steps=base.steps // 16, data_fraction=0.06),
        dict(width=8, depth=1, steps=base.steps // 32, data_fraction=0.04),
    ]
    if not 1 <= count <= len(grades):
        raise ValueError(f"family size must be between 1 and {len(grades)}, got {count}")
    if shared_network:
        grades = [{k: v for k, v in g.items() if k not in ("width", "depth")} for g in grades]
    return [base.replace(**g, patience=10**6) if g else base for g in grades[:count]]
