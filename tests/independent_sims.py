"""Robot data from simulators this project did not write: the equations are written out here, in NumPy,
and share no code with contractlearn.systems."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

G, MASS, LENGTH, DT, MAX_TORQUE, MAX_SPEED = 10.0, 1.0, 1.0, 0.05, 4.5, 8.0
#: A weaker actuator: gravity's torque (m g L / 2) sin(theta) exceeds it beyond 19.9 degrees from upright,
#: a third of X0's +-60 degrees, so a start further out cannot be held and must swing away and back.
WEAK_TORQUE = 1.7
#: X0 of the swing-up robot: theta within 60 degrees of upright, omega within +-1 rad/s.
WITHIN, OMEGA0 = np.pi / 3, 1.0


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def pendulum_step(th, om, u, max_torque=MAX_TORQUE):
    """One step of dt: the torque clipped to +-``max_torque``, then semi-implicit Euler (arrays or floats)."""
    u = np.clip(u, -max_torque, max_torque)
    om = np.clip(om + (3 * G / (2 * LENGTH) * np.sin(th) + 3.0 / (MASS * LENGTH**2) * u) * DT, -MAX_SPEED, MAX_SPEED)
    return th + om * DT, om


def holding_angle(max_torque):
    """The largest angle from upright (radians) at which ``max_torque`` balances gravity's torque."""
    return float(np.arcsin(min(1.0, 2.0 * max_torque / (MASS * G * LENGTH))))


def torque_limited_pendulum(episodes=40, steps=200, seed=0, start_angle=2.5, noise=0.3, max_torque=MAX_TORQUE,
                            kd=2.0):
    """A torque-limited pendulum (theta = 0 upright; the equations of the common Pendulum benchmark) under a
    PD-plus-noise law, u = -8 theta - kd omega + noise. The torque limit (4.5) holds the arm still only
    within 64 degrees of upright: about half of the episodes end upright, and the rest swing and spin
    through +-pi for good. Returns a list of (angles, angular velocities, torques) per episode."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        th, om = rng.uniform(-start_angle, start_angle), rng.uniform(-1.0, 1.0)
        ths, oms, us = [th], [om], []
        for _ in range(steps):
            u = float(np.clip(-8.0 * _wrap(th) - kd * om + noise * rng.normal(), -max_torque, max_torque))
            th, om = (float(v) for v in pendulum_step(th, om, u, max_torque))
            ths.append(th)
            oms.append(om)
            us.append(u)
        out.append((np.asarray(ths), np.asarray(oms), np.asarray(us)))
    return out


def swing_up_pendulum(episodes=100, steps=200, seed=0):
    """The swing-up robot's data: :data:`WEAK_TORQUE`, starts in X0 (within 60 degrees, omega within
    +-1) and the PD-plus-noise law with kd 2.5, under which about half of the episodes end upright (in
    the last state, |theta| < 0.1 and |omega| < 0.5); the others fall, or swing without being caught."""
    return torque_limited_pendulum(episodes, steps, seed, start_angle=WITHIN, max_torque=WEAK_TORQUE, kd=2.5)


def swing_up_starts(count=256, seed=1):
    """Evaluation starts (theta, omega) drawn as the data's: uniform in X0, velocities nonzero."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-WITHIN, WITHIN, count), rng.uniform(-OMEGA0, OMEGA0, count)


def stabilised(act, th, om, steps=200, max_torque=WEAK_TORQUE):
    """Which starts ``act(theta, omega) -> torques`` brings upright on the simulator. The success
    criterion: over the last 20 steps (1 s) of ``steps``, the mean of ||(theta wrapped, omega)|| is below
    0.05. Returns a boolean array, one per start."""
    err = []
    for _ in range(steps):
        th, om = pendulum_step(th, om, np.asarray(act(th, om), np.float64), max_torque)
        err.append(np.hypot(_wrap(th), om))
    return np.mean(np.stack(err)[-20:], axis=0) < 0.05


def energy_swing_up(th, om, max_torque=WEAK_TORQUE):
    """A swing-up that needs the equations: pump the energy (I omega^2 / 2 + m g L cos(theta) / 2, I = m L^2
    / 3) to the upright's, and catch with PD within 0.4 rad. What a controller can reach on this robot."""
    w = _wrap(th)
    energy = 0.5 * (MASS * LENGTH**2 / 3) * om**2 + MASS * G * LENGTH / 2 * np.cos(th)
    pump = np.clip(3.0 * (MASS * G * LENGTH / 2 - energy) * om, -max_torque, max_torque)
    catch = -10.0 * w - 3.0 * om
    return np.where((np.abs(w) < 0.4) & (np.abs(catch) <= 1.5 * max_torque), catch, pump)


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
