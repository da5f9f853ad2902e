"""Second-order Taylor models of a JAX function over a box: a polynomial in delta = x - c and a remainder.

:func:`taylor_models` runs a function's jaxpr, as :func:`.enclosure.enclose` does, on
:class:`TaylorModel` values. Each value v carries, for x in the box ``c +- r``,

    v(x) = v0 + g . delta + 1/2 delta^T H delta + eps(x),   |eps(x)| <= e,

with ``v0`` its exact value at the centre, ``g`` and ``H`` point coefficients (not intervals), and
bounds ``[lo, hi]``. Only what is of third order or higher in delta, or what comes from the remainders
of the inputs, goes into ``e``.

Why: the mean-value form (:mod:`.enclosure`) holds a value's Jacobian as an interval over the box, so
the Jacobian's spread, which is first order in the box's size, enters every later product as an
independent interval. On the double pendulum's closed loop that spread is 20 to 40 times the sampled
variation of the matrix the bound needs (docs/certificate.md). A Taylor model keeps the first and
second order exactly, as polynomials in the same delta, so the correlations between a network's
neurons, and between the policy and the dynamics it feeds, survive to the end.

The rules (each sound for real arithmetic in float64, rounding not enclosed, as in :mod:`.enclosure`):

* a linear map acts on ``v0``, ``g`` and ``H`` exactly, and on ``e`` by ``|W|``;
* a product p q keeps p0 q0, p0 g_q + q0 g_p, and p0 H_q + q0 H_p + g_p g_q^T + g_q g_p^T; the rest,
  |p0| e_q + |q0| e_p + L_p N_q + N_p L_q + N_p N_q, goes into ``e``, where L bounds the linear part
  over the box and N the quadratic part plus the remainder;
* a smooth phi of p: phi(p0) + phi'(p0) q + 1/2 phi''(p0) q^2 + phi'''(xi) q^3 / 6, q = p - p0, with
  sup |phi'''| over p's bounds (:data:`THIRD`); or, where it is smaller, phi's range over p's bounds
  alone as the remainder (a saturated neuron).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from .enclosure import _Interpreter
from .ranges import ELEMENTWISE, _candidates_range, _cos_range, _sin_range, pow_range
from .values import F64, INF, Tri, UnsupportedOperation

__all__ = ["TaylorModel", "taylor_models", "THIRD"]


@dataclasses.dataclass(frozen=True)
class TaylorModel:
    """``c + g . delta + 1/2 delta^T H delta`` plus a remainder within ``+- e``, and bounds ``[lo, hi]``.
    ``g``: value shape + [n]; ``H``: value shape + [n, n], symmetric."""

    c: jax.Array
    lo: jax.Array
    hi: jax.Array
    g: jax.Array
    H: jax.Array
    e: jax.Array

    def arrays(self):
        return (self.c, self.lo, self.hi, self.g, self.H, self.e)

    def collapsed(self) -> "TaylorModel":
        return self


jax.tree_util.register_dataclass(TaylorModel, data_fields=["c", "lo", "hi", "g", "H", "e"], meta_fields=[])


def _third(phi):
    """The third derivative of an elementwise phi, by nested forward derivatives."""
    def d(f):
        return lambda x: jax.jvp(f, (x,), (jnp.ones_like(x),))[1]
    return d(d(d(phi)))


def _sup_abs(fn, points):
    """sup over [lo, hi] of |fn|, where |fn| has its interior maxima only at ``points``."""
    def sup(lo, hi):
        _, top = _candidates_range(lambda p: jnp.abs(fn(p)), lo, hi, points)
        return top * (1 + 1e-9)  # the extrema are known to 12 digits
    return sup


def _abs_range(rng):
    def sup(lo, hi):
        a, b = rng(lo, hi)
        return jnp.maximum(jnp.abs(a), jnp.abs(b))
    return sup


#: name -> sup of the third derivative's magnitude over [lo, hi]: its ends and its interior extrema,
#: where the fourth derivative is 0 (tanh's third derivative is -2 at 0 and 2/3 at +-1.1462;
#: logistic's is -1/8 at 0 and 1/24 at +-2.2924; silu's is +-0.30818 at -+1.0320 and +-0.01386 at
#: -+4.4292), so a saturated neuron's is small
THIRD: dict[str, Callable] = {
    "tanh": _sup_abs(_third(jnp.tanh), [0.0, -1.146215834781, 1.146215834781]),
    "logistic": _sup_abs(_third(jax.nn.sigmoid), [0.0, -2.292431669561, 2.292431669561]),
    "silu": _sup_abs(_third(lambda p: p * jax.nn.sigmoid(p)),
                     [-4.429235100557, -1.031958241781, 1.031958241781, 4.429235100557]),
    # silu_d''' is silu'''': -1/2 at 0, 0.20369 at +-1.8198, -0.0052434 at +-5.4008
    "silu_d": _sup_abs(_third(lambda p: jax.nn.sigmoid(p) * (1.0 + p * (1.0 - jax.nn.sigmoid(p)))),
                       [-5.400818739495, -1.819775611725, 0.0, 1.819775611725, 5.400818739495]),
    # tanh_d''' is tanh'''': +-4.0859 at +-0.42132, -+0.61009 at +-1.5722
    "tanh_d": _sup_abs(_third(lambda p: 1.0 - jnp.tanh(p) ** 2),
                       [-1.572159203077, -0.421316474065, 0.421316474065, 1.572159203077]),
    "sin": _abs_range(_cos_range),   # the third derivative of sin is -cos
    "cos": _abs_range(_sin_range),   # and of cos, sin
    "exp": lambda lo, hi: jnp.exp(hi),
    "log": lambda lo, hi: jnp.where(lo > 0, 2.0 / jnp.where(lo > 0, lo, 1.0) ** 3, INF),
    "sqrt": lambda lo, hi: jnp.where(lo > 0, 0.375 / jnp.where(lo > 0, lo, 1.0) ** 2.5, INF),
}


class _TMInterpreter(_Interpreter):
    V = TaylorModel

    # -- helpers ------------------------------------------------------------------------------------
    def linear_size(self, t: TaylorModel):
        """Bound on |g . delta| over the box."""
        return jnp.sum(jnp.abs(t.g) * self.r, axis=-1)

    def quadratic_size(self, t: TaylorModel):
        """Bound on |1/2 delta^T H delta| over the box."""
        return 0.5 * jnp.einsum("...ij,i,j->...", jnp.abs(t.H), self.r, self.r)

    def make(self, c, lo, hi, g, H, e):
        """A Taylor model, its bounds tightened by its polynomial's range."""
        t = TaylorModel(c, lo, hi, g, H, e)
        dev = self.linear_size(t) + self.quadratic_size(t) + e
        return TaylorModel(c, jnp.maximum(lo, c - dev), jnp.minimum(hi, c + dev), g, H, e)

    def lift(self, x, shape=None):
        x = self.const(x)
        if shape is not None:
            x = jnp.broadcast_to(x, shape)
        n = self.r.shape[0]
        return TaylorModel(x, x, x, jnp.zeros(x.shape + (n,), F64), jnp.zeros(x.shape + (n, n), F64),
                           jnp.zeros(x.shape, F64))

    def unbounded(self, c):
        n = self.r.shape[0]
        inf = jnp.full(c.shape, INF, F64)
        return TaylorModel(c, -inf, inf, jnp.zeros(c.shape + (n,), F64), jnp.zeros(c.shape + (n, n), F64), inf)

    def guarded(self, ok, t: TaylorModel):
        bad = self.unbounded(t.c)
        parts = [jnp.where(jnp.reshape(ok, ok.shape + (1,) * (u.ndim - ok.ndim)), u, v)
                 for u, v in zip(t.arrays()[1:], bad.arrays()[1:])]
        return TaylorModel(t.c, *parts)

    def smooth(self, p: TaylorModel, f0, f1, f2, third, rng):
        """phi(p) from phi(p0), phi'(p0), phi''(p0), sup |phi'''| and phi's range over p's bounds."""
        lin, quad = self.linear_size(p), self.quadratic_size(p)
        rest = quad + p.e
        dev = lin + rest
        e2 = jnp.abs(f1) * p.e + 0.5 * jnp.abs(f2) * (2.0 * lin * rest + rest**2) + third * dev**3 / 6.0
        g2 = f1[..., None] * p.g
        H2 = f1[..., None, None] * p.H + f2[..., None, None] * p.g[..., :, None] * p.g[..., None, :]
        lo, hi = rng
        e0 = jnp.maximum(hi - f0, f0 - lo)
        # the range alone where it is the smaller remainder (a saturated neuron, a wide box)
        flat = e0 <= e2
        g2 = jnp.where(flat[..., None], 0.0, g2)
        H2 = jnp.where(flat[..., None, None], 0.0, H2)
        e = jnp.where(flat, e0, e2)
        e = jnp.where(jnp.isnan(e), INF, e)
        return self.make(f0, lo, hi, g2, H2, e)

    def elementwise(self, name, p: TaylorModel):
        phi, rng, _ = ELEMENTWISE[name]
        one = jnp.ones_like(p.c)
        d1 = lambda x: jax.jvp(phi, (x,), (one,))[1]  # noqa: E731
        f1, f2 = jax.jvp(d1, (p.c,), (one,))
        out = self.smooth(p, phi(p.c), f1, f2, THIRD[name](p.lo, p.hi), rng(p.lo, p.hi))
        if name in ("log", "sqrt"):
            return self.guarded(p.lo > 0, out)
        return out

    def power(self, p, k):
        if k == 0:
            return self.lift(jnp.ones_like(p.c))
        if k == 1:
            return p
        a = jnp.maximum(jnp.abs(p.lo), jnp.abs(p.hi))
        b = jnp.where((p.lo > 0) | (p.hi < 0), jnp.minimum(jnp.abs(p.lo), jnp.abs(p.hi)), 0.0)
        coeff = abs(k * (k - 1) * (k - 2))
        if k in (1, 2):
            third = jnp.zeros_like(p.c)
        elif k > 2:
            third = coeff * a ** (k - 3)
        else:
            third = coeff * jnp.where(b > 0, b, jnp.nan) ** (k - 3)
        c = p.c
        f0, f1, f2 = c**k, k * c ** (k - 1), k * (k - 1) * c ** (k - 2)
        if k > 0:
            rng = pow_range(k)(p.lo, p.hi)
        else:
            rng = (jnp.full_like(c, -INF), jnp.full_like(c, INF))
        out = self.smooth(p, f0, f1, f2, third, rng)
        return out if k > 0 else self.guarded(b > 0, out)

    def reciprocal(self, p):
        ok = (p.lo > 0) | (p.hi < 0)
        b = jnp.where(ok, jnp.minimum(jnp.abs(p.lo), jnp.abs(p.hi)), 1.0)
        c = jnp.where(ok, p.c, 1.0)
        safe_lo, safe_hi = jnp.where(ok, p.lo, 1.0), jnp.where(ok, p.hi, 1.0)
        out = self.smooth(p, 1.0 / c, -1.0 / c**2, 2.0 / c**3, 6.0 / b**4, (1.0 / safe_hi, 1.0 / safe_lo))
        return self.guarded(ok, out)

    def times(self, a, b):
        return self.product(lambda x, y: x * y, a, b)

    def product(self, prod, a, b, vmap_jac=True):
        """A bilinear ``prod`` of two Taylor models (module docstring)."""
        g_left = jax.vmap(prod, in_axes=(-1, None), out_axes=-1)
        g_right = jax.vmap(prod, in_axes=(None, -1), out_axes=-1)
        h_left = jax.vmap(g_left, in_axes=(-1, None), out_axes=-1)
        h_right = jax.vmap(g_right, in_axes=(None, -1), out_axes=-1)
        cross = jax.vmap(jax.vmap(prod, in_axes=(None, -1), out_axes=-1), in_axes=(-1, None), out_axes=-2)
        c = prod(a.c, b.c)
        g = g_left(a.g, b.c) + g_right(a.c, b.g)
        gg = cross(a.g, b.g)  # [..., i, j] = prod(a.g_i, b.g_j)
        H = h_left(a.H, b.c) + h_right(a.c, b.H) + gg + jnp.swapaxes(gg, -1, -2)
        la, lb = self.linear_size(a), self.linear_size(b)
        na, nb = self.quadratic_size(a) + a.e, self.quadratic_size(b) + b.e
        e = (prod(jnp.abs(a.c), b.e) + prod(a.e, jnp.abs(b.c)) + prod(la, nb) + prod(na, lb) + prod(na, nb))
        e = jnp.where(jnp.isnan(e), INF, e)
        am, ar = 0.5 * (a.lo + a.hi), 0.5 * (a.hi - a.lo)
        bm, br = 0.5 * (b.lo + b.hi), 0.5 * (b.hi - b.lo)
        mid = prod(am, bm)
        rad = prod(jnp.abs(am), br) + prod(ar, jnp.abs(bm)) + prod(ar, br)
        return self.make(c, mid - rad, mid + rad, g, H, e)

    def _broadcast(self, a, b):
        shape = jnp.broadcast_shapes(jnp.shape(a.c if isinstance(a, TaylorModel) else a),
                                     jnp.shape(b.c if isinstance(b, TaylorModel) else b))

        def fit(x):
            if not isinstance(x, TaylorModel) or x.c.shape == shape:
                return x
            return TaylorModel(*(jnp.broadcast_to(u, shape + u.shape[x.c.ndim:]) for u in x.arrays()))
        return fit(a), fit(b), shape

    def scale(self, t, k):
        k = jnp.broadcast_to(self.const(k), t.c.shape)
        lo, hi = jnp.minimum(t.lo * k, t.hi * k), jnp.maximum(t.lo * k, t.hi * k)
        return TaylorModel(t.c * k, lo, hi, t.g * k[..., None], t.H * k[..., None, None], t.e * jnp.abs(k))

    def add(self, a, b, sign):
        a, b, shape = self._broadcast(a, b)
        a = a if isinstance(a, TaylorModel) else self.lift(a, shape)
        b = b if isinstance(b, TaylorModel) else self.lift(b, shape)
        lo, hi = (a.lo + b.lo, a.hi + b.hi) if sign > 0 else (a.lo - b.hi, a.hi - b.lo)
        return self.make(a.c + sign * b.c, lo, hi, a.g + sign * b.g, a.H + sign * b.H, a.e + b.e)

    def dot(self, eqn, params, a, b):
        p = eqn.primitive
        if isinstance(a, TaylorModel) and isinstance(b, TaylorModel):
            return self.product(lambda x, y: p.bind(x, y, **params), a, b)
        if isinstance(a, TaylorModel):
            t, w = a, self.const(b)
            prod = lambda x, ww: p.bind(x, ww, **params)  # noqa: E731
        else:
            t, w = b, self.const(a)
            prod = lambda x, ww: p.bind(ww, x, **params)  # noqa: E731
        along = jax.vmap(prod, in_axes=(-1, None), out_axes=-1)
        along2 = jax.vmap(along, in_axes=(-1, None), out_axes=-1)
        mid, rad = prod(0.5 * (t.lo + t.hi), w), prod(0.5 * (t.hi - t.lo), jnp.abs(w))
        return self.make(prod(t.c, w), mid - rad, mid + rad, along(t.g, w), along2(t.H, w), prod(t.e, jnp.abs(w)))

    def structural(self, eqn, params, ins):
        """Operations that move, copy or sum entries: linear with coefficients 0 or 1, so they act on the
        centre, g, H and e alike, and map bounds to bounds."""
        p = eqn.primitive
        if any(isinstance(x, Tri) for x in ins):
            if any(isinstance(x, TaylorModel) for x in ins):
                raise UnsupportedOperation(f"{p.name} of a comparison and a varying value")
            return super().structural(eqn, params, ins)
        floating = [isinstance(x, TaylorModel) or jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in ins]
        tms = [x if (not fl or isinstance(x, TaylorModel)) else self.lift(x) for x, fl in zip(ins, floating)]
        n = self.r.shape[0]

        def pick(field, flat=False):
            out = []
            for x in tms:
                if not isinstance(x, TaylorModel):
                    out.append(self.const(x))
                    continue
                v = getattr(x, field)
                out.append(v.reshape(x.c.shape + (n * n,)) if flat else v)
            return out
        bind = lambda *xs: p.bind(*xs, **params)  # noqa: E731
        axes = [-1 if isinstance(x, TaylorModel) else None for x in tms]
        along = jax.vmap(bind, in_axes=axes, out_axes=-1)
        c, lo, hi, e = bind(*pick("c")), bind(*pick("lo")), bind(*pick("hi")), bind(*pick("e"))
        g, H = along(*pick("g")), along(*pick("H", flat=True))
        if not p.multiple_results:
            return TaylorModel(c, lo, hi, g, H.reshape(H.shape[:-1] + (n, n)), e)
        return [TaylorModel(c[i], lo[i], hi[i], g[i], H[i].reshape(H[i].shape[:-1] + (n, n)), e[i])
                for i in range(len(c))]


def taylor_models(fn: Callable, center, radius) -> Any:
    """Second-order Taylor models of ``fn``'s outputs (a pytree of arrays) over the box ``center +- radius``.
    ``fn`` maps one vector ``[n]`` to a pytree of arrays; works under ``jax.vmap`` and ``jax.jit``."""
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    closed = jax.make_jaxpr(fn)(jax.ShapeDtypeStruct(center.shape, F64))
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(fn, jax.ShapeDtypeStruct(center.shape, F64)))
    n = center.shape[0]
    x = TaylorModel(center, center - radius, center + radius, jnp.eye(n, dtype=F64), jnp.zeros((n, n, n), F64),
                    jnp.zeros(n, F64))
    interp = _TMInterpreter(radius)
    outs = interp.run(closed.jaxpr, closed.consts, [x])
    outs = [_unbounded_where_nan(o) if isinstance(o, TaylorModel) else interp.lift(o) for o in outs]
    return jax.tree_util.tree_unflatten(out_tree, outs)


def _unbounded_where_nan(t: TaylorModel) -> TaylorModel:
    """A product with an unbounded factor makes inf * 0 or inf - inf, and NaN then runs through every rule
    that follows: what is NaN is unknown, so it becomes unbounded. Done once, on the outputs."""
    bad = jnp.isnan(t.e) | jnp.any(jnp.isnan(t.g), -1) | jnp.any(jnp.isnan(t.H), (-2, -1)) | jnp.isnan(t.c)
    return TaylorModel(t.c, jnp.where(jnp.isnan(t.lo), -INF, t.lo), jnp.where(jnp.isnan(t.hi), INF, t.hi),
                       jnp.where(bad[..., None], 0.0, t.g), jnp.where(bad[..., None, None], 0.0, t.H),
                       jnp.where(bad, INF, t.e))
