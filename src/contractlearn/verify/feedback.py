"""The verifier's feedback into training: where the bound on rho fails, train harder.

:func:`verifier_focus` builds the ``refocus`` callback of
:func:`contractlearn.policy_training.train_policy`. Between training rounds it runs the branch and bound of
:mod:`.branch` on the learned closed loop over X0 for a short budget, and returns the centres of the
boxes it could not verify: the falsified ones first (rho >= 1 at the centre, a counterexample), then the
undecided ones, worst rho at the centre first. The next round adds the rate hinge at those points, beside
the falsifier's points of :class:`~contractlearn.contraction.RateLoss`. It runs on the learned model only:
training never touches the true dynamics.

The networks enter the compiled bound as arguments, not constants, so the bound compiles once, in
the first round (about 25 s for the second-order form on the double pendulum here), and each later
round costs its ``boxes`` bounds (a work budget: the same rounds on any machine) and the search's own
overhead, within a wall-clock cap of ``budget_s``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .branch import FALSIFIED, UNDECIDED, VERIFIED, SearchSettings, search
from .rate import rate_bound
from .verify import closed_loop_of, default_batch, scaled_region


@dataclasses.dataclass(frozen=True)
class FocusReport:
    """One refocus: box counts by verdict, the verified share of X0, and the time taken."""

    boxes: int
    falsified: int
    undecided: int
    verified_fraction: float
    time_s: float


def focus_points(part, lo, hi, points: int, rng: np.random.Generator) -> np.ndarray:
    """``points`` scaled centres of the partition's unverified leaves, falsified ones first and then by
    rho at the centre, worst first; cycled where there are fewer, uniform in [lo, hi] where none."""
    leaves = part.leaves
    open_ = leaves[part.verdict[leaves] != VERIFIED]
    if open_.size == 0:
        return rng.uniform(lo, hi, (points, len(lo)))
    rho = np.nan_to_num(part.rho_center[open_], nan=-np.inf)
    order = open_[np.lexsort((-rho, part.verdict[open_] != FALSIFIED))]
    centres = 0.5 * (part.lo[order] + part.hi[order])
    return centres[np.arange(points) % len(centres)]


def verifier_focus(system, model, *, boxes: int = 2048, budget_s: float = 120.0, points: int = 256, taylor: bool = True,
                   beta: float = 0.999, seed: int = 0,
                   reports: list[FocusReport] | None = None) -> Callable[..., np.ndarray]:
    """``refocus(policy, metric)`` for :func:`~contractlearn.policy_training.train_policy`: ``points``
    centres (system units) of the boxes of X0 that branch and bound on the learned closed loop, ``boxes``
    boxes bounded (``budget_s`` seconds at most), leaves unverified. Each call's :class:`FocusReport` is appended to ``reports``."""
    rng = np.random.default_rng(seed)
    region = system.initial_box

    @eqx.filter_jit
    def bound_batch(policy, metric, c, r):
        # the batch step of branch.bounder, with the networks as arguments: one compilation for every round
        loop, exact = closed_loop_of(system, model, policy, metric, "learned")
        out = jax.vmap(lambda cc, rr: rate_bound(loop, cc, rr, taylor=taylor))(c, r)
        return out, jax.vmap(exact)(c)

    def refocus(policy, metric) -> np.ndarray:
        t0 = time.perf_counter()
        scaling = metric.scaling
        lo, hi = scaled_region(scaling, region)
        settings = SearchSettings(beta=beta, boxes=boxes, budget_s=budget_s, max_boxes=2_000_000,
                                  batch=default_batch(system.n, taylor))
        part, _ = search(lambda c, r: bound_batch(policy, metric, c, r), lo, hi, settings)
        z = focus_points(part, lo, hi, points, rng)
        if reports is not None:
            verdicts = part.verdict[part.leaves]
            reports.append(FocusReport(int(part.leaves.size), int(np.sum(verdicts == FALSIFIED)),
                                       int(np.sum(verdicts == UNDECIDED)), part.fraction(VERIFIED),
                                       time.perf_counter() - t0))
        return np.asarray(jax.device_get(scaling.from_scaled(jnp.asarray(z, jnp.float64))))

    return refocus
