"""The enclosure rule of the operations that select, move, copy or sum entries (reshape, slice,
gather, reduce_sum, ...): monotone and linear, so they map bounds to bounds and Jacobian radii to radii.
:class:`contractlearn.verify.enclosure._Interpreter` calls it; the Taylor-model interpreter has its own
and defers to it for comparisons' outcomes."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .values import F64, Enclosure, Tri, UnsupportedOperation, tri_of

#: operations that select, move or sum entries (see :func:`structural_rule`)
STRUCTURAL = frozenset({
    "reshape", "broadcast_in_dim", "concatenate", "slice", "squeeze", "transpose", "expand_dims", "gather",
    "scatter", "dynamic_slice", "dynamic_update_slice", "convert_element_type", "copy", "copy_p", "rev",
    "reduce_sum", "select_n", "pad", "scatter-add", "scatter_add", "cumsum", "split", "stack",
})


def structural_rule(interp, eqn, params, ins):
    """Operations that move, copy or sum entries: monotone and linear, so they map bounds to bounds and
    Jacobian radii to radii, and act on a term's ``L`` like on the Jacobian."""
    p = eqn.primitive
    if any(isinstance(x, Tri) for x in ins):  # a comparison's outcome, moved about
        if any(isinstance(x, interp.V) for x in ins):
            raise UnsupportedOperation(f"{p.name} of a comparison and a varying value")
        tris = [tri_of(x) if isinstance(x, Tri) or jnp.asarray(x).dtype == bool else x for x in ins]
        part = lambda field: p.bind(*[getattr(x, field) if isinstance(x, Tri) else x for x in tris],  # noqa: E731
                                    **params)
        return Tri(part("c"), part("t"), part("f"))
    floating = [isinstance(x, interp.V) or jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in ins]
    encs = [x if (not fl or isinstance(x, interp.V)) else interp.lift(x) for x, fl in zip(ins, floating)]
    pick = lambda field: [getattr(x, field) if isinstance(x, interp.V) else interp.const(x) for x in encs]  # noqa: E731
    bind = lambda *xs: p.bind(*xs, **params)  # noqa: E731
    c, lo, hi = bind(*pick("c")), bind(*pick("lo")), bind(*pick("hi"))
    axes = [-1 if isinstance(x, interp.V) else None for x in encs]
    along = jax.vmap(bind, in_axes=axes, out_axes=-1)
    terms = {}
    for x in encs:
        if isinstance(x, interp.V):
            for t in x.terms:
                terms.setdefault(t.id, t)
    mapped = []
    for tid, t in terms.items():
        w = t.dr.shape[0]
        ls = []
        for x in encs:
            if not isinstance(x, interp.V):
                ls.append(x)
                continue
            own = next((u.L for u in x.terms if u.id == tid), None)
            ls.append(own if own is not None else jnp.zeros(x.c.shape + (w,), F64))
        mapped.append(dataclasses.replace(t, L=along(*ls)))
    jc, jr = along(*pick("jc")), along(*pick("jr"))
    if not p.multiple_results:
        return Enclosure(c, lo, hi, jc, jr, tuple(mapped))
    return [Enclosure(c[i], lo[i], hi[i], jc[i], jr[i], tuple(dataclasses.replace(t, L=t.L[i]) for t in mapped))
            for i in range(len(c))]
