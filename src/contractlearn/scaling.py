"""The state scaling used wherever states of mixed units are compared: z = (x - c_X) / h_X.

lambda (the radius of the displacement ball), the tracking loss, the metric Theta and the
contraction rate all live in these box-scaled coordinates, where every state ranges over [-1, 1].
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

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
