"""Finite-horizon discrete LQR by the backward Riccati recursion: the known answer for iLQR and MPC tests."""

import numpy as np


def riccati_gains(a, b, q, r, qf, horizon):
    """Gains K_0..K_{H-1} of u_t = -K_t x_t minimising sum x'Qx + u'Ru + x_H' Qf x_H."""
    p = qf
    gains = []
    for _ in range(horizon):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
        gains.append(k)
    return gains[::-1]
