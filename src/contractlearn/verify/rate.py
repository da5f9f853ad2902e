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

The second-order (Taylor) form is tighter on small boxes (docs/certificate.md). With delta = x - x_c,
each entry of A obeys Taylor's theorem with the Lagrange remainder,

    A(x) = A(x_c) + DA(x_c) delta + R,   |R_kl| <= 1/2 sum_ij |delta_i| |delta_j| sup_box |d_i d_j A_kl|,

with A(x_c) and DA(x_c) exact (``jax.jacfwd``), and the second derivatives enclosed over the box. The
norm of an affine map of delta is convex, so its maximum over the box is at one of its 2^n vertices:
the first-order part is bounded exactly. B likewise, with sigma_min(B) >= sigma_min(B(x_c)) - the
largest norm of DB(x_c) delta at a vertex - ||R_B||.

The mean-value form with vertices needs nothing beyond the first-order enclosure. The enclosure of A
holds an interval matrix DA_m +- DA_r that contains A's Jacobian at every x in the box, so by the
mean-value theorem, entry by entry,

    A(x) = A(x_c) + DA_m delta + E,   |E_kl| <= sum_i DA_r[k, l, i] |delta_i|,

and sup ||A|| <= max over vertices ||A(x_c) + DA_m delta|| + ||DA_r r||. It keeps the correlation
between A's entries (they move with the same delta), which the midpoint-radius bound loses; its
remainder is first order in r times DA's spread, so second order in r. :func:`rate_bound` returns
the smallest of the bounds it computes; each holds, so the smallest does.

The Taylor-model form (``taylor_model=True``, what ``verify`` uses) replaces all of these. It runs the
closed loop on second-order Taylor models (:mod:`.taylor_model`), so each entry of A is a polynomial
in delta with point coefficients and a remainder of third order:
A(x) = A(x_c) + G delta + 1/2 delta^T H delta + E, |E| <= e, with G = DA(x_c) exactly. Then

    sup ||A|| <= max over vertices ||A(x_c) + G delta|| + || 1/2 sum_ij |H_ij| r_i r_j + e ||,

and sigma_min(B) likewise. No interval of the Jacobian is formed, so the products of the policy, the
model and the metric keep their correlations; on the double pendulum's true closed loop the part
beyond the first order is bounded within 1.5 to 5 times its sampled size, against 20 to 40 times
for the mean-value form's (docs/certificate.md).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .enclosure import F64, enclose
from .taylor_model import taylor_models

#: relative slack on each computed singular value, for the rounding of the float64 SVDs
ROUNDING = 1e-9


def svdvals(a):
    """The singular values of ``a``, largest first; NaN where ``a`` has a non-finite entry, as LAPACK's answer
    would be, without handing it that matrix (it prints an error line for each one it refuses)."""
    finite = jnp.all(jnp.isfinite(a))
    return jnp.where(finite, jnp.linalg.svd(jnp.where(finite, a, 0.0), compute_uv=False), jnp.nan)


def _norm2(a):
    return svdvals(a)[0]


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


#: the largest state size whose 2^n box vertices the Taylor form visits (above it, the triangle inequality)
MAX_VERTEX_DIM = 12


def _ratio(smax, smin, ok=True):
    ok = ok & jnp.isfinite(smax) & (smin > 0)
    return jnp.where(ok, smax / jnp.where(smin > 0, smin, 1.0), jnp.inf)


def _vertex_norm(a0, da, radius):
    """max over the box's vertices delta of ||a0 + da delta||_2 (da: [..., n]); the maximum over the box."""
    n = radius.shape[0]
    if n > MAX_VERTEX_DIM:
        return _norm2(a0) + jnp.sum(jax.vmap(_norm2, in_axes=-1)(da) * radius)
    signs = jnp.asarray(np.array(list(itertools.product((-1.0, 1.0), repeat=n))), F64)
    moved = a0[None] + jnp.einsum("...i,vi->v...", da, signs * radius)
    return jnp.max(jax.vmap(_norm2)(moved))


def _parts(loop: ClosedLoop, center):
    """``z -> (A(z), B(z), g(z))`` with T = L^-T fixed at ``center`` (module docstring)."""
    theta_c = jnp.asarray(loop.theta(center), F64)
    chol = jnp.linalg.cholesky(theta_c.T @ theta_c)
    t = jax.scipy.linalg.solve_triangular(chol.T, jnp.eye(loop.n, dtype=F64), lower=False)  # L^-T
    t = jax.lax.stop_gradient(t)

    def parts(z):
        jac = jax.jacfwd(loop.g)(z)
        gz = loop.g(z)
        return loop.theta(gz) @ (jac @ t), loop.theta(z) @ t, gz
    return parts


#: how far past hi an enclosure's lo may lie and still count as ordered, relative to their size: float64
#: rounding of a zero-width range (a point, lo = hi in real arithmetic) puts lo above hi by an ulp or
#: two, and rounding is not what the bounds enclose
ORDER_SLACK = 1e-12


def _checked(out: BoxBound, *enclosures) -> BoxBound:
    """``out`` where every enclosure's value range is ordered (lo <= hi up to rounding, no NaN); where one
    is not, the rule that made it was wrong, and the box gets no bound and an unbounded image (never
    verified, never inside anything)."""
    ok = jnp.all(jnp.stack([jnp.all(e.lo <= e.hi + ORDER_SLACK * (1.0 + jnp.abs(e.lo) + jnp.abs(e.hi)))
                            for e in enclosures]))
    return BoxBound(jnp.where(ok, out.bound, jnp.inf), jnp.where(ok, out.g_lo, -jnp.inf),
                    jnp.where(ok, out.g_hi, jnp.inf), out.sensitivity)


def rate_bound(loop: ClosedLoop, center, radius, factored: bool = False, taylor: bool = True,
               taylor_model: bool = False) -> BoxBound:
    """Sound upper bound on rho over the box ``center +- radius`` (scaled coordinates); vmap it over boxes.
    ``taylor``: also the second-order form (module docstring), and the smaller of the two.
    ``taylor_model``: the Taylor-model form alone (module docstring); ``taylor`` is then ignored."""
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    parts = _parts(loop, center)
    if taylor_model:
        return _taylor_model_bound(parts, center, radius)
    a, b, gz = enclose(parts, center, radius, factored=factored)
    smin = svdvals(b.mid)[-1] * (1 - ROUNDING) - _norm2(b.rad) * (1 + ROUNDING)
    smax = (_norm2(a.mid) + _norm2(a.rad)) * (1 + ROUNDING)
    bound = _ratio(smax, smin, jnp.all(jnp.isfinite(b.rad)))
    bound = jnp.minimum(bound, _mean_value_bound(a, b, radius))
    if taylor:
        bound = jnp.minimum(bound, _taylor_bound(parts, a.c, b.c, center, radius, factored))
    # how much of A's spread each axis makes: the axis to split first
    sens = jnp.sum(jnp.abs(a.jc) + a.jr, axis=(0, 1)) * radius
    return _checked(BoxBound(bound, gz.lo, gz.hi, jnp.where(jnp.isfinite(sens), sens, radius)), a, b, gz)


def mean_value_rate_bound(loop: ClosedLoop, center, radius, factored: bool = False) -> jax.Array:
    """The mean-value form with vertices' bound on rho over the box alone (module docstring)."""
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    a, b, _ = enclose(_parts(loop, center), center, radius, factored=factored)
    return _mean_value_bound(a, b, radius)


def _mean_value_bound(a, b, radius):
    """The mean-value form with vertices (module docstring), from the enclosures of A and B."""
    def remainder(e):
        return _norm2(jnp.einsum("kli,i->kl", e.jr, radius))

    smax = (_vertex_norm(a.c, a.jc, radius) + remainder(a)) * (1 + ROUNDING)
    spread = _vertex_norm(jnp.zeros_like(b.c), b.jc, radius) + remainder(b)
    smin = svdvals(b.c)[-1] * (1 - ROUNDING) - spread * (1 + ROUNDING)
    ok = jnp.all(jnp.isfinite(a.jc)) & jnp.all(jnp.isfinite(a.jr)) & jnp.all(jnp.isfinite(b.jr))
    return _ratio(smax, smin, ok)


def _taylor_model_bound(parts, center, radius) -> BoxBound:
    a, b, gz = taylor_models(parts, center, radius)

    def rest(t):  # the part beyond the first order, entrywise
        return 0.5 * jnp.einsum("klij,i,j->kl", jnp.abs(t.H), radius, radius) + t.e

    smax = (_vertex_norm(a.c, a.g, radius) + _norm2(rest(a))) * (1 + ROUNDING)
    spread = _vertex_norm(jnp.zeros_like(b.c), b.g, radius) + _norm2(rest(b))
    smin = svdvals(b.c)[-1] * (1 - ROUNDING) - spread * (1 + ROUNDING)
    ok = jnp.all(jnp.isfinite(rest(a))) & jnp.all(jnp.isfinite(rest(b))) & jnp.all(jnp.isfinite(a.g))
    bound = _ratio(smax, smin, ok)
    # how much of A's spread each axis makes: the axis to split first
    sens = (jnp.sum(jnp.abs(a.g), axis=(0, 1)) * radius
            + 0.5 * jnp.einsum("klij,i,j->i", jnp.abs(a.H), radius, radius))
    return _checked(BoxBound(bound, gz.lo, gz.hi, jnp.where(jnp.isfinite(sens), sens, radius)), a, b, gz)


def taylor_model_rate_bound(loop: ClosedLoop, center, radius) -> jax.Array:
    """The Taylor-model form's bound on rho over the box (module docstring)."""
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    return _taylor_model_bound(_parts(loop, center), center, radius).bound


def taylor_rate_bound(loop: ClosedLoop, center, radius, factored: bool = False) -> jax.Array:
    """The second-order form's bound on rho over the box alone (module docstring)."""
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    parts = _parts(loop, center)
    a, b, _ = enclose(parts, center, radius, factored=factored)  # for A(c), B(c) as the enclosures compute them
    return _taylor_bound(parts, a.c, b.c, center, radius, factored)


def _taylor_bound(parts, a0, b0, center, radius, factored):
    """The second-order form, given A and B at the centre. Every centre value is taken from an enclosure
    (the float64 function of the stored weights that the remainder bounds), not from a second evaluation
    that may run parts of a network in float32."""
    jac = jax.jacfwd(lambda z: parts(z)[:2])
    # DA, DB on the box; their centre values are DA(c), DB(c) exactly, their Jacobians enclose d2A, d2B
    ea, eb = enclose(jac, center, radius, factored=factored)

    def remainder(e):
        h = jnp.abs(e.jc) + e.jr
        return _norm2(0.5 * jnp.einsum("klij,i,j->kl", h, radius, radius))

    smax = (_vertex_norm(a0, ea.c, radius) + remainder(ea)) * (1 + ROUNDING)
    spread = _vertex_norm(jnp.zeros_like(b0), eb.c, radius) + remainder(eb)
    smin = svdvals(b0)[-1] * (1 - ROUNDING) - spread * (1 + ROUNDING)
    return _ratio(smax, smin)
