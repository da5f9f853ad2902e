"""The 3D drone of the paper's Section 6, after Sun, Jha and Fan (2020, "C3M"), with the thrust term restored."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .base import AbstractSystem, Box

GRAVITY = 9.81


def _hover(p_ref=(0.0, 0.0, 0.0)):
    return jnp.array([*p_ref, 0.0, 0.0, 0.0, GRAVITY, 0.0, 0.0, 0.0])


class Drone(AbstractSystem):
    """``x = [p(3), v(3), F, phi, theta, psi]``, ``u = [F', phi', theta', psi']`` (z axis down).

    ``p' = v``, ``v' = [-F sin theta, F cos theta sin phi, g - F cos theta cos phi]``, and F and the
    three Euler angles are integrators of the four inputs. The paper drops F from v_z' and lists
    three inputs; both are errata (NOTES.md). psi does not enter the translational dynamics.

    F is the thrust per unit of the nominal mass. ``mass_ratio`` is the actual mass over the nominal
    one, so the acceleration that F produces is F / mass_ratio, and hover needs F = mass_ratio g (the
    robustness scenarios' mass shifts, +-20%).

    Boxes (m, m/s, m/s^2 for the normalised thrust F, rad; inputs per second):
        X  = [-5, 5]^3 x [-3, 3]^3 x [0.5 g, 2 g] x [-pi/3, pi/3]^2 x [-pi, pi]
        U  = [-5, 5] x [-2, 2]^3
        X0 = [-3, 3]^3 x [-1, 1]^3 x [g - 2, g + 2] x [-0.3, 0.3]^3
    The reference is hover at the origin: v = 0, F = g, angles 0.
    """

    state_box: Box = eqx.field(
        default_factory=lambda: Box(
            [-5.0, -5.0, -5.0, -3.0, -3.0, -3.0, 0.5 * GRAVITY, -jnp.pi / 3, -jnp.pi / 3, -jnp.pi],
            [5.0, 5.0, 5.0, 3.0, 3.0, 3.0, 2.0 * GRAVITY, jnp.pi / 3, jnp.pi / 3, jnp.pi],
        )
    )
    control_box: Box = eqx.field(default_factory=lambda: Box([-5.0, -2.0, -2.0, -2.0], [5.0, 2.0, 2.0, 2.0]))
    initial_box: Box = eqx.field(
        default_factory=lambda: Box(
            [-3.0, -3.0, -3.0, -1.0, -1.0, -1.0, GRAVITY - 2.0, -0.3, -0.3, -0.3],
            [3.0, 3.0, 3.0, 1.0, 1.0, 1.0, GRAVITY + 2.0, 0.3, 0.3, 0.3],
        )
    )
    x_ref: Float[Array, " 10"] = eqx.field(default_factory=_hover)
    u_ref: Float[Array, " 4"] = eqx.field(default_factory=lambda: jnp.zeros(4))
    dt: float = eqx.field(default=0.1, static=True)
    horizon: int = eqx.field(default=100, static=True)
    mass_ratio: float = eqx.field(default=1.0, static=True)

    name: ClassVar[str] = "drone"
    state_names: ClassVar[tuple[str, ...]] = ("p_x", "p_y", "p_z", "v_x", "v_y", "v_z", "F", "phi", "theta", "psi")
    control_names: ClassVar[tuple[str, ...]] = ("F_dot", "phi_dot", "theta_dot", "psi_dot")
    angle_indices: ClassVar[tuple[int, ...]] = (7, 8, 9)
    position_indices: ClassVar[tuple[int, ...]] = (0, 1, 2)
    cost_weights: ClassVar[tuple[float, ...]] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 1.0, 1.0, 1.0)
    parameter_shifts: ClassVar = (("mass+20%", (("mass_ratio", 1.2),)), ("mass-20%", (("mass_ratio", 0.8),)))

    def vector_field(self, x, u):
        v = x[3:6]
        force, phi, theta = x[6] / self.mass_ratio, x[7], x[8]
        acc = jnp.stack(
            [
                -force * jnp.sin(theta),
                force * jnp.cos(theta) * jnp.sin(phi),
                GRAVITY - force * jnp.cos(theta) * jnp.cos(phi),
            ]
        )
        return jnp.concatenate([v, acc, u])
