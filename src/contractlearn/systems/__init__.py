"""True systems for experiments, and the base class for your own."""

from .base import AbstractSystem, Box, rk4_step
from .car import Car
from .drone import Drone
from .pendulum import DoublePendulum

BUILTIN_SYSTEMS = {"car": Car, "drone": Drone, "pendulum": DoublePendulum}


def make_system(name: str) -> AbstractSystem:
    """Build a built-in system by name (``car``, ``drone`` or ``pendulum``)."""
    try:
        return BUILTIN_SYSTEMS[name]()
    except KeyError:
        raise ValueError(f"unknown system {name!r}; expected one of {sorted(BUILTIN_SYSTEMS)}") from None


__all__ = ["AbstractSystem", "Box", "Car", "Drone", "DoublePendulum", "rk4_step", "make_system", "BUILTIN_SYSTEMS"]
