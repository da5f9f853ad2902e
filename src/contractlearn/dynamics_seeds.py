"""A batch of seeds of the learned dynamics, trained together: the seeds a ``vmap`` dimension of
:mod:`contractlearn.dynamics`'s jitted chunk (as :mod:`contractlearn.policy_seeds` is for policies)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .data import Dataset
from .dynamics import (DTYPE, DynamicsConfig, DynamicsReport, LearnedDynamics, _chunk_function, _initial_train_state,
                       _optimizer, _report, _setup)
from .training import pad_runs, run_training, stack_runs


def fit_dynamics_seeds(
    datasets: list[Dataset],
    *,
    angle_indices: tuple[int, ...] = (),
    config: DynamicsConfig = DynamicsConfig(),
    seeds: list[int] | None = None,
    checkpoint_dir: str | Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> list[tuple[LearnedDynamics, DynamicsReport]]:
    """One model per seed, each on its own dataset, trained together: the seeds are a batch dimension
    (``vmap``) of one jitted chunk. Seed ``k`` uses ``config.replace(seed=seeds[k])``. Each stops early
    on its own (a stopped seed is frozen while the others train), so each model is the one that
    :func:`fit_dynamics` gives for its seed alone, to float32 rounding. The batch stops when every seed
    has; the reported training time is the batch's."""
    seeds = list(range(len(datasets))) if seeds is None else list(seeds)
    if len(seeds) != len(datasets) or not seeds:
        raise ValueError(f"need one dataset per seed; got {len(datasets)} datasets and {len(seeds)} seeds")
    setups = [_setup(d, angle_indices, config.replace(seed=s)) for d, s in zip(datasets, seeds)]
    opt = _optimizer(config)
    state = stack_runs([_initial_train_state(model, opt) for _, model, _, _, _ in setups])
    xs, _ = pad_runs([w[0] for _, _, w, _, _ in setups], DTYPE)
    us, _ = pad_runs([w[1] for _, _, w, _, _ in setups], DTYPE)
    vxs, v_weights = pad_runs([v[0] for _, _, _, v, _ in setups], DTYPE)
    vus, _ = pad_runs([v[1] for _, _, _, v, _ in setups], DTYPE)
    n_windows = jnp.asarray([len(w[0]) for _, _, w, _, _ in setups])
    keys = jnp.stack([k for *_, k in setups])
    run_chunk = eqx.filter_jit(eqx.filter_vmap(_chunk_function(config, opt), in_axes=(eqx.if_array(0),) * 8 + (None,)))

    def chunk(st, n):
        st, train_loss, val_loss = run_chunk(st, xs, us, n_windows, vxs, vus, v_weights, keys, n)
        return st, {"train": jnp.mean(train_loss), "val": jnp.mean(val_loss)}

    run = run_training(state, chunk, name="dynamics_seeds", config_json={**config.to_json(), "seeds": seeds},
                       inputs=(xs, us, vxs, vus),
                       total=config.steps, chunk=config.eval_every, checkpoint_every=config.checkpoint_every,
                       checkpoint=Path(checkpoint_dir) / "dynamics_seeds_train" if checkpoint_dir is not None else None,
                       progress=progress, stop=lambda st: bool(np.all(np.asarray(st.stale) >= config.patience)))
    out = []
    for k, (s, (splits, *_)) in enumerate(zip(seeds, setups)):
        pick = lambda a, k=k: a[k] if eqx.is_array(a) else a  # noqa: E731
        best = jax.tree.map(pick, run.state.best_model)
        out.append((best, _report(best, splits, config.replace(seed=s), int(np.asarray(run.state.step)[k]),
                                  int(np.asarray(run.state.best_step)[k]), run.elapsed_s)))
    return out
