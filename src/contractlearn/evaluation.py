"""Closed-loop evaluation on the true dynamics (or on a learned model) from seeded starts in X0.

Per start: the tracking-error norm ||x_t - x_r|| at every step (and the position error where the
system has positions), the initial error, the converged error (mean over the last 10 steps), the
RMSE sqrt(mean_t ||e_t||^2) and whether it stabilised (converged < ``ratio`` x initial error).
Per method: mean and std of the RMSE, the median initial and converged errors, and the stabilised
fraction; a method is reported N/A (not stabilising) below ``min_fraction``.

Every start counts. A start *diverges* at the first step where its state is not finite or leaves X
widened by ``divergence_margin`` half-widths on each side (so, by default, a box twice the size of X
about its centre). From then on its error is the cap, the diameter of that widened box (and likewise
for the position error), so it enters the RMSE with a bounded, documented value instead of being
dropped, and it counts as not stabilised.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .angles import difference
from .config import FrozenConfig
from .controllers import AbstractController


@dataclasses.dataclass(frozen=True)
class Criterion(FrozenConfig):
    """A start is stabilised when converged error < ``ratio`` * initial error; a method is
    stabilising when at least ``min_fraction`` of its starts are."""

    ratio: float = 0.1
    min_fraction: float = 0.9
    converged_window: int = 10
    #: A start diverges where it leaves X widened by this many half-widths on each side (module docstring).
    divergence_margin: float = 1.0


@dataclasses.dataclass(frozen=True)
class Trajectories:
    states: np.ndarray  # [B, T+1, n]
    controls: np.ndarray  # [B, T, m]


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Per-start and aggregate figures of one controller (see the module docstring)."""

    error: np.ndarray  # [B, T+1] tracking-error norm
    position_error: np.ndarray | None  # [B, T+1]
    initial_error: np.ndarray
    converged_error: np.ndarray
    rmse: np.ndarray
    stabilized: np.ndarray
    criterion: Criterion
    diverged: np.ndarray | None = None  # [B]; None: every start stayed in range

    @property
    def stabilized_fraction(self) -> float:
        return float(np.mean(self.stabilized))

    @property
    def stabilizing(self) -> bool:
        return self.stabilized_fraction >= self.criterion.min_fraction

    def summary(self) -> dict[str, Any]:
        diverged = np.zeros(len(self.rmse), bool) if self.diverged is None else self.diverged
        out = {
            "rmse_mean": float(np.mean(self.rmse)),
            "rmse_std": float(np.std(self.rmse)),
            "stabilized_fraction": self.stabilized_fraction,
            "converged_error_median": float(np.median(self.converged_error)),
            "initial_error_median": float(np.median(self.initial_error)),
            "stabilizing": bool(self.stabilizing),
            "diverged_fraction": float(np.mean(diverged)),
            "n_starts": int(len(self.rmse)),
        }
        if self.position_error is not None:
            conv_pos = self.position_error[:, -self.criterion.converged_window:].mean(axis=1)
            out["converged_position_error_median"] = float(np.median(conv_pos))
        return out


def rollout(step: Callable, controller, x0s, horizon: int, disturbance=None, *, gain: float = 1.0,
            delay: bool = False) -> Trajectories:
    """Closed-loop rollout of a batched controller under ``step(x, u) -> x_next`` (single sample).

    ``disturbance`` (``[horizon, B, n]``) is added to the state after each step (process noise). The
    robot applies ``gain`` times the input, and with ``delay`` the input computed one step earlier (the
    first step's at once); the controls recorded are the inputs applied, before the gain.

    The perturbations enter a jitted rollout as values, not as code, so the nominal rollout and every
    perturbed one of the same controller share one compilation (an MPC rollout takes seconds to compile).
    Pass ``step`` as a function or module method that stays the same between calls, not a fresh lambda,
    for the same reason.
    """
    x0s = jnp.asarray(x0s)
    w = jnp.zeros((horizon, *x0s.shape), x0s.dtype) if disturbance is None else jnp.asarray(disturbance, x0s.dtype)
    gain_, delay_ = jnp.asarray(gain, x0s.dtype), jnp.asarray(delay, bool)
    if isinstance(controller, AbstractController):
        xs, us = _scan(step, controller, x0s, horizon, w, gain_, delay_)
        return Trajectories(np.asarray(xs), np.asarray(us))
    state = controller.reset(np.asarray(x0s))
    xs, us = [x0s], []
    x, previous = x0s, None
    for t in range(horizon):
        u, state = controller.act(state, np.asarray(x))
        u = jnp.asarray(u, x.dtype)
        applied = previous if delay and previous is not None else u
        previous = u
        x = _step_batch(step, x, gain_ * applied, w[t])
        xs.append(x)
        us.append(applied)
    return Trajectories(np.stack([np.asarray(a) for a in xs], 1), np.stack([np.asarray(a) for a in us], 1))


@eqx.filter_jit
def _step_batch(step, x, u, w):
    return jax.vmap(step)(x, u) + w


@eqx.filter_jit
def _scan(step, controller, x0s, horizon, w, gain, delay):
    def body(carry, w_t):
        x, st, previous, first = carry
        u, st = controller.act(st, x)
        applied = jnp.where(delay & ~first, previous, u)
        x_next = jax.vmap(step)(x, gain * applied.astype(x.dtype)) + w_t
        return (x_next, st, u, jnp.array(False)), (x_next, applied)

    st0 = controller.reset(x0s)
    u0 = jax.eval_shape(controller.act, st0, x0s)[0]  # the input's shape, without acting
    carry = (x0s, st0, jnp.zeros(u0.shape, u0.dtype), jnp.array(True))
    _, (xs, us) = jax.lax.scan(body, carry, w, length=horizon)
    return jnp.concatenate([x0s[None], xs], 0).swapaxes(0, 1), us.swapaxes(0, 1)


def evaluate_trajectories(traj: Trajectories, x_ref, position_indices=(), criterion: Criterion = Criterion(),
                          state_box=None, angle_indices=()) -> Evaluation:
    """Per-start figures of ``traj`` (module docstring); divergence is judged against ``state_box`` (X).
    Errors in the ``angle_indices`` coordinates go the short way round the circle (:mod:`.angles`)."""
    states = np.asarray(traj.states, np.float64)
    with np.errstate(invalid="ignore"):
        err_vec = difference(states, np.asarray(x_ref, np.float64)[None, None], angle_indices)
    pos_idx = list(position_indices)
    with np.errstate(over="ignore", invalid="ignore"):
        error = np.linalg.norm(err_vec, axis=-1)
        pos = np.linalg.norm(err_vec[..., pos_idx], axis=-1) if pos_idx else None
        outside = ~np.isfinite(error)
        if state_box is not None:
            c, h = np.asarray(state_box.center), np.asarray(state_box.half_width) * (1.0 + criterion.divergence_margin)
            outside |= np.any(~(np.abs(difference(states, c, angle_indices)) <= h), axis=-1)
            cap, pos_cap = float(np.linalg.norm(2 * h)), float(np.linalg.norm(2 * h[pos_idx])) if pos_idx else 0.0
        else:  # no box to judge by: only non-finite states diverge, at the largest finite error seen
            finite = error[np.isfinite(error)]
            cap = pos_cap = float(finite.max()) if finite.size else 1.0
    gone = np.logical_or.accumulate(outside, axis=1)  # once diverged, diverged for good
    error = np.where(gone, cap, error)
    if pos is not None:
        pos = np.where(gone, pos_cap, pos)
    diverged = gone[:, -1]
    initial = error[:, 0]
    converged = error[:, -criterion.converged_window:].mean(axis=1)
    rmse = np.sqrt(np.mean(error**2, axis=1))
    stabilized = ~diverged & (converged < criterion.ratio * initial)
    return Evaluation(error, pos, initial, converged, rmse, stabilized, criterion, diverged)


def evaluate(system, controller, *, n_starts: int = 256, seed: int = 0, step: Callable | None = None,
             criterion: Criterion = Criterion(), x0s=None) -> tuple[Evaluation, Trajectories]:
    """Evaluate ``controller`` on ``step`` (default: the true dynamics) from ``n_starts`` seeded starts in
    X0, or from the given starts ``x0s``."""
    if x0s is None:
        x0s = system.sample_initial(jax.random.PRNGKey(seed), n_starts)
    traj = rollout(step or system.step, controller, x0s, system.horizon)
    return evaluate_trajectories(traj, system.x_ref, system.position_indices, criterion, system.state_box,
                                 system.angle_indices), traj
