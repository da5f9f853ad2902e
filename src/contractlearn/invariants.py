"""Conserved quantities the data show: linear combinations of the state that no transition changes.

If every recorded transition keeps w.x constant, whatever the input, then no input the data contain
moves the state along w, and no closed loop learned from them contracts in that direction: two
states that differ only along w stay that far apart. (cos, sin) pairs, whose conserved quantity
cos^2 + sin^2 is quadratic, are found and removed first (:mod:`contractlearn.circles`); this finds
the linear ones that remain, by the singular values of the increments.
"""

from __future__ import annotations

import numpy as np

from .angles import difference

#: An increment direction counts as absent when its singular value is below this share of the largest.
RELATIVE = 1e-7


def conserved_directions(states, next_states, angle_indices=(), relative: float = RELATIVE) -> list[np.ndarray]:
    """Unit vectors w (in the state's own units) with w . (x_{t+1} - x_t) = 0 on every transition, to
    ``relative`` of the largest increment."""
    x, y = np.asarray(states, np.float64), np.asarray(next_states, np.float64)
    d = np.asarray(difference(y, x, tuple(angle_indices)), np.float64)
    scale = np.std(x, axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    _, s, vt = np.linalg.svd(d / scale, full_matrices=True)
    s = np.concatenate([s, np.zeros(vt.shape[0] - s.size)])
    if s[0] == 0:
        return [np.eye(x.shape[1])[i] for i in range(x.shape[1])]
    out = []
    for k in np.flatnonzero(s < relative * s[0]):
        w = vt[k] / scale  # back to the state's units
        out.append(w / np.linalg.norm(w))
    return out


def explain(directions, state_names=()) -> str:
    names = list(state_names) or [f"x{i}" for i in range(len(directions[0]))]
    terms = ["; ".join(" + ".join(f"{c:.3g} {n}" for c, n in zip(w, names) if abs(c) > 1e-6) for w in directions)]
    return (f"every transition conserves {terms[0]}: no input in the data changes it, so no closed loop learned "
            "from them contracts along it, and rho >= 1 there whatever the metric; train and certify in the "
            "other coordinates, or bring data in which the inputs move it")
