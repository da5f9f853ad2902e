"""The swing-up robot of tests/independent_sims.py: a torque-limited pendulum whose actuator cannot hold
it beyond a third of X0's angle range, its PD-plus-noise data, and its success criterion."""

import numpy as np
import pytest

import independent_sims as sim


def test_the_actuator_holds_the_arm_only_within_a_third_of_x0():
    # holding at theta takes (m g L / 2) sin(theta) of torque: 1.7 = 5 sin(theta) at 19.88 degrees
    assert np.degrees(sim.holding_angle(sim.WEAK_TORQUE)) == pytest.approx(19.88, abs=0.01)
    assert sim.holding_angle(sim.WEAK_TORQUE) <= sim.WITHIN / 3
    # the strong actuator of the other experiments holds every start in X0
    assert sim.holding_angle(sim.MAX_TORQUE) > sim.WITHIN
    # a start at rest just beyond the holding angle falls under the largest torque toward upright
    th, om = np.array([sim.holding_angle(sim.WEAK_TORQUE) + 0.02]), np.zeros(1)
    for _ in range(20):
        th, om = sim.pendulum_step(th, om, -sim.WEAK_TORQUE * np.sign(th), sim.WEAK_TORQUE)
    assert th[0] > sim.holding_angle(sim.WEAK_TORQUE) + 0.02


def test_about_half_of_the_data_episodes_end_upright():
    episodes = sim.swing_up_pendulum(episodes=100)
    up = np.mean([abs(sim._wrap(th[-1])) < 0.1 and abs(om[-1]) < 0.5 for th, om, _ in episodes])
    assert 0.4 <= up <= 0.6
    assert max(np.abs(u).max() for _, _, u in episodes) <= sim.WEAK_TORQUE


def test_holding_is_not_enough_and_a_swing_up_reaches_every_start():
    th, om = sim.swing_up_starts()
    assert np.abs(om).min() < 0.05 < np.abs(om).max()  # nonzero velocities, both signs near +-1
    far = np.abs(th) > np.radians(46)
    # the data's law without its noise, saturated: it holds near upright (within 10 degrees, whatever the
    # start's velocity) and mostly fails far out (6% of the starts beyond 46 degrees)
    pd = sim.stabilised(lambda t, o: np.clip(-8.0 * sim._wrap(t) - 2.5 * o, -1.7, 1.7), th, om)
    assert pd[np.abs(th) < np.radians(10)].all() and pd[far].mean() < 0.5
    # an energy-pumping swing-up that knows the equations stabilises every start within the horizon
    assert sim.stabilised(sim.energy_swing_up, th, om).all()
