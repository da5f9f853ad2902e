"""The state scaling used wherever states of mixed units are compared: z = (x - c_X) / h_X.

lambda (the radius of the displacement ball), the tracking loss, the metric Theta and the
contraction rate all live in these box-scaled coordinates, where every state ranges over [-1, 1].
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .angles import difference, wrap_angles
from .dynamics import DTYPE


class StateScaling(eqx.Module):
    center: Float[Array, " n"]
    half_width: Float[Array, " n"]

    @classmethod
    def from_box(cls, box) -> "StateScaling":
        return cls(jnp.asarray(box.center, DTYPE), jnp.asarray(box.half_width, DTYPE))

    def to_scaled(self, x):
        return (x - self.center) / self.half_width

    def from_scaled(self, z):
        return self.center + self.half_width * z

    def displacement_to_scaled(self, dx):
        return dx / self.half_width


def safe_norm(v, axis=-1):
    # the gradient of a plain norm is NaN at 0; the tiny floor changes no reported value
    return jnp.sqrt(jnp.sum(v * v, axis=axis) + 1e-20)


def ball_point(scaling: StateScaling, x, dz, angle_indices=()):
    """x + Delta x for a displacement ``dz`` in scaled units: a point of D', its angles wrapped."""
    return wrap_angles(x + dz * scaling.half_width, angle_indices)


def scaled_error(scaling: StateScaling, x, z_ref, angle_indices=()):
    """||x - x_r|| in scaled units, the short way round for angles (:mod:`.angles`)."""
    if not angle_indices:
        return safe_norm(scaling.to_scaled(x) - z_ref)
    return safe_norm(scaling.displacement_to_scaled(difference(x, scaling.from_scaled(z_ref), angle_indices)))
