"""A double pendulum of point masses, driven through saturating (tanh) joint actuators."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .base import AbstractSystem, Box

GRAVITY = 9.81


class DoublePendulum(AbstractSystem):
    """``x = [theta1, theta2, theta1', theta2']`` (absolute angles from the downward vertical), ``u`` in R^2.

    Joint torques pass through a saturating actuator, ``torque_i = tau_max tanh(u_i)``. With plain
    torques the system is control-affine although the paper calls it non-affine; the actuator makes
    the input genuinely non-affine (NOTES.md). The shoulder receives ``tau1 - tau2`` and the elbow
    ``tau2``: ``M(q) q'' + h(q, q') = [tau1 - tau2, tau2]``.

    Each 0.1 s sample integrates with four RK4 steps of 25 ms (one step diverges on fast swings).

    The reference holds the arms still at theta = (pi/6, pi/4), which needs gravity-compensating
    torques of about (16.7, 6.9) N m, i.e. u_ref = atanh(torque / tau_max).

    Boxes (rad, rad/s; u dimensionless):
        X  = [-pi, pi]^2 x [-6, 6]^2
        U  = [-2, 2]^2 (torques up to 0.96 tau_max)
        X0 = [-0.5, 1.0] x [-0.5, 1.3] x [-1, 1]^2
    """

    state_box: Box = eqx.field(default_factory=lambda: Box([-jnp.pi, -jnp.pi, -6.0, -6.0], [jnp.pi, jnp.pi, 6.0, 6.0]))
    control_box: Box = eqx.field(default_factory=lambda: Box([-2.0, -2.0], [2.0, 2.0]))
    initial_box: Box = eqx.field(default_factory=lambda: Box([-0.5, -0.5, -1.0, -1.0], [1.0, 1.3, 1.0, 1.0]))
    x_ref: Float[Array, " 4"] = eqx.field(default_factory=lambda: jnp.array([jnp.pi / 6, jnp.pi / 4, 0.0, 0.0]))
    m1: float = eqx.field(default=1.0, static=True)
    m2: float = eqx.field(default=1.0, static=True)
    l1: float = eqx.field(default=1.0, static=True)
    l2: float = eqx.field(default=1.0, static=True)
    tau_max: float = eqx.field(default=25.0, static=True)
    dt: float = eqx.field(default=0.1, static=True)
    horizon: int = eqx.field(default=100, static=True)

    name: ClassVar[str] = "pendulum"
    state_names: ClassVar[tuple[str, ...]] = ("theta1", "theta2", "omega1", "omega2")
    control_names: ClassVar[tuple[str, ...]] = ("u1", "u2")
    angle_indices: ClassVar[tuple[int, ...]] = (0, 1)
    position_indices: ClassVar[tuple[int, ...]] = ()
    #: both masses and both lengths 10% larger (the robustness scenario)
    parameter_shifts: ClassVar = (("links+10%", (("m1", 1.1), ("m2", 1.1), ("l1", 1.1), ("l2", 1.1))),)
    trace_groups: ClassVar[tuple[tuple[str, tuple[int, ...]], ...]] = (
        ("angle (rad)", (0, 1)), ("angular velocity (rad/s)", (2, 3)))
    # A single RK4 step of 0.1 s diverges (NaN) on fast swings from X0; four 25 ms steps do not.
    substeps: ClassVar[int] = 4

    @property
    def u_ref(self) -> Float[Array, " 2"]:
        return jnp.arctanh(self.gravity_torques(self.x_ref[:2]) / self.tau_max)

    def gravity_torques(self, q):
        """Actuator torques (tau1, tau2) that hold the arms still at angles ``q``."""
        h1 = (self.m1 + self.m2) * GRAVITY * self.l1 * jnp.sin(q[0])
        h2 = self.m2 * GRAVITY * self.l2 * jnp.sin(q[1])
        # shoulder sees tau1 - tau2 = h1, elbow sees tau2 = h2
        return jnp.stack([h1 + h2, h2])

    def warm_start_control(self, x):
        # gravity compensation plus joint PD: keeps iLQR's first rollout out of the chaotic regime
        q, dq = x[:2], x[2:]
        err = self.x_ref[:2] - q
        torque = self.gravity_torques(q) + jnp.stack([30.0 * err[0] + 10.0 * err[1], 10.0 * err[1]]) - 8.0 * dq
        return jnp.clip(jnp.arctanh(jnp.clip(torque / self.tau_max, -0.95, 0.95)), self.control_box.low, self.control_box.high)

    def mass_matrix(self, q):
        c = jnp.cos(q[0] - q[1])
        m12 = self.m2 * self.l1 * self.l2 * c
        return jnp.array(
            [[(self.m1 + self.m2) * self.l1**2, m12], [m12, self.m2 * self.l2**2]]
        )

    def energy(self, x):
        """Total mechanical energy (J), conserved when unforced."""
        q, dq = x[:2], x[2:]
        kinetic = 0.5 * dq @ self.mass_matrix(q) @ dq
        potential = -(self.m1 + self.m2) * GRAVITY * self.l1 * jnp.cos(q[0]) - self.m2 * GRAVITY * self.l2 * jnp.cos(q[1])
        return kinetic + potential

    def vector_field(self, x, u):
        q, dq = x[:2], x[2:]
        s = jnp.sin(q[0] - q[1])
        h1 = self.m2 * self.l1 * self.l2 * s * dq[1] ** 2 + (self.m1 + self.m2) * GRAVITY * self.l1 * jnp.sin(q[0])
        h2 = -self.m2 * self.l1 * self.l2 * s * dq[0] ** 2 + self.m2 * GRAVITY * self.l2 * jnp.sin(q[1])
        tau = self.tau_max * jnp.tanh(u)
        rhs = jnp.stack([tau[0] - tau[1], tau[1]]) - jnp.stack([h1, h2])
        # the 2x2 solve written out (Cramer's rule): the same numbers to rounding, and only elementwise
        # operations, which contractlearn.verify can enclose (an LU factorisation it cannot)
        mm = self.mass_matrix(q)
        det = mm[0, 0] * mm[1, 1] - mm[0, 1] * mm[1, 0]
        ddq = jnp.stack([mm[1, 1] * rhs[0] - mm[0, 1] * rhs[1], mm[0, 0] * rhs[1] - mm[1, 0] * rhs[0]]) / det
        return jnp.concatenate([dq, ddq])
