"""The values :mod:`.enclosure` computes with: an :class:`Enclosure` (bounds and an interval Jacobian over a
box), its factored Jacobian :class:`Term`, and a comparison's outcome over the box."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

F64 = jnp.float64
INF = jnp.inf

@dataclasses.dataclass(frozen=True)
class Term:
    """One nonlinearity's part of a Jacobian radius, kept factored: ``L diag(e) R`` with |e| <= ``dr``.

    Later linear operations act on ``L`` exactly, signs and all, so the cancellations between a
    network's layers survive; only at the end is the term bounded by ``|L| diag(dr) R``. Without the
    factoring, every later layer would multiply the radius by |W|.
    """

    id: int
    L: jax.Array   # value shape + [w]
    dr: jax.Array  # [w]
    R: jax.Array   # [w, n]

    def radius(self):
        return jnp.einsum("...w,wn->...n", jnp.abs(self.L) * self.dr, jnp.abs(self.R))


jax.tree_util.register_dataclass(Term, data_fields=["L", "dr", "R"], meta_fields=["id"])


@dataclasses.dataclass(frozen=True)
class Enclosure:
    """A value's centre ``c``, bounds ``[lo, hi]`` and Jacobian interval (trailing axis: x): centre
    ``jc``, radius ``jr`` plus the factored radii of ``terms``."""

    c: jax.Array
    lo: jax.Array
    hi: jax.Array
    jc: jax.Array
    jr: jax.Array
    terms: tuple[Term, ...] = ()

    @property
    def mid(self):
        return 0.5 * (self.lo + self.hi)

    @property
    def rad(self):
        return 0.5 * (self.hi - self.lo)

    def nan_unbounded(self) -> "Enclosure":
        """An unbounded factor's midpoint is inf - inf, and NaN then runs through every rule that follows
        (each propagates it): what is NaN is unknown, so it becomes unbounded (the interpreter does this
        once, on its outputs)."""
        bad_j = jnp.isnan(self.jc) | jnp.isnan(self.jr)
        return dataclasses.replace(self, lo=jnp.where(jnp.isnan(self.lo), -INF, self.lo),
                                   hi=jnp.where(jnp.isnan(self.hi), INF, self.hi),
                                   jc=jnp.where(bad_j, 0.0, self.jc), jr=jnp.where(bad_j, INF, self.jr))

    @property
    def jac_radius(self):
        """The whole Jacobian radius: ``jr`` plus every term's."""
        out = self.jr
        for t in self.terms:
            out = out + t.radius()
        return out

    def collapsed(self) -> "Enclosure":
        """The same enclosure with its terms folded into ``jr``."""
        return Enclosure(self.c, self.lo, self.hi, self.jc, self.jac_radius)

    def arrays(self):
        return (self.c, self.lo, self.hi, self.jc, self.jr)


jax.tree_util.register_dataclass(Enclosure, data_fields=["c", "lo", "hi", "jc", "jr", "terms"], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class Tri:
    """A comparison over the box: its value at the centre, and where it is certainly true or false."""

    c: jax.Array
    t: jax.Array
    f: jax.Array


class UnsupportedOperation(NotImplementedError):
    """The function uses an operation that has no enclosure rule here."""


def tri_of(x) -> Tri:
    """A comparison's outcome, or a constant boolean as one."""
    if isinstance(x, Tri):
        return x
    x = jnp.asarray(x)
    return Tri(x, x, ~x)


def tri_logic(name: str, ins) -> Tri:
    """``and``, ``or``, ``not`` of outcomes: certainly true or false only where the inputs decide it."""
    xs = [tri_of(x) for x in ins]
    if name == "not":
        return Tri(~xs[0].c, xs[0].f, xs[0].t)
    a, b = xs
    if name == "and":
        return Tri(a.c & b.c, a.t & b.t, a.f | b.f)
    return Tri(a.c | b.c, a.t | b.t, a.f & b.f)
