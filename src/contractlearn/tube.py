"""The tube that contraction predicts under a bounded disturbance (docs/robustness.md).

Work in the box-scaled coordinates z, where the metric Theta acts. Let the closed loop g contract
at rate beta < 1 in Theta: ||Theta(g(x)) J(x) v|| <= beta ||Theta(x) v|| along the way, and let
sigma_lo <= sigma_min(Theta(x)) and sigma_max(Theta(x)) <= sigma_hi. The robot is disturbed,
z_{t+1} = g(z_t) + w_t with ||w_t|| <= delta. Since x_r is a fixed point of g, the Riemannian distance
d_t from x_r obeys d_{t+1} <= beta d_t + sigma_hi delta, so

    d_t <= beta^t d_0 + sigma_hi delta (1 - beta^t) / (1 - beta),

and with sigma_lo ||e|| <= d <= sigma_hi ||e|| the Euclidean error e_t = z_t - z_r satisfies

    ||e_t|| <= kappa beta^t ||e_0|| + kappa delta (1 - beta^t) / (1 - beta),   kappa = sigma_hi / sigma_lo.

Its limit, kappa delta / (1 - beta), is the ultimate bound. The bound is exact for a linear loop
with a constant metric Theta = I under a constant disturbance along the slowest eigenvector.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .angles import difference
from .contraction import contraction_rates
from .policy import cast_floats
from .scaling import StateScaling


def tube_bound(t, e0: float, beta: float, delta: float, sigma_hi: float = 1.0, sigma_lo: float = 1.0):
    """The bound on ||e_t|| (module docstring); infinite for beta >= 1. ``t`` may be an array."""
    t = np.asarray(t, np.float64)
    if beta >= 1.0:
        return np.full(t.shape, math.inf)
    kappa = sigma_hi / sigma_lo
    return kappa * beta**t * e0 + kappa * delta * (1.0 - beta**t) / (1.0 - beta)


def ultimate_bound(beta: float, delta: float, sigma_hi: float = 1.0, sigma_lo: float = 1.0) -> float:
    """kappa delta / (1 - beta), the limit of :func:`tube_bound`; infinite for beta >= 1."""
    return math.inf if beta >= 1.0 else (sigma_hi / sigma_lo) * delta / (1.0 - beta)


@dataclasses.dataclass(frozen=True)
class TubeReport:
    """The predicted ultimate bound beside the measured converged error, both in scaled units.

    ``beta`` and the metric's singular values are sampled on the states the disturbed closed loop
    visited (``beta_source`` says so): an estimate, not a sound bound. ``delta`` is the largest scaled
    disturbance drawn.
    """

    beta: float
    beta_source: str
    sigma_hi: float
    sigma_lo: float
    delta: float
    ultimate_bound: float
    converged_median: float
    converged_max: float
    #: the fraction of starts whose converged error is within the bound; None when there is no bound
    within_bound_fraction: float | None
    points: int

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}


def predict_tube(system, policy, metric, states: np.ndarray, disturbance: np.ndarray, *, window: int = 10,
                 max_points: int = 2048, seed: int = 0) -> TubeReport:
    """The tube of a policy under the disturbance it was evaluated with (``states`` ``[B, T+1, n]``,
    ``disturbance`` ``[T, B, n]``), on the true closed loop ``x -> step(x, u(x))``."""
    pol, met = cast_floats(policy, jnp.float64), cast_floats(metric, jnp.float64)
    scaling = cast_floats(StateScaling.from_box(system.state_box), jnp.float64)
    flat = np.asarray(states, np.float64).reshape(-1, system.n)
    flat = flat[np.all(np.isfinite(flat), axis=1)]
    rng = np.random.default_rng(seed)
    pts = jnp.asarray(flat[rng.choice(len(flat), min(max_points, len(flat)), replace=False)])
    g = lambda x: system.step(x, pol(x))  # noqa: E731
    rho = np.asarray(jax.jit(lambda p: contraction_rates(met, g, scaling, p))(pts))
    sv = np.asarray(jax.jit(jax.vmap(lambda x: jnp.linalg.svd(met(x), compute_uv=False)))(pts))
    beta, hi, lo = float(np.max(rho)), float(np.max(sv[:, 0])), float(np.min(sv[:, -1]))
    w_z = np.asarray(disturbance, np.float64) / np.asarray(system.state_box.half_width)
    delta = float(np.max(np.linalg.norm(w_z, axis=-1)))
    bound = ultimate_bound(beta, delta, hi, lo)
    e_z = difference(np.asarray(states, np.float64), np.asarray(system.x_ref, np.float64),
                     system.angle_indices) / np.asarray(system.state_box.half_width)
    converged = np.linalg.norm(e_z, axis=-1)[:, -window:].mean(axis=1)
    converged = np.where(np.isfinite(converged), converged, np.inf)
    return TubeReport(beta, "sampled: the largest exact rho of the true closed loop on the visited states", hi, lo,
                      delta, bound, float(np.median(converged)), float(np.max(converged)),
                      float(np.mean(converged <= bound)) if math.isfinite(bound) else None, int(len(pts)))
