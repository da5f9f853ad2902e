"""The floating-point operations of a jitted function, loops counted in full.

XLA's cost analysis counts a while loop's body once, whatever its trip count: a ``lax.scan`` of 40
matmuls reports the FLOPs of one. A training step's tracking rollout (a scan over k steps) and its
chunked rates (``lax.map``) were undercounted that way, by a factor of k for the rollout. Here every
``lax.scan`` (``lax.map`` is one) is unrolled while the function is lowered for counting, so that each
iteration appears in the program; the compiled program that runs is unchanged.
"""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def unrolled_loops():
    """``jax.lax.scan`` and ``jax.lax.map`` fully unrolled inside the block (for counting only)."""
    import jax
    from jax._src.lax.control_flow import loops

    scan = loops.scan

    def unrolled(*args, **kwargs):
        kwargs["unroll"] = True
        return scan(*args, **kwargs)

    loops.scan, jax.lax.scan = unrolled, unrolled
    try:
        yield
    finally:
        loops.scan, jax.lax.scan = scan, scan


def flops(fn, *args) -> float:
    """FLOPs of one call of ``fn(*args)`` (``fn`` not jitted), jitted with every loop iteration counted."""
    import equinox as eqx

    with unrolled_loops():  # filter_jit: arguments may hold static leaves (modules, Python numbers)
        compiled = eqx.filter_jit(fn).lower(*args).compile().compiled
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan")))
