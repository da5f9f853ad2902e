"""True systems for experiments, your own systems, and the base class for them."""

from .base import AbstractSystem, Box, rk4_step
from .car import Car
from .custom import CustomSystem, DataSystem, NoTrueDynamics, SystemSpecError, check_system, define_system, load_system
from .drone import Drone
from .pendulum import DoublePendulum

BUILTIN_SYSTEMS = {"car": Car, "drone": Drone, "pendulum": DoublePendulum}


def make_system(spec: str) -> AbstractSystem:
    """Build a system from a spec: ``car``, ``drone``, ``pendulum``, an import path ``pkg.mod:name``, a file
    ``robots.py:name`` or a system card ``card.json`` (see :mod:`contractlearn.systems.custom`)."""
    return load_system(spec)


__all__ = ["AbstractSystem", "Box", "Car", "CustomSystem", "DataSystem", "DoublePendulum", "Drone", "NoTrueDynamics",
           "SystemSpecError", "check_system", "define_system", "load_system", "make_system", "rk4_step",
           "BUILTIN_SYSTEMS"]
