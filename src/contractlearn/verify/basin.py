"""The starts a verified box guarantees: a ball about the closed loop's fixed point whose every start converges.

A box S (scaled coordinates) on which rho <= beta is verified does not by itself say where trajectories
go: they may leave S. A box is rarely forward invariant for a mechanical system (at a corner where the
position is largest and the velocity points out, the next state lies outside), so the check "S maps
into S" fails even where the closed loop converges. What does hold is a ball inside S:

Norms. ``||v||_E = ||L^T v||`` with ``Theta(z_r)^T Theta(z_r) = L L^T``, the metric at the reference.
On S the metric is bounded in it, ``a ||v||_E <= ||Theta(z) v|| <= b ||v||_E`` (``a``, ``b`` enclosed over
the leaves of S, like B in :mod:`.rate`). The length of a curve in the metric, ``l(gamma) = int
||Theta(gamma) gamma'||``, shrinks under the closed loop g by beta wherever the curve lies in S, since
``||Theta(g(z)) J(z) v|| <= rho(z) ||Theta(z) v||``.

The argument. Take any point p (here g^K(z_r), close to the fixed point), e = ||g(p) - p||_E, and R_p the
radius of the largest E-ball about p inside S. Let ``D = (b / a) e / (1 - beta)`` and suppose D < R_p.

1. The segment from p to g(p) has length at most b e; its k-th image joins g^k(p) to g^(k+1)(p) and has
   length at most beta^k b e while it stays in S. A curve that left the ball of radius R_p would have
   E-length, inside S, at least the distance to the ball's edge, and length at least a times that. By
   induction every image stays inside, so ``||g^k(p) - p||_E <= D``, and g^k(p) converges to a fixed point
   z* with ``||z* - p||_E <= D``.
2. A start z0 with ``||z0 - p||_E <= r = (a / b) (R_p - D)``: the segment from p to z0 has length at most
   b r, its k-th image joins g^k(p) to g^k(z0) with length at most beta^k b r, hence E-length at most
   ``(b / a) r = R_p - D`` while in S, so it stays inside S by the same first-exit argument. Then
   ``||g^k(z0) - z*||_E <= beta^k (b / a) (r + e / (1 - beta))``: exponential convergence at rate beta.

So every start in the E-ball of radius r about p converges to z*, and the union of their trajectories is a
forward-invariant set inside S on which rho <= beta. Nothing needs x_r to be an exact fixed point: the
policy pins u(x_r) to an input estimated from the learned model, so on the true dynamics x_r moves a
little (docs/certificate.md).
"""

from __future__ import annotations

import dataclasses
import itertools
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import gammaln

from .branch import OUTSIDE, VERIFIED, Partition, batched, largest_whole, search
from .enclosure import F64, enclose
from .rate import ROUNDING, ClosedLoop, svdvals

#: vertices visited for the box inscribed in the ball (above it, the triangle inequality per axis)
MAX_VERTEX_DIM = 12


@dataclasses.dataclass(frozen=True)
class Basin:
    """A guaranteed ball of starts (module docstring), all lengths in the E-norm of scaled coordinates."""

    rate: float               # beta: rho <= beta at every state of S (the largest bound over its leaves)
    metric_low: float         # a
    metric_high: float        # b
    centre: list[float]       # p, in scaled coordinates
    centre_offset: float      # ||p - z_r||_E
    step_at_centre: float     # e = ||g(p) - p||_E
    fixed_point_within: float  # D: ||z* - p||_E <= D
    radius: float             # r: every start with ||z0 - p||_E <= r converges to z*
    box_fraction: float       # the largest box z_r +- t h inside that ball: t (h, the region's half-widths)
    volume_fraction: float    # the ball's volume over the region's (the ball lies inside S, S inside the region)
    contains_region: bool     # every vertex of the region (hence the region) lies in the ball
    contains_x0: bool | None = None  # likewise for X0 (None: not asked)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def e_norm_factor(loop: ClosedLoop, z_ref) -> np.ndarray:
    """``L^T`` of the metric at the reference: ``||v||_E = ||L^T v||``."""
    theta = np.asarray(enclose(loop.theta, jnp.asarray(z_ref, F64), jnp.zeros(loop.n, F64)).c, np.float64)
    return np.linalg.cholesky(theta.T @ theta).T


@partial(jax.jit, static_argnums=0)
def _metric_batch(loop: ClosedLoop, t, c, r):
    def one(cc, rr):
        e = enclose(loop.theta, cc, rr)
        bm, br = e.mid @ t, e.rad @ jnp.abs(t)
        sv = svdvals(bm)
        spread = svdvals(br)[0]
        return sv[-1] * (1 - ROUNDING) - spread * (1 + ROUNDING), (sv[0] + spread) * (1 + ROUNDING)
    return jax.vmap(one)(c, r)


def metric_bounds(loop: ClosedLoop, lt: np.ndarray, lo: np.ndarray, hi: np.ndarray, batch: int = 64):
    """Sound (a, b) with ``a ||v||_E <= ||Theta(z) v|| <= b ||v||_E`` for z in every box ``[lo_i, hi_i]``."""
    t = jnp.asarray(np.linalg.inv(lt), F64)  # L^-T
    a, b = batched(partial(_metric_batch, loop, t), 0.5 * (lo + hi), 0.5 * (hi - lo), batch)
    return float(np.min(a)), float(np.max(b))


def _vertices(n: int) -> np.ndarray:
    return np.array(list(itertools.product((-1.0, 1.0), repeat=n)))


def max_norm_over_boxes(lt, offsets, halves) -> np.ndarray:
    """For each row: max over the box ``offset +- half`` of ``||L^T v||`` (convex: at a vertex; above
    :data:`MAX_VERTEX_DIM` states, the triangle inequality per axis)."""
    offsets, halves = np.atleast_2d(offsets), np.atleast_2d(halves)
    n = offsets.shape[1]
    if n > MAX_VERTEX_DIM:
        return np.linalg.norm(offsets @ lt.T, axis=1) + halves @ np.linalg.norm(lt, axis=0)
    corners = offsets[:, None, :] + _vertices(n)[None] * halves[:, None, :]
    return np.max(np.linalg.norm(corners @ lt.T, axis=2), axis=1)


def _max_norm_over_box(lt, offset, half) -> float:
    return float(max_norm_over_boxes(lt, offset, half)[0])


def meets_ball(lt: np.ndarray, z_ref, radius: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``keep(lo, hi)`` for :func:`~contractlearn.verify.branch.search`: False only for boxes that certainly
    miss the E-ball ``||L^T (z - z_ref)|| <= radius``. A box is dropped when a hyperplane separates it: for
    any d, min over the box of d.(z - z_ref) > radius ||L^-1 d|| (the ball's support). d is the ball's
    outward normal at the box's nearest point, found by projected gradient steps (any d is sound)."""
    m = lt.T @ lt
    l_inv = np.linalg.inv(lt.T)
    step = 1.0 / np.linalg.eigvalsh(m)[-1]
    z_ref = np.asarray(z_ref, np.float64)

    def keep(lo, hi):
        q = np.clip(z_ref, lo, hi)
        for _ in range(30):
            q = np.clip(q - step * (q - z_ref) @ m, lo, hi)
        d = (q - z_ref) @ m
        nearest = np.sum(np.minimum(d * (lo - z_ref), d * (hi - z_ref)), axis=1)
        support = radius * np.linalg.norm(d @ l_inv.T, axis=1)
        return ~(nearest > support * (1 + 1e-9))
    return keep


def largest_verified_ball(step, loop: ClosedLoop, z_ref, lo, hi, settings, steps: int = 12,
                          lt: np.ndarray | None = None) -> tuple[float, Partition | None]:
    """The largest E-ball about ``z_ref`` inside ``[lo, hi]`` that branch and bound verifies whole (bisection
    on its radius, like the centred box), and its partition (the boxes meeting the ball verified, the
    rest :data:`~contractlearn.verify.branch.OUTSIDE`). ``lt``: :func:`e_norm_factor`, if already known."""
    lt = e_norm_factor(loop, z_ref) if lt is None else lt
    reach = np.linalg.norm(np.linalg.inv(lt), axis=1)
    z_ref = np.asarray(z_ref, np.float64)
    each = dataclasses.replace(settings, max_boxes=4096)  # each attempt: settings.boxes bounded at most

    def attempt(radius):
        part, _ = search(step, z_ref - radius * reach, z_ref + radius * reach, each, keep=meets_ball(lt, z_ref, radius))
        leaves = part.leaves
        inside = leaves[part.verdict[leaves] != OUTSIDE]
        return part if np.all(part.verdict[inside] == VERIFIED) else None
    return largest_whole(attempt, float(np.min(np.minimum(z_ref - lo, hi - z_ref) / reach)), steps)


def ball_in_partition(part: Partition, lt: np.ndarray, z_ref, steps: int = 40) -> tuple[float, Partition | None]:
    """The largest E-ball about ``z_ref`` inside ``part``'s region that meets only verified leaves (by the
    sound test of :func:`meets_ball`; bisection on the radius), and a copy of ``part`` in which the leaves
    that miss it are :data:`~contractlearn.verify.branch.OUTSIDE`: the ball the search itself verified,
    with no second search."""
    z_ref = np.asarray(z_ref, np.float64)
    reach = np.linalg.norm(np.linalg.inv(lt), axis=1)
    edge = float(np.min(np.minimum(z_ref - part.lo[0], part.hi[0] - z_ref) / reach))
    leaves = part.leaves
    bad = leaves[part.verdict[leaves] != VERIFIED]

    def fits(radius):
        return not np.any(meets_ball(lt, z_ref, radius)(part.lo[bad], part.hi[bad])) if bad.size else True
    if edge <= 0 or not fits(edge * 2.0 ** -steps):
        return 0.0, None
    good, top = edge * 2.0 ** -steps, edge
    if fits(edge):
        good = edge
    else:
        for _ in range(steps):
            mid = 0.5 * (good + top)
            good, top = (mid, top) if fits(mid) else (good, mid)
    verdict = part.verdict.copy()
    verdict[leaves[~meets_ball(lt, z_ref, good)(part.lo[leaves], part.hi[leaves])]] = OUTSIDE
    return good, dataclasses.replace(part, verdict=verdict)


@dataclasses.dataclass(frozen=True)
class FixedPointEstimate:
    """What every candidate set S shares: the E-norm's factor ``lt`` (L^T), the point p near the fixed
    point, and e = ||g(p) - p||_E."""

    lt: np.ndarray
    p: np.ndarray
    e: float


def estimate_fixed_point(loop: ClosedLoop, z_ref, point_map=None, iterate=None,
                         iterations: int = 200) -> FixedPointEstimate:
    """p: ``iterations`` steps of ``iterate`` from ``z_ref`` (default ``loop.g`` as compiled, which may run
    networks in float32; the closer it is to the float64 function, the smaller e). p need only be near the
    fixed point, while e is taken from ``point_map(z)``: g at a point as the bounds see it (the float64
    function of the stored weights; default the enclosure at zero radius, compiled here)."""
    lt = e_norm_factor(loop, z_ref)
    point = point_map or jax.jit(lambda z: enclose(loop.g, z, jnp.zeros_like(z)).c)
    g_iter = iterate or loop.g
    p = np.asarray(jax.jit(lambda z: jax.lax.fori_loop(0, iterations, lambda _, x: g_iter(x), z))(
        jnp.asarray(z_ref, F64)), np.float64)
    with np.errstate(invalid="ignore", over="ignore"):  # an unbounded point map: handled below
        e = float(np.linalg.norm(lt @ (np.asarray(point(p), np.float64) - p))) * (1 + ROUNDING)
    # an unbounded g at p (or an iteration that diverged): no fixed point is located, so no ball is guaranteed
    return FixedPointEstimate(lt, p, e if np.isfinite(e) else np.inf)


def x0_ball_radius(loop: ClosedLoop, estimate: FixedPointEstimate, z_ref, x0_lo, x0_hi, beta: float,
                   rounds: int = 3) -> float:
    """The radius of an E-ball about ``z_ref`` whose verification (every leaf meeting it verified with rho
    <= ``beta``) makes :func:`guaranteed_starts` cover the box ``[x0_lo, x0_hi]`` (scaled): the module's
    r must reach X0's farthest corner from p, so the ball needs ``(b / a) max ||c - p||_E + D + ||p -
    z_ref||_E``. a and b are enclosed over the ball's bounding box, which depends on the radius, hence
    ``rounds`` passes (exact at once for a constant metric). A slightly smaller ratio b / a on the
    verified leaves only helps."""
    lt, p, e = estimate.lt, estimate.p, estimate.e
    z_ref = np.asarray(z_ref, np.float64)
    reach = np.linalg.norm(np.linalg.inv(lt), axis=1)
    far = _max_norm_over_box(lt, 0.5 * (x0_lo + x0_hi) - p, 0.5 * (x0_hi - x0_lo))
    offset = float(np.linalg.norm(lt @ (p - z_ref)))
    ratio = 1.0
    for _ in range(rounds):
        radius = (ratio * (far + e / (1.0 - beta)) + offset) * (1 + 1e-6)
        a, b = metric_bounds(loop, lt, (z_ref - radius * reach)[None], (z_ref + radius * reach)[None])
        if not (a > 0 and np.isfinite(b)):
            return float("inf")
        if b / a <= ratio:
            break
        ratio = b / a
    return (ratio * (far + e / (1.0 - beta)) + offset) * (1 + 1e-6)


def guaranteed_starts(loop: ClosedLoop, part: Partition, z_ref, region_lo, region_hi, ball: float | None = None,
                      estimate: FixedPointEstimate | None = None, x0=None) -> Basin | None:
    """The ball of guaranteed starts inside S, every box of which must be verified (``part.bound`` holds
    each leaf's bound on rho). S is ``part``'s root box, or with ``ball`` the E-ball of that radius about
    ``z_ref`` (the leaves that meet it, as :func:`largest_verified_ball` leaves them). None where the
    argument does not close (D >= R_p). ``estimate``: :func:`estimate_fixed_point` (computed here by
    default), the same for every S of one closed loop. ``x0``: ``(lo, hi)`` of X0 (scaled), to say whether
    the ball holds it."""
    leaves = part.leaves
    if ball is not None:
        leaves = leaves[part.verdict[leaves] != OUTSIDE]
    if leaves.size == 0 or not np.all(part.verdict[leaves] == VERIFIED):
        raise ValueError("every box of S must be verified")
    z_ref = np.asarray(z_ref, np.float64)
    s_lo, s_hi = part.lo[0], part.hi[0]
    if np.any(z_ref <= s_lo) or np.any(z_ref >= s_hi):
        return None
    beta = float(np.max(part.bound[leaves]))
    estimate = estimate or estimate_fixed_point(loop, z_ref)
    lt, p, e = estimate.lt, estimate.p, estimate.e
    if not np.all(np.isfinite(p)) or np.any(p <= s_lo) or np.any(p >= s_hi):
        return None
    a, b = metric_bounds(loop, lt, part.lo[leaves], part.hi[leaves])
    if not (a > 0 and np.isfinite(b)):
        return None
    reach = np.linalg.norm(np.linalg.inv(lt), axis=1)  # the E-ball of radius 1 reaches +- reach_i along axis i
    if ball is None:
        r_p = float(np.min(np.minimum(p - s_lo, s_hi - p) / reach))
    else:
        r_p = ball - float(np.linalg.norm(lt @ (p - z_ref)))
    d = (b / a) * e / (1.0 - beta)
    if d >= r_p:
        return None
    r = (a / b) * (r_p - d) * (1 - 1e-9)
    h = 0.5 * (np.asarray(region_hi) - np.asarray(region_lo))
    unit = _max_norm_over_box(lt, np.zeros_like(h), h)
    t = max(0.0, (r - float(np.linalg.norm(lt @ (z_ref - p)))) / unit)
    centre_r = 0.5 * (np.asarray(region_hi) + np.asarray(region_lo))
    contains = _max_norm_over_box(lt, centre_r - p, h) <= r
    holds_x0 = None if x0 is None else bool(
        _max_norm_over_box(lt, 0.5 * (np.asarray(x0[0]) + np.asarray(x0[1])) - p, 0.5 * (np.asarray(x0[1]) - np.asarray(x0[0]))) <= r)
    n = len(h)
    log_ball = n * np.log(r) + 0.5 * n * np.log(np.pi) - gammaln(0.5 * n + 1) - np.linalg.slogdet(lt)[1]
    volume = float(np.exp(log_ball - np.sum(np.log(2 * h))))
    return Basin(rate=beta, metric_low=a, metric_high=b, centre=p.tolist(),
                 centre_offset=float(np.linalg.norm(lt @ (p - z_ref))), step_at_centre=e, fixed_point_within=d,
                 radius=r, box_fraction=float(t), volume_fraction=min(volume, 1.0),
                 contains_region=bool(contains), contains_x0=holds_x0)
