"""The common controller interface: every method is evaluated through ``reset`` and ``act``.

A controller is batched: ``reset(x0s [B, n]) -> state`` and ``act(state, xs [B, n]) -> (us [B, m], state)``.
Controllers that are equinox modules run inside ``jax.lax.scan``; others (CQL, through torch) are
stepped from Python.
"""

from __future__ import annotations

import abc
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from .policy import Policy, cast_floats


class AbstractController(eqx.Module):
    """A jittable batched controller."""

    @abc.abstractmethod
    def reset(self, x0s) -> Any:
        """The controller's state for a batch of initial states."""

    @abc.abstractmethod
    def act(self, state, xs) -> tuple[jax.Array, Any]:
        """Controls for a batch of states, and the next controller state."""


class PolicyController(AbstractController):
    """A static state feedback u(x) (contraction policy, ablation).

    The networks train in float32 (about twice as fast here), but a controller runs them in float64 by
    default, the precision of the dynamics it drives: the float32 rounding of a width-128 network is
    about 1e-5 on u, and in float64 the same function is what an exported policy computes
    (:mod:`contractlearn.export`) to 1e-14. ``precision="float32"`` runs them as trained.
    """

    policy: Policy
    precision: str = eqx.field(static=True)

    def __init__(self, policy: Policy, precision: str = "float64"):
        if precision not in ("float32", "float64"):
            raise ValueError(f"precision must be float32 or float64, got {precision!r}")
        self.policy = cast_floats(policy, jnp.dtype(precision))
        self.precision = precision

    def reset(self, x0s):
        return None

    def act(self, state, xs):
        return jax.vmap(self.policy)(xs.astype(self.precision)).astype(xs.dtype), state
