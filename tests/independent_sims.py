"""Robot data from simulators this project did not write: the equations are written out here, in NumPy,
and share no code with contractlearn.systems."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

G, MASS, LENGTH, DT, MAX_TORQUE, MAX_SPEED = 10.0, 1.0, 1.0, 0.05, 4.5, 8.0


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def torque_limited_pendulum(episodes=40, steps=200, seed=0, start_angle=2.5, noise=0.3):
    """A torque-limited pendulum (theta = 0 upright; the equations of the common Pendulum benchmark) under a
    PD-plus-noise law. The torque limit (4.5) holds the arm still only within 64 degrees of upright: about
    half of the episodes end upright, and the rest swing and spin through +-pi for good.
    Returns a list of (angles, angular velocities, torques) per episode."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        th, om = rng.uniform(-start_angle, start_angle), rng.uniform(-1.0, 1.0)
        ths, oms, us = [th], [om], []
        for _ in range(steps):
            u = float(np.clip(-8.0 * _wrap(th) - 2.0 * om + noise * rng.normal(), -MAX_TORQUE, MAX_TORQUE))
            om = float(np.clip(om + (3 * G / (2 * LENGTH) * np.sin(th) + 3.0 / (MASS * LENGTH**2) * u) * DT,
                               -MAX_SPEED, MAX_SPEED))
            th = th + om * DT
            ths.append(th)
            oms.append(om)
            us.append(u)
        out.append((np.asarray(ths), np.asarray(oms), np.asarray(us)))
    return out


def write_pendulum_csv(path: Path, episodes, observation: str = "cos_sin") -> Path:
    """Log episodes of :func:`torque_limited_pendulum` as a CSV: observations (cos, sin, omega), or
    (angle wrapped to [-pi, pi), omega) with ``observation="angle"``."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        names = ["x_cos", "x_sin", "x_omega"] if observation == "cos_sin" else ["x_theta", "x_omega"]
        w.writerow(["episode", "t", *names, "u_torque"])
        for e, (th, om, us) in enumerate(episodes):
            for t in range(len(th)):
                obs = [np.cos(th[t]), np.sin(th[t]), om[t]] if observation == "cos_sin" else [_wrap(th[t]), om[t]]
                w.writerow([e, f"{DT * t:.6f}", *obs, us[t] if t < len(us) else ""])
    return path
