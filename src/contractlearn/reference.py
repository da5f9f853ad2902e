"""The reference x_r of dataset-only mode: inferred from where the episodes end, and checked.

A data set with no card says nothing of x_r. The mean final state is no answer: when half of the
episodes end upright and the rest swing, that mean is no state of the system at all (for a pendulum
logged as (cos, sin, omega) it lies inside the unit circle). So x_r is taken where the most episodes
end: the densest cluster of final states, in box-scaled units (every state ranges over [-1, 1] in its
data box). Then it is checked, with numbers a user can judge:

- the distance from x_r to the nearest state of the data (a reference the data never visit cannot be
  learned from them);
- how many episodes end within ``radius`` of x_r (a reference the data never reach is no target they
  demonstrate);
- after the dynamics are fitted, the learned model's residual ||f'(x_r, u_r') - x_r||
  (:mod:`contractlearn.equilibrium`, in the report).

A check that fails stops dataset-only mode with an error naming the card's fields, unless the user
accepts the reference (``reproduce --accept-reference``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

#: Box-scaled radius of "near" (2.5% of each state's range in the data).
RADIUS = 0.05
#: The least share of episodes that must end near x_r (and never fewer than two).
MIN_SHARE = 0.1


@dataclasses.dataclass(frozen=True)
class ReferenceCheck:
    """An inferred reference and what the data say of it (distances in box-scaled units)."""

    x_ref: tuple[float, ...]
    u_ref: tuple[float, ...]
    radius: float
    #: Distance from x_r to the nearest state (x_t or x_{t+1}) of the data.
    nearest_data_distance: float
    #: Episodes whose final state lies within ``radius`` of x_r, of ``episodes``.
    episodes_near: int
    episodes: int

    @property
    def needed(self) -> int:
        return max(2, math.ceil(MIN_SHARE * self.episodes))

    @property
    def passed(self) -> bool:
        return self.nearest_data_distance <= self.radius and self.episodes_near >= self.needed

    def text(self) -> str:
        vec = "[" + ", ".join(f"{v:.4g}" for v in self.x_ref) + "]"
        return (f"x_r = {vec} (the densest cluster of final states); nearest data state at box-scaled distance "
                f"{self.nearest_data_distance:.3g}; {self.episodes_near} of {self.episodes} episodes end within "
                f"{self.radius:g} of it (at least {self.needed} needed)")

    def to_json(self) -> dict[str, Any]:
        return {**{k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()},
                "passed": self.passed}


@dataclasses.dataclass(frozen=True)
class _Ends:
    """What both checks read of a data set: its box scaling, a tree of its states, and where episodes end."""

    center: np.ndarray
    half: np.ndarray
    states: cKDTree
    finals: np.ndarray
    last_u: np.ndarray

    @classmethod
    def of(cls, dataset) -> "_Ends":
        states = np.concatenate([dataset.states, dataset.next_states])
        lo, hi = states.min(0), states.max(0)
        center, half = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1e-9)
        episodes = list(dataset.episodes())
        return cls(center, half, cKDTree((states - center) / half), np.stack([x[-1] for x, _ in episodes]),
                   np.stack([u[-1] for _, u in episodes]))

    def scale(self, x):
        return (np.asarray(x, np.float64) - self.center) / self.half


def check_reference(dataset, x_ref, u_ref, radius: float = RADIUS, *, _ends: _Ends | None = None) -> ReferenceCheck:
    """What the data say of the reference ``x_ref`` (see the module docstring)."""
    ends = _ends or _Ends.of(dataset)
    z_ref = ends.scale(x_ref)
    nearest = float(ends.states.query(z_ref)[0])
    near = int(np.sum(np.linalg.norm(ends.scale(ends.finals) - z_ref, axis=1) <= radius))
    return ReferenceCheck(tuple(float(v) for v in np.asarray(x_ref)), tuple(float(v) for v in np.asarray(u_ref)),
                          float(radius), nearest, near, len(ends.finals))


def infer_reference(dataset, radius: float = RADIUS) -> ReferenceCheck:
    """x_r as the mean of the densest cluster of final states, u_r as the mean final input there, checked."""
    ends = _Ends.of(dataset)
    z = ends.scale(ends.finals)
    tree = cKDTree(z)
    counts = np.array([len(c) for c in tree.query_ball_point(z, radius)])
    best = int(np.argmax(counts))  # the first of equals: deterministic
    members = np.asarray(tree.query_ball_point(z[best], radius), dtype=int)
    return check_reference(dataset, ends.finals[members].mean(0), ends.last_u[members].mean(0), radius, _ends=ends)
