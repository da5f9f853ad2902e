"""A policy-training step as two programs that run at once, one on each CPU core.

The tracking term's rollouts are a chain of small dependent matmuls (64 rows, 40 steps forward and 40
back): a second core barely speeds them up, and XLA's CPU runtime runs one program's loops and the
other terms one after another. Two programs called from two threads do run side by side. So each step
here is the gradient of two parts of the loss, computed at once, then one optimiser update on their sum:

* an objective with a penalty: its tracking term in one program, its penalty (and a teacher's term) in
  the other;
* one without (the ablation, tracking only): the first half of the starts Y in one, the second in the other.

The step is the scanned step's up to float rounding (the gradient of a sum is summed in another order),
and it draws the same batch: both parts draw it from the step's key. BENCHMARKS.md has the times.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp


def part_plan(config) -> tuple[tuple[str, slice | None, float], ...] | None:
    """The two parts ``(part, starts, weight)`` whose weighted sum is ``config``'s loss; ``None`` where the
    step runs as one program: an objective that does not gain by the split (``splits_step``: the rate
    variant), or a loss with no penalty and an odd number of starts."""
    if not config.objective.splits_step:
        return None
    if config.objective.has_penalty:
        return (("tracking", None, 1.0), ("penalty", None, 1.0))
    half = config.n_starts // 2
    if config.n_starts % 2:
        return None
    return (("all", slice(0, half), 0.5), ("all", slice(half, None), 0.5))


def _combine(plan, results) -> tuple[jax.Array, dict[str, jax.Array], object]:
    """The weighted sum of the parts' losses and gradients; each diagnostic the weighted mean over the
    parts that report it (a half's L_tr with the other's; the penalty's L_u alone)."""
    loss = sum(w * r[0][0] for (_, _, w), r in zip(plan, results))
    grads = jax.tree.map(lambda *g: sum(w * gi for (_, _, w), gi in zip(plan, g)), *[r[1] for r in results])
    info: dict[str, jax.Array] = {}
    for key in dict.fromkeys(k for r in results for k in r[0][1]):
        pairs = [(w, r[0][1][key]) for (_, _, w), r in zip(plan, results) if key in r[0][1]]
        info[key] = sum(w * v for w, v in pairs) / sum(w for w, _ in pairs)
    return loss, info, grads


def concurrent_chunk_function(loss_of, apply, plan) -> Callable:
    """``run_chunk(state, n_steps, args)`` as :func:`contractlearn.policy_training._chunk_function`'s,
    but each step's two parts (``plan``) computed at once in two threads; ``loss_of`` and ``apply`` are
    :func:`contractlearn.policy_training._batch_loss`'s and ``_apply`` with the optimiser bound."""
    from .policy_training import _trainable

    def grads_of(part, starts):
        def fn(state, args):
            trainable = _trainable(state.policy, state.metric)
            return eqx.filter_value_and_grad(loss_of, has_aux=True)(trainable, state, *args, part, starts)
        return eqx.filter_jit(fn)

    programs = [grads_of(part, starts) for part, starts, _ in plan]

    @eqx.filter_jit
    def update(state, results):
        loss, info, grads = _combine(plan, results)
        return apply(state, grads), {"loss": loss, **info}

    def run_chunk(state, n_steps: int, args):
        infos = []
        # a pool per chunk, so that no thread outlives the training run that made it
        with ThreadPoolExecutor(1, thread_name_prefix="step-part") as pool:
            for _ in range(n_steps):
                other = pool.submit(lambda s=state: jax.block_until_ready(programs[0](s, args)))
                mine = jax.block_until_ready(programs[1](state, args))
                state, info = update(state, (other.result(), mine))
                infos.append(info)
        return state, jax.tree.map(lambda *v: jnp.mean(jnp.stack(v)), *infos)

    return run_chunk
