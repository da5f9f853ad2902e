"""Sound enclosures of a JAX function and of its Jacobian over a box: the mean-value (centred) form.

:func:`enclose` runs the function's jaxpr on :class:`Enclosure` values instead of arrays. Each value
carries, for inputs x in the box ``c +- r``:

* ``c``: its value at the centre, computed exactly as the function computes it (in float64);
* ``lo``, ``hi``: bounds that hold for every x in the box;
* ``jc``, ``jr``: an interval matrix (centre, radius) that contains its Jacobian d value / d x at every
  x in the box.

An activation phi maps the Jacobian to ``phi'(range) * J`` (:mod:`.ranges`); a weight W maps it to ``W J``
exactly at the centre, with radius ``|W| J_r``; bounds are then tightened by the mean-value theorem,
``v(x) in v(c) + J(box) (x - c)``. So centre products keep the cancellations between layers, which the
natural interval extension (immrax's ``natif``) loses (docs/certificate.md).

Soundness is that of real arithmetic on the stored weights, evaluated in float64: rounding is not
enclosed. A network that runs in float32 differs from that function by about 1e-6 (docs/certificate.md).

A comparison whose outcome is not the same over the whole box (an angle that may wrap at +-pi, say)
makes every value it selects unbounded, so the box cannot be verified; a finer box may be.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from ..networks import silu_slope_body, tanh_slope_body
from .ranges import ELEMENTWISE, is_silu, pow_range, same_computation
from .structural import STRUCTURAL, structural_rule
from .values import F64, INF, Enclosure, Term, Tri, UnsupportedOperation, tri_logic, tri_of

__all__ = ["ELEMENTWISE", "F64", "Enclosure", "Term", "UnsupportedOperation", "enclose"]

#: calls with a rule of their own for differentiation: run as their primal body
CUSTOM_CALLS = ("custom_jvp_call", "custom_vjp_call", "custom_vjp_call_jaxpr")


class _Interpreter:
    #: the value type this interpreter computes with
    V = Enclosure

    def __init__(self, radius, factored: bool = True):
        self.r = radius  # the box's half-widths, [n]
        self.factored = factored
        self.next_id = 0

    # -- helpers ------------------------------------------------------------------------------------
    def tighten(self, c, lo, hi, jc, jr, terms=()):
        e = Enclosure(c, lo, hi, jc, jr, tuple(terms))
        width = jnp.sum((jnp.abs(jc) + e.jac_radius) * self.r, axis=-1)
        return dataclasses.replace(e, lo=jnp.maximum(lo, c - width), hi=jnp.minimum(hi, c + width))

    def const(self, x):
        x = jnp.asarray(x)
        return x.astype(F64) if jnp.issubdtype(x.dtype, jnp.floating) else x

    def lift(self, x, shape=None):
        """An enclosure of a constant."""
        x = self.const(x)
        if shape is not None:
            x = jnp.broadcast_to(x, shape)
        zero = jnp.zeros(x.shape + self.r.shape, F64)
        return Enclosure(x, x, x, zero, zero)

    def unbounded(self, c):
        inf = jnp.full(c.shape, INF, F64)
        jinf = jnp.full(c.shape + self.r.shape, INF, F64)
        return Enclosure(c, -inf, inf, jnp.zeros_like(jinf), jinf)

    def new_term(self, dr, jc):
        """The term ``diag(e) jc``, |e| <= dr: a nonlinearity's slope range around its centre."""
        w = int(np.prod(dr.shape))
        self.next_id += 1
        eye = jnp.eye(w, dtype=F64).reshape(dr.shape + (w,))
        return Term(self.next_id, eye, dr.reshape(w), jc.reshape(w, -1))

    def slope(self, e: Enclosure, dlo, dhi):
        """phi'(range) * J, for a phi' in [dlo, dhi]: the centre slope scales every term exactly, the
        slope's spread makes a new term, and the spread times the radius (second order) goes to jr."""
        dm, dr = 0.5 * (dlo + dhi), 0.5 * (dhi - dlo)
        jc = dm[..., None] * e.jc
        jr = jnp.abs(dm)[..., None] * e.jr + dr[..., None] * e.jac_radius
        terms = tuple(dataclasses.replace(t, L=dm[..., None] * t.L) for t in e.terms)
        if not self.factored:
            return jc, jr + dr[..., None] * jnp.abs(e.jc), terms
        return jc, jr, terms + (self.new_term(dr, e.jc),)

    def elementwise(self, name, e: Enclosure):
        phi, rng, drng = ELEMENTWISE[name]
        lo, hi = rng(e.lo, e.hi)
        jc, jr, terms = self.slope(e, *drng(e.lo, e.hi))
        return self.tighten(phi(e.c), lo, hi, jc, jr, terms)

    def times(self, a, b):
        """a * b, both enclosures: intervals for the value, the product rule for the Jacobian."""
        return self.product(lambda x, y: x * y, a, b, vmap_jac=False)

    def product(self, prod, a, b, vmap_jac=True):
        """A bilinear ``prod`` of two enclosures. d(ab) = da b + a db: each factor's terms are carried on,
        multiplied exactly by the other's midpoint; what the other's radius adds is second order, to jr."""
        if vmap_jac:
            left = jax.vmap(prod, in_axes=(-1, None), out_axes=-1)   # d a along x (or a term's axis), times b
            right = jax.vmap(prod, in_axes=(None, -1), out_axes=-1)  # a times d b
        else:
            left = lambda da, y: da * y[..., None]  # noqa: E731
            right = lambda x, db: x[..., None] * db  # noqa: E731
        am, ar, bm, br = a.mid, a.rad, b.mid, b.rad
        if vmap_jac:
            mid, rad = prod(am, bm), prod(jnp.abs(am), br) + prod(ar, jnp.abs(bm)) + prod(ar, br)
            lo, hi = mid - rad, mid + rad
        else:
            prods = jnp.stack([a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi])
            lo, hi = jnp.min(prods, 0), jnp.max(prods, 0)
        jc = left(a.jc, bm) + right(am, b.jc)
        jr = (left(a.jr, jnp.abs(bm)) + left(jnp.abs(a.jc) + a.jac_radius, br)
              + right(jnp.abs(am), b.jr) + right(ar, jnp.abs(b.jc) + b.jac_radius))
        terms = {t.id: dataclasses.replace(t, L=left(t.L, bm)) for t in a.terms}
        for t in b.terms:
            mine = right(am, t.L)
            terms[t.id] = dataclasses.replace(t, L=mine if t.id not in terms else terms[t.id].L + mine)
        return self.tighten(prod(a.c, b.c), lo, hi, jc, jr, terms.values())

    def guarded(self, ok, e: Enclosure):
        """``e`` where ``ok``, an unbounded enclosure elsewhere (terms folded in)."""
        e = e.collapsed()
        bad = self.unbounded(e.c)
        parts = [jnp.where(ok if u.ndim == ok.ndim else ok[..., None], u, v)
                 for u, v in zip(e.arrays()[1:], bad.arrays()[1:])]
        return Enclosure(e.c, *parts)

    def reciprocal(self, b):
        ok = (b.lo > 0) | (b.hi < 0)
        safe_lo, safe_hi = jnp.where(ok, b.lo, 1.0), jnp.where(ok, b.hi, 1.0)
        d = jnp.stack([-1.0 / safe_lo**2, -1.0 / safe_hi**2])
        jc, jr, terms = self.slope(b, jnp.min(d, 0), jnp.max(d, 0))
        return self.guarded(ok, self.tighten(1.0 / b.c, 1.0 / safe_hi, 1.0 / safe_lo, jc, jr, terms))

    # -- the interpreter ------------------------------------------------------------------------------
    def run(self, jaxpr, consts, args):
        env: dict[Any, Any] = {}

        def read(v):
            return v.val if isinstance(v, jcore.Literal) else env[v]

        for v, x in zip(jaxpr.constvars, consts):
            env[v] = self.const(x)
        for v, x in zip(jaxpr.invars, args):
            env[v] = x
        for eqn in jaxpr.eqns:
            ins = [read(v) for v in eqn.invars]
            if not any(isinstance(x, (self.V, Tri)) for x in ins) and eqn.primitive.name in CUSTOM_CALLS:
                closed = eqn.params.get("call_jaxpr") or eqn.params.get("fun_jaxpr")  # no params to bind again with
                out = self.run(closed.jaxpr, closed.consts, ins)
            elif not any(isinstance(x, (self.V, Tri)) for x in ins):
                out = eqn.primitive.bind(*[self.const(x) for x in ins], **self._params(eqn))
            else:
                out = self.rule(eqn, ins)
            outs = out if eqn.primitive.multiple_results else [out]
            if len(outs) != len(eqn.outvars):
                raise UnsupportedOperation(f"{eqn.primitive.name}: {len(outs)} results for {len(eqn.outvars)} outputs")
            for v, x in zip(eqn.outvars, outs):
                env[v] = x
        return [read(v) for v in jaxpr.outvars]

    def _params(self, eqn):
        params = dict(eqn.params)
        if eqn.primitive.name == "convert_element_type" and jnp.issubdtype(params["new_dtype"], jnp.floating):
            params["new_dtype"] = F64
        if "preferred_element_type" in params and params["preferred_element_type"] is not None:
            if jnp.issubdtype(params["preferred_element_type"], jnp.floating):
                params["preferred_element_type"] = F64
        return params

    def rule(self, eqn, ins):
        name = eqn.primitive.name
        params = self._params(eqn)
        if name in ("jit", "pjit", "closed_call", "core_call"):
            closed = params["jaxpr"]
            if len(ins) == 1 and isinstance(ins[0], self.V) and is_silu(closed.jaxpr):
                return [self.elementwise("silu", ins[0])]
            if len(ins) == 1 and isinstance(ins[0], self.V):
                for slope, body in (("silu_d", silu_slope_body), ("tanh_d", tanh_slope_body)):
                    if same_computation(closed.jaxpr, body):
                        return [self.elementwise(slope, ins[0])]
            return self.run(closed.jaxpr, closed.consts, ins)
        if name in CUSTOM_CALLS:
            closed = params.get("call_jaxpr") or params.get("fun_jaxpr")
            return self.run(closed.jaxpr, closed.consts, ins)
        if name == "scan":
            return self.loop(params, ins)
        if name in ELEMENTWISE:
            return self.elementwise(name, ins[0])
        if name == "integer_pow":
            return self.power(ins[0], int(params["y"]))
        if name in ("add", "add_any", "sub"):
            return self.add(ins[0], ins[1], sign=-1.0 if name == "sub" else 1.0)
        if name == "neg":
            return self.scale(ins[0], -1.0)
        if name == "mul":
            return self.mul(*ins)
        if name == "div":
            a, b = ins
            if isinstance(b, self.V):
                # a constant numerator may have another shape (a vector over a scalar): broadcast both first
                a, b, shape = self._broadcast(a, b)
                a = a if isinstance(a, self.V) else self.lift(a, shape)
                return self.times(a, self.reciprocal(b))
            return self.mul(a, 1.0 / self.const(b))
        if name == "dot_general":
            return self.dot(eqn, params, *ins)
        if name in ("lt", "le", "gt", "ge", "eq", "ne"):
            return self.compare(name, *ins)
        if name in ("and", "or", "not"):
            return tri_logic(name, ins)
        if name == "select_n":
            return self.select(eqn, params, ins)
        if name == "rem":
            return self.rem(*ins)
        if name == "convert_element_type" and not jnp.issubdtype(params["new_dtype"], jnp.floating):
            raise UnsupportedOperation("a varying value converted to an integer (a jump the mean-value form cannot hold)")
        if name in STRUCTURAL:
            return self.structural(eqn, params, ins)
        raise UnsupportedOperation(f"no enclosure rule for the operation {name!r}")

    def loop(self, params, ins):
        """A scan that repeats one step on its carry (an integrator's substeps), run step by step."""
        n_consts, n_carry = params["num_consts"], params["num_carry"]
        body = params["jaxpr"]
        if params["reverse"] or len(ins) != n_consts + n_carry or len(body.jaxpr.outvars) != n_carry:
            raise UnsupportedOperation("a scan over sequences (only a loop repeating a step on its carry is enclosed)")
        consts, carry = list(ins[:n_consts]), list(ins[n_consts:])
        length = params["length"]
        step = lambda _, c: tuple(self.run(body.jaxpr, body.consts, consts + list(c)))  # noqa: E731
        # Unrolled, the double pendulum's four RK4 substeps made a 20-million-character program that took
        # XLA seven minutes to compile; as a loop the body is compiled once. A constant carry that the
        # step makes an enclosure is lifted to one (exactly), so the carry's kind is the same every step;
        # where it still is not (the mean-value form's terms grow with each step), the loop is unrolled.
        kinds = jax.eval_shape(lambda c: step(0, c), tuple(carry))
        carry = [self.lift(x) if isinstance(k, self.V) and not isinstance(x, self.V) else x
                 for x, k in zip(carry, kinds)]
        try:
            return list(lax.fori_loop(0, length, step, tuple(carry)))
        except TypeError:
            for _ in range(length):
                carry = self.run(body.jaxpr, body.consts, consts + carry)
            return carry

    def power(self, e, k):
        if k == 0:
            return self.lift(jnp.ones_like(e.c))
        if k == 1:
            return e
        if k < 0:  # pow_range and the slope hold for k > 0 only; x^-k = 1 / x^k, unbounded where x^k can be 0
            return self.reciprocal(self.power(e, -k))
        lo, hi = pow_range(k)(e.lo, e.hi)
        dlo, dhi = pow_range(k - 1)(e.lo, e.hi)
        jc, jr, terms = self.slope(e, jnp.minimum(k * dlo, k * dhi), jnp.maximum(k * dlo, k * dhi))
        return self.tighten(e.c**k, lo, hi, jc, jr, terms)

    def _broadcast(self, a, b):
        shape = jnp.broadcast_shapes(jnp.shape(a.c if isinstance(a, self.V) else a),
                                     jnp.shape(b.c if isinstance(b, self.V) else b))

        def fit(x):
            if not isinstance(x, self.V) or x.c.shape == shape:
                return x
            x = x.collapsed()
            return Enclosure(*(jnp.broadcast_to(u, shape + u.shape[x.c.ndim:]) for u in x.arrays()))
        return fit(a), fit(b), shape

    def scale(self, e, k):
        """k * e for a constant k (of e's shape, or broadcasting to it)."""
        k = jnp.broadcast_to(self.const(k), e.c.shape)
        lo, hi = jnp.minimum(e.lo * k, e.hi * k), jnp.maximum(e.lo * k, e.hi * k)
        terms = tuple(dataclasses.replace(t, L=k[..., None] * t.L) for t in e.terms)
        return Enclosure(e.c * k, lo, hi, e.jc * k[..., None], e.jr * jnp.abs(k)[..., None], terms)

    def add(self, a, b, sign):
        a, b, shape = self._broadcast(a, b)
        a = a if isinstance(a, self.V) else self.lift(a, shape)
        b = b if isinstance(b, self.V) else self.lift(b, shape)
        terms = {t.id: t for t in a.terms}
        for t in b.terms:
            mine = terms.get(t.id)
            terms[t.id] = dataclasses.replace(t, L=sign * t.L if mine is None else mine.L + sign * t.L)
        if sign > 0:
            return self.tighten(a.c + b.c, a.lo + b.lo, a.hi + b.hi, a.jc + b.jc, a.jr + b.jr, terms.values())
        return self.tighten(a.c - b.c, a.lo - b.hi, a.hi - b.lo, a.jc - b.jc, a.jr + b.jr, terms.values())

    def mul(self, a, b):
        a, b, shape = self._broadcast(a, b)
        if isinstance(a, self.V) and isinstance(b, self.V):
            return self.times(a, b)
        e, k = (a, b) if isinstance(a, self.V) else (b, a)
        return self.scale(e, k)

    def dot(self, eqn, params, a, b):
        p = eqn.primitive
        if isinstance(a, self.V) and isinstance(b, self.V):
            return self.dot_both(p, params, a, b)
        if isinstance(a, self.V):
            e, w = a, self.const(b)
            prod = lambda x, ww: p.bind(x, ww, **params)  # noqa: E731
        else:
            e, w = b, self.const(a)
            prod = lambda x, ww: p.bind(ww, x, **params)  # noqa: E731
        along = jax.vmap(prod, in_axes=(-1, None), out_axes=-1)  # the Jacobian's (or a term's) trailing axis
        mid, rad = prod(e.mid, w), prod(e.rad, jnp.abs(w))
        terms = tuple(dataclasses.replace(t, L=along(t.L, w)) for t in e.terms)
        return self.tighten(prod(e.c, w), mid - rad, mid + rad, along(e.jc, w), along(e.jr, jnp.abs(w)), terms)

    def dot_both(self, p, params, a, b):
        """A product of two varying matrices (see :meth:`product`)."""
        return self.product(lambda x, y: p.bind(x, y, **params), a, b)

    def compare(self, name, a, b):
        if isinstance(a, Tri) or isinstance(b, Tri):
            if name not in ("eq", "ne"):
                raise UnsupportedOperation(f"{name!r} of two booleans")
            a, b = tri_of(a), tri_of(b)
            same, differ = (a.t & b.t) | (a.f & b.f), (a.t & b.f) | (a.f & b.t)
            c = a.c == b.c
            return Tri(c, same, differ) if name == "eq" else Tri(~c, differ, same)
        a = a if isinstance(a, self.V) else self.lift(a)
        b = b if isinstance(b, self.V) else self.lift(b)
        c = getattr(lax, f"{name}_p").bind(a.c, b.c)
        lt_sure, ge_sure = a.hi < b.lo, a.lo >= b.hi
        le_sure, gt_sure = a.hi <= b.lo, a.lo > b.hi
        eq_sure = (a.lo == a.hi) & (b.lo == b.hi) & (a.lo == b.lo)
        ne_sure = lt_sure | gt_sure
        t, f = {"lt": (lt_sure, ge_sure), "ge": (ge_sure, lt_sure), "le": (le_sure, gt_sure),
                "gt": (gt_sure, le_sure), "eq": (eq_sure, ne_sure), "ne": (ne_sure, eq_sure)}[name]
        return Tri(c, t, f)

    def select(self, eqn, params, ins):
        pred, cases = ins[0], ins[1:]
        if not isinstance(pred, Tri):
            return self.structural(eqn, params, ins)
        if len(cases) != 2:
            raise UnsupportedOperation("select_n over more than two cases of a varying predicate")
        shape = pred.c.shape
        f_case, t_case = ((x if isinstance(x, self.V) else self.lift(x, shape)).collapsed() for x in cases)
        c = jnp.where(pred.c, t_case.c, f_case.c)
        bad = self.unbounded(c)
        parts = [c]
        for tv, fv, bv in list(zip(t_case.arrays(), f_case.arrays(), bad.arrays()))[1:]:
            extra = (1,) * (tv.ndim - pred.t.ndim)  # a derivative's trailing axes
            t_, f_ = pred.t.reshape(pred.t.shape + extra), pred.f.reshape(pred.f.shape + extra)
            parts.append(jnp.where(t_, tv, jnp.where(f_, fv, bv)))
        return self.V(*parts)

    def rem(self, a, b):
        if isinstance(b, self.V):
            raise UnsupportedOperation("rem by a varying divisor")
        k = self.const(b)
        q = jnp.trunc(a.c / k)
        same = (jnp.trunc(a.lo / k) == q) & (jnp.trunc(a.hi / k) == q)
        shifted = dataclasses.replace(a, c=a.c - k * q, lo=a.lo - k * q, hi=a.hi - k * q)
        return self.guarded(same, shifted)

    def structural(self, eqn, params, ins):
        return structural_rule(self, eqn, params, ins)


def enclose(fn: Callable, center, radius, collapse: bool = True, factored: bool = True) -> Any:
    """Enclosures of ``fn``'s outputs (a pytree of arrays) over the box ``center +- radius``.

    ``fn`` maps one vector ``[n]`` to a pytree of arrays; it is traced once, at ``center``'s shape.
    Works under ``jax.vmap`` over boxes and ``jax.jit``. With ``collapse=False`` the outputs keep their
    factored Jacobian terms (:class:`Term`), for a caller that multiplies them further. With
    ``factored=False`` no terms are made: cheaper, and looser where later layers would cancel.
    """
    center = jnp.asarray(center, F64)
    radius = jnp.asarray(radius, F64)
    closed = jax.make_jaxpr(fn)(jax.ShapeDtypeStruct(center.shape, F64))
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(fn, jax.ShapeDtypeStruct(center.shape, F64)))
    n = center.shape[0]
    x = Enclosure(center, center - radius, center + radius, jnp.eye(n, dtype=F64), jnp.zeros((n, n), F64))
    interp = _Interpreter(radius, factored)
    outs = interp.run(closed.jaxpr, closed.consts, [x])
    outs = [o if isinstance(o, Enclosure) else interp.lift(o) for o in outs]
    if collapse:
        outs = [o.collapsed().nan_unbounded() for o in outs]
    return jax.tree_util.tree_unflatten(out_tree, outs)
