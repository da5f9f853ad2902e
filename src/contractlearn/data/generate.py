"""Offline data: batched iLQR (diffilqrax) on the true dynamics, from diverse starts to the reference.

Exploration: a learned model fitted to iLQR's own inputs only sees one input per state, and is then
wrong about every other input (measured: along an MPC closed loop from X0 the one-step error was
0.1, against 5e-3 on test data). So each episode executes its iLQR plan under the plan's own
time-varying LQR feedback (diffilqrax's backward pass on the linearisation about the solution) with
Gaussian input noise added: ``v_t = v*_t + K_t (x_t - x*_t) + sigma_e (1 - t / t_n)_+ h_u eps_t``,
with ``sigma_e`` drawn per episode uniformly in [0, ``exploration_noise``]. The noise fades out at
``t_n = noise_until * T``, so that the feedback brings the episode back to x_r.

Controls respect U by construction: iLQR optimises an unconstrained ``v`` and the dynamics see
``u = squash(v)`` (a tanh onto U), so every stored input lies inside U. States are kept inside X by a
rejection: an episode that leaves X is dropped and replaced by a fresh one (the card records how
many were). An optional soft barrier (``barrier_weight``) is off by default: its curvature stalled the
solver in measurements here, and the reference-seeking cost rarely leaves X from X0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import diffilqrax  # noqa: F401  (switches on float64 for the solver)
import jax
import jax.numpy as jnp
import numpy as np
from diffilqrax.batch import batched_ilqr_solver
from diffilqrax.ilqr import approx_lqr
from diffilqrax.lqr import lqr_backward_pass
from diffilqrax.typs import iLQRParams, ModelDims, System

from ..config import FrozenConfig
from .._io import write_npz
from ..errors import ContractLearnError, InputError
from ..systems import AbstractSystem
from .dataset import Dataset


class DataGenerationFailed(ContractLearnError, RuntimeError):
    """Too few iLQR episodes stayed inside X (fewer than ``min_kept`` of those asked for)."""


@dataclasses.dataclass(frozen=True)
class ILQRDataConfig(FrozenConfig):
    """Settings of the offline-data generator.

    Cost weights act on errors in SI units, ``e = x - x_r`` and ``w = u - u_r``; ``state_weights``
    (default: the system's ``cost_weights``) weights each state.
    """

    episodes: int = 200
    seed: int = 0
    state_weight: float = 1.0
    control_weight: float = 0.1
    terminal_weight: float = 1000.0
    #: Soft barrier weight on leaving 95% of the state box (scaled units).
    barrier_weight: float = 0.0
    state_weights: tuple[float, ...] | None = None
    max_iter: int = 100
    kkt_tol: float = 1e-6
    #: Episodes ending within this Euclidean distance of x_r (SI units) count as reaching it.
    reach_tolerance: float = 0.1
    #: Largest per-episode exploration noise, as a fraction of the half-width of U (0 turns it off).
    exploration_noise: float = 0.3
    #: The noise fades linearly to zero at this fraction of the horizon.
    noise_until: float = 0.6
    #: Solves per lax.map chunk ("map" strategy, measured fastest on this CPU).
    chunk: int = 8
    max_rounds: int = 5
    #: The fewest episodes kept, as a fraction of ``episodes``, below which generation stops with an error
    #: rather than hand a few episodes on as if they were the data asked for (0: keep whatever stayed in X).
    min_kept: float = 0.5


def _problem(system: AbstractSystem, config: ILQRDataConfig) -> System:
    h_x = system.state_box.half_width
    center = system.state_box.center
    x_ref, v_ref = system.x_ref, system.unsquash_control(system.u_ref)

    def control(v):
        return system.squash_control(v)

    def barrier(x):
        over = jnp.abs((x - center) / h_x) - 0.95
        return config.barrier_weight * jnp.sum(jnp.where(over > 0, over, 0.0) ** 2)

    q = jnp.asarray(config.state_weights or system.cost_weights or (1.0,) * system.n)

    def cost(t, x, v, theta):
        e = x - x_ref
        # penalising the unsquashed v keeps the cost convex in v (squashed inputs saturate, and a
        # cost on tanh(v) has a negative curvature there that stalls the regularised backward pass)
        w = v - v_ref
        return config.state_weight * e @ (q * e) + config.control_weight * w @ w + barrier(x)

    def costf(x, theta):
        e = x - x_ref
        return config.terminal_weight * e @ (q * e) + barrier(x)

    def dynamics(t, x, v, theta):
        return system.step(x, control(v))

    return System(cost, costf, dynamics, ModelDims(n=system.n, m=system.m, horizon=system.horizon, dt=system.dt))


def _warm_start(system: AbstractSystem, x0):
    """iLQR's initial input sequence: the system's warm-start feedback rolled out from x0."""

    def body(x, _):
        u = system.clip_control(system.warm_start_control(x))
        # stay strictly inside U so that the unsquashed input is finite
        u = system.control_box.center + 0.999 * (u - system.control_box.center)
        return system.step(x, u), system.unsquash_control(u)

    return jax.lax.scan(body, x0, None, length=system.horizon)[1]


def _load_progress(path: Path, tag: str, system) -> dict | None:
    """The saved generator state, if it belongs to this system and config; a corrupt file is an error."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            st = {k: f[k] for k in f.files}
    except Exception as exc:
        raise InputError(path, None, f"unreadable generator checkpoint ({type(exc).__name__}: {exc}); delete it to "
                                     "start over") from None
    if str(st.get("tag")) != tag:
        return None  # another system or config: start afresh (the file is overwritten)
    return {k: (v.item() if v.ndim == 0 else v) for k, v in st.items()}


def _solve_fn(system: AbstractSystem, config: ILQRDataConfig) -> Callable:
    problem = _problem(system, config)

    h_u = system.control_box.half_width
    horizon = system.horizon
    fade = jnp.clip(1.0 - jnp.arange(horizon) / max(config.noise_until * horizon, 1e-9), 0.0, 1.0)

    def explore(x0, xs_plan, vs_plan, key):
        """Execute the plan under its LQR feedback, with fading input noise (module docstring)."""
        lqr = approx_lqr(problem, xs_plan, vs_plan, iLQRParams(x0=x0, theta=jnp.zeros(1)))
        _, gains = lqr_backward_pass(lqr)
        k1, k2 = jax.random.split(key)
        sigma = config.exploration_noise * jax.random.uniform(k1, ())
        noise = sigma * fade[:, None] * h_u * jax.random.normal(k2, vs_plan.shape, vs_plan.dtype)

        def body(x, inputs):
            x_plan, v_plan, gain, eps = inputs
            v = v_plan + gain @ (x - x_plan) + eps
            x_next = system.step(x, system.squash_control(v))
            return x_next, (x_next, v)

        xs, vs = jax.lax.scan(body, x0, (xs_plan[:-1], vs_plan, gains.K, noise))[1]
        return jnp.concatenate([x0[None], xs]), vs

    @jax.jit
    def solve(x0s, keys):
        b = x0s.shape[0]
        v0 = jax.vmap(lambda x0: _warm_start(system, x0))(x0s)
        params = iLQRParams(x0=x0s, theta=jnp.zeros((b, 1)))
        (xs, vs, _), _, _, converged, iters = batched_ilqr_solver(
            problem,
            params,
            v0,
            strategy="map",
            batch_size=config.chunk,
            max_iter=config.max_iter,
            kkt_tol=config.kkt_tol,
            return_info=True,
        )
        if config.exploration_noise > 0:
            xs, vs = jax.vmap(explore)(x0s, xs, vs, keys)
        return xs, system.squash_control(vs), converged, iters

    return solve


def generate_dataset(
    system: AbstractSystem,
    config: ILQRDataConfig = ILQRDataConfig(),
    *,
    progress: Callable[[int, int], None] | None = None,
    checkpoint_dir: str | Path | None = None,
) -> Dataset:
    """Run batched iLQR from ``config.episodes`` starts in X0 and return the trajectories.

    ``progress(done, total)`` is called after every chunk of solves. With ``checkpoint_dir`` the
    episodes solved so far and the generator's position are saved after every chunk
    (``data_progress.npz``), and a rerun with the same system and config continues from there; the
    result is bit-identical to an uninterrupted run.
    """
    solve = _solve_fn(system, config)
    chunk = max(1, config.chunk)
    # every call solves this many problems, padded with copies of the last start: a shorter call (the
    # last of a round, or a later round) would compile the solver again, which costs more than the padding
    size = min(chunk * 4, config.episodes)
    ckpt = Path(checkpoint_dir) / "data_progress.npz" if checkpoint_dir is not None else None
    tag = json.dumps({"system": system.describe(), "config": config.to_json()}, sort_keys=True, default=str)
    st = _load_progress(ckpt, tag, system) if ckpt is not None else None
    if st is None:
        st = {"key": np.asarray(jax.random.PRNGKey(config.seed)), "round": 0, "next_start": 0, "need": 0,
              "round_key": np.zeros(2, np.uint32), "rejected": 0, "reached": 0, "elapsed": 0.0,
              "worst_excess": np.zeros(system.n), "kept_x": np.zeros((0, system.horizon + 1, system.n)),
              "kept_u": np.zeros((0, system.horizon, system.m))}
    kept_x, kept_u = list(st["kept_x"]), list(st["kept_u"])
    rejected, reached, worst_excess = int(st["rejected"]), int(st["reached"]), np.asarray(st["worst_excess"])
    key = jnp.asarray(st["key"], jnp.uint32)
    n_kept = len(kept_x)
    t0 = time.perf_counter() - float(st["elapsed"])
    low, high = np.asarray(system.state_box.low), np.asarray(system.state_box.high)
    round_, start, need, round_key = int(st["round"]), int(st["next_start"]), int(st["need"]), st["round_key"]
    while round_ < config.max_rounds:
        if start == 0:  # a new round: fresh starts for the episodes still missing
            need = config.episodes - n_kept
            if need <= 0:
                break
            key, sub = jax.random.split(key)
            round_key = np.asarray(sub)
        x0s = system.sample_initial(jnp.asarray(round_key, jnp.uint32), need).astype(jnp.float64)
        while start < need:
            key, noise_key = jax.random.split(key)
            batch = x0s[start : start + chunk * 4]
            n_real = batch.shape[0]
            keys = jax.random.split(noise_key, n_real)
            pad = ((0, size - n_real), (0, 0))
            xs, us, _, _ = solve(jnp.pad(batch, pad, mode="edge"), jnp.pad(keys, pad, mode="edge"))
            xs, us = np.asarray(xs)[:n_real], np.asarray(us)[:n_real]
            inside = np.asarray(system.state_box.contains(xs)).all(axis=1) & np.isfinite(xs).all(axis=(1, 2))
            with np.errstate(invalid="ignore"):
                excess = np.nan_to_num(np.maximum(low - xs, xs - high), nan=np.inf).max(axis=(0, 1))
            worst_excess = np.maximum(worst_excess, excess)
            for i in range(xs.shape[0]):
                if not inside[i]:
                    rejected += 1
                    continue
                if n_kept >= config.episodes:
                    break
                kept_x.append(xs[i])
                kept_u.append(us[i])
                n_kept += 1
                final = np.linalg.norm(xs[i, -1] - np.asarray(system.x_ref))
                reached += int(final < config.reach_tolerance)
            start += chunk * 4
            if ckpt is not None:
                at_end = start >= need
                write_npz(ckpt, tag=np.asarray(tag), key=np.asarray(key), round=np.asarray(round_ + at_end),
                          next_start=np.asarray(0 if at_end else start), need=np.asarray(need),
                          round_key=np.asarray(round_key), rejected=np.asarray(rejected), reached=np.asarray(reached),
                          elapsed=np.asarray(time.perf_counter() - t0), worst_excess=worst_excess,
                          kept_x=np.asarray(kept_x).reshape(-1, system.horizon + 1, system.n),
                          kept_u=np.asarray(kept_u).reshape(-1, system.horizon, system.m))
            if progress is not None:
                progress(n_kept, config.episodes)
        round_, start = round_ + 1, 0
    elapsed = time.perf_counter() - t0
    if n_kept == 0 or n_kept < config.min_kept * config.episodes:
        names = system.state_names or tuple(f"x{i}" for i in range(system.n))
        j = int(np.argmax(worst_excess))
        raise DataGenerationFailed(
            f"iLQR kept {n_kept} of the {config.episodes} episodes asked for on system {system.name!r}: {rejected} "
            f"solves in {config.max_rounds} rounds left the state box X and were dropped, and at least "
            f"{max(1, math.ceil(config.min_kept * config.episodes))} must stay. The state furthest out is "
            f"{names[j]}, by up to {worst_excess[j]:.3g} beyond [{float(system.state_box.low[j]):.3g}, "
            f"{float(system.state_box.high[j]):.3g}]. Widen X, shrink X0 (initial_box), shorten the horizon, or "
            "lower the exploration noise" + ("; or accept fewer episodes (`--min-kept 0`, ILQRDataConfig.min_kept)"
                                             if n_kept else ""))
    states = np.stack(kept_x)
    controls = np.stack(kept_u)
    info = {
        "generator": "ilqr",
        "generator_settings": config.to_json(),
        "episodes": n_kept,
        "episodes_asked": config.episodes,
        "episodes_rejected_outside_box": rejected,
        "reached_fraction": reached / n_kept,
        "reach_tolerance": config.reach_tolerance,
        "wall_time_s": elapsed,
        "solves_per_s": (n_kept + rejected) / elapsed,
    }
    return Dataset.from_episodes(states, controls, system_name=system.name, info=info)
