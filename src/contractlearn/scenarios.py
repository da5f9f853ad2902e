"""Perturbation scenarios: how each controller fares when the robot is not the system it was trained for.

Every scenario runs on the true dynamics from the same seeded starts as the nominal evaluation, and
is judged against the same x_r and X (:mod:`contractlearn.evaluation`):

* :class:`ProcessNoise`: Gaussian noise added to the state after each step, its standard deviation a
  fraction ``scale`` of X's half-width in each state;
* :class:`ParameterShift`: a named shift that the system declares (:attr:`AbstractSystem.parameter_shifts`),
  a drone 20% heavier say;
* :class:`ActuatorGain`: the robot applies ``gain * u``;
* :class:`InputDelay`: the robot applies the input computed one step earlier (the first step's at
  once);
* :class:`WideStarts`: starts from X0 widened ``factor`` times about its centre, clipped to X (out of
  distribution).

``scenarios_for(system, names)`` builds the list a study runs; ``shift`` stands for every parameter
shift the system declares.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .config import Strategy
from .errors import InputError
from .evaluation import Criterion, Evaluation, Trajectories, evaluate_trajectories, rollout


class Scenario(Strategy):
    """One perturbation (module docstring). Each hook defaults to no change."""

    @property
    def name(self) -> str:
        """The scenario's name in tables and on the command line (its kind, unless it has parameters
        that name it)."""
        return self.kind

    @abc.abstractmethod
    def describe(self, system) -> str:
        """What the scenario does to ``system``, with its size in the system's units."""

    def system(self, system):
        """The system the robot is (the true system, or a shifted one)."""
        return system

    @property
    def input_gain(self) -> float:
        """The robot applies this multiple of the input the controller asks for."""
        return 1.0

    @property
    def input_delay(self) -> bool:
        """Whether the robot applies the input computed one step earlier."""
        return False

    def disturbance(self, system, key, horizon: int, n_starts: int) -> np.ndarray | None:
        """Added to the state after each step, ``[horizon, n_starts, n]``, or None."""
        return None

    def starts(self, system, key, n: int):
        return system.sample_initial(key, n)


@dataclasses.dataclass(frozen=True)
class ProcessNoise(Scenario):
    kind: ClassVar[str] = "noise"
    scale: float = 0.01

    def std(self, system) -> np.ndarray:
        return self.scale * np.asarray(system.state_box.half_width)

    def describe(self, system):
        std = ", ".join(f"{n or i}: {s:.3g}" for i, (n, s) in
                        enumerate(zip(system.state_names or [""] * system.n, self.std(system))))
        return f"Gaussian process noise after each step, std {self.scale:g} of X's half-width ({std})"

    def disturbance(self, system, key, horizon, n_starts):
        noise = jax.random.normal(key, (horizon, n_starts, system.n), jnp.float64)
        return np.asarray(noise) * self.std(system)


@dataclasses.dataclass(frozen=True)
class ParameterShift(Scenario):
    kind: ClassVar[str] = "shift"
    shift: str = ""

    @property
    def name(self) -> str:
        return f"shift:{self.shift}"

    def describe(self, system):
        changes = dict(system.parameter_shifts)[self.shift]
        return f"parameter shift {self.shift}: " + ", ".join(
            f"{k} = {v:g}" if isinstance(v, (int, float)) else f"{k} replaced" for k, v in changes)

    def system(self, system):
        return system.shifted(self.shift)


@dataclasses.dataclass(frozen=True)
class ActuatorGain(Scenario):
    kind: ClassVar[str] = "gain"
    gain: float = 0.8

    def describe(self, system):
        return f"actuator gain {self.gain:g}: the robot applies {self.gain:g} u"

    @property
    def input_gain(self) -> float:
        return self.gain


@dataclasses.dataclass(frozen=True)
class InputDelay(Scenario):
    kind: ClassVar[str] = "delay"

    def describe(self, system):
        return f"one-step input delay ({system.dt:g} s): the robot applies the input computed a step earlier"

    @property
    def input_delay(self) -> bool:
        return True


@dataclasses.dataclass(frozen=True)
class WideStarts(Scenario):
    kind: ClassVar[str] = "wide"
    factor: float = 2.0

    def describe(self, system):
        return f"starts from X0 widened {self.factor:g} times about its centre, clipped to X"

    def starts(self, system, key, n):
        c, h = system.initial_box.center, system.initial_box.half_width * self.factor
        x0s = jax.random.uniform(key, (n, system.n), jnp.float64, c - h, c + h)
        return jnp.clip(x0s, system.state_box.low, system.state_box.high)


#: The scenario names a study accepts; ``shift`` expands to the system's parameter shifts.
SCENARIOS = ("noise", "shift", "gain", "delay", "wide")


def scenarios_for(system, names=SCENARIOS) -> list[Scenario]:
    out: list[Scenario] = []
    for name in names:
        if name not in SCENARIOS:
            raise InputError("scenarios", name, f"unknown scenario; expected names among {list(SCENARIOS)}")
        if name == "shift":
            out += [ParameterShift(shift=s) for s, _ in system.parameter_shifts]
        else:
            out.append({"noise": ProcessNoise, "gain": ActuatorGain, "delay": InputDelay, "wide": WideStarts}[name]())
    return out


def disturbance_of(system, scenario: Scenario, *, n_starts: int, seed: int) -> np.ndarray | None:
    """The disturbance :func:`evaluate_scenario` adds with these arguments."""
    return scenario.disturbance(system, jax.random.fold_in(jax.random.PRNGKey(seed), 1), system.horizon, n_starts)


def evaluate_scenario(system, controller, scenario: Scenario, *, n_starts: int = 256, seed: int = 0,
                      criterion: Criterion = Criterion()) -> tuple[Evaluation, Trajectories]:
    """``controller`` on the robot of ``scenario``, from the nominal evaluation's seeded starts (for
    :class:`WideStarts`, its own starts from the same key), judged against the nominal x_r and X."""
    robot = scenario.system(system)
    x0s = scenario.starts(system, jax.random.PRNGKey(seed), n_starts)
    disturbance = disturbance_of(system, scenario, n_starts=n_starts, seed=seed)
    traj = rollout(robot.step, controller, x0s, system.horizon, disturbance=disturbance, gain=scenario.input_gain,
                   delay=scenario.input_delay)
    return evaluate_trajectories(traj, system.x_ref, system.position_indices, criterion, system.state_box,
                                 system.angle_indices), traj
