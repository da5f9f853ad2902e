"""A region of attraction: the states proven to reach the ball of guaranteed starts, by backward reachability.

The ball B of :mod:`.basin` is small: it must lie in a set where rho <= beta is verified, and X0 is
larger than any such set (on the double pendulum's true loop some states of X0 have rho >= 1, so no
verified set holds X0). Trajectories from X0 still reach B, in a few steps. This proves it, with no bound
on rho outside B.

Cover a box R (scaled; it holds X0 and the trajectories from it) by the leaves of a bisection tree. For
each leaf L bound its orbit over k = 1 .. K steps: boxes I_k holding g^k(L)
(:func:`~contractlearn.verify.taylor_model.taylor_model_orbit`). Call L *good at level j* when L lies in
B (j = 0), or when for some k the box I_k lies in B, or lies in R and every leaf L' meeting I_k is good at
a level below j or meets I_k only inside B. Levels are assigned in the order the leaves are found, so the
definition is well founded.

The argument. Let z be in a good leaf L. For its k, g^k(z) lies in I_k, which the closed leaves cover
(I_k lies in R). So g^k(z) lies in B, or in a leaf L' good at a lower level. By induction on the level,
every trajectory from L enters B, within J(L) = k + max J(L') steps, and from there converges to B's
fixed point z*, exponentially at B's rate. So when the good leaves cover X0, every start in X0 converges
to z*; the set of all their trajectories is forward invariant and holds X0. Nothing here says rho < 1
along the way, only that the trajectory arrives.

One-step boxes put back into a fixed partition do not compound the wrapping of box images the way a
long tube does (:mod:`.reach`): each leaf needs only K steps of its own. A leaf whose images do not
qualify is bisected along its widest axis, where it can matter (it meets X0, or an image of such a
leaf that is not yet good meets it), until the budget runs out.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order

from .basin import Basin
from .branch import Partition, batched
from .enclosure import F64
from .rate import ClosedLoop
from .reach import in_ball
from .taylor_model import taylor_model_orbit

#: not (yet) proven to reach the ball
UNKNOWN = -1


@dataclasses.dataclass(frozen=True)
class AttractionSet:
    """What :func:`attraction_set` found (boxes in scaled coordinates)."""

    region_low: list[float]    # R
    region_high: list[float]
    x0_fraction: float         # the share of X0's volume in leaves proven to reach the ball
    holds_x0: bool             # every leaf meeting X0 is proven to reach the ball
    steps: int                 # J: every start of those leaves lies in the ball within this many steps
    orbit_steps: int           # K: steps of each leaf's own orbit bound
    leaves: int
    leaves_good: int
    rounds: int
    time_s: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def orbit_bounds(loop: ClosedLoop, steps: int) -> Callable:
    """The compiled batch ``(c, r) -> (lo, hi)``, each ``[batch, steps, n]``: bounds on g^k over each box,
    k = 1 .. steps."""
    def one(c, r):
        lo, hi = taylor_model_orbit(loop.g, c, r, steps)
        return lo[1:], hi[1:]
    return jax.jit(jax.vmap(one))


def orbit_hull(g: Callable, x0_lo, x0_hi, steps: int, starts: int = 256, seed: int = 0,
               margin: float = 0.2, limit: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A box R for :func:`attraction_set`: the hull of X0 and of ``starts`` sampled orbits of ``g`` (scaled)
    over ``steps`` steps, widened by ``margin`` of its width on each side and clipped to ``+- limit`` (X).
    R is only where the proof looks; nothing sampled enters the proof."""
    x0_lo, x0_hi = np.asarray(x0_lo, np.float64), np.asarray(x0_hi, np.float64)
    z0 = jax.random.uniform(jax.random.PRNGKey(seed), (starts, x0_lo.size), F64, x0_lo, x0_hi)
    run = jax.jit(jax.vmap(lambda z: jax.lax.scan(lambda x, _: (g(x), x), z, None, length=steps)[1]))
    traj = np.asarray(run(z0), np.float64).reshape(-1, x0_lo.size)
    traj = traj[np.all(np.isfinite(traj), axis=1)]
    lo = np.minimum(x0_lo, traj.min(axis=0)) if traj.size else x0_lo
    hi = np.maximum(x0_hi, traj.max(axis=0)) if traj.size else x0_hi
    width = hi - lo
    return np.maximum(lo - margin * width, -limit), np.minimum(hi + margin * width, limit)


def attraction_set(orbit: Callable, basin: Basin, lt: np.ndarray, region_lo, region_hi, x0_lo, x0_hi, *,
                   batch: int, budget_s: float, initial_leaves: int = 256, max_leaves: int = 400_000,
                   min_width: float = 1e-5, progress: Callable[[dict], None] | None = None) -> AttractionSet:
    """The leaves of a partition of R = ``[region_lo, region_hi]`` proven to reach ``basin``'s ball (module
    docstring), from ``initial_leaves`` equal cells, refined until they hold X0 = ``[x0_lo, x0_hi]`` or
    ``budget_s`` runs out. ``orbit``: :func:`orbit_bounds`; ``lt``: the E-norm's factor of the ball."""
    t0 = time.perf_counter()
    r_lo, r_hi = np.asarray(region_lo, np.float64), np.asarray(region_hi, np.float64)
    x0_lo, x0_hi = np.asarray(x0_lo, np.float64), np.asarray(x0_hi, np.float64)
    if np.any(x0_lo < r_lo) or np.any(x0_hi > r_hi):
        raise ValueError("the region R must hold X0")
    part = Partition.root(r_lo, r_hi)
    n = r_lo.size
    d = 0
    while part.leaves.size < initial_leaves:  # a uniform start: bisect every leaf, one axis after another
        part.split(part.leaves, np.full(part.leaves.size, d % n))
        d += 1
    centre = np.asarray(basin.centre, np.float64)
    level = np.full(part.split_dim.size, UNKNOWN)
    img_lo = img_hi = None
    rounds = 0
    while True:
        rounds += 1
        nodes = part.split_dim.size
        level = np.concatenate([level, np.full(nodes - level.size, UNKNOWN)])
        fresh = np.arange(0 if img_lo is None else img_lo.shape[0], nodes)
        fresh = fresh[part.split_dim[fresh] < 0]   # the new leaves (inner nodes need no bounds)
        a, b = batched(orbit, 0.5 * (part.lo[fresh] + part.hi[fresh]), 0.5 * (part.hi[fresh] - part.lo[fresh]), batch)
        grown_lo = np.full((nodes,) + a.shape[1:], np.nan)
        grown_hi = grown_lo.copy()
        if img_lo is not None:
            grown_lo[:img_lo.shape[0]], grown_hi[:img_hi.shape[0]] = img_lo, img_hi
        grown_lo[fresh], grown_hi[fresh] = a, b
        img_lo, img_hi = grown_lo, grown_hi
        leaves = part.leaves
        inside_ball = in_ball(basin, lt, part.lo[leaves], part.hi[leaves])
        level[leaves[inside_ball & (level[leaves] == UNKNOWN)]] = 0
        _close(part, level, img_lo, img_hi, basin, lt)
        holds, share, steps = _x0_share(part, level, x0_lo, x0_hi)
        elapsed = time.perf_counter() - t0
        if progress:
            progress({"round": rounds, "leaves": int(part.leaves.size), "x0_fraction": share, "elapsed_s": elapsed})
        if holds or elapsed >= budget_s or part.leaves.size >= max_leaves:
            break
        chosen = _needed(part, level, img_lo, img_hi, x0_lo, x0_hi)
        chosen = chosen[np.max(part.hi[chosen] - part.lo[chosen], axis=1) > min_width]
        if not chosen.size:
            break
        # each child costs about what a leaf has cost so far: cut the round to what the budget allows
        per_leaf = elapsed / max(part.split_dim.size, 1)
        room = min(max_leaves - part.leaves.size, int((budget_s - elapsed) / max(per_leaf, 1e-9) / 2))
        # a leaf must be small against its distance to the ball for its images to land inside: the largest
        # ratio first, so the proven set grows outward from the ball
        half = 0.5 * (part.hi[chosen] - part.lo[chosen])
        size = np.linalg.norm(half @ lt.T, axis=1)
        gap = np.linalg.norm((0.5 * (part.lo[chosen] + part.hi[chosen]) - centre) @ lt.T, axis=1) - basin.radius
        chosen = chosen[np.argsort(-size / np.maximum(gap, 1e-3 * basin.radius))][:max(1, room)]
        part.split(chosen, np.argmax((part.hi[chosen] - part.lo[chosen]) / (r_hi - r_lo), axis=1))
    leaves = part.leaves
    good = leaves[level[leaves] != UNKNOWN]
    return AttractionSet(region_low=r_lo.tolist(), region_high=r_hi.tolist(), x0_fraction=share, holds_x0=holds,
                         steps=steps if holds else 0,
                         orbit_steps=int(img_lo.shape[1]), leaves=int(leaves.size), leaves_good=int(good.size),
                         rounds=rounds, time_s=time.perf_counter() - t0)


def _close(part: Partition, level, img_lo, img_hi, basin: Basin, lt) -> None:
    """Raise ``level`` to the least fixed point of the module's definition on the current partition."""
    leaves = part.leaves
    open_ = leaves[level[leaves] == UNKNOWN]
    if not open_.size:
        return
    K, n = img_lo.shape[1], img_lo.shape[2]
    lo, hi = img_lo[open_].reshape(-1, n), img_hi[open_].reshape(-1, n)      # query (leaf, k)
    owner, k_of = np.repeat(open_, K), np.tile(np.arange(1, K + 1), open_.size)
    finite = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    direct = np.zeros(lo.shape[0], bool)
    direct[finite] = in_ball(basin, lt, lo[finite], hi[finite])
    inside = finite & ~direct & np.all((lo >= part.lo[0]) & (hi <= part.hi[0]), axis=1)
    inside &= _not_blown_up(part, owner, lo, hi)
    qi = np.flatnonzero(inside)
    q, met = _meeting(part, lo[qi], hi[qi])
    q = qi[q]
    # a leaf met only inside the ball needs nothing of that leaf
    cut_lo, cut_hi = np.maximum(lo[q], part.lo[met]), np.minimum(hi[q], part.hi[met])
    need = ~in_ball(basin, lt, cut_lo, cut_hi)
    q, met = q[need], met[need]
    soonest = np.full(part.split_dim.size, np.iinfo(np.int64).max)
    np.minimum.at(soonest, owner[direct], k_of[direct])
    hit = np.unique(owner[direct])
    level[hit] = soonest[hit]
    candidate = np.zeros(lo.shape[0], bool)
    candidate[qi] = True
    while True:
        known = level[met] != UNKNOWN
        blocked = np.zeros(lo.shape[0], bool)
        np.logical_or.at(blocked, q[~known], True)
        deepest = np.zeros(lo.shape[0], int)
        np.maximum.at(deepest, q[known], level[met[known]])
        ok = candidate & ~blocked & (level[owner] == UNKNOWN)
        if not ok.any():
            return
        steps = np.where(ok, k_of + deepest, np.iinfo(np.int64).max)
        best = np.full(part.split_dim.size, np.iinfo(np.int64).max)
        np.minimum.at(best, owner, steps)
        newly = np.unique(owner[ok])
        level[newly] = best[newly]


#: an image box this many times its leaf's volume cannot qualify in practice (its bound has blown up), and
#: would meet so many leaves that the pairs fill the memory: it is left out (that only withholds a proof)
MAX_GROWTH = 16.0


def _not_blown_up(part: Partition, owner, lo, hi) -> np.ndarray:
    own = np.prod(part.hi[owner] - part.lo[owner], axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        return np.prod(np.clip(hi - lo, 0.0, None), axis=1) <= MAX_GROWTH * own


def _meeting(part: Partition, lo, hi, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Partition.meeting` in chunks of queries, so that its frontier stays small."""
    qs, ms = [np.zeros(0, int)], [np.zeros(0, int)]
    for s in range(0, len(lo), chunk):
        q, m = part.meeting(lo[s:s + chunk], hi[s:s + chunk])
        qs.append(q + s)
        ms.append(m)
    return np.concatenate(qs), np.concatenate(ms)


def _x0_share(part: Partition, level, x0_lo, x0_hi) -> tuple[bool, float, int]:
    """Whether every leaf whose interior meets X0 is good, the good leaves' share of X0's volume, and the
    most steps any of them takes to the ball."""
    _, met = part.meeting(x0_lo[None], x0_hi[None], touching=False)
    good = level[met] != UNKNOWN
    overlap = np.prod(np.clip(np.minimum(part.hi[met], x0_hi) - np.maximum(part.lo[met], x0_lo), 0.0, None), axis=1)
    steps = int(np.max(level[met[good]])) if good.any() else 0
    return bool(met.size and np.all(good)), float(np.sum(overlap[good]) / np.prod(x0_hi - x0_lo)), steps


def _needed(part: Partition, level, img_lo, img_hi, x0_lo, x0_hi) -> np.ndarray:
    """The leaves not yet good that can matter: those meeting X0, and every such leaf met by an image of
    one of them (followed to the end)."""
    leaves = part.leaves
    open_ = leaves[level[leaves] == UNKNOWN]
    if not open_.size:
        return open_
    index = np.full(part.split_dim.size, -1)
    index[open_] = np.arange(open_.size)
    K, n = img_lo.shape[1], img_lo.shape[2]
    lo, hi = img_lo[open_].reshape(-1, n), img_hi[open_].reshape(-1, n)
    src = np.repeat(np.arange(open_.size), K)
    ok = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1)
    # the first image only: it is the one the refinement can make qualify soonest
    first = ok & (np.tile(np.arange(K), open_.size) == 0) & _not_blown_up(part, np.repeat(open_, K), lo, hi)
    q, met = _meeting(part, lo[first], hi[first])
    q = src[np.flatnonzero(first)[q]]
    keep = index[met] >= 0
    edges_from, edges_to = q[keep], index[met[keep]]
    _, x0_met = part.meeting(x0_lo[None], x0_hi[None], touching=False)
    roots = index[x0_met[index[x0_met] >= 0]]
    sink = open_.size
    rows = np.concatenate([edges_from, np.full(roots.size, sink)])
    cols = np.concatenate([edges_to, roots])
    graph = coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(sink + 1, sink + 1)).tocsr()
    reached = breadth_first_order(graph, sink, directed=True, return_predecessors=False)
    return open_[reached[reached < sink]]
