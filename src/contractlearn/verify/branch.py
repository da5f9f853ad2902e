"""Branch and bound over a region: split boxes until each is verified, falsified or out of budget.

A box is *verified* when the sound bound of :mod:`.rate` is below ``beta`` (< 1): rho <= beta at every
state in it. It is *falsified* when rho >= 1 at its centre (computed exactly, a counterexample). Every
other box is bisected along the axis where the bound's spread comes from, until the time or box budget
runs out; what is left is *undecided*. The boxes of one round are bounded together, vmapped, in batches
of fixed size (one compilation), so the same code fills a GPU.

The partition is kept as a bisection tree, so a state's box is found by descending it
(:meth:`Partition.locate`), and the largest verified box centred at a point follows from the boxes that
are not verified (:meth:`Partition.largest_centred`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .enclosure import F64
from .rate import ClosedLoop, rate_bound

VERIFIED, FALSIFIED, UNDECIDED = 1, -1, 0
#: a box that lies wholly outside the set being verified (``search(..., keep=)``): neither bounded nor split
OUTSIDE = 2


@dataclasses.dataclass
class Partition:
    """A bisection tree of boxes over the region ``[lo, hi]`` (scaled coordinates)."""

    lo: np.ndarray            # [nodes, n]
    hi: np.ndarray            # [nodes, n]
    split_dim: np.ndarray     # [nodes], -1 for a leaf
    left: np.ndarray          # [nodes] child index (right is left + 1), -1 for a leaf
    verdict: np.ndarray       # [nodes] VERIFIED / FALSIFIED / UNDECIDED (leaves)
    bound: np.ndarray         # [nodes] the bound on rho (inf where not computed)
    g_lo: np.ndarray          # [nodes, n] enclosure of g(box)
    g_hi: np.ndarray
    rho_center: np.ndarray    # [nodes] exact rho at the centre (nan where not computed)
    sensitivity: np.ndarray   # [nodes, n] where the bound's spread comes from, per axis

    @classmethod
    def root(cls, lo, hi) -> "Partition":
        n = len(lo)
        return cls(np.asarray(lo, float)[None], np.asarray(hi, float)[None], np.array([-1]), np.array([-1]),
                   np.array([UNDECIDED]), np.array([np.inf]), np.full((1, n), -np.inf), np.full((1, n), np.inf),
                   np.array([np.nan]), np.ones((1, n)))

    @property
    def leaves(self) -> np.ndarray:
        return np.flatnonzero(self.split_dim < 0)

    def split(self, nodes: np.ndarray, dims: np.ndarray) -> np.ndarray:
        """Bisect ``nodes`` along ``dims``; returns the new children (left, right interleaved)."""
        k, n = len(nodes), self.lo.shape[1]
        mid = 0.5 * (self.lo[nodes, dims] + self.hi[nodes, dims])
        lo = np.repeat(self.lo[nodes], 2, axis=0)
        hi = np.repeat(self.hi[nodes], 2, axis=0)
        rows = np.arange(k)
        hi[2 * rows, dims] = mid
        lo[2 * rows + 1, dims] = mid
        first = len(self.split_dim)
        self.split_dim[nodes] = dims
        self.left[nodes] = first + 2 * rows
        self.lo, self.hi = np.concatenate([self.lo, lo]), np.concatenate([self.hi, hi])
        self.split_dim = np.concatenate([self.split_dim, np.full(2 * k, -1)])
        self.left = np.concatenate([self.left, np.full(2 * k, -1)])
        self.verdict = np.concatenate([self.verdict, np.full(2 * k, UNDECIDED)])
        self.bound = np.concatenate([self.bound, np.full(2 * k, np.inf)])
        self.g_lo = np.concatenate([self.g_lo, np.full((2 * k, n), -np.inf)])
        self.g_hi = np.concatenate([self.g_hi, np.full((2 * k, n), np.inf)])
        self.rho_center = np.concatenate([self.rho_center, np.full(2 * k, np.nan)])
        self.sensitivity = np.concatenate([self.sensitivity, np.ones((2 * k, n))])
        return np.arange(first, first + 2 * k)

    def locate(self, z: np.ndarray) -> np.ndarray:
        """The leaf holding each row of ``z`` (scaled), or -1 outside the region."""
        z = np.atleast_2d(z)
        inside = np.all((z >= self.lo[0]) & (z <= self.hi[0]), axis=1)
        node = np.where(inside, 0, -1)
        while True:
            active = (node >= 0) & (self.split_dim[np.maximum(node, 0)] >= 0)
            if not active.any():
                return node
            nd = node[active]
            d = self.split_dim[nd]
            mid = 0.5 * (self.lo[nd, d] + self.hi[nd, d])
            node[active] = self.left[nd] + (z[active, d] > mid)

    def meeting(self, lo: np.ndarray, hi: np.ndarray, touching: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Every (query, leaf) pair where the closed box ``[lo[q], hi[q]]`` meets the closed leaf: a
        descent of the tree, all queries at once. ``touching``: boxes that only touch count as meeting;
        without it, only those whose interiors overlap (which cover a query box of positive width)."""
        lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
        q, node = np.arange(len(lo)), np.zeros(len(lo), int)
        below = np.less_equal if touching else np.less
        found_q, found_leaf = [np.zeros(0, int)], [np.zeros(0, int)]
        while q.size:
            meet = np.all(below(self.lo[node], hi[q]) & below(lo[q], self.hi[node]), axis=1)
            q, node = q[meet], node[meet]
            leaf = self.split_dim[node] < 0
            found_q.append(q[leaf])
            found_leaf.append(node[leaf])
            q, node = np.repeat(q[~leaf], 2), (self.left[node[~leaf]][:, None] + np.arange(2)).ravel()
        return np.concatenate(found_q), np.concatenate(found_leaf)

    def volumes(self, nodes) -> np.ndarray:
        return np.prod(self.hi[nodes] - self.lo[nodes], axis=1)

    def fraction(self, verdict: int) -> float:
        """The share of the region's volume in leaves of ``verdict``."""
        leaves = self.leaves
        chosen = leaves[self.verdict[leaves] == verdict]
        return float(self.volumes(chosen).sum() / self.volumes([0])[0])

    def largest_centred(self, z0: np.ndarray) -> float:
        """The largest s such that the box z0 +- s h (h: the region's half-widths) lies in the region
        and in verified leaves: the smallest scaled Chebyshev distance from z0 to a leaf that is not
        verified, and to the region's edge."""
        h = 0.5 * (self.hi[0] - self.lo[0])
        edge = np.min(np.minimum(z0 - self.lo[0], self.hi[0] - z0) / h)
        if edge <= 0:
            return 0.0
        leaves = self.leaves
        bad = leaves[self.verdict[leaves] != VERIFIED]
        if bad.size == 0:
            return float(edge)
        gap = np.maximum(np.maximum(self.lo[bad] - z0, z0 - self.hi[bad]), 0.0) / h
        return float(min(edge, np.min(np.max(gap, axis=1))))


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    beta: float = 0.999          # verified means rho <= beta at every state of the box
    #: the work budget: boxes bounded at most, so that the same search gives the same verdicts on any
    #: machine; None: the clock alone ends the search
    boxes: int | None = None
    budget_s: float = 600.0      # wall-clock cap of the search (not counting compilation)
    deadline: float | None = None  # and a cap shared with other searches: a time.perf_counter() value
    max_boxes: int = 2_000_000   # leaves at most
    batch: int = 64              # boxes bounded per compiled call (see VerifyConfig.batch)
    min_width: float = 1e-7      # boxes narrower than this (scaled) are not split further


def bounder(loop: ClosedLoop, exact_rate: Callable, taylor: bool = True, taylor_model: bool = False) -> Callable:
    """The compiled batch step: bounds on rho over boxes (centres, radii), and rho at their centres.
    ``exact_rate(z)`` is rho at a state (scaled), for the falsification check. Build it once and pass
    it to every :func:`search` on the same closed loop: each build compiles anew. ``taylor``,
    ``taylor_model``: see :func:`~contractlearn.verify.rate.rate_bound`."""
    @jax.jit
    def compiled(c, r):
        out = jax.vmap(lambda cc, rr: rate_bound(loop, cc, rr, taylor=taylor, taylor_model=taylor_model))(c, r)
        return out, jax.vmap(exact_rate)(c)

    def bound_batch(c, r):
        # one dtype for every caller: a weakly typed or float32 batch would compile the step a second time
        return compiled(jnp.asarray(c, F64), jnp.asarray(r, F64))
    return bound_batch


def search(bound_batch: Callable, lo, hi, settings: SearchSettings,
           progress: Callable[[dict], None] | None = None,
           keep: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
           stop: Callable[[Partition], bool] | None = None) -> tuple[Partition, dict]:
    """Branch and bound over the box ``[lo, hi]`` (scaled), with the batch step of :func:`bounder`.
    ``keep(lo, hi)``: False for boxes that lie wholly outside the set to verify (a sound test); those
    become :data:`OUTSIDE`. ``stop(partition)``: True ends the search after a round (a counterexample
    that settles the question). Returns the partition and counts: rounds, boxes bounded, seconds, and
    ``cut_short``, True where the wall-clock cap, not the work budget, ended or cut a round."""
    part = Partition.root(lo, hi)
    batch = int(settings.batch)

    t0 = time.perf_counter()
    if settings.deadline is not None:
        settings = dataclasses.replace(settings, budget_s=min(settings.budget_s, max(settings.deadline - t0, 0.0)))
    todo = np.array([0])
    rounds = compile_s = 0.0
    cut = [False]

    def next_round():
        children, by_clock = _next_round(part, settings, time.perf_counter() - t0 - compile_s)
        cut[0] |= by_clock
        return children
    while todo.size:
        if keep is not None:
            inside = np.asarray(keep(part.lo[todo], part.hi[todo]), bool)
            part.verdict[todo[~inside]] = OUTSIDE
            todo = todo[inside]
            if not todo.size:
                todo = next_round()
                continue
        c_all = 0.5 * (part.lo[todo] + part.hi[todo])
        r_all = 0.5 * (part.hi[todo] - part.lo[todo])
        bounds, rho_c, sens, g_lo, g_hi = [], [], [], [], []
        for s in range(0, len(todo), batch):
            c, r = c_all[s:s + batch], r_all[s:s + batch]
            cp, rp = padded(c, batch), padded(r, batch)
            t_call = time.perf_counter()
            out, rho = bound_batch(jnp.asarray(cp, F64), jnp.asarray(rp, F64))
            out, rho = jax.device_get((out, rho))
            if rounds == 0 and s == 0:
                compile_s = time.perf_counter() - t_call
            k = len(c)
            bounds.append(out.bound[:k])
            rho_c.append(rho[:k])
            sens.append(out.sensitivity[:k])
            g_lo.append(out.g_lo[:k])
            g_hi.append(out.g_hi[:k])
        bound, rho_c, sens = np.concatenate(bounds), np.concatenate(rho_c), np.concatenate(sens)
        part.bound[todo], part.g_lo[todo], part.g_hi[todo] = bound, np.concatenate(g_lo), np.concatenate(g_hi)
        part.sensitivity[todo] = sens
        part.verdict[todo] = np.where(bound <= settings.beta, VERIFIED, np.where(rho_c >= 1.0, FALSIFIED, UNDECIDED))
        rounds += 1
        elapsed = time.perf_counter() - t0 - compile_s
        if progress:
            progress({"round": rounds, "boxes": int(part.leaves.size), "bounded": int(part.split_dim.size),
                      "verified": part.fraction(VERIFIED), "elapsed_s": elapsed})
        part.rho_center[todo] = rho_c
        todo = np.array([], int) if stop is not None and stop(part) else next_round()
    return part, {"rounds": int(rounds), "bounded": int(part.split_dim.size), "compile_s": float(compile_s),
                  "search_s": float(time.perf_counter() - t0 - compile_s), "cut_short": bool(cut[0])}


def padded(rows: np.ndarray, batch: int) -> np.ndarray:
    """``rows`` filled up to ``batch`` rows with copies of its first: a compiled batch step's fixed shape."""
    pad = batch - len(rows)
    return np.concatenate([rows, np.repeat(rows[:1], pad, 0)]) if pad else rows


def batched(fn: Callable, c: np.ndarray, r: np.ndarray, batch: int):
    """``fn(centres, radii)`` (a compiled batch step of fixed size ``batch``) over every row of ``c`` and
    ``r``, in padded batches: its outputs (a pytree of arrays) for the rows given, fetched to the host."""
    parts = []
    for s in range(0, len(c), batch):
        k = len(c[s:s + batch])
        out = jax.device_get(fn(jnp.asarray(padded(c[s:s + batch], batch), F64),
                                jnp.asarray(padded(r[s:s + batch], batch), F64)))
        parts.append(jax.tree.map(lambda a: np.asarray(a)[:k], out))
    return jax.tree.map(lambda *a: np.concatenate(a), *parts)


def largest_whole(attempt: Callable[[float], Partition | None], edge: float,
                  steps: int = 12) -> tuple[float, Partition | None]:
    """The largest size in (0, edge] at which ``attempt(size)`` gives a wholly verified partition (None where
    it does not): shrink by 4 from ``edge`` until one holds, then bisect 4 times between what held and what
    did not. Returns the size and its partition, or (0, None)."""
    if edge <= 0:
        return 0.0, None
    good, kept, size = 0.0, None, edge
    for _ in range(steps):
        kept = attempt(size)
        if kept is not None:
            good = size
            break
        size *= 0.25
    if kept is None:
        return 0.0, None
    top = min(edge, 4 * good)
    for _ in range(4):
        mid = 0.5 * (good + top)
        part = attempt(mid)
        if part is not None:
            good, kept = mid, part
        else:
            top = mid
    return float(good), kept


def _next_round(part: Partition, settings: SearchSettings, elapsed: float) -> tuple[np.ndarray, bool]:
    """Split the open boxes the budgets allow: their children (empty when the search is done), and whether
    the wall-clock cap, rather than the work budget, ended the search or cut this round."""
    leaves = part.leaves
    open_ = leaves[(part.verdict[leaves] != VERIFIED) & (part.verdict[leaves] != OUTSIDE)]
    open_ = open_[np.max(part.hi[open_] - part.lo[open_], axis=1) > settings.min_width]
    room = (settings.max_boxes - part.leaves.size)
    bounded = part.split_dim.size  # every node of the tree has been bounded by now
    work = room if settings.boxes is None else min(room, (settings.boxes - bounded) // 2)  # two children a split
    if work <= 0 or open_.size == 0:
        return np.array([], int), False
    if elapsed >= settings.budget_s:
        return np.array([], int), True
    # undecided boxes before falsified ones (whose counterexample is already known: splitting them
    # only finds the verified parts inside), and the largest first where the budget cannot split all
    key = np.lexsort((-part.volumes(open_), part.verdict[open_] == FALSIFIED))
    # each child costs about what a box has cost so far: a round that cannot finish before the cap is
    # cut to what can, so the search overruns its cap by one batch, not by a doubled round
    affordable = int((settings.budget_s - elapsed) / (elapsed / bounded) / 2) if elapsed > 0 else work
    want = min(work, open_.size)
    chosen = open_[key[:max(1, min(want, affordable))]]
    return part.split(chosen, np.argmax(part.sensitivity[chosen], axis=1)), affordable < want
