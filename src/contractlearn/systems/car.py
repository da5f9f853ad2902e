"""The 2D planar car of the paper's Section 6 (kinematic unicycle with acceleration input)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .base import AbstractSystem, Box


class Car(AbstractSystem):
    """``x = [p_x, p_y, theta, v]``, ``u = [a, omega]``, ``x' = [v cos theta, v sin theta, omega, a]``.

    The reference is the origin at rest facing +x. A nonholonomic car cannot be driven to a point by
    a smooth static feedback (Brockett's condition), so the full-state error of any such policy
    plateaus; evaluation reports the position error beside it.

    Boxes (SI units: m, rad, m/s, m/s^2, rad/s):
        X  = [-5, 5]^2 x [-pi, pi] x [-2, 2]
        U  = [-2, 2] x [-1.5, 1.5]
        X0 = [-2, 2]^2 x [-pi/4, pi/4] x [-0.5, 0.5]
    The farthest start (2.8 m away) is reachable in well under T = 10 s at |a| <= 2 m/s^2.

    ``steering_gain`` scales the turn rate the steering input produces (1 nominal; 0.8 in the
    robustness scenario ``steering-0.8``).
    """

    state_box: Box = eqx.field(default_factory=lambda: Box([-5.0, -5.0, -jnp.pi, -2.0], [5.0, 5.0, jnp.pi, 2.0]))
    control_box: Box = eqx.field(default_factory=lambda: Box([-2.0, -1.5], [2.0, 1.5]))
    initial_box: Box = eqx.field(
        default_factory=lambda: Box([-2.0, -2.0, -jnp.pi / 4, -0.5], [2.0, 2.0, jnp.pi / 4, 0.5])
    )
    x_ref: Float[Array, " 4"] = eqx.field(default_factory=lambda: jnp.zeros(4))
    u_ref: Float[Array, " 2"] = eqx.field(default_factory=lambda: jnp.zeros(2))
    dt: float = eqx.field(default=0.1, static=True)
    horizon: int = eqx.field(default=100, static=True)
    steering_gain: float = eqx.field(default=1.0, static=True)

    name: ClassVar[str] = "car"
    state_names: ClassVar[tuple[str, ...]] = ("p_x", "p_y", "theta", "v")
    control_names: ClassVar[tuple[str, ...]] = ("a", "omega")
    angle_indices: ClassVar[tuple[int, ...]] = (2,)
    position_indices: ClassVar[tuple[int, ...]] = (0, 1)
    parameter_shifts: ClassVar = (("steering-0.8", (("steering_gain", 0.8),)),)
    report_note: ClassVar[str] = (
        "The car is nonholonomic: no smooth static feedback drives it to a point (Brockett), so the "
        "full-state error plateaus; the position error is shown beside it. For the same reason no box holding "
        "x_r can be verified to contract: contraction there would make x_r exponentially stable. At x_r the "
        "lateral position's row of the closed loop's Jacobian is e_y whatever the policy, so rho(x_r) >= 1 "
        "in every metric.")

    def vector_field(self, x, u):
        _, _, theta, v = x
        a, omega = u
        return jnp.stack([v * jnp.cos(theta), v * jnp.sin(theta), self.steering_gain * omega, a])
