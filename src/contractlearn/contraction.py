"""Deep contraction policy learning (the paper's Algorithm 1), its rate variant (rho < 1 enforced at training samples) and the ablations.

Everything is in box-scaled coordinates z (see :mod:`contractlearn.scaling`).

* ``contraction_loss`` (paper's L_u, with the erratum fixed):
  E_{D'} [ ||Theta(x'_{t+1}) (x~'_{t+1} - x'_{t+1})|| - ||Theta(x_t) Delta x_t|| ].
* ``tracking_loss`` (L_tr): mean over x_0 in Y of ||z'_k(x_0) - z_r|| after k model steps (the paper sums;
  the mean makes alpha independent of |Y|).
The objective is a strategy (:class:`PolicyObjective`), holding only its own parameters:

* :class:`PaperLoss`: the paper's L_u + alpha L_tr.
* :class:`RateLoss`: the variant that enforces rho < 1 at its training samples. It penalises the exact discrete-time
  rate rho(x) = sigma_max(Theta(g(x)) J(x) Theta(x)^+) above ``1 - margin`` at every sample, a hinge on
  rho^2, instead of the averaged difference of norms (which can be met while rho > 1 everywhere).
* :class:`RatioLoss`: hinge on ||Theta' delta'|| / ||Theta delta|| above ``1 - margin`` at every sample.
* :class:`NoContraction`: the paper's ablation (Section 6.2), the paper loss without its penalty:
  alpha L_tr alone, the same k and form, and no metric.
* :class:`TrackingOnly`: a second baseline with no metric, trained on the discounted mean tracking
  error of longer rollouts from the same starts Y.

Training them (``PolicyConfig``, ``train_policy``) is :mod:`contractlearn.policy_training`; those names
are importable from here too.
"""

from __future__ import annotations

import abc
import dataclasses
import functools
from typing import TYPE_CHECKING, ClassVar, Literal

import jax
import jax.numpy as jnp
import numpy as np

from .angles import angles_of, difference
from .config import Strategy
from .dynamics import DTYPE, LearnedDynamics
from .policy import ContractionMetric, Policy
from .scaling import StateScaling, ball_point, scaled_error
from .scaling import safe_norm as _norm
from .methods import Tracking

if TYPE_CHECKING:
    from .policy_training import PolicyConfig

#: What :meth:`PolicyObjective.loss` computes: the whole loss, its tracking term or its penalty
Part = Literal["all", "tracking", "penalty"]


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
    #: Whether the loss has a penalty beside its tracking term, so that ``loss(..., part=...)`` can give
    #: either alone (:mod:`contractlearn.step_parts` runs the two at once)
    has_penalty: ClassVar[bool] = False
    #: Whether the step runs faster with its parts as two programs at once (:func:`contractlearn.step_parts.part_plan`)
    splits_step: ClassVar[bool] = True

    def resolved(self, dt: float) -> "PolicyObjective":
        """This objective with its horizons in steps of ``dt`` (those left to the system's time)."""
        return self

    @abc.abstractmethod
    def loss(self, policy, metric, dynamics, scaling: StateScaling, z_ref, x_data, x0s, dz,
             config: "PolicyConfig", x_focus=None, x_region=None, part: Part = "all"
             ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """``(loss, info)`` for one batch; ``x_focus``, where given, are points drawn from the verifier's
        focus set (:func:`train_policy`'s ``refocus``); ``x_region``, where given, the step's starts of
        the counterexample search (default the starts in X0). ``part``: the whole loss, or (where
        ``has_penalty``) its tracking term or its penalty alone; the two sum to the whole."""


class ContractionObjective(PolicyObjective):
    """``penalty_weight`` times a contraction penalty on D', plus alpha L_tr; members differ in the
    penalty only. A weight of 0 (a Python number, so known when the step compiles) leaves the penalty out
    of the program: L_tr alone, computed as it is with the penalty."""

    penalty_weight: ClassVar[float] = 1.0

    @property
    def has_penalty(self) -> bool:  # type: ignore[override]
        return self.penalty_weight != 0

    def loss(self, policy, metric, dynamics, scaling, z_ref, x_data, x0s, dz, config, x_focus=None, x_region=None,
             part="all"):
        angles = angles_of(dynamics)
        if part != "penalty":
            traj = jax.vmap(lambda x: tracking_rollout(dynamics, policy, x, config.k))(x0s)
            l_tr = jnp.mean(scaled_error(scaling, traj[:, -1] if config.tracking == "final" else traj, z_ref, angles))
            if self.penalty_weight == 0 or part == "tracking":
                return config.alpha * l_tr, {"L_tr": l_tr}
        g = closed_loop(dynamics, policy)
        after, before = jax.vmap(lambda x, d: contraction_terms(metric, g, scaling, x, d, angles))(x_data, dz)
        l_u = jnp.mean(after - before)
        info = {"L_u": l_u, **({} if part == "penalty" else {"L_tr": l_tr}), "frac_C_neg": jnp.mean(after < before)}
        rates = lambda xs, chunk: contraction_rates(metric, g, scaling, xs, chunk)  # noqa: E731
        starts = x0s if x_region is None else x_region
        search = lambda k, steps, size: falsify(metric, g, scaling, starts[:k], steps, size)  # noqa: E731
        penalty = self.penalty(l_u, after, before, rates, x_data, info, search, x_focus)
        if self.penalty_weight != 1:
            penalty = self.penalty_weight * penalty
        return (penalty, info) if part == "penalty" else (penalty + config.alpha * l_tr, info)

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
    #: its penalty (a Jacobian and LAPACK calls per point) keeps both cores busy alone: split, the drone's
    #: step took 1.1 times as long (BENCHMARKS.md, "Two programs at once")
    splits_step: ClassVar[bool] = False
    #: The hinge's weight against alpha L_tr (and a teacher's term, where one is given)
    penalty_weight: float = 1.0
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

    def loss(self, policy, metric, dynamics, scaling, z_ref, x_data, x0s, dz, config, x_focus=None, x_region=None,
             part="all"):
        h = self.horizon
        traj = jax.vmap(lambda x: tracking_rollout(dynamics, policy, x, h))(x0s)
        err = scaled_error(scaling, traj, z_ref, angles_of(dynamics))
        w = self.discount ** jnp.arange(h, dtype=DTYPE)
        loss = jnp.mean(err @ w) / jnp.sum(w)
        return loss, {"L_tr": loss}


#: The training names, defined in :mod:`contractlearn.policy_training` and still importable from here.
_TRAINING = ("PolicyConfig", "PolicyTrainingResult", "train_policy", "policy_losses", "OPTIMISER")


def __getattr__(name: str):
    # lazily, since policy_training imports this module
    if name in _TRAINING:
        from . import policy_training

        return getattr(policy_training, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
