"""Deep contraction policy learning (the paper's Algorithm 1), its rate variant (rho < 1 enforced at training samples) and the ablations.

Everything is in box-scaled coordinates z (see :mod:`contractlearn.scaling`).

* ``contraction_loss`` (paper's L_u, with the erratum fixed):
  E_{D'} [ ||Theta(x'_{t+1}) (x~'_{t+1} - x'_{t+1})|| - ||Theta(x_t) Delta x_t|| ].
* ``tracking_loss`` (L_tr): mean over x_0 in Y of ||z'_k(x_0) - z_r|| after k model steps (the paper sums;
  the mean makes alpha independent of |Y|).
The objective is a strategy (:class:`PolicyObjective`), holding only its own parameters:

* :class:`PaperLoss`: the paper's L_u + alpha L_tr.
* :class:`RateLoss`: the variant that certifies what it claims. It penalises the exact discrete-time
  rate rho(x) = sigma_max(Theta(g(x)) J(x) Theta(x)^+) above ``1 - margin`` at every sample, a hinge on
  rho^2, instead of the averaged difference of norms (which can be met while rho > 1 everywhere).
* :class:`RatioLoss`: hinge on ||Theta' delta'|| / ||Theta delta|| above ``1 - margin`` at every sample.
* :class:`NoContraction`: the paper's ablation (Section 6.2), the paper loss without its penalty:
  alpha L_tr alone, the same k and form, and no metric.
* :class:`TrackingOnly`: a second baseline with no metric, trained on the discounted mean tracking
  error of longer rollouts from the same starts Y.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Any, Callable, ClassVar, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .angles import angles_of, difference
from .config import FrozenConfig, Strategy
from .dynamics import DTYPE, LearnedDynamics
from .policy import ContractionMetric, Policy
from .scaling import StateScaling, ball_point, scaled_error
from .scaling import safe_norm as _norm
from .methods import Tracking
from .training import chunk_length, run_training


@functools.partial(jax.jit, static_argnums=(1, 2))
def sample_ball(key, shape: tuple[int, ...], n: int, radius: float) -> jax.Array:
    """Uniform samples in the open n-ball of ``radius``: isotropic direction, radial CDF (r / radius)^n.
    Jitted, since callers outside a jit would otherwise compile each of its operations."""
    k1, k2 = jax.random.split(key)
    direction = jax.random.normal(k1, (*shape, n), DTYPE)
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    r = radius * jax.random.uniform(k2, (*shape, 1), DTYPE) ** (1.0 / n)
    return direction * r


def metric_ball_points(metric: ContractionMetric, scaling: StateScaling, x_ref, low, high, unit) -> jax.Array:
    """Points (system units) of the smallest metric ball about x_r that holds the box ``[low, high]``:
    ``{z : ||Theta(x_r) (z - z_r)|| <= R}`` in scaled coordinates, R the largest over the box's corners
    (the norm is convex). ``unit``: points in the unit ball, mapped by ``R L^-T`` with ``L L^T =
    Theta(x_r)^T Theta(x_r)``. This is the set whose verification carries a guarantee for every start in
    the box (:mod:`contractlearn.verify.basin`); X0 itself is not forward invariant. No gradient flows
    through the points."""
    theta = jax.lax.stop_gradient(metric(x_ref))
    z_ref = scaling.to_scaled(x_ref)
    n = z_ref.shape[0]
    corners = jnp.asarray(np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T, z_ref.dtype)
    lo, hi = scaling.to_scaled(jnp.asarray(low, z_ref.dtype)), scaling.to_scaled(jnp.asarray(high, z_ref.dtype))
    radius = jnp.max(jnp.linalg.norm((lo + corners * (hi - lo) - z_ref) @ theta.T, axis=1))
    chol = jnp.linalg.cholesky(theta.T @ theta)
    v = jax.scipy.linalg.solve_triangular(chol.T, unit.T, lower=False).T
    return jax.lax.stop_gradient(scaling.from_scaled(z_ref + radius * v))


def closed_loop(dynamics: LearnedDynamics, policy: Policy):
    """g(x) = f'(x, u(x)), the closed-loop learned model."""
    return lambda x: dynamics(x, policy(x))


def contraction_terms(metric: ContractionMetric, g, scaling: StateScaling, x, dz, angle_indices=()):
    """C(x, Delta) pieces for one sample: (||Theta(x'_{t+1}) delta'||, ||Theta(x_t) delta||) in scaled units."""
    x_next = g(x)
    x_tilde_next = g(ball_point(scaling, x, dz, angle_indices))
    dz_next = scaling.displacement_to_scaled(difference(x_tilde_next, x_next, angle_indices))
    after = _norm(metric(x_next) @ dz_next)
    before = _norm(metric(x) @ dz)
    return after, before


def contraction_rate(metric: ContractionMetric, g, scaling: StateScaling, x) -> jax.Array:
    """rho(x) = sigma_max(Theta(g(x)) J Theta(x)^+), J the closed-loop Jacobian in scaled coordinates.

    Computed as the square root of the largest eigenvalue of L^-1 J^T M' J L^-T, with M = Theta^T Theta =
    L L^T (Cholesky) and M' = M(g(x)): triangular solves, no explicit inverse, and only ``eigvalsh`` of
    a small symmetric matrix.
    """
    gz = lambda z: scaling.to_scaled(g(scaling.from_scaled(z)))  # noqa: E731
    z = scaling.to_scaled(x)
    jac = jax.jacfwd(gz)(z)
    return rate_from_parts(metric(x), metric(g(x)), jac)


#: Points per batched LAPACK call (Cholesky, triangular solve, eigvalsh). A vmap of the rate over 1024
#: points inside a long lax.scan deadlocked XLA on a 2-core CPU; chunks of 128 ran (docs/design.md).
LAPACK_CHUNK = 128


def contraction_rates(metric: ContractionMetric, g, scaling: StateScaling, xs, chunk: int = LAPACK_CHUNK) -> jax.Array:
    """:func:`contraction_rate` at each row of ``xs``, batched in chunks of ``chunk`` points."""
    return jax.lax.map(lambda x: contraction_rate(metric, g, scaling, x), xs, batch_size=chunk)


def rate_from_parts(theta, theta_next, jac):
    """rho = sigma_max(Theta' J Theta^+) for full-column-rank Theta (see :func:`contraction_rate`)."""
    m = theta.T @ theta
    chol = jnp.linalg.cholesky(m)
    b = theta_next @ jac  # rho^2 = lambda_max(L^-1 B^T B L^-T)
    y = jax.scipy.linalg.solve_triangular(chol, b.T, lower=True)  # L^-1 B^T
    s = y @ y.T
    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(0.5 * (s + s.T))[-1], 0.0))


#: L_tr's horizon k and the ablation's rollout horizon, in the system's own time: 40 and 60 steps at
#: dt = 0.1 s, the built-in systems' (docs/tuning.md). A system sampled at dt = 0.05 s gets 80 and 120
#: steps, the same transient in seconds; a fixed count would ask it to arrive in half the time (on the
#: torque-limited pendulum of docs/results.md, k = 40 steps left the paper loss at 0% stabilised).
TRACKING_TIME_S = 4.0
ABLATION_TIME_S = 6.0


def steps_in(seconds: float, dt: float) -> int:
    """The number of steps of ``dt`` closest to ``seconds`` (at least one)."""
    return max(1, round(seconds / dt))


def default_tracking(system_name: str) -> Tracking:
    """The form of L_tr a study or ``train`` uses when none is asked for: the paper's final error on the
    paper's three systems, so that the study tests the paper's method, and the mean error on every other
    system. Where the open loop is unstable and the starts are far from x_r, the final error is a seed
    lottery: on the real pendulum's (cos, sin) data (docs/results.md) the paper loss with it stabilised
    at least 95% of the simulator's starts in 1 of 6 runs (3 seeds, 2 clippings), and with the mean in 3 of 3."""
    from .systems import BUILTIN_SYSTEMS

    return "final" if system_name in BUILTIN_SYSTEMS else "mean"


def tracking_rollout(dynamics, policy, x0, k: int):
    def body(x, _):
        x = dynamics(x, policy(x))
        return x, x
    return jax.lax.scan(body, x0, None, length=k)[1]


class PolicyObjective(Strategy):
    """What a policy is trained to minimise, given one batch (see the module docstring).

    ``uses_metric`` says whether the objective learns a contraction metric Theta beside the policy.
    """

    uses_metric: ClassVar[bool] = True

    def resolved(self, dt: float) -> "PolicyObjective":
        """This objective with its horizons in steps of ``dt`` (those left to the system's time)."""
        return self

    @abc.abstractmethod
    def loss(self, policy, metric, dynamics, scaling: StateScaling, z_ref, x_data, x0s, dz,
             config: "PolicyConfig", x_focus=None, x_region=None) -> tuple[jax.Array, dict[str, jax.Array]]:
        """``(loss, info)`` for one batch; ``x_focus``, where given, are points drawn from the verifier's
        focus set (:func:`train_policy`'s ``refocus``); ``x_region``, where given, the step's starts of
        the counterexample search (default the starts in X0)."""


class ContractionObjective(PolicyObjective):
    """``penalty_weight`` times a contraction penalty on D', plus alpha L_tr; members differ in the
    penalty only. A weight of 0 (a Python number, so known when the step compiles) leaves the penalty out
    of the program: L_tr alone, computed as it is with the penalty."""

    penalty_weight: ClassVar[float] = 1.0

    def loss(self, policy, metric, dynamics, scaling, z_ref, x_data, x0s, dz, config, x_focus=None, x_region=None):
        angles = angles_of(dynamics)
        traj = jax.vmap(lambda x: tracking_rollout(dynamics, policy, x, config.k))(x0s)
        l_tr = jnp.mean(scaled_error(scaling, traj[:, -1] if config.tracking == "final" else traj, z_ref, angles))
        if self.penalty_weight == 0:
            return config.alpha * l_tr, {"L_tr": l_tr}
        g = closed_loop(dynamics, policy)
        after, before = jax.vmap(lambda x, d: contraction_terms(metric, g, scaling, x, d, angles))(x_data, dz)
        l_u = jnp.mean(after - before)
        info = {"L_u": l_u, "L_tr": l_tr, "frac_C_neg": jnp.mean(after < before)}
        rates = lambda xs, chunk: contraction_rates(metric, g, scaling, xs, chunk)  # noqa: E731
        starts = x0s if x_region is None else x_region
        search = lambda k, steps, size: falsify(metric, g, scaling, starts[:k], steps, size)  # noqa: E731
        penalty = self.penalty(l_u, after, before, rates, x_data, info, search, x_focus)
        if self.penalty_weight != 1:
            penalty = self.penalty_weight * penalty
        return penalty + config.alpha * l_tr, info

    @abc.abstractmethod
    def penalty(self, l_u, after, before, rates, x_data, info: dict, search, focus=None) -> jax.Array:
        """The contraction term, from the paper's two norms per sample (``after``, ``before``) or from
        ``rates(points, chunk)``, the exact rho; it may add diagnostics to ``info``. ``search(k, steps,
        size)`` gives k points of high rho found from the step's starts in X0 (:func:`falsify`);
        ``focus``, where given, the step's points of the verifier's focus set."""


def falsify(metric, g, scaling: StateScaling, xs, steps: int, size: float):
    """Points of high rho near ``xs``: ``steps`` signed-gradient ascent steps on rho of ``size`` (scaled
    units), kept inside X (the scaled box [-1, 1]). The points carry no gradient back to the networks:
    the penalty at them does, not the search that found them."""
    def rho_at(z):
        return contraction_rate(metric, g, scaling, scaling.from_scaled(z))

    def body(z, _):
        up = jax.vmap(jax.grad(rho_at))(z)
        return jnp.clip(z + size * jnp.sign(up), -1.0, 1.0), None

    z = jax.lax.scan(body, scaling.to_scaled(xs), None, length=steps)[0]
    return jax.lax.stop_gradient(scaling.from_scaled(z))


@dataclasses.dataclass(frozen=True)
class PaperLoss(ContractionObjective):
    """The paper's L_u, E_{D'}[||Theta' delta'|| - ||Theta delta||], plus alpha L_tr; L_u weighted by
    ``penalty_weight`` (1, the paper's; 0 is :class:`NoContraction`'s loss, with a metric beside it)."""

    kind: ClassVar[str] = "paper"
    penalty_weight: float = 1.0

    def penalty(self, l_u, after, before, rates, x_data, info, search, focus=None):
        return l_u


@dataclasses.dataclass(frozen=True)
class NoContraction(ContractionObjective):
    """The paper's ablation (Section 6.2): the paper loss without its contraction penalty, so alpha L_tr
    with the same k, the same form of L_tr, the same Y and the same policy initialisation, and no
    metric to learn. The comparison with :class:`PaperLoss` then isolates the penalty."""

    kind: ClassVar[str] = "no_contraction"
    uses_metric: ClassVar[bool] = False
    penalty_weight: ClassVar[float] = 0.0

    def penalty(self, l_u, after, before, rates, x_data, info, search, focus=None):
        raise AssertionError("a penalty weight of 0 leaves the penalty out")


@dataclasses.dataclass(frozen=True)
class RatioLoss(ContractionObjective):
    """A hinge on the per-sample ratio ||Theta' delta'|| / ||Theta delta|| above ``1 - margin``."""

    kind: ClassVar[str] = "ratio"
    margin: float = 0.02

    def penalty(self, l_u, after, before, rates, x_data, info, search, focus=None):
        return jnp.mean(jax.nn.relu(after / (before + 1e-12) - (1.0 - self.margin)))


@dataclasses.dataclass(frozen=True)
class RateLoss(ContractionObjective):
    """A hinge on rho^2 above ``(1 - margin)^2`` at the first ``points`` points of the batch, their
    rates computed in chunks of ``chunk`` (:data:`LAPACK_CHUNK`).

    Counterexample-guided (``region_points`` > 0): the hinge also at that many of the step's fresh
    starts in X0, each first moved uphill in rho by :func:`falsify` (``ascent_steps`` steps of
    ``ascent_size``). The data points lie on converging trajectories; X0, which a verifier must cover,
    is mostly away from them, and there the plain variant's rho is above 1 far more often
    (docs/certificate.md). Everything here runs on the learned model.

    ``region``: where those starts are drawn. ``"x0"``: X0. ``"x0_ball"``: the smallest metric ball about
    x_r (the current metric at x_r) that holds X0 (:func:`metric_ball_points`). A guarantee for every start
    in X0 needs rho below 1 on such a ball, not on X0 alone, since trajectories leave X0 on their way in.

    Verifier-guided (:func:`train_policy` with ``refocus``): the hinge also at ``focus_points`` points
    per step drawn from the verifier's focus set, the centres of the boxes it could not verify.
    """

    kind: ClassVar[str] = "rate"
    margin: float = 0.02
    points: int = 256
    chunk: int = LAPACK_CHUNK
    region_points: int = 0
    ascent_steps: int = 4
    ascent_size: float = 0.02
    focus_points: int = 64
    region: Literal["x0", "x0_ball"] = "x0"

    def __post_init__(self):
        if self.region not in ("x0", "x0_ball"):
            raise ValueError(f"RateLoss.region must be 'x0' or 'x0_ball', got {self.region!r}")

    def penalty(self, l_u, after, before, rates, x_data, info, search, focus=None):
        rho = rates(x_data[: self.points], self.chunk)
        info["frac_rho_lt_1"] = jnp.mean(rho < 1.0)
        hinge = jnp.mean(jax.nn.relu(rho**2 - (1.0 - self.margin) ** 2))
        if self.region_points:
            rho_x0 = rates(search(self.region_points, self.ascent_steps, self.ascent_size), self.chunk)
            info["frac_rho_lt_1_falsifier"] = jnp.mean(rho_x0 < 1.0)
            hinge = hinge + jnp.mean(jax.nn.relu(rho_x0**2 - (1.0 - self.margin) ** 2))
        if focus is not None:
            rho_focus = rates(focus, self.chunk)
            info["frac_rho_lt_1_focus"] = jnp.mean(rho_focus < 1.0)
            hinge = hinge + jnp.mean(jax.nn.relu(rho_focus**2 - (1.0 - self.margin) ** 2))
        return hinge


@dataclasses.dataclass(frozen=True)
class TrackingOnly(PolicyObjective):
    """A second baseline beside the paper's ablation: no metric; the discounted mean tracking error of
    ``horizon``-step rollouts (by default 6 s, longer than L_tr's k) from the same fresh set Y of starts in
    X0 as the contraction policy's L_tr. Its loss is close to the evaluation's RMSE, so it differs from
    the paper loss in more than the penalty; :class:`NoContraction` is the ablation that isolates it."""

    kind: ClassVar[str] = "tracking"
    uses_metric: ClassVar[bool] = False
    #: Steps per rollout; ``None``: :data:`ABLATION_TIME_S` of the system's time (60 steps at dt 0.1 s).
    horizon: int | None = None
    discount: float = 1.0

    def resolved(self, dt: float) -> "TrackingOnly":
        return self if self.horizon is not None else dataclasses.replace(self, horizon=steps_in(ABLATION_TIME_S, dt))

    def loss(self, policy, metric, dynamics, scaling, z_ref, x_data, x0s, dz, config, x_focus=None, x_region=None):
        h = self.horizon
        traj = jax.vmap(lambda x: tracking_rollout(dynamics, policy, x, h))(x0s)
        err = scaled_error(scaling, traj, z_ref, angles_of(dynamics))
        w = self.discount ** jnp.arange(h, dtype=DTYPE)
        loss = jnp.mean(err @ w) / jnp.sum(w)
        return loss, {"L_tr": loss}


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
                  x_region=None):
    """The training loss and its parts for one batch. Returns ``(loss, info)``."""
    policy, metric = params
    return config.objective.loss(policy, metric, dynamics, system_scaling, z_ref, x_data, x0s, dz, config, x_focus,
                                 x_region)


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
    scaling = StateScaling.from_box(system.state_box)
    x_ref = jnp.asarray(system.x_ref, DTYPE)
    z_ref = scaling.to_scaled(x_ref)
    x0_low = jnp.asarray(system.initial_box.low, DTYPE)
    x0_high = jnp.asarray(system.initial_box.high, DTYPE)

    def step(st: _State, dynamics, data, n_data, kloop, focus=None):
        k = jax.random.fold_in(kloop, st.step)
        k1, k2, k3 = jax.random.split(k, 3)
        idx = jax.random.randint(k1, (batch,), 0, n_data)
        dz = sample_ball(k2, (batch,), system.n, config.lambda_)
        x0s = jax.random.uniform(k3, (config.n_starts, system.n), DTYPE, x0_low, x0_high)
        x_focus = None
        if focus is not None:  # its own key, so that a run without a focus set draws what it always drew
            pick = jax.random.randint(jax.random.fold_in(k, 1), (config.objective.focus_points,), 0, focus.shape[0])
            x_focus = focus[pick]
        x_region = None
        if getattr(config.objective, "region", "x0") == "x0_ball":  # its own key, as for the focus set
            unit = sample_ball(jax.random.fold_in(k, 2), (config.objective.region_points,), system.n, 1.0)
            x_region = metric_ball_points(st.metric, scaling, x_ref, x0_low, x0_high, unit)

        def loss_of(trainable):
            return policy_losses(_with_trainable(st.policy, st.metric, trainable), dynamics, scaling, z_ref,
                                 data[idx], x0s, dz, config, x_focus, x_region)

        trainable = _trainable(st.policy, st.metric)
        (loss, info), grads = eqx.filter_value_and_grad(loss_of, has_aux=True)(trainable)
        updates, opt_state = opt.update(grads, st.opt_state, eqx.filter(trainable, eqx.is_array))
        pol, met = _with_trainable(st.policy, st.metric, eqx.apply_updates(trainable, updates))
        return _State(pol, met, opt_state, st.step + 1), {"loss": loss, **info}

    return step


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
    step = _step_function(system, config, opt, min(config.batch_size, n_data))

    @eqx.filter_jit
    def sampled_rate(pol, met, xs):
        g = closed_loop(dynamics, pol)
        return jnp.mean(contraction_rates(met, g, scaling, xs) < 1.0)

    metric = state.metric
    rate_points = data[jax.random.choice(jax.random.PRNGKey(config.seed + 1), n_data, (min(256, n_data),), replace=False)]
    checkpoint = Path(checkpoint_dir) / "policy_train" if checkpoint_dir is not None else None
    run_chunk = _chunk_function(step)

    def train(state, focus, config_json, stop=None, checkpoint_every=config.checkpoint_every):
        args = (dynamics, data, n_data, kloop) + (() if focus is None else (jnp.asarray(focus, DTYPE),))
        return run_training(state, lambda st, n: run_chunk(st, n, args), name="policy", config_json=config_json,
                            total=config.steps, inputs=(dynamics, data, system.initial_box.low,
                                                        system.initial_box.high),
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
