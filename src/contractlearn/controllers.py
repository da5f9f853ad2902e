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

from .policy import Policy


class AbstractController(eqx.Module):
    """A jittable batched controller."""

    @abc.abstractmethod
    def reset(self, x0s) -> Any:
        """The controller's state for a batch of initial states."""

    @abc.abstractmethod
    def act(self, state, xs) -> tuple[jax.Array, Any]:
        """Controls for a batch of states, and the next controller state."""


class PolicyController(AbstractController):
    """A static state feedback u(x) (contraction policy, ablation)."""

    policy: Policy

    def reset(self, x0s):
        return None

    def act(self, state, xs):
        return jax.vmap(self.policy)(xs.astype(jnp.float32)).astype(xs.dtype), state
