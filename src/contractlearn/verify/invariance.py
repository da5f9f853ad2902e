"""A forward-invariant union of verified boxes, and the starts it guarantees.

The region as a whole is rarely forward invariant (at a corner where an angle is largest and its
velocity points out, the next state lies outside), and a ball inside a convex verified set (:mod:`.basin`)
is small where the verified set is not convex. This works with the verified boxes as they are.

The set. Let U be the verified leaves of a partition. Remove every leaf whose enclosure of g (the same
enclosure the bound on rho is computed with) leaves the region or meets a leaf not in U, and repeat until
nothing changes: what is left, U*, is the largest such set, and g(U*) lies in U*. On U*, rho <= beta, the
largest bound over its leaves.

The argument. For a curve gamma in U*, g(gamma) lies in U*, and its length in the metric,
``l(gamma) = int ||Theta(gamma) gamma'||``, shrinks: ``l(g(gamma)) <= beta l(gamma)``, since
``||Theta(g(z)) J(z) v|| <= rho(z) ||Theta(z) v||`` at every point (no convexity is needed). A verified
leaf bounds sigma_min(Theta) away from 0, so metric length bounds distance. Each leaf's image enclosure
is covered by leaves of U*, which it meets, so it lies in one connected component of U* (closed boxes
that touch are connected); g(K) is connected, so a whole component K maps into one component. Take C,
the component holding x_r's leaf L, when L's image meets C: then g(C) lies in C. C is path-connected.
For p in L a curve in C joins p to g(p); its k-th image joins g^k(p) to g^(k+1)(p) with length at most
beta^k l, so g^k(p) is a Cauchy sequence and converges to a point z* of C (closed), a fixed point of g.
Every start z0 in C is joined to p by a curve in C, of length l0 say, so the metric length from g^k(z0)
to z* is at most ``beta^k (l0 + l / (1 - beta))``: every start in C converges to z*, exponentially at
rate beta, and z* is the one fixed point in C.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

from .branch import VERIFIED, Partition


@dataclasses.dataclass(frozen=True)
class InvariantSet:
    """The component C of the forward-invariant union of verified leaves (module docstring)."""

    leaves: np.ndarray          # the leaves of C (node indices of the partition)
    rate: float                 # beta: the largest bound on rho over C's leaves
    volume_fraction: float      # C's share of the region's volume

    def contains(self, part: Partition, lo, hi) -> bool:
        """Whether the box ``[lo, hi]`` (scaled, of positive width) lies in C: it lies in the region, and
        every leaf whose interior meets it belongs to C (those leaves, closed, cover it)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if np.any(lo < part.lo[0]) or np.any(hi > part.hi[0]) or np.any(hi <= lo):
            return False
        _, met = part.meeting(lo[None], hi[None], touching=False)
        return bool(np.all(np.isin(met, self.leaves)))


def forward_invariant_leaves(part: Partition) -> np.ndarray:
    """U*: the largest set of verified leaves whose enclosures of g lie in the region and meet only
    leaves of the set. A leaf leaves U* exactly when, following "its image meets", it reaches a leaf that is
    not verified or an image that leaves the region: one breadth-first search from those."""
    leaves = part.leaves
    index = np.full(part.split_dim.size, -1)
    index[leaves] = np.arange(leaves.size)
    g_lo, g_hi = part.g_lo[leaves], part.g_hi[leaves]
    inside = np.all(np.isfinite(g_lo) & np.isfinite(g_hi), axis=1)
    inside &= np.all((g_lo >= part.lo[0]) & (g_hi <= part.hi[0]), axis=1)
    good = (part.verdict[leaves] == VERIFIED) & inside
    q, met = part.meeting(g_lo[good], g_hi[good])
    src = np.flatnonzero(good)[q]
    # reversed edges (the met leaf -> the leaf whose image meets it), and a source node for the bad leaves
    sink = leaves.size
    bad = np.flatnonzero(~good)
    rows = np.concatenate([index[met], np.full(bad.size, sink)])
    cols = np.concatenate([src, bad])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(sink + 1, sink + 1)).tocsr()
    reached = breadth_first_order(graph, sink, directed=True, return_predecessors=False)
    keep = np.ones(sink + 1, bool)
    keep[reached] = False
    return leaves[keep[:sink]]


def invariant_component(part: Partition, point: np.ndarray) -> InvariantSet | None:
    """C: the connected component of :func:`forward_invariant_leaves` that holds the leaf of ``point``
    (scaled), when g maps it into itself; None otherwise. g(C) is connected and lies in U*, so it lies in
    one component, and in C exactly when the image enclosure of one of C's leaves meets C."""
    core = forward_invariant_leaves(part)
    at = part.locate(np.asarray(point, np.float64))[0]
    if core.size == 0 or at < 0 or not np.isin(at, core):
        return None
    index = np.full(part.split_dim.size, -1)
    index[core] = np.arange(core.size)
    q, met = part.meeting(part.lo[core], part.hi[core])
    q, met = q[index[met] >= 0], met[index[met] >= 0]
    graph = coo_matrix((np.ones(q.size, np.int8), (q, index[met])), shape=(core.size, core.size))
    _, label = connected_components(graph, directed=False)
    here = label[index[at]]
    _, image_met = part.meeting(part.g_lo[at], part.g_hi[at])
    if not np.all(label[index[image_met]] == here):
        return None
    chosen = core[label == here]
    return InvariantSet(leaves=chosen, rate=float(np.max(part.bound[chosen])),
                        volume_fraction=float(part.volumes(chosen).sum() / part.volumes([0])[0]))
