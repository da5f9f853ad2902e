"""One resumable training loop, shared by the dynamics model and the policies.

A run advances a pytree ``state`` (with an integer ``step`` leaf) by jitted chunks of steps. After
each chunk it checks that every loss is finite, logs, and, with a checkpoint path, writes the log to
``train.jsonl`` beside it and a checkpoint (:mod:`contractlearn.checkpoint`) every
``checkpoint_every`` steps and at the end. A rerun whose header carries the same config resumes from
the checkpoint, its log and its elapsed time; one with another config starts over.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ._io import write_text
from .checkpoint import load_checkpoint, read_header, save_checkpoint
from .errors import TrainingDiverged


@dataclasses.dataclass(frozen=True)
class TrainingRun:
    """The final state, the log (one entry per chunk) and the wall time, resumed runs included."""

    state: Any
    log: list[dict[str, float]]
    elapsed_s: float


def inputs_digest(*trees) -> str:
    """A hash of every array in ``trees`` (the initial networks, the model, the data): a training
    checkpoint resumes only the run of the same inputs, not of the same settings on other data."""
    import hashlib

    import equinox as eqx
    import jax

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(eqx.filter(trees, eqx.is_array_like)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def chunk_length(total: int, chunk: int) -> int:
    """The steps per call of :func:`run_training`'s ``run_chunk``: ``total`` split into chunks of one
    length, at most ``chunk`` each (a shorter last chunk would compile the chunk function a second time)."""
    return math.ceil(total / math.ceil(total / max(chunk, 1)))


def run_training(
    state: Any,
    run_chunk: Callable[[Any, int], tuple[Any, dict[str, Any]]],
    *,
    name: str,
    config_json: dict[str, Any],
    total: int,
    chunk: int,
    checkpoint_every: int,
    checkpoint: Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
    stop: Callable[[Any], bool] | None = None,
    diagnostics: Callable[[Any], dict[str, float]] | None = None,
    inputs: tuple = (),
    origin: Any = None,
) -> TrainingRun:
    """Run ``run_chunk(state, n) -> (state, losses)`` until ``total`` steps, or until ``stop(state)``.

    ``diagnostics(state)`` adds figures to each log entry after the finiteness check (they may be
    anything, a rate fraction for example). ``progress(step, total, entry)`` follows every chunk.
    ``total`` is split into chunks of equal length, at most ``chunk`` steps each.
    The checkpoint's kind is ``f"{name}_train"``. It resumes only a run of the same ``config_json``,
    initial ``state`` and ``inputs`` (the model, the data: :func:`inputs_digest`). A run continued in
    several calls passes its first state as ``origin``, so that every call names the same run.
    """
    kind = f"{name}_train"
    config_json = {**config_json, "inputs": inputs_digest(state if origin is None else origin, *inputs)}
    log: list[dict[str, float]] = []
    elapsed_before = 0.0
    if checkpoint is not None:
        checkpoint.parent.mkdir(parents=True, exist_ok=True)
        if checkpoint.with_suffix(".json").exists():
            header = read_header(checkpoint, kind=kind)
            if header.get("config") == config_json:
                state = load_checkpoint(checkpoint, state)
                elapsed_before = float(header.get("elapsed_s", 0.0))
                log = list(header.get("log", []))
    if total > 0:
        chunk = chunk_length(total, chunk)
    t0 = time.perf_counter()
    while _step_of(state) < total and not (stop is not None and stop(state)):
        before = _step_of(state)
        new_state, losses = run_chunk(state, min(chunk, total - before))
        info = {k: float(v) for k, v in losses.items()}
        if not all(np.isfinite(v) for v in info.values()):
            raise TrainingDiverged(f"{name} training diverged between steps {before} and {_step_of(new_state)} "
                                   f"(losses {info}); the last good checkpoint is kept")
        state = new_state
        step = _step_of(state)
        if diagnostics is not None:
            info.update(diagnostics(state))
        log.append({"step": step, **info})
        if checkpoint is not None:
            write_text(checkpoint.parent / "train.jsonl", "".join(json.dumps(e) + "\n" for e in log))
            if step % checkpoint_every < chunk or step >= total:
                save_checkpoint(checkpoint, state, {"kind": kind, "config": config_json, "step": step,
                                                    "elapsed_s": elapsed_before + time.perf_counter() - t0,
                                                    "log": log})
        if progress is not None:
            progress(step, total, info)
    return TrainingRun(state, log, elapsed_before + time.perf_counter() - t0)


def stack_runs(trees):
    """Trees of one structure (one per run, a seed say), their arrays stacked along a new leading axis."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda *leaves: jnp.stack(leaves) if eqx.is_array(leaves[0]) else leaves[0], *trees)


def pad_runs(arrays: list[np.ndarray], dtype) -> tuple[Any, Any]:
    """Per-run arrays of different lengths, zero-padded to the longest and stacked along a new leading
    axis; and the 0/1 weights of the real rows."""
    import jax.numpy as jnp

    longest = max(len(a) for a in arrays)
    padded = [np.concatenate([a, np.zeros((longest - len(a), *a.shape[1:]), a.dtype)]) for a in arrays]
    weights = [np.concatenate([np.ones(len(a)), np.zeros(longest - len(a))]) for a in arrays]
    return jnp.asarray(np.stack(padded), dtype), jnp.asarray(np.stack(weights), dtype)


def _step_of(state) -> int:
    # a batch of runs (seeds) advances in lockstep: its step leaf holds one equal count per run
    return int(np.asarray(state.step).reshape(-1)[0])
