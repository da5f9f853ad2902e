"""Perturbation scenarios and the contraction tube: each scenario does what it says, and the tube
bound is met, with equality where the theory says it is tight."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from contractlearn.contraction import rate_from_parts
from contractlearn.controllers import AbstractController
from contractlearn.scenarios import (ActuatorGain, InputDelay, ParameterShift, ProcessNoise, WideStarts,
                                     evaluate_scenario, scenarios_for)
from contractlearn.systems import Car, DoublePendulum, Drone, define_system
from contractlearn.tube import predict_tube, tube_bound, ultimate_bound


class Linear(AbstractController):
    """u = K x, the same for every start."""

    k: jax.Array

    def reset(self, x0s):
        return None

    def act(self, state, xs):
        return xs @ self.k.T, state


def _integrator(n=2, shifts=None):
    # x+ = x + u on the box [-1, 1]^n, so scaled and plain coordinates agree
    box = (-np.ones(n), np.ones(n))
    return define_system("integrator", lambda x, u: x + u, state_box=box, control_box=box, x_ref=np.zeros(n),
                         u_ref=np.zeros(n), initial_box=(-0.5 * np.ones(n), 0.5 * np.ones(n)), discrete=True,
                         horizon=50, parameter_shifts=shifts)


# --- the tube ---------------------------------------------------------------------------------------------

def test_ultimate_bound_is_tight_for_a_constant_disturbance_along_the_slowest_direction():
    a_cl = jnp.diag(jnp.array([0.9, 0.5]))
    theta = jnp.eye(2)
    beta = float(rate_from_parts(theta, theta, a_cl))
    assert beta == pytest.approx(0.9, abs=1e-12)
    delta = 0.03
    e, d = np.zeros(2), np.array([delta, 0.0])
    for _ in range(400):
        e = np.asarray(a_cl) @ e + d
    bound = ultimate_bound(beta, delta)
    assert bound == pytest.approx(0.3)
    assert np.linalg.norm(e) == pytest.approx(bound, rel=0.10)
    assert np.linalg.norm(e) <= bound * (1 + 1e-12)


def test_random_bounded_disturbances_stay_in_the_tube_of_a_non_normal_loop():
    # A = T D T^-1 contracts at rate 0.8 in the constant metric Theta = T^-1, though ||A||_2 > 1
    t = np.array([[1.0, 3.0], [0.0, 1.0]])
    a_cl = t @ np.diag([0.8, -0.5]) @ np.linalg.inv(t)
    theta = np.linalg.inv(t)
    assert np.linalg.norm(a_cl, 2) > 1.0
    beta = float(rate_from_parts(jnp.asarray(theta), jnp.asarray(theta), jnp.asarray(a_cl)))
    assert beta == pytest.approx(0.8, abs=1e-9)
    sv = np.linalg.svd(theta, compute_uv=False)
    rng = np.random.default_rng(0)
    delta, steps = 0.05, 200
    for _ in range(20):
        e = rng.normal(size=2)
        e0, worst = np.linalg.norm(e), 0.0
        bounds = tube_bound(np.arange(steps + 1), e0, beta, delta, sv[0], sv[-1])
        for k in range(1, steps + 1):
            w = rng.normal(size=2)
            e = a_cl @ e + delta * rng.uniform() * w / np.linalg.norm(w)
            worst = max(worst, np.linalg.norm(e) / bounds[k])
        assert worst <= 1.0


def test_predict_tube_on_a_linear_closed_loop_matches_the_measured_error():
    class ConstantMetric(eqx.Module):
        theta: jax.Array

        def __call__(self, x):
            return self.theta

    class LinearPolicy(eqx.Module):
        k: jax.Array

        def __call__(self, x):
            return self.k @ x

    system = _integrator()
    k = -np.diag([0.1, 0.5])  # closed loop diag(0.9, 0.5)
    delta = 0.02
    starts = np.zeros((4, 2))
    disturbance = np.broadcast_to(np.array([delta, 0.0]), (system.horizon * 4, 4, 2)).copy()
    x, states = starts, [starts]
    for w in disturbance:
        x = x + x @ k.T + w
        states.append(x)
    states = np.stack(states, 1)
    theta = np.vstack([0.5 * np.eye(2), 0.1 * np.eye(2)])  # the 2n x n shape of contractlearn's metric
    report = predict_tube(system, LinearPolicy(jnp.asarray(k)), ConstantMetric(jnp.asarray(theta)), states, disturbance)
    assert report.beta == pytest.approx(0.9, abs=1e-9)
    assert report.delta == pytest.approx(delta)
    assert report.sigma_hi == pytest.approx(report.sigma_lo)
    assert report.ultimate_bound == pytest.approx(delta / 0.1)
    assert report.converged_max == pytest.approx(report.ultimate_bound, rel=0.10)
    assert report.within_bound_fraction == 1.0


# --- the scenarios ----------------------------------------------------------------------------------------

def _hover_thrust(drone):
    hover = lambda f: float(drone.vector_field(drone.x_ref.at[6].set(f), jnp.zeros(4))[5])  # noqa: E731
    return brentq(hover, 1.0, 30.0)


def test_drone_mass_shifts_change_the_hover_thrust_by_twenty_percent():
    drone = Drone()
    nominal = _hover_thrust(drone)
    assert nominal == pytest.approx(9.81)
    assert _hover_thrust(ParameterShift(shift="mass+20%").system(drone)) == pytest.approx(1.2 * nominal)
    assert _hover_thrust(ParameterShift(shift="mass-20%").system(drone)) == pytest.approx(0.8 * nominal)
    # the nominal reference is no longer a hover for the heavy drone: it sinks (z down, v_z' > 0)
    assert float(drone.shifted("mass+20%").vector_field(drone.x_ref, jnp.zeros(4))[5]) == pytest.approx(9.81 / 6)


def test_pendulum_and_car_shifts():
    pend = DoublePendulum()
    heavy = pend.shifted("links+10%")
    assert (heavy.m1, heavy.m2, heavy.l1, heavy.l2) == (1.1, 1.1, 1.1, 1.1)
    # gravity torques scale with mass x length
    np.testing.assert_allclose(heavy.gravity_torques(pend.x_ref[:2]), 1.21 * pend.gravity_torques(pend.x_ref[:2]))
    car = Car()
    x, u = jnp.array([0.0, 0.0, 0.3, 1.0]), jnp.array([0.5, 1.0])
    assert float(car.shifted("steering-0.8").vector_field(x, u)[2]) == pytest.approx(0.8)
    with pytest.raises(KeyError, match="declares no parameter shift"):
        car.shifted("mass+20%")


def test_a_custom_system_declares_its_own_parameter_shift():
    system = _integrator(shifts={"sticky": lambda x, u: x + 0.5 * u})
    assert [s.name for s in scenarios_for(system, ("shift",))] == ["shift:sticky"]
    x = jnp.array([0.2, -0.1])
    np.testing.assert_allclose(system.shifted("sticky").step(x, jnp.ones(2)), x + 0.5)


def test_one_step_delay_shifts_the_inputs_by_one_step():
    system = _integrator()
    ctrl = Linear(jnp.asarray(-0.3 * np.eye(2)))
    ev, traj = evaluate_scenario(system, ctrl, InputDelay(), n_starts=8, seed=0)
    computed = traj.states[:, :-1] @ (-0.3 * np.eye(2)).T  # what the policy asked for at each state
    np.testing.assert_allclose(traj.controls[:, 1:], computed[:, :-1], atol=1e-12)
    np.testing.assert_allclose(traj.controls[:, 0], computed[:, 0], atol=1e-12)

    class PythonController:  # stepped from Python, as CQL is
        def reset(self, x0s):
            return None

        def act(self, state, xs):
            return -0.3 * np.asarray(xs), state

    _, traj_py = evaluate_scenario(system, PythonController(), InputDelay(), n_starts=8, seed=0)
    np.testing.assert_allclose(traj_py.states, traj.states, atol=1e-12)


def test_actuator_gain_and_noise_do_what_they_say():
    system = _integrator()
    ctrl = Linear(jnp.asarray(-0.5 * np.eye(2)))
    _, traj = evaluate_scenario(system, ctrl, ActuatorGain(gain=0.8), n_starts=8, seed=0)
    np.testing.assert_allclose(traj.states[:, 1:], traj.states[:, :-1] + 0.8 * traj.controls, atol=1e-12)

    zero = Linear(jnp.zeros((2, 2)))
    noise = ProcessNoise(scale=0.02)
    _, traj = evaluate_scenario(system, zero, noise, n_starts=256, seed=1)
    steps = np.diff(traj.states, axis=1)  # x+ = x + w: the increments are the noise itself
    np.testing.assert_allclose(steps.std(axis=(0, 1)), 0.02 * np.ones(2), rtol=0.03)
    _, again = evaluate_scenario(system, zero, noise, n_starts=256, seed=1)
    np.testing.assert_array_equal(traj.states, again.states)  # seeded


def test_wide_starts_leave_x0_but_stay_in_x():
    drone = Drone()
    x0s = np.asarray(WideStarts().starts(drone, jax.random.PRNGKey(0), 4096))
    x0 = drone.initial_box
    outside = ~np.asarray(x0.contains(jnp.asarray(x0s)))
    assert 0.5 < outside.mean() < 1.0
    assert np.all(np.asarray(drone.state_box.contains(jnp.asarray(x0s))))
    c, h = np.asarray(x0.center), np.asarray(x0.half_width)
    assert np.all(np.abs(x0s - c) <= 2 * h + 1e-12)
    # position starts spread to the widened box, +-6 m clipped to X's +-5 m
    assert x0s[:, 0].max() == pytest.approx(5.0)


def test_scenario_names_are_checked():
    from contractlearn.errors import InputError

    assert [s.name for s in scenarios_for(Drone())] == ["noise", "shift:mass+20%", "shift:mass-20%", "gain", "delay",
                                                        "wide"]
    with pytest.raises(InputError, match="unknown scenario"):
        scenarios_for(Drone(), ("noise", "wind"))
