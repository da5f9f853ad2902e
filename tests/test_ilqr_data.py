import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import contractlearn  # noqa: F401
from diffilqrax.ilqr import ilqr_solver
from diffilqrax.typs import iLQRParams, ModelDims, System

from contractlearn.data.generate import ILQRDataConfig, generate_dataset
from contractlearn.systems import Car, Drone

from lq import riccati_gains


def test_ilqr_matches_discrete_riccati_on_lq_problem():
    a = np.array([[1.0, 0.1], [0.0, 1.0]])
    b = np.array([[0.005], [0.1]])
    q, r, qf, horizon = np.eye(2), np.array([[0.5]]), 10 * np.eye(2), 30
    model = System(lambda t, x, u, th: x @ q @ x + u @ r @ u, lambda x, th: x @ qf @ x,
                   lambda t, x, u, th: jnp.asarray(a) @ x + jnp.asarray(b) @ u, ModelDims(2, 1, horizon, 0.1))
    x0 = jnp.array([1.0, -0.5])
    (xs, us, _), _, _ = ilqr_solver(model, iLQRParams(x0=x0, theta=None), jnp.zeros((horizon, 1)), kkt_tol=1e-10)
    gains = riccati_gains(a, b, q, r, qf, horizon)
    x = np.asarray(x0)
    for t in range(horizon):
        u = -gains[t] @ x
        np.testing.assert_allclose(np.asarray(us[t]), u, atol=1e-6)
        x = a @ x + b @ u


def test_ilqr_with_the_dare_terminal_cost_applies_the_stationary_lqr_gain():
    """With terminal cost x' P x, P the DARE solution, the finite-horizon optimum is the stationary LQR
    law u_t = -K x_t at every step, K = (R + B'PB)^-1 B'PA: a known answer for the solver we use."""
    a = np.array([[1.0, 0.1], [0.0, 1.0]])
    b = np.array([[0.005], [0.1]])
    q, r, horizon = np.eye(2), np.array([[0.5]]), 25
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    model = System(lambda t, x, u, th: x @ q @ x + u @ r @ u, lambda x, th: x @ jnp.asarray(p) @ x,
                   lambda t, x, u, th: jnp.asarray(a) @ x + jnp.asarray(b) @ u, ModelDims(2, 1, horizon, 0.1))
    x0 = jnp.array([1.0, -0.5])
    (xs, us, _), _, _ = ilqr_solver(model, iLQRParams(x0=x0, theta=None), jnp.zeros((horizon, 1)), kkt_tol=1e-10)
    np.testing.assert_allclose(np.asarray(us), -np.asarray(xs[:-1]) @ k.T, atol=1e-6)


# the car's boxes and reach are also checked in the exploration test below, on its own compile
@pytest.mark.parametrize("make", [pytest.param(Car, marks=pytest.mark.slow), Drone])
def test_generated_data_respect_boxes_and_reach_reference(make):
    for system in (make(),):
        ds = generate_dataset(system, ILQRDataConfig(episodes=6, seed=3))
        report = ds.box_report(system)
        assert report["states"]["outside"] == 0 and report["controls"]["outside"] == 0
        assert ds.info["reached_fraction"] >= 5 / 6
        assert ds.num_episodes == 6 and len(ds) == 6 * system.horizon
        # transitions are those of the true dynamics
        pred = jax.vmap(system.step)(jnp.asarray(ds.states[:50]), jnp.asarray(ds.controls[:50]))
        np.testing.assert_allclose(np.asarray(pred), ds.next_states[:50], atol=1e-9)


def test_exploration_varies_inputs_yet_reaches_reference():
    car = Car()
    cfg = ILQRDataConfig(episodes=4, seed=3, chunk=4)
    plain = generate_dataset(car, cfg.replace(exploration_noise=0.0))
    noisy = generate_dataset(car, cfg.replace(exploration_noise=0.5))
    first = [s.start for s in plain.episode_slices]
    # the same starts, and therefore the same plans
    np.testing.assert_array_equal(plain.states[first], noisy.states[first])
    t_noise = int(cfg.noise_until * car.horizon)
    du = np.abs(plain.controls - noisy.controls).reshape(4, car.horizon, car.m)
    assert du[:, : t_noise // 2].max() > 0.05  # exploration changed the inputs early on
    assert noisy.info["reached_fraction"] >= 0.75  # and the LQR feedback still brings them home
    assert (noisy.box_report(car)["controls"]["outside"] == 0) and (noisy.box_report(car)["states"]["outside"] == 0)


def _escaping_system():
    """x_{t+1} = 1.3 x + 0.1 u with |u| <= 0.1: over 10 steps a start leaves X = [-1, 1] unless
    |x_0| < about 0.1, which few starts in X0 = [-0.9, 0.9] are."""
    from contractlearn.systems import define_system

    return define_system("escaping", lambda x, u: 1.3 * x + 0.1 * u, state_box=([-1.0], [1.0]),
                         control_box=([-0.1], [0.1]), x_ref=[0.0], initial_box=([-0.9], [0.9]), dt=0.1,
                         horizon=10, discrete=True)


def test_data_whose_episodes_mostly_leave_x_stop_below_the_floor_with_what_to_change():
    from contractlearn.data.generate import DataGenerationFailed

    # seed 2 keeps 3 episodes after 5 rounds (29 solves dropped); the default floor is half of the 8
    with pytest.raises(DataGenerationFailed, match=r"kept 3 of the 8 episodes asked for.*29 solves in 5 rounds left "
                                                   r"the state box X.*at least 4 must stay.*Widen X.*--min-kept 0"):
        generate_dataset(_escaping_system(), ILQRDataConfig(episodes=8, seed=2, chunk=2, max_iter=20))


def test_the_report_says_how_many_episodes_were_asked_for_kept_and_dropped():
    from contractlearn.report import _data_text

    text = _data_text({"episodes": 3, "episodes_asked": 8, "episodes_rejected_outside_box": 29,
                       "reached_fraction": 2 / 3, "reach_tolerance": 0.1})
    assert "3 of 8 iLQR episodes asked for kept (29 solves dropped for leaving X)" in text
    assert "66.7% of those kept" in text and "Only 3 of 8" in text
    assert "Only" not in _data_text({"episodes": 8, "episodes_asked": 8, "reached_fraction": 1.0})
