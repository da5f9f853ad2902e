"""Elementwise rules of :mod:`.enclosure`: the range of phi, and of its slope phi', over an interval [l, u].

Each range is exact up to rounding: a monotone function's is its ends'; the others' add their
interior extrema where [l, u] holds them (silu's minimum, tanh' and logistic' at 0, sin's +-1).
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .values import INF


def _even_decreasing(fprime):
    """Range over [l, u] of a derivative that is even and decreasing in |p| (tanh', logistic')."""
    def rng(lo, hi):
        near = jnp.clip(0.0, lo, hi)
        far = jnp.maximum(jnp.abs(lo), jnp.abs(hi))
        return fprime(far), fprime(near)
    return rng


def _tanh_d(p):
    return 1.0 - jnp.tanh(p) ** 2


def _logistic_d(p):
    return jax.nn.sigmoid(p) * jax.nn.sigmoid(-p)


def _silu(p):
    return p * jax.nn.sigmoid(p)


def _silu_d(p):
    s = jax.nn.sigmoid(p)
    return s * (1.0 + p * (1.0 - s))


def _tanh_dd(p):
    t = jnp.tanh(p)
    return -2.0 * t * (1.0 - t**2)


TANH_DD_EXTREMA = 0.658478948462  # tanh''' = 0 at +-this: tanh'' has its min and max there


def _silu_dd(p):
    s = jax.nn.sigmoid(p)
    return s * (1.0 - s) * (2.0 + p * (1.0 - 2.0 * s))


SILU_MIN_AT = -1.2784645427610737  # silu' = 0: silu's minimum
SILU_D_EXTREMA = 2.3993572805171300  # silu'' = 0 at +-this: silu' has its min and max there
SILU_DD_EXTREMA = 3.435840993535  # silu''' = 0 at 0 and +-this: silu'' has its max (0.5) and its min there


def _candidates_range(fn, lo, hi, points):
    vals = [fn(lo), fn(hi)]
    lows, highs = list(vals), list(vals)
    for p in points:
        inside = (lo <= p) & (p <= hi)
        v = fn(jnp.asarray(p, lo.dtype))
        lows.append(jnp.where(inside, v, INF))
        highs.append(jnp.where(inside, v, -INF))
    return jnp.min(jnp.stack(lows), 0), jnp.max(jnp.stack(highs), 0)


def _sin_range(lo, hi):
    two_pi = 2.0 * math.pi
    has_max = math.pi / 2 + two_pi * jnp.ceil((lo - math.pi / 2) / two_pi) <= hi
    has_min = -math.pi / 2 + two_pi * jnp.ceil((lo + math.pi / 2) / two_pi) <= hi
    a, b = jnp.sin(lo), jnp.sin(hi)
    rlo = jnp.where(has_min, -1.0, jnp.minimum(a, b))
    rhi = jnp.where(has_max, 1.0, jnp.maximum(a, b))
    wide = hi - lo >= two_pi
    return jnp.where(wide, -1.0, rlo), jnp.where(wide, 1.0, rhi)


def _cos_range(lo, hi):
    return _sin_range(lo + math.pi / 2, hi + math.pi / 2)


def _neg_range(rng):
    def out(lo, hi):
        a, b = rng(lo, hi)
        return -b, -a
    return out


def _monotone(fn):
    return lambda lo, hi: (fn(lo), fn(hi))


def pow_range(k):
    def rng(lo, hi):
        a, b = lo**k, hi**k
        if k % 2:
            return a, b
        has_zero = (lo <= 0) & (hi >= 0)
        return jnp.where(has_zero, 0.0, jnp.minimum(a, b)), jnp.maximum(a, b)
    return rng


def _positive_only(rng):
    def out(lo, hi):
        a, b = rng(jnp.where(lo > 0, lo, jnp.nan), hi)
        return jnp.where(lo > 0, a, -INF), jnp.where(lo > 0, b, INF)
    return out


#: name -> (phi, range of phi over [l, u], range of phi' over [l, u])
ELEMENTWISE: dict[str, tuple[Callable, Callable, Callable]] = {
    "tanh": (jnp.tanh, _monotone(jnp.tanh), _even_decreasing(_tanh_d)),
    "logistic": (jax.nn.sigmoid, _monotone(jax.nn.sigmoid), _even_decreasing(_logistic_d)),
    "silu": (_silu, lambda lo, hi: _candidates_range(_silu, lo, hi, [SILU_MIN_AT]),
             lambda lo, hi: _candidates_range(_silu_d, lo, hi, [-SILU_D_EXTREMA, SILU_D_EXTREMA])),
    # the slopes of silu and tanh as functions of their own: what the Jacobian of a network of
    # contractlearn.networks' activations holds, enclosed far tighter than as products of their parts
    "silu_d": (_silu_d, lambda lo, hi: _candidates_range(_silu_d, lo, hi, [-SILU_D_EXTREMA, SILU_D_EXTREMA]),
               lambda lo, hi: _candidates_range(_silu_dd, lo, hi, [-SILU_DD_EXTREMA, 0.0, SILU_DD_EXTREMA])),
    "tanh_d": (_tanh_d, _even_decreasing(_tanh_d),
               lambda lo, hi: _candidates_range(_tanh_dd, lo, hi, [-TANH_DD_EXTREMA, TANH_DD_EXTREMA])),
    "sin": (jnp.sin, _sin_range, _cos_range),
    "cos": (jnp.cos, _cos_range, _neg_range(_sin_range)),
    "exp": (jnp.exp, _monotone(jnp.exp), _monotone(jnp.exp)),
    "log": (jnp.log, _positive_only(_monotone(jnp.log)),
            _positive_only(lambda lo, hi: (1.0 / hi, 1.0 / lo))),
    "sqrt": (jnp.sqrt, _positive_only(_monotone(jnp.sqrt)),
             _positive_only(lambda lo, hi: (0.5 / jnp.sqrt(hi), 0.5 / jnp.sqrt(lo)))),
}


def is_silu(jaxpr) -> bool:
    """Whether a called function is x * logistic(x), as ``jax.nn.silu``'s body is: then it is enclosed as
    one elementwise function, far tighter than the product. The body is checked, not the name, since a
    user's system may call its own function ``silu``."""
    if len(jaxpr.invars) != 1 or len(jaxpr.outvars) != 1 or len(jaxpr.eqns) != 2:
        return False
    first, second = jaxpr.eqns
    x = jaxpr.invars[0]
    return (first.primitive.name == "logistic" and list(first.invars) == [x]
            and second.primitive.name == "mul" and set(map(id, second.invars)) == {id(x), id(first.outvars[0])}
            and list(second.outvars) == list(jaxpr.outvars))


def same_computation(jaxpr, fn) -> bool:
    """Whether a called function's jaxpr is, equation by equation, the one ``fn`` traces to at the same
    input: the same primitives with the same parameters, wired the same way, the same constants. Then
    the call may be enclosed as the elementwise function ``fn`` is (its name is never trusted)."""
    if len(jaxpr.invars) != 1 or len(jaxpr.outvars) != 1:
        return False
    aval = jaxpr.invars[0].aval
    try:
        ref = jax.make_jaxpr(fn)(jax.ShapeDtypeStruct(aval.shape, aval.dtype)).jaxpr
    except Exception:  # noqa: BLE001 -- an input fn cannot take is not a match
        return False
    if len(ref.eqns) != len(jaxpr.eqns) or ref.constvars or jaxpr.constvars:
        return False
    env = {id(ref.invars[0]): jaxpr.invars[0]}

    def same(r, v):
        if hasattr(r, "val") or hasattr(v, "val"):
            return hasattr(r, "val") and hasattr(v, "val") and np.array_equal(np.asarray(r.val), np.asarray(v.val))
        return env.get(id(r)) is v
    for er, ev in zip(ref.eqns, jaxpr.eqns):
        if (er.primitive is not ev.primitive or len(er.invars) != len(ev.invars)
                or len(er.outvars) != len(ev.outvars) or str(er.params) != str(ev.params)):
            return False
        if not all(same(r, v) for r, v in zip(er.invars, ev.invars)):
            return False
        env.update({id(r): v for r, v in zip(er.outvars, ev.outvars)})
    return same(ref.outvars[0], jaxpr.outvars[0])
