"""Control systems: continuous dynamics, RK4 discretisation, boxes and references.

A system is an equinox module (a pytree), so every method below works under ``jit`` and
``vmap``. Subclasses implement only :meth:`AbstractSystem.vector_field`.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray


class Box(eqx.Module):
    """An axis-aligned box ``{x : low <= x <= high}``."""

    low: Float[Array, " d"]
    high: Float[Array, " d"]

    def __init__(self, low, high):
        low = jnp.asarray(low, dtype=jnp.float64)
        high = jnp.asarray(high, dtype=jnp.float64)
        if low.shape != high.shape or low.ndim != 1:
            raise ValueError(f"Box bounds must be 1-D and of equal shape, got {low.shape} and {high.shape}")
        if not bool(jnp.all(high > low)):
            raise ValueError(f"Box needs high > low in every dimension, got low={low}, high={high}")
        self.low = low
        self.high = high

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    @property
    def center(self) -> Float[Array, " d"]:
        return 0.5 * (self.low + self.high)

    @property
    def half_width(self) -> Float[Array, " d"]:
        return 0.5 * (self.high - self.low)

    def contains(self, x: Float[Array, "... d"], tol: float = 0.0) -> jax.Array:
        """Boolean over the leading axes: every coordinate within the box (widened by ``tol``)."""
        return jnp.all((x >= self.low - tol) & (x <= self.high + tol), axis=-1)

    def sample(self, key: PRNGKeyArray, n: int) -> Float[Array, "n d"]:
        return jax.random.uniform(key, (n, self.dim), minval=self.low, maxval=self.high, dtype=self.low.dtype)

    def squash(self, v: Float[Array, "... d"]) -> Float[Array, "... d"]:
        """Smooth map of R^d onto the open box: ``c + h tanh((v - c) / h)`` (the identity near c)."""
        c, h = self.center, self.half_width
        return c + h * jnp.tanh((v - c) / h)

    def unsquash(self, u: Float[Array, "... d"], limit: float = 1.0) -> Float[Array, "... d"]:
        """Inverse of :meth:`squash`. With ``limit < 1`` the point is first pulled inside the fraction
        ``limit`` of the box, so that the result stays finite on the boundary."""
        c, h = self.center, self.half_width
        r = (u - c) / h
        return c + h * jnp.arctanh(jnp.clip(r, -limit, limit) if limit < 1.0 else r)

    def to_json(self) -> dict:
        return {"low": np.asarray(self.low).tolist(), "high": np.asarray(self.high).tolist()}


def rk4_step(f, x, u, dt):
    """One classical Runge-Kutta step of ``x' = f(x, u)`` with ``u`` held constant (zero-order hold)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@eqx.filter_jit
def _jit_step(system, x, u):
    return system._step(x, u)


class AbstractSystem(eqx.Module):
    """A control system ``x' = f(x, u)`` sampled with zero-order hold and RK4 at ``dt``.

    Attributes:
        state_box: the state set X.
        control_box: the control set U.
        initial_box: the set X0 ⊂ X from which evaluation starts are drawn.
        x_ref: the reference state x_r.
        u_ref: the equilibrium input, ``f(x_r, u_ref) = 0`` (a field or a property of each system).
        dt: sampling time in seconds.
        horizon: number of steps in an episode (T / dt).
    """

    state_box: eqx.AbstractVar[Box]
    control_box: eqx.AbstractVar[Box]
    initial_box: eqx.AbstractVar[Box]
    x_ref: eqx.AbstractVar[Float[Array, " n"]]
    dt: eqx.AbstractVar[float]
    horizon: eqx.AbstractVar[int]

    name: ClassVar[str] = "system"
    state_names: ClassVar[tuple[str, ...]] = ()
    control_names: ClassVar[tuple[str, ...]] = ()
    #: Indices of states that are angles; models embed them as (sin, cos).
    angle_indices: ClassVar[tuple[int, ...]] = ()
    #: Indices of the position states, reported beside the full-state error.
    position_indices: ClassVar[tuple[int, ...]] = ()
    #: Per-state weights of the data generator's iLQR cost (SI units); empty means all ones.
    cost_weights: ClassVar[tuple[float, ...]] = ()
    #: False for a system known only from data (dataset-only mode): ``step`` is then unavailable.
    has_true_dynamics: ClassVar[bool] = True
    #: The report's trace figure (paper Fig. 4): rows of (axis label, state indices), drawn for two
    #: starts under the contraction policy on the learned model and the true dynamics; empty for none.
    trace_groups: ClassVar[tuple[tuple[str, tuple[int, ...]], ...]] = ()
    #: What the report should say about this system's results (a known limit of static feedback, say).
    report_note: ClassVar[str] = ""

    @abc.abstractmethod
    def vector_field(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        """Continuous-time dynamics ``x' = f(x, u)``."""

    @property
    def n(self) -> int:
        return self.state_box.dim

    @property
    def m(self) -> int:
        return self.control_box.dim

    #: RK4 steps per sample; the double pendulum needs several for stability at fast swings.
    substeps: ClassVar[int] = 1
    #: Named parameter shifts for the robustness scenarios (:mod:`contractlearn.scenarios`):
    #: ``(name, ((field, value), ...))`` pairs; :meth:`shifted` replaces those fields.
    parameter_shifts: ClassVar[tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]] = ()

    def step(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        """The discrete-time true dynamics ``x_{t+1} = f_d(x_t, u_t)`` (RK4, zero-order hold)."""
        # one jitted call, traced once however often a solver or rollout calls and differentiates it
        return _jit_step(self, x, u)

    def _step(self, x, u):
        h = self.dt / self.substeps
        if self.substeps == 1:
            return rk4_step(self.vector_field, x, u, h)
        # a loop, not unrolled code: with the four substeps unrolled, the pendulum's iLQR data solve
        # took 37 s to trace and compile, against 13 s now
        return jax.lax.scan(lambda x, _: (rk4_step(self.vector_field, x, u, h), None), x, None,
                            length=self.substeps)[0]

    def shifted(self, name: str) -> "AbstractSystem":
        """The system under its parameter shift ``name`` (the robot with, say, a 20% heavier frame)."""
        shifts = dict(self.parameter_shifts)
        if name not in shifts:
            raise KeyError(f"system {self.name!r} declares no parameter shift {name!r}; it declares {sorted(shifts)}")
        return dataclasses.replace(self, **dict(shifts[name]))

    def sample_initial(self, key: PRNGKeyArray, n: int) -> Float[Array, "n n_x"]:
        """``n`` initial states drawn uniformly from X0 (seeded by ``key``)."""
        return self.initial_box.sample(key, n)

    def clip_control(self, u: Float[Array, "... m"]) -> Float[Array, "... m"]:
        return jnp.clip(u, self.control_box.low, self.control_box.high)

    def squash_control(self, v: Float[Array, "... m"]) -> Float[Array, "... m"]:
        """Smooth map of R^m onto the open box U (:meth:`Box.squash`)."""
        return self.control_box.squash(v)

    def warm_start_control(self, x: Float[Array, " n"]) -> Float[Array, " m"]:
        """A crude feedback whose rollout seeds the data generator's iLQR (default: u_ref)."""
        return self.u_ref

    def unsquash_control(self, u: Float[Array, "... m"]) -> Float[Array, "... m"]:
        """Inverse of :meth:`squash_control` on the open box U."""
        return self.control_box.unsquash(u)

    def describe(self) -> dict:
        """A JSON-serialisable card of the system."""
        return {
            "name": self.name,
            "n": self.n,
            "m": self.m,
            "dt": float(self.dt),
            "horizon": int(self.horizon),
            "state_names": list(self.state_names),
            "control_names": list(self.control_names),
            "state_box": self.state_box.to_json(),
            "control_box": self.control_box.to_json(),
            "initial_box": self.initial_box.to_json(),
            "x_ref": np.asarray(self.x_ref).tolist(),
            "u_ref": np.asarray(self.u_ref).tolist(),
            "angle_indices": list(self.angle_indices),
            "position_indices": list(self.position_indices),
            "has_true_dynamics": bool(self.has_true_dynamics),
        }
