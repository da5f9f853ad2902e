"""A batch of seeds of one policy method, trained together: the seeds are a batch dimension (``vmap``)
of the jitted step of :mod:`contractlearn.contraction`, so K seeds cost far less than K runs."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .policy_training import (PolicyConfig, PolicyTrainingResult, _chunk_runner, _initial_state, _optimiser,
                              _step_function)
from .dynamics import DTYPE, LearnedDynamics
from .training import pad_runs, run_training, stack_runs


def train_policies(
    system,
    dynamics: list[LearnedDynamics],
    states: list[np.ndarray],
    config: PolicyConfig = PolicyConfig(),
    seeds: list[int] | None = None,
    *,
    checkpoint_dir: str | Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> list[PolicyTrainingResult]:
    """One policy per seed, each on its own model and data, trained together: the seeds are a batch
    dimension (``vmap``) of one jitted step, so K seeds cost far less than K runs.

    Seed ``k`` starts from the networks and draws of ``config.replace(seed=seeds[k])``; its data are
    padded to the longest and sampled from its own rows only. ``system`` is one system, or one per
    seed (data views that differ in their estimated u_r only). The log holds the losses' mean over
    seeds; each seed's final networks are its own.
    """
    seeds = list(range(len(dynamics))) if seeds is None else list(seeds)
    systems = list(system) if isinstance(system, (list, tuple)) else [system] * len(seeds)
    if not (len(seeds) == len(dynamics) == len(states) == len(systems)) or not seeds:
        raise ValueError(f"need one model and one state array per seed; got {len(seeds)} seeds, {len(dynamics)} "
                         f"models and {len(states)} state arrays")
    system = systems[0]  # the boxes and x_r; each seed's own u_r (its data view) is in its policy
    config = config.resolved(system.dt)
    opt = _optimiser(config)
    starts = [_initial_state(sys_k, config.replace(seed=s), opt) for sys_k, s in zip(systems, seeds)]
    state = stack_runs([s for s, _ in starts])
    kloops = jnp.stack([k for _, k in starts])
    n_data = np.array([len(x) for x in states])
    data, _ = pad_runs([np.asarray(x) for x in states], DTYPE)
    step = eqx.filter_vmap(_step_function(system, config, opt, min(config.batch_size, int(n_data.min()))))
    run_chunk = _chunk_runner(step, (stack_runs(dynamics), data, jnp.asarray(n_data), kloops))
    run = run_training(state, run_chunk, name="policy_seeds",
                       config_json={**config.to_json(), "seeds": seeds},
                       inputs=(stack_runs(dynamics), data, n_data, system.initial_box.low, system.initial_box.high),
                       total=config.steps, chunk=config.log_every,
                       checkpoint_every=config.checkpoint_every,
                       checkpoint=Path(checkpoint_dir) / "policy_seeds_train" if checkpoint_dir is not None else None,
                       progress=progress)
    out = []
    for k, s in enumerate(seeds):
        pick = lambda a, k=k: a[k] if eqx.is_array(a) else a  # noqa: E731
        policy, metric = jax.tree.map(pick, (run.state.policy, run.state.metric))
        out.append(PolicyTrainingResult(policy, metric, run.log, run.elapsed_s, config.replace(seed=s)))
    return out
