"""Where X0's trajectories go: tubes that carry every start of X0 into the guaranteed ball.

A ball of guaranteed starts B (:mod:`.basin`) lies about the fixed point; X0 is much larger, and its
trajectories leave it on their way in, so no ball inside a verified region holds X0, and a union of
verified boxes that maps into itself over one step is lost to the wrapping of box images
(:mod:`.invariance`). Over several steps the argument closes:

Cut X0 into cells. For a cell P, bound its orbit: boxes R_k holding g^k(P), k = 0 .. K, from Taylor models
of g^k composed step by step (:func:`~contractlearn.verify.taylor_model.taylor_model_orbit`). P's tube
*closes* at J when

1. for every k < J, rho <= beta on R_k: every leaf of the main search meeting R_k is verified (R_k inside
   the searched region), or else the sound bound over R_k itself is at most beta;
2. R_J lies in B.

Then every start x0 in P has g^J(x0) in B, so it converges to B's fixed point z*, exponentially at rate beta
from step J on, and its whole trajectory lies where rho <= beta is verified: in the boxes R_0 .. R_(J-1),
then in B's set S. When every cell of X0 closes, the union of X0's trajectories is a forward-invariant set
(g maps each trajectory into itself) that holds X0 and on which rho <= beta: the guarantee for X0.
A cell whose tube does not close is bisected along its widest axis, until the time budget runs out.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from .basin import Basin, max_norm_over_boxes
from .branch import VERIFIED, Partition, batched
from .rate import ClosedLoop
from .taylor_model import taylor_model_orbit


@dataclasses.dataclass(frozen=True)
class ReachTubes:
    """What :func:`close_tubes` found (all boxes in scaled coordinates)."""

    closed_fraction: float     # the share of X0's volume in cells whose tubes closed
    cells_closed: int
    cells_open: int            # cells left when the budget ran out (their tubes did not close)
    steps: int                 # J: every start of a closed cell lies in the ball after this many steps
    rate: float                # beta over every box the closed tubes pass through, and the ball's
    bounded_boxes: int         # tube boxes outside the verified leaves, bounded on their own
    time_s: float

    @property
    def holds_x0(self) -> bool:
        return self.cells_open == 0 and self.cells_closed > 0

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "holds_x0": self.holds_x0}


def orbit_bounder(loop: ClosedLoop, steps: int):
    """The compiled batch ``(c, r) -> (lo, hi)``, each ``[batch, steps + 1, n]``: bounds on g^k over each box."""
    return jax.jit(jax.vmap(lambda c, r: taylor_model_orbit(loop.g, c, r, steps)))


def in_ball(basin: Basin, lt: np.ndarray, lo: np.ndarray, hi: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    """Whether each box ``[lo_i, hi_i]`` lies in the E-ball of ``basin`` (its radius about its centre p):
    the E-norm is convex, so at the box's vertices (below :data:`~contractlearn.verify.basin.MAX_VERTEX_DIM`
    states; above, by the triangle inequality per axis). In chunks of boxes: the vertex test holds 2^n
    states a box."""
    out = np.zeros(len(lo), bool)
    p = np.asarray(basin.centre, np.float64)
    for s in range(0, len(lo), chunk):
        a, b = lo[s:s + chunk], hi[s:s + chunk]
        far = max_norm_over_boxes(lt, 0.5 * (a + b) - p, 0.5 * (b - a))
        out[s:s + chunk] = np.isfinite(far) & (far <= basin.radius)
    return out


def _covered_rate(part: Partition, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """For each box: the largest bound over the leaves meeting it where all of them are verified and the
    box lies in the region; inf otherwise."""
    out = np.full(len(lo), np.inf)
    inside = np.all(np.isfinite(lo) & np.isfinite(hi) & (lo >= part.lo[0]) & (hi <= part.hi[0]), axis=1)
    idx = np.flatnonzero(inside)
    if not idx.size:
        return out
    q, leaf = part.meeting(lo[idx], hi[idx], touching=True)
    bad = np.zeros(idx.size, bool)
    np.logical_or.at(bad, q, part.verdict[leaf] != VERIFIED)
    worst = np.full(idx.size, -np.inf)
    np.maximum.at(worst, q, part.bound[leaf])
    out[idx] = np.where(bad, np.inf, worst)
    return out


def close_tubes(orbit, bound_batch, part: Partition, basin: Basin, lt: np.ndarray, x0_lo, x0_hi, *, beta: float,
                batch: int, budget_s: float, cells_per_axis: int = 4, min_width: float = 1e-4) -> ReachTubes:
    """Cut X0 (``[x0_lo, x0_hi]``, scaled) into ``cells_per_axis`` cells a side and close each cell's tube
    (module docstring), bisecting the cells that do not close until ``budget_s`` runs out or a cell is
    narrower than ``min_width``. ``orbit``: :func:`orbit_bounder`; ``bound_batch``: the bound on rho over
    boxes (:func:`~contractlearn.verify.branch.bounder`); ``part``: the main search's partition."""
    t0 = time.perf_counter()
    x0_lo, x0_hi = np.asarray(x0_lo, np.float64), np.asarray(x0_hi, np.float64)
    n = x0_lo.size
    edges = [np.linspace(a, b, cells_per_axis + 1) for a, b in zip(x0_lo, x0_hi)]
    grid = np.stack(np.meshgrid(*[np.arange(cells_per_axis)] * n, indexing="ij"), -1).reshape(-1, n)
    lo = np.stack([edges[d][grid[:, d]] for d in range(n)], 1)
    hi = np.stack([edges[d][grid[:, d] + 1] for d in range(n)], 1)
    closed_vol, closed, worst, steps, bounded = 0.0, 0, float(basin.rate), 0, 0
    total = float(np.prod(x0_hi - x0_lo))
    while lo.shape[0] and time.perf_counter() - t0 < budget_s:
        ok, rate_c, j_c, nb = _try_cells(orbit, bound_batch, part, basin, lt, lo, hi, beta, batch)
        bounded += nb
        closed_vol += float(np.sum(np.prod(hi[ok] - lo[ok], axis=1)))
        closed += int(ok.sum())
        if ok.any():
            worst = max(worst, float(np.max(rate_c[ok])))
            steps = max(steps, int(np.max(j_c[ok])))
        lo, hi = lo[~ok], hi[~ok]
        width = hi - lo
        if not lo.shape[0] or np.min(np.max(width, axis=1)) < min_width:
            break
        d = np.argmax(width, axis=1)
        mid = 0.5 * (lo[np.arange(len(lo)), d] + hi[np.arange(len(lo)), d])
        lo_r, hi_l = lo.copy(), hi.copy()
        lo_r[np.arange(len(lo)), d] = mid
        hi_l[np.arange(len(lo)), d] = mid
        lo, hi = np.concatenate([lo, lo_r]), np.concatenate([hi_l, hi])
    return ReachTubes(closed_fraction=min(closed_vol / total, 1.0), cells_closed=closed, cells_open=int(lo.shape[0]),
                      steps=steps, rate=worst, bounded_boxes=bounded, time_s=time.perf_counter() - t0)


def _try_cells(orbit, bound_batch, part, basin, lt, lo, hi, beta, batch):
    """For each cell: whether its tube closes, the largest rate along it, J, and the boxes bounded anew."""
    k = len(lo)
    tlo, thi = batched(orbit, 0.5 * (lo + hi), 0.5 * (hi - lo), batch)   # [cells, K + 1, n]
    steps = tlo.shape[1]
    flat_lo, flat_hi = tlo.reshape(-1, lo.shape[1]), thi.reshape(-1, lo.shape[1])
    inside = in_ball(basin, lt, flat_lo, flat_hi).reshape(k, steps)
    reached = inside.any(axis=1)
    j = np.where(reached, np.argmax(inside, axis=1), steps)
    need = np.arange(steps)[None, :] < j[:, None]                 # the boxes before the ball
    rate = np.full((k, steps), -np.inf)
    rate[need] = _covered_rate(part, tlo[need], thi[need])
    # the boxes not covered by verified leaves: their own bound (those of cells that can still close)
    fresh = need & ~np.isfinite(rate) & reached[:, None] & np.all(np.isfinite(tlo) & np.isfinite(thi), axis=2)
    cells, ks = np.nonzero(fresh)
    if cells.size:
        bc, br = 0.5 * (tlo[cells, ks] + thi[cells, ks]), 0.5 * (thi[cells, ks] - tlo[cells, ks])
        out, _ = batched(bound_batch, bc, br, batch)
        rate[cells, ks] = out.bound
    worst = np.max(np.where(need, rate, -np.inf), axis=1)
    ok = reached & (worst <= beta)
    return ok, worst, j, int(cells.size)
