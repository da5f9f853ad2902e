"""Gymnasium environments of the true systems (built-in or your own); needs the ``gym`` extra.

``ContractLearnEnv(system)`` steps the system's true dynamics (RK4, zero-order hold):

* action space: ``Box(U)``; actions outside U are clipped onto it, as a robot's actuators would;
* observation: the state x (float64), in an unbounded ``Box`` since a poor controller can leave X;
* ``reset(seed=...)``: x_0 uniform in X0, drawn from the environment's seeded generator;
* reward: ``-||x_{t+1} - x_r||``, the reward the CQL baseline is trained with;
* ``truncated`` at the horizon T / dt; ``terminated`` only if the state stops being finite.

The three built-in systems are registered as ``contractlearn/Car-v0``, ``contractlearn/Drone-v0`` and
``contractlearn/DoublePendulum-v0``; ``gymnasium.make("contractlearn/Custom-v0", system="pkg.mod:arm")``
takes any system spec. :func:`policy_actor` turns a trained policy into a function of the observation.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import numpy as np

from .angles import difference
from .errors import MissingExtra

try:
    import gymnasium
    from gymnasium import spaces
except ImportError:  # pragma: no cover - exercised by the missing-extra test via sys.modules
    gymnasium = None


def _require():
    if gymnasium is None:
        raise MissingExtra("gym", "gymnasium")


class ContractLearnEnv(gymnasium.Env if gymnasium is not None else object):  # type: ignore[misc]
    metadata = {"render_modes": []}

    def __init__(self, system="car", render_mode=None):
        _require()
        from .systems import AbstractSystem, make_system

        self.system = system if isinstance(system, AbstractSystem) else make_system(system)
        if not self.system.has_true_dynamics:
            from .systems import NoTrueDynamics

            raise NoTrueDynamics(f"system {self.system.name!r} has no true dynamics to simulate")
        s = self.system
        self._low_u, self._high_u = np.asarray(s.control_box.low), np.asarray(s.control_box.high)
        self._x_ref = np.asarray(s.x_ref, dtype=np.float64)
        self.action_space = spaces.Box(self._low_u, self._high_u, dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(s.n,), dtype=np.float64)
        self._step = jax.jit(lambda x, u: s.step(x, u))  # the system's arrays become constants
        self.render_mode = render_mode
        self._x: np.ndarray | None = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        box = self.system.initial_box
        self._x = self.np_random.uniform(np.asarray(box.low), np.asarray(box.high)).astype(np.float64)
        self._t = 0
        return self._x.copy(), {}

    def step(self, action):
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        u = np.clip(np.asarray(action, dtype=np.float64).reshape(self.system.m), self._low_u, self._high_u)
        x = np.asarray(self._step(self._x, u), dtype=np.float64)
        self._t += 1
        finite = bool(np.all(np.isfinite(x)))
        reward = -float(np.linalg.norm(difference(x, self._x_ref, self.system.angle_indices))) if finite else -np.inf
        self._x = x if finite else self._x
        return self._x.copy(), reward, not finite, self._t >= self.system.horizon, {"t": self._t * self.system.dt}


def policy_actor(policy):
    """A NumPy function ``obs -> action`` from a trained :class:`~contractlearn.policy.Policy`."""
    from .policy import cast_floats

    policy = cast_floats(policy, jax.numpy.float64)  # as PolicyController runs it
    f = eqx.filter_jit(lambda p, x: p(x))
    return lambda obs: np.asarray(f(policy, np.asarray(obs, dtype=np.float64)), dtype=np.float64)


def register() -> None:
    """Register the environments with Gymnasium (done on import when Gymnasium is installed)."""
    _require()
    for env_id, spec in (("Car-v0", "car"), ("Drone-v0", "drone"), ("DoublePendulum-v0", "pendulum"),
                         ("Custom-v0", None)):
        full = f"contractlearn/{env_id}"
        if full not in gymnasium.registry:
            gymnasium.register(full, entry_point="contractlearn.envs:ContractLearnEnv",
                               kwargs={} if spec is None else {"system": spec})


if gymnasium is not None:
    register()
