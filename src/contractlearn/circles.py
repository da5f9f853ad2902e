"""States on a circle logged as (cos, sin): where contraction is impossible, and the coordinates where it is not.

A robot's joint angle is often logged as the pair (cos theta, sin theta). Then cos^2 + sin^2 = 1 holds
along every trajectory, whatever the inputs: the closed loop conserves it. A map that conserves a
non-constant function cannot contract in the ambient coordinates. Two nearby states on different
level sets of it would have to converge, yet each stays on its own level set. (The data only ever
show level 1, but the ball D' of Algorithm 1 samples displacements off the circle, and a metric that
certifies contraction there certifies the impossible.)

So the study runs in the angle instead. :class:`CircleCoordinates` maps an observation ``o`` to a
state ``x`` in which each (cos, sin) pair becomes one angle theta = atan2(sin, cos), placed where the
cos column was, the sin column removed, and the angle listed in ``angle_indices``
(:mod:`contractlearn.angles` wraps it). The policy deployed on the robot takes the robot's
observation: :class:`ObservationPolicy` is u(o) = u(x(o)).

The pairs come from the system card (``circle_pairs: [[cos_index, sin_index], ...]``) or are found
in the data by :func:`detect_circle_pairs`: two columns whose squares sum to 1 in every row.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

#: Largest |cos^2 + sin^2 - 1| over the data for a pair of columns to count as one angle.
TOLERANCE = 1e-3


def detect_circle_pairs(states: np.ndarray, tolerance: float = TOLERANCE) -> tuple[tuple[int, int], ...]:
    """The column pairs (c, s) of ``states`` with |x_c^2 + x_s^2 - 1| <= ``tolerance`` in every row, with
    both columns in [-1, 1] and taking both signs (so a constant pair such as (1, 0) does not count);
    each column in one pair at most, and c before s, taken in column order."""
    x = np.asarray(states, np.float64)
    n = x.shape[1]
    used: set[int] = set()
    pairs = []
    for c in range(n):
        for s in range(c + 1, n):
            if c in used or s in used:
                continue
            if np.max(np.abs(x[:, c] ** 2 + x[:, s] ** 2 - 1.0)) <= tolerance and np.ptp(x[:, c]) > 0.1 \
                    and np.ptp(x[:, s]) > 0.1:
                pairs.append((c, s))
                used |= {c, s}
    return tuple(pairs)


@dataclasses.dataclass(frozen=True)
class CircleCoordinates:
    """Observations with (cos, sin) pairs <-> states with angles (module docstring)."""

    n_obs: int
    pairs: tuple[tuple[int, int], ...]

    def __post_init__(self):
        cols = [i for p in self.pairs for i in p]
        if len(set(cols)) != len(cols) or any(not 0 <= i < self.n_obs for i in cols):
            raise ValueError(f"circle pairs {self.pairs} must name distinct columns among {self.n_obs}")

    @property
    def dropped(self) -> tuple[int, ...]:
        return tuple(sorted(s for _, s in self.pairs))

    @property
    def kept(self) -> tuple[int, ...]:
        """The observation columns that become state coordinates (each pair's cos column holds its angle)."""
        return tuple(i for i in range(self.n_obs) if i not in self.dropped)

    @property
    def n(self) -> int:
        return self.n_obs - len(self.pairs)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """Where each pair's angle sits in the state."""
        return tuple(self.kept.index(c) for c, _ in self.pairs)

    def to_state(self, o):
        """x(o): each pair's angle atan2(sin, cos) where its cos was, its sin column removed (NumPy or JAX)."""
        xp = np if isinstance(o, np.ndarray) else jnp
        cols = []
        sin_of = dict(self.pairs)
        for i in self.kept:
            cols.append(xp.arctan2(o[..., sin_of[i]], o[..., i]) if i in sin_of else o[..., i])
        return xp.stack(cols, axis=-1)

    def to_observation(self, x):
        """o(x), the inverse of :meth:`to_state` (angles back to their (cos, sin))."""
        xp = np if isinstance(x, np.ndarray) else jnp
        sin_of = dict(self.pairs)
        out: list = [None] * self.n_obs
        for k, i in enumerate(self.kept):
            if i in sin_of:
                out[i], out[sin_of[i]] = xp.cos(x[..., k]), xp.sin(x[..., k])
            else:
                out[i] = x[..., k]
        return xp.stack(out, axis=-1)

    def names(self, obs_names: Sequence[str]) -> tuple[str, ...]:
        sin_of = dict(self.pairs)
        return tuple(f"atan2({obs_names[sin_of[i]]}, {obs_names[i]})" if i in sin_of else obs_names[i]
                     for i in self.kept) if obs_names else ()

    def to_json(self) -> dict:
        return {"n_obs": self.n_obs, "pairs": [list(p) for p in self.pairs]}

    @classmethod
    def from_json(cls, doc: dict) -> "CircleCoordinates":
        return cls(int(doc["n_obs"]), tuple((int(c), int(s)) for c, s in doc["pairs"]))

    def explain(self) -> str:
        pairs = ", ".join(f"({c}, {s})" for c, s in self.pairs)
        return (f"state columns {pairs} are (cos, sin) of one angle each: cos^2 + sin^2 = 1 is conserved, so no "
                f"closed loop contracts in those {self.n_obs} coordinates. Training and certification use "
                f"{self.n} coordinates with each pair replaced by its angle atan2(sin, cos) (wrapped, at state "
                f"indices {list(self.angle_indices)}); the policy still takes the {self.n_obs} observations "
                "(contractlearn.circles.ObservationPolicy)")


class ObservationPolicy(eqx.Module):
    """u(o) = policy(x(o)): a policy trained in angle coordinates, deployed on the robot's observations."""

    policy: eqx.Module
    coordinates: CircleCoordinates = eqx.field(static=True)

    def __call__(self, o):
        return self.policy(self.coordinates.to_state(o))



def to_angle_coordinates(dataset, system, pairs) -> tuple[object, object]:
    """``dataset`` and its data-only ``system`` (states: observations) in angle coordinates: each (cos, sin)
    pair in ``pairs`` becomes one wrapped angle (module docstring). Returns ``(dataset, system)``."""
    from .data import Dataset
    from .systems import DataSystem

    coords = CircleCoordinates(system.n, tuple(pairs))
    kept, angles = list(coords.kept), list(coords.angle_indices)
    states, next_states = coords.to_state(dataset.states), coords.to_state(dataset.next_states)
    firsts = np.stack([states[s.start] for s in dataset.episode_slices])

    def allowed_arc(b, angle_low, angle_high):
        """Where the data start, cut to the angles whose (cos, sin) lie in the pair's box: a card's X0 of
        cos in [cos 2.5, 1] means |theta| <= 2.5."""
        theta = np.linspace(-np.pi, np.pi, 20001)
        low, high = np.asarray(b.low, np.float64), np.asarray(b.high, np.float64)
        out_low, out_high = np.array(angle_low, np.float64), np.array(angle_high, np.float64)
        for k, (ci, si) in enumerate(coords.pairs):
            inside = theta[(np.cos(theta) >= low[ci]) & (np.cos(theta) <= high[ci])
                           & (np.sin(theta) >= low[si]) & (np.sin(theta) <= high[si])]
            if inside.size and not (inside[0] <= -np.pi + 1e-3 and inside[-1] >= np.pi - 1e-3):  # an arc, not the circle
                out_low[k], out_high[k] = max(out_low[k], inside[0]), min(out_high[k], inside[-1])
        return out_low, out_high

    def box(b, angle_low, angle_high):
        low, high = np.asarray(b.low, np.float64)[kept], np.asarray(b.high, np.float64)[kept]
        low[angles], high[angles] = angle_low, angle_high
        return {"low": low.tolist(), "high": high.tolist()}

    remap = {old: new for new, old in enumerate(kept)}
    card = system.describe()
    card.update({
        "n": coords.n,
        "state_names": list(coords.names(system.state_names)),
        "state_box": box(system.state_box, -np.pi, np.pi),
        "initial_box": box(system.initial_box, *allowed_arc(system.initial_box, firsts[:, angles].min(0),
                                                            firsts[:, angles].max(0))),
        "x_ref": np.asarray(coords.to_state(np.asarray(system.x_ref, np.float64))).tolist(),
        "angle_indices": sorted({remap[i] for i in system.angle_indices if i in remap} | set(angles)),
        "position_indices": [remap[i] for i in system.position_indices if i in remap],
        "circle_pairs": [], "observation_dim": coords.n_obs, "observation_pairs": [list(p) for p in coords.pairs],
    })
    converted = Dataset(states, dataset.controls, next_states, dataset.episode_ids, system_name=dataset.system_name,
                        info={**dataset.info, "observation": coords.to_json()})
    return converted, DataSystem.from_card(card, "angle coordinates")
