"""A sound upper bound on the contraction rate rho over a box of states.

rho(x) = sigma_max(Theta(g(x)) J(x) Theta(x)^+), J the closed loop's Jacobian in box-scaled coordinates
(:func:`contractlearn.contraction.contraction_rate`). For every x in a box with centre x_c, and any
invertible T,

    rho(x) = max_w ||Theta(g(x)) J(x) T w|| / ||Theta(x) T w||  <=  sigma_max(A(x)) / sigma_min(B(x)),

with A = Theta(g(x)) J T and B = Theta(x) T. Take T = L^-T, where Theta(x_c)^T Theta(x_c) = L L^T:
then B(x_c) has orthonormal columns, and at the centre the bound is rho(x_c) itself.
:func:`contractlearn.verify.enclosure.enclose` encloses A and B over the box as interval matrices,
A in A_m +- A_r and B in B_m +- B_r (J itself is enclosed as a value, by the mean-value form of its
own derivative, so its radius is first order in the box's size with the exact centre derivative).
For any E with |E| <= R entrywise, ||E||_2 <= ||R||_2. So

    sup over the box of rho  <=  (||A_m||_2 + ||A_r||_2) / (sigma_min(B_m) - ||B_r||_2),

the midpoint-radius bound, after a congruence by T that makes it exact at the centre. T need not be
exact for the bound to hold: any invertible T gives an upper bound.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from .enclosure import F64, enclose

#: relative slack on each computed singular value, for the rounding of the float64 SVDs
ROUNDING = 1e-9


def _norm2(a):
    return jnp.linalg.svd(a, compute_uv=False)[0]


@dataclasses.dataclass(frozen=True)
class ClosedLoop:
    """What the bound needs of a closed loop, all in box-scaled coordinates z = (x - c) / h.

    ``g(z)`` is the closed-loop map, ``theta(z)`` the metric (acting on scaled displacements, as
    :class:`contractlearn.policy.ContractionMetric` does).
    """

    g: Callable
    theta: Callable
    n: int

    @classmethod
    def of(cls, scaling, step, metric, n: int) -> "ClosedLoop":
        """From a closed-loop map ``step(x)`` in the system's units and a metric Theta(x)."""
        def g(z):
            return scaling.to_scaled(step(scaling.from_scaled(z)))

        def theta(z):
            return metric(scaling.from_scaled(z))
        return cls(g, theta, n)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BoxBound:
    """For one box: the bound on rho, the box enclosing g(box), and where rho varies most (per axis)."""

    bound: jax.Array
    g_lo: jax.Array
    g_hi: jax.Array
    sensitivity: jax.Array


def rate_bound(loop: ClosedLoop, center, radius, factored: bool = False) -> BoxBound:
    """Sound upper bound on rho over the box ``center +- radius`` (scaled coordinates); vmap it over boxes."""
    center = jnp.asarray(center, F64)
    theta_c = jnp.asarray(loop.theta(center), F64)
    chol = jnp.linalg.cholesky(theta_c.T @ theta_c)
    t = jax.scipy.linalg.solve_triangular(chol.T, jnp.eye(loop.n, dtype=F64), lower=False)  # L^-T
    t = jax.lax.stop_gradient(t)

    def parts(z):
        jac = jax.jacfwd(loop.g)(z)
        gz = loop.g(z)
        return loop.theta(gz) @ (jac @ t), loop.theta(z) @ t, gz

    a, b, gz = enclose(parts, center, radius, factored=factored)
    smin = jnp.linalg.svd(b.mid, compute_uv=False)[-1] * (1 - ROUNDING) - _norm2(b.rad) * (1 + ROUNDING)
    smax = (_norm2(a.mid) + _norm2(a.rad)) * (1 + ROUNDING)
    finite = jnp.isfinite(smax) & jnp.all(jnp.isfinite(b.rad)) & (smin > 0)
    bound = jnp.where(finite, smax / jnp.where(smin > 0, smin, 1.0), jnp.inf)
    # how much of A's spread each axis makes: the axis to split first
    sens = jnp.sum(jnp.abs(a.jc) + a.jr, axis=(0, 1)) * radius
    return BoxBound(bound, gz.lo, gz.hi, jnp.where(jnp.isfinite(sens), sens, radius))
