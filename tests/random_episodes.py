"""Episodes of a true system under uniformly random inputs: data for tests of the training stages,
which need data but not iLQR's (a compile of iLQR costs a test tens of seconds)."""

import jax
import jax.numpy as jnp
import numpy as np

from contractlearn.data import Dataset


def random_input_episodes(system, episodes: int = 12, steps: int = 40, seed: int = 0) -> Dataset:
    """``episodes`` rollouts of ``system.step`` from X0 under inputs uniform in U."""
    k0, k1 = jax.random.split(jax.random.PRNGKey(seed))
    x = system.initial_box.sample(k0, episodes)
    us = jax.random.uniform(k1, (steps, episodes, system.m), jnp.float64, system.control_box.low,
                            system.control_box.high)
    step = jax.jit(jax.vmap(system.step))
    xs = [x]
    for u in us:
        xs.append(step(xs[-1], u))
    return Dataset.from_episodes(np.asarray(jnp.stack(xs, 1)), np.asarray(jnp.swapaxes(us, 0, 1)),
                                 system_name=system.name)
