"""Training a policy (the paper's Algorithm 1 and its ablations) on a frozen learned model:
:class:`PolicyConfig` and :func:`train_policy`, with the optimiser, the jitted step and the resumable
loop. The objectives and the contraction quantities they use are :mod:`contractlearn.contraction`'s.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import FrozenConfig
from .contraction import (TRACKING_TIME_S, PaperLoss, PolicyObjective, RateLoss, closed_loop, contraction_rates,
                          metric_ball_points, sample_ball, steps_in)
from .dynamics import DTYPE, LearnedDynamics
from .methods import Tracking
from .policy import ContractionMetric, Policy
from .scaling import StateScaling
from .step_parts import concurrent_chunk_function, part_plan
from .training import chunk_length, run_training


@dataclasses.dataclass(frozen=True)
class PolicyConfig(FrozenConfig):
    """Settings of :func:`train_policy` (both the contraction policy and the ablation).

    ``objective`` is the loss (:class:`PaperLoss`, :class:`RateLoss`, :class:`RatioLoss` or
    :class:`TrackingOnly`). ``lambda_`` is the radius of the displacement ball in scaled units,
    ``alpha`` the tracking weight, ``k`` the tracking horizon in steps (``None``:
    :data:`TRACKING_TIME_S` of the system's time, 40 steps at dt 0.1 s), ``n_starts`` the size of the
    fresh set Y drawn from X0 at every step. ``tracking`` is what L_tr measures of each rollout: its
    error after k steps (``"final"``, the paper's) or its mean error over the k steps (``"mean"``).
    """

    objective: PolicyObjective = PaperLoss()
    lambda_: float = 0.1
    alpha: float = 1.0
    k: int | None = None
    tracking: Tracking = "final"
    n_starts: int = 64
    batch_size: int = 1024
    steps: int = 2000
    learning_rate: float = 1e-3
    policy_width: int = 128
    policy_depth: int = 2
    metric_width: int = 128
    metric_depth: int = 2
    #: Theta constant over the states (a learned matrix): far easier to verify soundly, since neither
    #: Theta(x) nor Theta(g(x)) then widens the bound (docs/certificate.md)
    metric_constant: bool = False
    gamma: float = 1.0
    w_lb: float = 0.1
    exact_equilibrium: bool = True
    log_every: int = 100
    checkpoint_every: int = 500
    seed: int = 0
    #: Weight of the teacher term (:mod:`contractlearn.teacher`): the mean squared difference, in units of
    #: U's half-widths, between u(x) and a teacher's input at ``teacher_batch`` of its states per step.
    #: 0 (the default) leaves the term out of the program; every objective gets it alike.
    teacher_weight: float = 0.0
    teacher_batch: int = 256

    def resolved(self, dt: float) -> "PolicyConfig":
        """These settings with every horizon in steps of ``dt``: what a training run records."""
        k = self.k if self.k is not None else steps_in(TRACKING_TIME_S, dt)
        return self.replace(k=k, objective=self.objective.resolved(dt))


@dataclasses.dataclass(frozen=True)
class PolicyTrainingResult:
    policy: Policy
    metric: ContractionMetric | None
    log: list[dict[str, float]]
    train_time_s: float
    config: PolicyConfig


class _State(eqx.Module):
    policy: Policy
    metric: ContractionMetric | None
    opt_state: Any
    step: jax.Array


def _trainable(policy, metric):
    # only the networks train; scalings, boxes and references are frozen leaves
    return (policy.mlp, None if metric is None else metric.mlp)


def _with_trainable(policy, metric, trainable):
    policy = eqx.tree_at(lambda p: p.mlp, policy, trainable[0])
    if metric is not None:
        metric = eqx.tree_at(lambda m: m.mlp, metric, trainable[1])
    return policy, metric


def policy_losses(params, dynamics, system_scaling, z_ref, x_data, x0s, dz, config: PolicyConfig, x_focus=None,
                  x_region=None, part="all"):
    """The training loss and its parts for one batch. Returns ``(loss, info)``.

    ``dynamics`` may be a tuple of learned models of the same data (an ensemble): the loss and its parts
    are then their means over the models, so the policy is trained to contract on each model's loop."""
    policy, metric = params
    if not isinstance(dynamics, tuple):
        return config.objective.loss(policy, metric, dynamics, system_scaling, z_ref, x_data, x0s, dz, config,
                                     x_focus, x_region, part)
    parts = [policy_losses(params, d, system_scaling, z_ref, x_data, x0s, dz, config, x_focus, x_region, part)
             for d in dynamics]
    return jax.tree.map(lambda *v: sum(v) / len(v), *parts)


def _initial_state(system, config: PolicyConfig, opt) -> tuple[_State, jax.Array]:
    """The untrained networks and optimiser state of seed ``config.seed``, and its loop key."""
    key = jax.random.PRNGKey(config.seed)
    kp, km, kloop = jax.random.split(key, 3)
    policy = Policy(system, width=config.policy_width, depth=config.policy_depth,
                    exact_equilibrium=config.exact_equilibrium, key=kp)
    metric = None
    if config.objective.uses_metric:
        metric = ContractionMetric(system, width=config.metric_width, depth=config.metric_depth,
                                   constant=config.metric_constant,
                                   gamma=config.gamma, w_lb=config.w_lb, key=km)
    return _State(policy, metric, opt.init(eqx.filter(_trainable(policy, metric), eqx.is_array)), jnp.array(0)), kloop


#: What :func:`_optimiser` builds; part of a study's policy stage key, so a change retrains.
OPTIMISER = "adam, cosine schedule, gradient clipped per network"


def _optimiser(config: PolicyConfig):
    """Adam on a cosine schedule, each network's gradient clipped by its own norm.

    One clip over both would couple them: a large metric gradient (the rate hinge's, early on) would
    shrink the policy's tracking step with it. On the real pendulum's (cos, sin) data that held the
    rate variant's policy, seed 0, at a tracking loss of 0.76 for all its steps; apart, 0.29."""
    schedule = optax.cosine_decay_schedule(config.learning_rate, max(config.steps, 1), 0.05)
    one = lambda: optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule))  # noqa: E731
    return optax.multi_transform({"policy": one(), "metric": one()}, _network_labels)


def _network_labels(trainable):
    policy, metric = trainable
    return jax.tree.map(lambda _: "policy", policy), jax.tree.map(lambda _: "metric", metric)


def _step_function(system, config: PolicyConfig, opt, batch: int):
    """One optimiser step ``(state, dynamics, data, n_data, kloop[, focus]) -> (state, info)``: a batch
    of ``batch`` of the first ``n_data`` rows of ``data``, fresh Delta x_t in the lambda-ball and a fresh
    Y from X0 (and, with ``focus``, the objective's ``focus_points`` rows of it). Pure in its arguments,
    so a batch of seeds is its ``vmap``."""
    loss_of = _batch_loss(system, config, batch)

    def step(st: _State, dynamics, data, n_data, kloop, focus=None, teacher=None):
        trainable = _trainable(st.policy, st.metric)
        (loss, info), grads = eqx.filter_value_and_grad(loss_of, has_aux=True)(
            trainable, st, dynamics, data, n_data, kloop, focus, teacher)
        return _apply(opt, st, grads), {"loss": loss, **info}

    return step


def _apply(opt, st: _State, grads) -> _State:
    trainable = _trainable(st.policy, st.metric)
    updates, opt_state = opt.update(grads, st.opt_state, eqx.filter(trainable, eqx.is_array))
    pol, met = _with_trainable(st.policy, st.metric, eqx.apply_updates(trainable, updates))
    return _State(pol, met, opt_state, st.step + 1)


def _batch_loss(system, config: PolicyConfig, batch: int):
    """``loss_of(trainable, state, dynamics, data, n_data, kloop, focus, teacher, part="all", starts=None)
    -> (loss, info)``: the loss of step ``state.step``'s batch (drawn from its key, so every part of one
    step sees the same batch), ``part`` of it (:data:`contractlearn.contraction.Part`), on the starts
    ``starts`` (a slice of Y; all of them by default). The teacher's term is in every part but
    ``"tracking"``."""
    scaling = StateScaling.from_box(system.state_box)
    x_ref = jnp.asarray(system.x_ref, DTYPE)
    z_ref = scaling.to_scaled(x_ref)
    x0_low = jnp.asarray(system.initial_box.low, DTYPE)
    x0_high = jnp.asarray(system.initial_box.high, DTYPE)

    u_half = jnp.asarray(system.control_box.half_width, DTYPE)

    def loss_of(trainable, st: _State, dynamics, data, n_data, kloop, focus=None, teacher=None, part="all",
                starts=None):
        k = jax.random.fold_in(kloop, st.step)
        k1, k2, k3 = jax.random.split(k, 3)
        idx = jax.random.randint(k1, (batch,), 0, n_data)
        dz = sample_ball(k2, (batch,), system.n, config.lambda_)
        x0s = jax.random.uniform(k3, (config.n_starts, system.n), DTYPE, x0_low, x0_high)
        if starts is not None:
            x0s = x0s[starts]
        x_focus = None
        if focus is not None:  # its own key, so that a run without a focus set draws what it always drew
            pick = jax.random.randint(jax.random.fold_in(k, 1), (config.objective.focus_points,), 0, focus.shape[0])
            x_focus = focus[pick]
        x_region = None
        if getattr(config.objective, "region", "x0") == "x0_ball":  # its own key, as for the focus set
            unit = sample_ball(jax.random.fold_in(k, 2), (config.objective.region_points,), system.n, 1.0)
            x_region = metric_ball_points(st.metric, scaling, x_ref, x0_low, x0_high, unit)

        params = _with_trainable(st.policy, st.metric, trainable)
        loss, info = policy_losses(params, dynamics, scaling, z_ref, data[idx], x0s, dz, config, x_focus, x_region,
                                   part)
        if teacher is None or not config.teacher_weight or part == "tracking":
            return loss, info
        # its own key, as for the focus set
        pick = jax.random.randint(jax.random.fold_in(k, 3), (config.teacher_batch,), 0, teacher[0].shape[0])
        x_teacher, u_teacher = teacher[0][pick], teacher[1][pick]
        l_teacher = jnp.mean(jnp.sum(((jax.vmap(params[0])(x_teacher) - u_teacher) / u_half) ** 2, axis=-1))
        return loss + config.teacher_weight * l_teacher, {**info, "L_teacher": l_teacher}

    return loss_of


def _chunk_runner(step, static_args):
    """``run_chunk(state, n_steps)`` for :func:`run_training`: ``n_steps`` of ``step`` in one lax.scan."""
    run_chunk = _chunk_function(step)
    return lambda state, n_steps: run_chunk(state, n_steps, static_args)


def _chunk_function(step):
    """``run_chunk(state, n_steps, args)``, jitted once: calls with new ``args`` of the same shapes (a new
    focus set each round) reuse its compilation."""

    @eqx.filter_jit
    def run_chunk(state, n_steps: int, args):
        dynamic, static = eqx.partition(state, eqx.is_array)

        def body(dyn, _):
            st, info = step(eqx.combine(dyn, static), *args)
            return eqx.filter(st, eqx.is_array), info

        dynamic, infos = jax.lax.scan(body, dynamic, None, length=n_steps)
        return eqx.combine(dynamic, static), jax.tree.map(jnp.mean, infos)

    return run_chunk


def train_policy(
    system,
    dynamics: LearnedDynamics,
    states: np.ndarray,
    config: PolicyConfig = PolicyConfig(),
    *,
    checkpoint_dir: str | Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
    refocus: Callable[[Policy, ContractionMetric], np.ndarray] | None = None,
    refocus_every: int = 500,
    teacher=None,
    concurrent: bool | None = None,
) -> PolicyTrainingResult:
    """Learn u (and Theta, when the objective uses a metric) on the frozen model ``dynamics``.

    ``states`` are the data points x_t of D. Every step draws a batch of them with fresh Delta x_t in
    the lambda-ball (Algorithm 1 redraws D' every epoch) and a fresh Y from X0. With
    ``checkpoint_dir`` the run writes ``train.jsonl`` and a checkpoint every ``checkpoint_every``
    steps, and a rerun with the same config resumes from it.

    With ``refocus`` (a :class:`RateLoss` objective only) training runs in rounds of ``refocus_every``
    steps. Before each round ``refocus(policy, metric)`` gives the focus set, points in the system's
    units (:func:`contractlearn.verify.feedback.verifier_focus`: the centres of the boxes the verifier
    could not verify), and every step of the round adds the rate hinge at ``focus_points`` of them. The
    first round's set is drawn uniformly from X0. Rounds end between logging chunks, so ``refocus_every``
    is rounded up to a whole number of ``log_every`` chunks. A checkpoint is written at the end of each round, and
    a resumed run recomputes the set from the checkpointed networks. The time spent in ``refocus``
    counts in ``train_time_s``, so that runs compare at equal time.

    ``teacher``: a :class:`contractlearn.teacher.Teacher` (states and a teacher's inputs there, on the
    learned model), pulled toward with ``config.teacher_weight``.

    ``concurrent``: each step's two parts in two programs at once (:mod:`contractlearn.step_parts`), equal
    to the scanned step up to float rounding. ``None`` (the default): where the backend is the CPU and it
    has two cores or more.
    """
    config = config.resolved(system.dt)
    if refocus is not None and not isinstance(config.objective, RateLoss):
        raise ValueError(f"refocus needs the rate objective (RateLoss), got {type(config.objective).__name__}")
    opt = _optimiser(config)
    state, kloop = _initial_state(system, config, opt)
    origin = state
    scaling = StateScaling.from_box(system.state_box)
    data = jnp.asarray(states, DTYPE)
    n_data = data.shape[0]
    batch = min(config.batch_size, n_data)

    @eqx.filter_jit
    def sampled_rate(pol, met, xs):  # on the first model of an ensemble
        g = closed_loop(dynamics[0] if isinstance(dynamics, tuple) else dynamics, pol)
        return jnp.mean(contraction_rates(met, g, scaling, xs) < 1.0)

    metric = state.metric
    rate_points = data[jax.random.choice(jax.random.PRNGKey(config.seed + 1), n_data, (min(256, n_data),), replace=False)]
    checkpoint = Path(checkpoint_dir) / "policy_train" if checkpoint_dir is not None else None
    plan = part_plan(config)
    if concurrent is None:
        concurrent = jax.default_backend() == "cpu" and (os.cpu_count() or 1) >= 2
    if concurrent and plan is not None:
        run_chunk = concurrent_chunk_function(_batch_loss(system, config, batch), functools.partial(_apply, opt), plan)
    else:
        run_chunk = _chunk_function(_step_function(system, config, opt, batch))

    pulled = None if teacher is None else (jnp.asarray(teacher.states, DTYPE), jnp.asarray(teacher.controls, DTYPE))

    def train(state, focus, config_json, stop=None, checkpoint_every=config.checkpoint_every):
        args = (dynamics, data, n_data, kloop, None if focus is None else jnp.asarray(focus, DTYPE), pulled)
        return run_training(state, lambda st, n: run_chunk(st, n, args), name="policy", config_json=config_json,
                            total=config.steps, inputs=(dynamics, data, system.initial_box.low,
                                                        system.initial_box.high) + (() if pulled is None else pulled),
                            chunk=config.log_every, checkpoint_every=checkpoint_every, checkpoint=checkpoint,
                            progress=progress, stop=stop, origin=origin,
                            diagnostics=None if metric is None else lambda st: {
                                "frac_rho_lt_1_sampled": float(sampled_rate(st.policy, st.metric, rate_points))})

    if refocus is None:
        run = train(state, None, config.to_json())
        return PolicyTrainingResult(run.state.policy, run.state.metric, run.log, run.elapsed_s, config)

    # rounds end on chunk boundaries (run_training stops between chunks), each with a checkpoint
    chunk = chunk_length(config.steps, config.log_every)
    every = max(chunk, math.ceil(refocus_every / chunk) * chunk)
    round_json = {**config.to_json(), "refocus_every": every}  # resumes only a verifier-guided run
    focus = np.asarray(system.initial_box.sample(jax.random.PRNGKey(config.seed + 2), 256))
    log: list[dict[str, float]] = []
    elapsed = refocus_s = 0.0
    while True:
        end = (int(state.step) // every + 1) * every
        run = train(state, focus, round_json, stop=lambda st, end=end: int(st.step) >= end, checkpoint_every=every)
        state = run.state
        # a checkpointed run's log and time are the whole run's; an unsaved one's are this round's
        log, elapsed = (run.log, run.elapsed_s) if checkpoint is not None else (log + run.log, elapsed + run.elapsed_s)
        if int(state.step) >= config.steps:
            break
        t0 = time.perf_counter()
        focus = np.asarray(refocus(state.policy, state.metric))
        refocus_s += time.perf_counter() - t0
    if log:
        log[-1]["refocus_s"] = refocus_s
    return PolicyTrainingResult(state.policy, state.metric, log, elapsed + refocus_s, config)
