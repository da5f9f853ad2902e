"""Angles: state coordinates on a circle, named by a system's ``angle_indices``.

An angle of pi - 0.01 and one of -pi + 0.01 are 0.02 apart, not 2 pi - 0.02. Every difference of
states the library forms (the model's increment target, its multi-step error, the tracking error
||x - x_r||, a displacement in the ball D', the certificate's distances) goes through
:func:`difference`, which wraps the angle coordinates of x - y into [-pi, pi). The learned model's
next state is wrapped the same way (:func:`wrap_angles`), so its angles stay in [-pi, pi).

Values already in [-pi, pi) pass through unchanged, bit for bit: wrapping changes nothing for data
whose angles never cross +-pi.
"""

from __future__ import annotations

import math
from typing import Sequence

import jax.numpy as jnp
import numpy as np


def _xp(a):
    return np if isinstance(a, (np.ndarray, np.generic, float, int)) else jnp


def wrap(a):
    """``a`` wrapped into [-pi, pi); values already there are returned as they are."""
    xp = _xp(a)
    inside = (a >= -math.pi) & (a < math.pi)
    return xp.where(inside, a, xp.mod(a + math.pi, 2 * math.pi) - math.pi)


def wrap_angles(x, angle_indices: Sequence[int]):
    """``x`` (``[..., n]``) with its angle coordinates wrapped into [-pi, pi)."""
    if not angle_indices:
        return x
    idx = list(angle_indices)
    if _xp(x) is np:
        out = np.array(x, dtype=np.result_type(x, np.float64), copy=True)
        out[..., idx] = wrap(out[..., idx])
        return out
    return x.at[..., jnp.asarray(idx)].set(wrap(x[..., jnp.asarray(idx)]))


def difference(x, y, angle_indices: Sequence[int]):
    """x - y, with the angle coordinates wrapped into [-pi, pi) (the shortest way round the circle)."""
    return wrap_angles(x - y, angle_indices)


def angles_of(model) -> tuple[int, ...]:
    """The angle coordinates of a model (none for a map that declares none)."""
    return tuple(getattr(model, "angle_indices", ()))


def periods_in_scaled_units(angle_indices: Sequence[int], half_widths, extra: int = 0) -> np.ndarray:
    """Per coordinate of a box-scaled vector ``z = (x - c) / h`` (plus ``extra`` non-angle columns, the
    inputs say): 2 pi / h_i for an angle, 0 for the rest."""
    h = np.asarray(half_widths, np.float64)
    period = np.zeros(h.size + extra)
    for i in angle_indices:
        period[i] = 2 * math.pi / h[i]
    return period


def _has_period(period) -> bool:
    return period is not None and bool(np.any(np.asarray(period) > 0))


def periodic(diff, period):
    """``diff`` with each coordinate of positive ``period`` taken the short way round its circle
    (``period`` ``None``: no coordinate)."""
    if not _has_period(period):
        return diff
    xp = _xp(diff)
    period = np.asarray(period, np.float64)
    p = np.where(period > 0, period, 1.0)
    return xp.where(period > 0, diff - p * xp.round(diff / p), diff)


def on_torus(points: np.ndarray, period: np.ndarray | None) -> np.ndarray:
    """``points`` with each coordinate of positive ``period`` taken into [0, period), as scipy's
    periodic KD-tree wants them."""
    if not _has_period(period):
        return points
    period = np.asarray(period, np.float64)
    p = np.where(period > 0, period, 1.0)
    wrapped = np.mod(points, p)
    wrapped = np.where(wrapped >= p, 0.0, wrapped)  # mod of a tiny negative rounds up to the period itself
    return np.where(period > 0, wrapped, points)


def periodic_tree(points: np.ndarray, period: np.ndarray | None):
    """scipy's KD-tree of ``points``, toroidal in the coordinates of positive ``period`` (its
    ``boxsize``; 0 leaves a coordinate open). Query it with :func:`on_torus` points."""
    from scipy.spatial import cKDTree

    if not _has_period(period):
        return cKDTree(points)
    return cKDTree(on_torus(points, period), boxsize=np.asarray(period, np.float64))

