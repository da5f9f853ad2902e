"""``verify``: a sound bound on the contraction rate over a region, and what it guarantees.

:func:`verify_policy` runs the branch and bound of :mod:`.branch` on a closed loop (the learned model
f'(x, u(x)), or the true system's step where it has one) over a region (X0 by default), and returns a
:class:`Verification`: the verified, falsified and undecided shares of the region's volume, the
largest verified box centred at x_r, the counterexamples, and where the true closed loop goes.

The guarantee is printed only when it holds. When every box of the region is verified and the region
maps into itself (checked soundly, with the same enclosures of g), every trajectory from the region
converges. When the verified boxes hold a forward-invariant union about x_r that contains X0
(:mod:`.invariance`), every trajectory from X0 converges. Otherwise :mod:`.basin` looks for a ball of
starts inside a wholly verified set (the region, the largest verified box centred at x_r, the largest
verified metric ball about x_r, or the metric ball about x_r that holds X0, searched on its own and
reaching beyond the region where it must) whose trajectories provably stay in that set, and so converge
to the closed loop's one fixed point there, exponentially (docs/certificate.md). Last, :mod:`.lyapunov`
fits a quadratic V on sampled transitions and proves it falls on a set that holds X0, down to that ball.
For the learned closed loop, :mod:`.transfer` estimates from the data what carries its guarantee over
to the true system.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..config import FrozenConfig
from ..contraction import contraction_rate
from ..policy import cast_floats
from .basin import (Basin, ball_in_partition, estimate_fixed_point, guaranteed_starts, largest_verified_ball,
                    meets_ball, x0_ball_radius)
from .branch import (FALSIFIED, OUTSIDE, UNDECIDED, VERIFIED, Partition, SearchSettings, bounder, largest_whole,
                     padded, search)
from .enclosure import UnsupportedOperation
from .invariance import invariant_component
from .lyapunov import lyapunov_certificate
from .rate import ClosedLoop
from .transfer import ModelErrorData, transfer_terms


@dataclasses.dataclass(frozen=True)
class VerifyConfig(FrozenConfig):
    """Settings of :func:`verify_policy`."""

    beta: float = 0.999
    #: the work budgets, which decide the verdicts (the same on any machine): boxes bounded by the search
    #: over the region, by each of the (at most 16) searches for the largest verified box and ball about
    #: x_r, by the search of the metric ball that holds X0, and cells of the Lyapunov search in all
    boxes: int = 100_000
    centred_boxes: int = 512
    x0_ball_boxes: int = 8192
    lyapunov_cells: int = 30_000
    #: one wall-clock cap for all the searches (compilation not counted): where it ends a search before its
    #: work budget, the result names that search (``Verification.cut_short``)
    budget_s: float = 900.0
    max_boxes: int = 2_000_000
    # boxes per compiled call (None: :func:`default_batch`): 256 hung XLA (no CPU used) on a 2-core CPU
    # for the drone's true closed loop; 32 ran; at 64 the real pendulum's learned loop took 0.65 ms a box
    batch: int | None = None
    counterexamples: int = 20   # the worst ones kept (largest rho at a falsified box's centre)
    starts: int = 256           # closed-loop starts in X0 for "where the robot goes" (true dynamics)
    #: search the metric ball about x_r that, verified whole, carries the guarantee for every start in X0
    #: (verify/basin.py); it reaches beyond X0, since trajectories from X0 leave it
    x0_ball: bool = True
    #: fit a quadratic Lyapunov function on sampled transitions and prove it falls on a set that holds X0,
    #: down to the guaranteed ball (verify/lyapunov.py)
    lyapunov: bool = True
    #: also bound rho by the second-order (Taylor) form, and keep the smaller bound (verify/rate.py).
    #: None: on the learned closed loop only. On the double pendulum's true loop (RK4 substeps, third
    #: derivatives enclosed) it compiled in 513 s against 148 s here, too long for a 15-minute run.
    taylor: bool | None = None
    #: bound rho by second-order Taylor models of the closed loop (verify/taylor_model.py): 15 to 20 times
    #: tighter beyond the first order than the mean-value form on the double pendulum; ``taylor`` is then unused
    taylor_model: bool = True
    #: 1 - delta: the confidence of the split-conformal bound on the model's error (verify/transfer.py)
    delta: float = 0.05
    seed: int = 0

    def __post_init__(self):
        from ..errors import InputError

        if not 0.0 < self.beta < 1.0:  # the basin's radius and the tube divide by 1 - beta
            raise InputError("VerifyConfig", "beta", f"expected a rate in (0, 1), got {self.beta}")
        if not 0.0 < self.delta < 1.0:  # a confidence 1 - delta strictly between 0 and 1
            raise InputError("VerifyConfig", "delta", f"expected a probability in (0, 1), got {self.delta}")
        for name in ("boxes", "centred_boxes", "x0_ball_boxes", "lyapunov_cells"):
            if int(getattr(self, name)) < 1:
                raise InputError("VerifyConfig", name, f"expected a positive number of boxes, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class Verification:
    """What :func:`verify_policy` found (``verification.json`` is :meth:`to_json`)."""

    dynamics: str
    region_low: list[float]
    region_high: list[float]
    verified_fraction: float
    falsified_fraction: float
    undecided_fraction: float
    largest_centred_box: float          # as a fraction of the region's half-widths, centred at x_r
    boxes: dict[str, int]
    counterexamples: list[dict[str, Any]]
    forward_invariant: bool | None      # the region maps into itself; None: not checked (some box not verified)
    #: the forward-invariant union of verified boxes about x_r (verify/invariance.py): its share of the
    #: region, its rate, and whether it holds X0; None where there is none
    invariant_set: dict[str, Any] | None
    x0_verified_fraction: float         # the share of X0's volume in verified boxes (the region may be larger)
    guarantee: str | None
    guaranteed_starts: dict[str, Any] | None  # the ball of starts that provably converge (verify/basin.py)
    #: the search of the metric ball that would carry X0's guarantee: its radius (E-norm, scaled), whether
    #: it was verified whole, its box counts and time; None where not searched
    x0_ball: dict[str, Any] | None
    #: the quadratic Lyapunov function that carries X0 into the guaranteed ball (verify/lyapunov.py); None
    #: where not searched
    lyapunov: dict[str, Any] | None
    #: for the learned closed loop: what carries its guarantee over to the true system, estimated from the
    #: model's error on the data (verify/transfer.py); None where not computed
    transfer: dict[str, Any] | None
    visited_in_verified: float | None   # true closed loop from X0, every step; None without true dynamics
    #: the searches the wall-clock cap ended before their work budget (their verdicts depend on the machine)
    cut_short: list[str]
    time_s: dict[str, float]
    config: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: ``verify``'s boxes on each closed loop (``--boxes``'s default): on the verifiable model's learned loop
#: a box costs about 0.6 ms here, and the double pendulum's X0 is verified to 96% at a million; the true
#: loop's RK4 substeps cost about five times as much a box (docs/certificate.md)
DEFAULT_BOXES = {"learned": 1_000_000, "true": 200_000}


def default_batch(n: int, taylor: bool, taylor_model: bool = False) -> int:
    """Boxes per compiled call: 64, but 4 for the second-order form above 6 states. On the drone's
    learned loop (10 states) that form ran at 4 boxes a call (0.1 s a box) and hung XLA at 16 and at 64
    (no CPU used, 13 minutes), as larger batches did for the first-order form on its true loop.
    The Taylor-model form: 64 up to 6 states, 8 above (its H holds n^2 numbers a value)."""
    if taylor_model:
        return 64 if n <= 6 else 8
    return 4 if taylor and n > 6 else 64


def scaled_region(scaling, region) -> tuple[np.ndarray, np.ndarray]:
    """The corners of ``region`` (a Box in the system's units) in scaled coordinates, float64."""
    return tuple(np.asarray(scaling.to_scaled(jnp.asarray(v, jnp.float64)), np.float64)
                 for v in (region.low, region.high))


def closed_loop_of(system, model, policy, metric, dynamics: str) -> tuple[ClosedLoop, Callable]:
    """The closed loop to verify, and rho at a scaled state (exact, for falsification)."""
    scaling = metric.scaling
    if dynamics == "learned":
        step = lambda x: model(x, policy(x))  # noqa: E731
    elif dynamics == "true":
        if not getattr(system, "has_true_dynamics", True):
            raise ValueError("this run has no true dynamics (a data set without a simulator): use --dynamics learned")
        step = lambda x: system.step(x, policy(x).astype(x.dtype))  # noqa: E731
    else:
        raise ValueError(f"dynamics must be 'learned' or 'true', got {dynamics!r}")
    loop = ClosedLoop.of(scaling, step, metric, system.n)

    def exact(z):
        return contraction_rate(metric, step, scaling, scaling.from_scaled(z).astype(jnp.float32))
    return loop, exact


def verify_policy(system, model, policy, metric, *, dynamics: str = "learned", region=None,
                  config: VerifyConfig = VerifyConfig(), progress: Callable[[dict], None] | None = None,
                  data: ModelErrorData | None = None, calibration: ModelErrorData | None = None):
    """Verify ``policy`` with ``metric`` on the closed loop ``dynamics`` over ``region`` (a Box in the
    system's units; default X0). ``data``: the model's error on the data set, for what carries a
    learned-loop guarantee over to the true system (:mod:`.transfer`); ``calibration``: held-out transitions the
    model was not fitted on, for that error's split-conformal bound. Returns ``(Verification, Partition)``."""
    t0 = time.perf_counter()
    region = region or system.initial_box
    scaling = metric.scaling
    lo, hi = scaled_region(scaling, region)
    loop, exact = closed_loop_of(system, model, policy, metric, dynamics)
    taylor = (config.taylor if config.taylor is not None else dynamics == "learned") and not config.taylor_model
    batch = config.batch or default_batch(system.n, taylor, config.taylor_model)
    clock = _Clock(config.budget_s)
    settings = SearchSettings(beta=config.beta, boxes=config.boxes, budget_s=config.budget_s,
                              max_boxes=config.max_boxes, batch=batch)
    step = bounder(loop, exact, taylor=taylor, taylor_model=config.taylor_model)
    try:
        part, timing = search(step, lo, hi, settings, progress)
    except UnsupportedOperation as exc:
        raise ValueError(f"cannot enclose the {dynamics} closed loop: {exc}") from None
    clock.note("the search over the region", timing["cut_short"])
    leaves = part.leaves
    verdicts = part.verdict[leaves]
    z_ref = np.asarray(scaling.to_scaled(jnp.asarray(system.x_ref, jnp.float64)), np.float64)
    searched, centred_part = largest_centred_box(step, z_ref, lo, hi, clock.settings(settings, config.centred_boxes))
    clock.note("the largest verified box at x_r")
    centred = max(part.largest_centred(z_ref), searched)

    all_verified = bool(np.all(verdicts == VERIFIED))
    invariant = None
    if all_verified:
        invariant = bool(np.all(part.g_lo[leaves] >= lo) and np.all(part.g_hi[leaves] <= hi))
    x0_lo, x0_hi = scaled_region(scaling, system.initial_box)
    component = invariant_component(part, z_ref)
    holds_x0 = component is not None and component.contains(part, x0_lo, x0_hi)
    invariant_set = None if component is None else {
        "volume_fraction": component.volume_fraction, "rate": component.rate, "boxes": int(component.leaves.size),
        "contains_x0": holds_x0}
    guarantee = None
    if all_verified and invariant:
        worst = float(np.max(part.bound[leaves]))
        guarantee = (f"every start in the region converges, on the {dynamics} closed loop, to its one fixed point "
                     f"in the region, exponentially: distances in the metric shrink by at least {worst:.4f} each step")
    elif holds_x0:
        guarantee = (f"every start in X0 converges, on the {dynamics} closed loop, to its one fixed point in a "
                     f"forward-invariant union of verified boxes that holds X0 ({component.volume_fraction:.1%} of "
                     f"the region), exponentially: lengths in the metric shrink by at least {component.rate:.4f} "
                     f"each step")
    t_basin = time.perf_counter()
    # the fixed point is sought on the float64 networks: the function the bounds enclose
    loop64, _ = closed_loop_of(system, *(cast_floats(m, jnp.float64) for m in (model, policy, metric)), dynamics)
    estimate = estimate_fixed_point(loop, z_ref, point_map=_point_map(step, batch), iterate=loop64.g)
    ball, ball_part = largest_verified_ball(step, loop, z_ref, lo, hi, clock.settings(settings, config.centred_boxes),
                                            lt=estimate.lt)
    clock.note("the largest verified ball about x_r")
    within, within_part = ball_in_partition(part, estimate.lt, z_ref)
    candidates = [(part if all_verified else None, None), (centred_part, None), (ball_part, ball),
                  (within_part, within)]
    x0_ball = None
    if guarantee is None and config.x0_ball:
        x0_ball, x0_part = _search_x0_ball(step, loop, estimate, z_ref, x0_lo, x0_hi,
                                           clock.settings(settings, config.x0_ball_boxes), config)
        clock.note("the metric ball that holds X0", x0_ball.get("cut_short", False))
        candidates.append((x0_part, x0_ball["radius"]))
    basin = _best_basin(loop, candidates, z_ref, lo, hi, estimate, x0=(x0_lo, x0_hi))
    lyapunov = None
    if guarantee is None and basin is not None and not basin.contains_x0 and config.lyapunov:
        lyapunov = lyapunov_certificate(loop, loop64.g, basin, estimate.lt, x0_lo, x0_hi, batch=batch,
                                        cells=config.lyapunov_cells, budget_s=clock.left(), seed=config.seed,
                                        progress=_staged(progress, "lyapunov"))
        clock.note("the Lyapunov search", lyapunov.cut_short)
        if lyapunov.holds:
            guarantee = (f"every start in X0 converges, on the {dynamics} closed loop, to its one fixed point: "
                         f"with V(z) = (z - p)^T P (z - p), V(g(z)) <= {lyapunov.rate**2:.4f} V(z) on "
                         f"{{V <= 1}}, which holds X0, until within {lyapunov.steps} steps it enters {{V <= "
                         f"{lyapunov.inner_level:.3g}}}, inside the ball of guaranteed starts, where lengths in the "
                         f"metric shrink by {basin.rate:.4f} each step; {{V <= 1}} and the trajectories from that "
                         f"ball form a forward-invariant set. rho < 1 is verified in the ball's set, not along "
                         f"the way")
    if guarantee is None and basin is not None:
        guarantee = basin_statement(basin, dynamics)
    transfer = None
    if dynamics == "learned" and data is not None and basin is not None:
        cu, hu = (jnp.asarray(v, jnp.float64) for v in (system.control_box.center, system.control_box.half_width))
        transfer = transfer_terms(loop, lambda z: (policy(scaling.from_scaled(z)) - cu) / hu, data, basin,
                                  estimate.lt, constant_metric=bool(metric.constant), seed=config.seed,
                                  calibration=calibration, delta=config.delta)

    bad = leaves[verdicts == FALSIFIED]
    worst_bad = bad[np.argsort(-part.rho_center[bad])][: config.counterexamples]
    centres = 0.5 * (part.lo[worst_bad] + part.hi[worst_bad])
    counter = [{"x": np.asarray(scaling.from_scaled(jnp.asarray(c))).tolist(), "rho": float(r)}
               for c, r in zip(centres, part.rho_center[worst_bad])]

    timing = {**timing, "basin_s": time.perf_counter() - t_basin}
    visited = None
    if getattr(system, "has_true_dynamics", True) and hasattr(system, "step"):
        visited = _visited_in_verified(system, policy, part, scaling, config)

    result = Verification(
        dynamics=dynamics, region_low=[float(v) for v in region.low], region_high=[float(v) for v in region.high],
        verified_fraction=part.fraction(VERIFIED), falsified_fraction=part.fraction(FALSIFIED),
        undecided_fraction=part.fraction(UNDECIDED), largest_centred_box=centred,
        boxes={"verified": int(np.sum(verdicts == VERIFIED)), "falsified": int(np.sum(verdicts == FALSIFIED)),
               "undecided": int(np.sum(verdicts == UNDECIDED))},
        counterexamples=counter, forward_invariant=invariant, invariant_set=invariant_set,
        x0_verified_fraction=_verified_share_of(part, x0_lo, x0_hi), guarantee=guarantee,
        guaranteed_starts=None if basin is None else basin.to_json(), x0_ball=x0_ball,
        lyapunov=None if lyapunov is None else lyapunov.to_json(),
        transfer=None if transfer is None else transfer.to_json(), visited_in_verified=visited,
        cut_short=clock.cut, time_s={**timing, "total_s": time.perf_counter() - t0},
        config=config.replace(taylor=taylor, batch=batch).to_json())  # as run: the defaults resolved
    return result, part


def _staged(progress: Callable[[dict], None] | None, stage: str) -> Callable[[dict], None] | None:
    """``progress`` for a later stage's rounds, each tagged with the stage (the CLI's bar shows them apart)."""
    return None if progress is None else (lambda d: progress({**d, "stage": stage}))


def largest_centred_box(step, z_ref, lo, hi, settings: SearchSettings,
                        steps: int = 12) -> tuple[float, Partition | None]:
    """The largest s (found by bisection on s) such that the box z_ref +- s h, h the region's half-widths,
    is verified whole by its own branch and bound of ``settings.boxes`` boxes; and that box's partition
    (None where no box was verified)."""
    h = 0.5 * (hi - lo)
    each = dataclasses.replace(settings, max_boxes=4096)

    def attempt(s):
        part, _ = search(step, z_ref - s * h, z_ref + s * h, each)
        return part if np.all(part.verdict[part.leaves] == VERIFIED) else None
    return largest_whole(attempt, float(np.min(np.minimum(z_ref - lo, hi - z_ref) / h)), steps)


class _Clock:
    """The one wall-clock cap of a verify run: each later search gets what is left of it, and the searches
    it ends before their work budget are named."""

    def __init__(self, cap_s: float):
        self.end, self.cut = time.perf_counter() + cap_s, []

    def left(self) -> float:
        return max(self.end - time.perf_counter(), 0.0)

    def settings(self, base: SearchSettings, boxes: int) -> SearchSettings:
        return dataclasses.replace(base, boxes=boxes, deadline=self.end)

    def note(self, stage: str, cut: bool | None = None) -> None:
        """Record ``stage`` as cut short: where ``cut`` says so, or, where it is not known, where the cap has
        been reached by the stage's end."""
        if (cut if cut is not None else self.left() <= 0.0) and stage not in self.cut:
            self.cut.append(stage)


def _search_x0_ball(step, loop, estimate, z_ref, x0_lo, x0_hi, settings: SearchSettings, config: VerifyConfig):
    """Branch and bound over the E-ball of :func:`~contractlearn.verify.basin.x0_ball_radius`. Returns its
    summary and its partition where every leaf meeting the ball was verified (else None)."""
    t0 = time.perf_counter()
    radius = x0_ball_radius(loop, estimate, z_ref, x0_lo, x0_hi, config.beta)
    summary = {"radius": radius, "verified": False, "boxes": {}, "time_s": 0.0}
    if not np.isfinite(radius):
        return summary, None
    reach = np.linalg.norm(np.linalg.inv(estimate.lt), axis=1)
    part, timing = search(step, z_ref - radius * reach, z_ref + radius * reach, settings,
                          keep=meets_ball(estimate.lt, z_ref, radius))
    leaves = part.leaves
    verdicts = part.verdict[leaves]
    inside = verdicts[verdicts != OUTSIDE]
    whole = bool(inside.size and np.all(inside == VERIFIED))
    summary.update(verified=whole, time_s=time.perf_counter() - t0, bounded=timing["bounded"],
                   cut_short=timing["cut_short"],
                   boxes={name: int(np.sum(inside == v)) for name, v in
                          (("verified", VERIFIED), ("falsified", FALSIFIED), ("undecided", UNDECIDED))})
    return summary, part if whole else None


def _point_map(step, batch: int):
    """g at a point as the compiled bound encloses it, at zero radius: no second compilation."""
    def point_map(z):
        out, _ = step(jnp.asarray(padded(np.asarray(z)[None], batch)), jnp.zeros((batch, len(z))))
        return np.asarray(out.g_hi[0])
    return point_map


def _best_basin(loop, parts, z_ref, lo, hi, estimate, x0=None) -> Basin | None:
    """The largest guaranteed ball of starts over the candidate sets S: (wholly verified partition, None) for
    its root box, (partition, radius) for the verified E-ball of that radius about x_r. A ball that holds
    X0 comes first."""
    found = [guaranteed_starts(loop, p, z_ref, lo, hi, ball=radius, estimate=estimate, x0=x0)
             for p, radius in parts if p is not None]
    found = [b for b in found if b is not None]
    return max(found, key=lambda b: (bool(b.contains_x0), b.radius)) if found else None


def basin_statement(basin: Basin, dynamics: str) -> str:
    """The guarantee a :class:`Basin` carries, in words."""
    where = ("every start in the region" if basin.contains_region else
             "every start in X0" if basin.contains_x0 else
             f"every start in the box x_r +- {basin.box_fraction:.3g} of the region's half-widths")
    return (f"{where} (and in the metric ball of radius {basin.radius:.3g} about the fixed point, "
            f"{basin.volume_fraction:.3g} of the region's volume) converges, on "
            f"the {dynamics} closed loop, to its one fixed point there, exponentially at rate {basin.rate:.4f} "
            f"per step; the union of those trajectories is a forward-invariant set on which rho <= {basin.rate:.4f}")


def _verified_share_of(part: Partition, lo, hi) -> float:
    """The share of the box ``[lo, hi]`` (scaled) covered by verified leaves."""
    leaves = part.leaves
    chosen = leaves[part.verdict[leaves] == VERIFIED]
    overlap = np.clip(np.minimum(part.hi[chosen], hi) - np.maximum(part.lo[chosen], lo), 0.0, None)
    return float(np.sum(np.prod(overlap, axis=1)) / np.prod(np.asarray(hi) - np.asarray(lo)))


def _visited_in_verified(system, policy, part: Partition, scaling, config: VerifyConfig) -> float:
    """The share of true closed-loop states (starts in X0, every step) that lie in verified boxes."""
    from ..controllers import PolicyController
    from ..evaluation import rollout

    x0s = system.sample_initial(jax.random.PRNGKey(config.seed), config.starts)
    traj = rollout(system.step, PolicyController(policy), x0s, system.horizon)
    xs = traj.states.reshape(-1, system.n)
    z = np.asarray(scaling.to_scaled(jnp.asarray(xs, jnp.float64)), np.float64)
    leaf = part.locate(z)
    ok = leaf >= 0
    return float(np.mean(np.where(ok, part.verdict[np.maximum(leaf, 0)] == VERIFIED, False)))
