"""A quadratic Lyapunov function that carries every start in X0 into the ball of guaranteed starts.

The ball B of :mod:`.basin` lies where rho <= beta is verified, and X0 is larger: on the double
pendulum's true loop some states of X0 have rho >= 1 for every policy trained so far, so no verified
set holds X0. Contraction is not needed to arrive, only a quantity that falls at every step. Take

    V(z) = (z - p)^T P (z - p)        (scaled coordinates, P positive definite),

with X0 inside S = {V <= 1} and S_0 = {V <= v_0} inside B. If V(g(z)) <= gamma^2 V(z), gamma < 1, at every
z in S outside S_0, then a start in X0 stays in S (V does not grow) and reaches S_0, hence B, within
J = ceil(log v_0 / log gamma^2) steps; from B it converges to B's fixed point z*, exponentially at B's
rate (:mod:`.basin`). So every start in X0 converges to z*, and S together with the trajectories from B
is a forward-invariant set that holds X0. Nothing here says rho < 1 in S, only that V falls.

How it is found and checked.

* **P** comes from a linear program on sampled transitions of the closed loop: the constraints
  ``V(g(z)) <= gamma^2 V(z)`` at states of trajectories from X0 and ``V(c) <= 1`` at X0's corners are
  linear in P's entries. The objective, the largest t with ``P_ii w_i >= t`` (w_i: X0's half-widths
  squared), makes S fit X0 on every axis. S is then sampled; where V does not fall at a sample, the
  sample joins the program (a cutting plane): as a state where V must fall if it lies in X0, and, in a
  first pass, as a state S must leave out (``V >= 1``) if it lies outside X0. The smallest gamma of
  :data:`RATES` that holds on every sample is kept. Sampling only proposes P; the proof is the next
  step, and a counterexample it finds joins the program for a new fit.
* **The proof** is a branch and bound (:func:`~contractlearn.verify.branch.search`) over the box that
  bounds S. Cells that miss S (a separating plane) or lie in S_0 (V is convex: its largest value is at a
  vertex) are dropped. Each other cell gets a second-order Taylor model of
  ``F(z) = V(g(z)) - V(z)`` (:func:`~contractlearn.verify.taylor_model.taylor_models`), whose upper bound
  ``F_hi`` holds over the cell. The function is bounded as one expression: its linear part at a cell's
  centre is about ``2 (A^T P A - P)(c - p)``, small where V falls, so the bound does not carry the width of
  g's image box (1.2 to 2.7 times a cell's width on the pendulum), as a bound of V over that box would.
  Where ``F_hi < 0`` and ``V <= V_hi`` on the cell, ``V(g(z)) / V(z) <= 1 + F_hi / V_hi``: the cell's
  bound on gamma^2. A cell is verified when that bound is at most ``1 - (1 - gamma_fit^2) / 2``, and the
  certificate holds when every cell kept is verified. Like the bound on rho (:mod:`.rate`), it is sound
  for the real-number function of the stored weights evaluated in float64.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linprog

from .basin import Basin, _vertices, max_norm_over_boxes, meets_ball
from .branch import FALSIFIED, OUTSIDE, UNDECIDED, VERIFIED, SearchSettings, search
from .enclosure import F64
from .rate import ROUNDING, BoxBound, ClosedLoop
from .taylor_model import taylor_models

#: the decrease rates tried for the fit, smallest first (a smaller gamma leaves the proof more margin)
RATES = (0.9, 0.95, 0.97, 0.98, 0.985, 0.99, 0.995, 0.999)


@dataclasses.dataclass(frozen=True)
class LyapunovCertificate:
    """What :func:`lyapunov_certificate` found (scaled coordinates)."""

    holds: bool                  # every cell of S outside S_0 is verified: every start in X0 converges
    centre: list[float]          # p
    P: list[list[float]]         # V(z) = (z - p)^T P (z - p); X0 lies in {V <= 1}
    inner_level: float           # v_0: {V <= v_0} lies in the ball of guaranteed starts
    fitted_rate: float | None    # gamma of the fit, on samples (None: no P fitted)
    rate: float | None           # gamma proven: V(g(z)) <= gamma^2 V(z) on S outside S_0 (None: not proven)
    steps: int | None            # J: every start in X0 lies in the ball within this many steps
    cells: dict[str, int]        # by verdict: verified, undecided, falsified (V(g(c)) >= V(c) at a centre)
    counterexample: list[float] | None  # a state of S where V does not fall (scaled), if one was found
    time_s: dict[str, float]
    cut_short: bool = False      # the wall-clock cap, not the cell budget, ended the search

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _features(e: np.ndarray) -> np.ndarray:
    """Rows phi(e) with ``e^T P e = phi(e) . theta``, theta P's upper triangle."""
    n = e.shape[-1]
    i, j = np.triu_indices(n)
    with np.errstate(over="ignore", invalid="ignore"):  # rows that overflow are left out of the program
        return e[..., i] * e[..., j] * np.where(i == j, 1.0, 2.0)


def _from_upper(theta: np.ndarray, n: int) -> np.ndarray:
    p = np.zeros((n, n))
    p[np.triu_indices(n)] = theta
    return p + np.triu(p, 1).T


def _corners(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * _vertices(len(lo))


def _quadratic(e: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``e_k^T P e_k`` for each row of e."""
    return np.einsum("ki,ij,kj->k", e, P, e)


def sample_ellipsoid(p: np.ndarray, P: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` uniform points of ``{(z - p)^T P (z - p) <= 1}``."""
    n = len(p)
    u = rng.normal(size=(count, n))
    u *= (rng.uniform(size=(count, 1)) ** (1.0 / n)) / np.linalg.norm(u, axis=1, keepdims=True)
    return p + u @ np.linalg.cholesky(np.linalg.inv(P)).T


def fit_quadratic(g_batch: Callable, p, x0_lo, x0_hi, *, skip: float = 0.0, extra: np.ndarray | None = None,
                  rates=RATES, starts: int = 1024, steps: int = 60, samples: int = 100_000, rounds: int = 24,
                  seed: int = 0) -> tuple[np.ndarray | None, float | None]:
    """P and gamma (module docstring), or ``(None, None)`` where no gamma of ``rates`` holds on the
    samples. ``g_batch`` maps states ``[k, n]`` (scaled) to their images. States within ``skip`` of p
    (Euclidean, scaled; inside the ball of guaranteed starts) need not fall: p is the fixed point only to
    within the ball's D. ``extra``: more states to hold the constraint at (counterexamples of a P before)."""
    p = np.asarray(p, np.float64)
    n = len(p)
    rng = np.random.default_rng(seed)
    corners = _corners(x0_lo, x0_hi)
    z = np.concatenate([rng.uniform(x0_lo, x0_hi, (starts, n)), corners])
    orbit = [z]
    for _ in range(steps):
        orbit.append(np.asarray(g_batch(orbit[-1])))
    base = np.concatenate(orbit[:-1])
    with np.errstate(invalid="ignore", over="ignore"):  # diverging orbits: no V falls on them; their finite part stays
        base = base[np.all(np.isfinite(np.concatenate(orbit[1:])), axis=1)
                    & (np.linalg.norm(base - p, axis=1) > max(skip, 1e-9))]
    base = base[:: max(1, len(base) // 20_000)]
    if extra is not None and len(extra):
        base = np.concatenate([base, extra])
    m = len(_features(p))
    diag = np.flatnonzero(np.equal(*np.triu_indices(n)))
    width2 = (0.5 * (np.asarray(x0_hi) - np.asarray(x0_lo))) ** 2
    # maximise t with P_ii w_i >= t (w_i: X0's half-widths squared), a trace term breaking ties: S fits X0
    # on every axis (a trace alone leaves P nearly singular along some axis, and S unbounded there)
    cost = np.zeros(m + 1)
    cost[-1] = -1.0
    cost[diag] = -1e-3 * width2
    tight = np.zeros((n, m + 1))
    tight[np.arange(n), diag] = -width2
    tight[:, -1] = 1.0
    for gamma, exclude in itertools.product(rates, (True, False)):
        pts, out = base, np.zeros((0, n))
        for _ in range(rounds):
            e0, e1 = pts - p, np.asarray(g_batch(pts)) - p
            finite = np.all(np.isfinite(e1), axis=1)  # where g overflows no V falls; the proof finds it
            e0, e1 = e0[finite], e1[finite]
            # each decrease row is scaled by |e0|^2, so a state's weight does not depend on its distance
            fall = (_features(e1) - gamma**2 * _features(e0)) / np.sum(e0**2, axis=1, keepdims=True)
            rows = [_features(corners - p), fall, -_features(out - p), tight[:, :m]]
            a_ub = np.concatenate([np.pad(r, ((0, 0), (0, 1))) for r in rows[:3]] + [tight])
            b_ub = np.concatenate([np.ones(len(corners)), np.full(len(fall), -1e-4), np.full(len(out), -1.001),
                                   np.zeros(n)])
            ok = np.all(np.isfinite(a_ub), axis=1)  # states so far out that their squares overflow
            res = linprog(cost, A_ub=a_ub[ok], b_ub=b_ub[ok], bounds=[(-1e4, 1e4)] * m + [(0, None)], method="highs")
            if res.status != 0:
                break
            P = _from_upper(res.x[:m], n)
            if np.linalg.eigvalsh(P)[0] <= 0:
                break
            s = sample_ellipsoid(p, P, samples, rng)
            v0 = _quadratic(s - p, P)
            gs = np.asarray(g_batch(s)) - p
            v1 = _quadratic(gs, P)
            bad = ~(v1 <= gamma**2 * v0) & (np.linalg.norm(s - p, axis=1) > skip)  # not finite: bad too
            if not bad.any():
                return P, gamma
            # outside X0 such a state is kept out of S (S reaches too far there); in X0, V must fall at it
            outside = bad & ~np.all((s >= x0_lo) & (s <= x0_hi), axis=1) & exclude
            pts = np.concatenate([pts, s[bad & ~outside][:2000]])
            out = np.concatenate([out, s[outside][:2000]])
    return None, None


def _reach(p, d, lo, hi) -> np.ndarray:
    """For each row of d: the largest t >= 0 with p + t d in the box [lo, hi] (p inside it)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - p) / d, np.where(d < 0, (lo - p) / d, np.inf))
    return np.min(t, axis=1)


def decrease_bounder(loop: ClosedLoop, g_exact: Callable) -> Callable:
    """The compiled batch step ``(c, r, P, p)``: over each cell (centres, radii), a sound bound on
    V(g(z)) / V(z) (module docstring; >= 1 where V is not proven to fall), and the exact ratio at its
    centre where the centre lies in S (>= 1: a counterexample). P and p are arguments, so a new fit
    does not compile anew."""
    def fall(g, P, p):
        def f(z):
            e1, e0 = g(z) - p, z - p
            return e1 @ P @ e1 - e0 @ P @ e0
        return f

    def one(c, r, P, p):
        t = taylor_models(fall(loop.g, P, p), c, r)
        e0 = c - p
        v_c = e0 @ P @ e0
        v_hi = v_c + jnp.abs(2.0 * P @ e0) @ r + r @ jnp.abs(P) @ r
        # float64 rounding of the two quadratic forms, each at most about v_hi here
        f_hi = t.hi + ROUNDING * (jnp.abs(t.hi) + 2.0 * v_hi)
        bound = jnp.where(f_hi < 0, 1.0 + f_hi / v_hi, 1.0 + jnp.abs(f_hi) / jnp.maximum(v_hi, 1e-300))
        # the remainder enters no single axis: it is shared by width, so a cell too wide on one axis splits there
        sens = jnp.abs(t.g) * r + (jnp.abs(t.H) @ r) * r + t.e * r / jnp.sum(r)
        # a counterexample only at a centre in S: a cell on S's edge may hold states outside S that need not fall
        ratio = jnp.where((v_c > 1e-12) & (v_c <= 1.0), 1.0 + fall(g_exact, P, p)(c) / jnp.maximum(v_c, 1e-12), 0.0)
        return BoxBound(jnp.where(jnp.isfinite(bound), bound, jnp.inf), c - r, c + r,
                        jnp.where(jnp.isfinite(sens), sens, r)), ratio

    @jax.jit
    def bound_batch(c, r, P, p):
        return jax.vmap(one, in_axes=(0, 0, None, None))(c, r, P, p)
    return bound_batch


def inner_level(P, p, basin: Basin, lt: np.ndarray) -> float:
    """The largest v_0 with {V <= v_0} inside the ball ``||L^T (z - q)|| <= r`` of guaranteed starts:
    ``||L^T (z - q)|| <= ||L^T (p - q)|| + ||L^T C^-T||_2 sqrt(V(z))``, where P = C C^T."""
    c_t = np.linalg.cholesky(P).T
    room = basin.radius - np.linalg.norm(lt @ (np.asarray(p) - np.asarray(basin.centre)))
    if room <= 0:
        return 0.0
    return float((room / np.linalg.norm(lt @ np.linalg.inv(c_t), 2) * (1 - 1e-9)) ** 2)


def lyapunov_certificate(loop: ClosedLoop, g_exact: Callable, basin: Basin, lt: np.ndarray, x0_lo, x0_hi, *,
                         batch: int, cells: int, budget_s: float = math.inf, seed: int = 0,
                         attempts: int = 6, progress: Callable[[dict], None] | None = None) -> LyapunovCertificate:
    """Fit V and prove it falls on S outside S_0 (module docstring), bounding at most ``cells`` cells in all
    (the work budget), within a cap of ``budget_s`` seconds of search. A counterexample (a cell's centre in
    S where V does not fall) ends a search: its falsified centres join the fit's states, and V is fitted and
    searched again, up to ``attempts`` times, each with the cells the ones before left.
    ``g_exact(z)`` is the closed loop on float64 networks (for the fit and the centres)."""
    t0 = time.perf_counter()
    x0_lo, x0_hi = np.asarray(x0_lo, np.float64), np.asarray(x0_hi, np.float64)
    corners = _corners(x0_lo, x0_hi)
    p = np.asarray(basin.centre, np.float64)
    g_batch = jax.jit(jax.vmap(g_exact))
    step = decrease_bounder(loop, g_exact)
    skip = 0.5 * basin.radius / np.linalg.norm(lt, 2)  # ||L^T v|| <= ||L^T||_2 |v|: inside the ball
    extra, rates = np.zeros((0, len(p))), RATES
    fit_s = search_s = compile_s = 0.0
    used, cut = 0, False
    found = None  # the last fit and its proof: a refit that fails leaves the one before as the answer
    for attempt in range(attempts):
        t_fit = time.perf_counter()
        P, gamma = fit_quadratic(lambda z: g_batch(jnp.asarray(z, F64)), p, x0_lo, x0_hi, skip=skip, extra=extra,
                                 rates=rates, seed=seed + attempt)
        fit_s += time.perf_counter() - t_fit
        if P is None:
            break
        rates = tuple(r for r in RATES if r >= gamma)
        # X0's corners may sit a rounding above 1 after the program: scale so that the largest is 1
        P = P / np.max(_quadratic(corners - p, P))
        # the proof must show a fall of half the fit's: a rate near 1 would promise little about how soon
        part, timing, v0 = _prove(step, P, p, basin, lt, batch, cells - used, budget_s - search_s, progress,
                                  beta=1.0 - 0.5 * (1.0 - gamma**2))
        search_s += timing["search_s"]
        compile_s += timing["compile_s"]
        used += timing["bounded"]
        cut |= timing["cut_short"]
        kept = part.leaves[part.verdict[part.leaves] != OUTSIDE]
        bad = kept[part.verdict[kept] == FALSIFIED]
        found = (P, gamma, part, v0, kept, bad)
        if not bad.size or used >= cells or search_s >= budget_s:
            cut |= bool(bad.size) and used < cells
            break
        extra = np.concatenate([extra, 0.5 * (part.lo[bad] + part.hi[bad])])
    times = {"fit_s": fit_s, "compile_s": compile_s, "search_s": search_s, "attempts": attempt + 1, "cells": used}
    if found is None:
        return LyapunovCertificate(False, p.tolist(), [], 0.0, None, None, None, {}, None,
                                   {**times, "total_s": time.perf_counter() - t0}, cut)
    P, gamma, part, v0, kept, bad = found
    verdict = part.verdict[part.leaves]
    counts = {"verified": int(np.sum(verdict == VERIFIED)), "undecided": int(np.sum(verdict == UNDECIDED)),
              "falsified": int(np.sum(verdict == FALSIFIED))}
    holds = bool(kept.size) and bool(np.all(part.verdict[kept] == VERIFIED)) and v0 > 0
    rate = steps = None
    if holds:
        rate = math.sqrt(float(np.max(part.bound[kept])))
        steps = max(1, math.ceil(math.log(v0) / math.log(rate**2))) if v0 < 1 else 0
    counter = None
    if bad.size:
        worst = bad[np.argmax(part.rho_center[bad])]
        counter = (0.5 * (part.lo[worst] + part.hi[worst])).tolist()
    return LyapunovCertificate(holds, p.tolist(), P.tolist(), v0, gamma, rate, steps, counts, counter,
                               {**times, "total_s": time.perf_counter() - t0}, cut)


def _prove(step, P, p, basin, lt, batch, cells, budget_s, progress, beta):
    """The branch and bound of V's fall over the box that bounds S (module docstring)."""
    v0 = inner_level(P, p, basin, lt)
    c_t = np.linalg.cholesky(P).T
    half = np.sqrt(np.diag(np.linalg.inv(P))) * (1 + 1e-6)
    in_s = meets_ball(c_t, p, 1.0)

    def keep(lo, hi):
        inside_inner = max_norm_over_boxes(c_t, 0.5 * (lo + hi) - p, 0.5 * (hi - lo)) ** 2 <= v0
        return in_s(lo, hi) & ~inside_inner

    Pj, pj = jnp.asarray(P, F64), jnp.asarray(p, F64)
    settings = SearchSettings(beta=beta, boxes=max(int(cells), 1), budget_s=max(budget_s, 0.0), batch=batch)
    part, timing = search(lambda c, r: step(c, r, Pj, pj), p - half, p + half, settings, progress=progress,
                          keep=keep, stop=lambda part: bool(np.any(part.verdict[part.leaves] == FALSIFIED)))
    return part, timing, v0
