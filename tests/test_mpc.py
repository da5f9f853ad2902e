"""MPC baseline: exact on a linear-quadratic problem, and its inputs always lie in U."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.evaluation import rollout
from contractlearn.mpc import LQRTerminal, MPCConfig, MPCController, WeightTerminal
from contractlearn.systems import Car
from contractlearn.systems.base import Box

from lq import riccati_gains

A = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.9]])
B = np.array([[0.0, 0.0], [0.005, 0.0], [0.1, 0.05]])


def _linear_mpc(horizon, constraint="none", terminal=WeightTerminal(300.0), half_x=(2.0, 1.0, 4.0), half_u=(1e3, 1e3)):
    hx, hu = np.asarray(half_x), np.asarray(half_u)
    model = lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u  # noqa: E731
    cfg = MPCConfig(horizon=horizon, constraint=constraint, max_iter=20, kkt_tol=1e-10, terminal=terminal)
    mpc = MPCController(model, Box(-hx, hx), Box(-hu, hu), jnp.zeros(3), jnp.zeros(2), cfg)
    return mpc, hx, hu, cfg


@pytest.mark.parametrize("strategy", ["vmap", pytest.param("map", marks=pytest.mark.slow)])  # vmap: the default
def test_first_mpc_control_equals_finite_horizon_lqr(strategy):
    horizon = 15
    mpc, hx, hu, cfg = _linear_mpc(horizon)
    mpc = MPCController(mpc.model, mpc.state_box, mpc.control_box, mpc.x_ref, mpc.u_ref,
                        cfg.replace(strategy=strategy, chunk=2))
    assert mpc.config.terminal == WeightTerminal(300.0)
    # The MPC cost q ||x / h_x||^2 + r ||u / h_u||^2 is the LQ cost with diagonal Q, R.
    q = cfg.state_weight * np.diag(1 / hx**2)
    r = cfg.control_weight * np.diag(1 / hu**2)
    qf = cfg.terminal.weight * np.diag(1 / hx**2)
    k0 = riccati_gains(A, B, q, r, qf, horizon)[0]
    x0s = jax.random.uniform(jax.random.PRNGKey(1), (5, 3), minval=-1.0, maxval=1.0, dtype=jnp.float64)
    u, _ = mpc.act(mpc.reset(x0s), x0s)
    np.testing.assert_allclose(np.asarray(u), -np.asarray(x0s) @ k0.T, atol=1e-6, rtol=0)


def test_lqr_terminal_cost_gives_the_infinite_horizon_lqr_law():
    import scipy.linalg

    mpc, hx, hu, cfg = _linear_mpc(3, terminal=LQRTerminal(steps=2000))
    q = cfg.state_weight * np.diag(1 / hx**2)
    r = cfg.control_weight * np.diag(1 / hu**2)
    p = scipy.linalg.solve_discrete_are(A, B, q, r)
    np.testing.assert_allclose(np.asarray(mpc.terminal_matrix), p, rtol=1e-9)
    k = np.linalg.solve(r + B.T @ p @ B, B.T @ p @ A)
    x0s = jnp.array([[0.3, -0.4, 0.8], [-1.0, 0.2, 0.1]])
    u, _ = mpc.act(mpc.reset(x0s), x0s)
    # with the cost-to-go as terminal cost, any horizon gives the stationary LQR gain
    np.testing.assert_allclose(np.asarray(u), -np.asarray(x0s) @ k.T, atol=1e-6, rtol=0)


def test_warm_start_shifts_the_previous_plan():
    mpc, *_ = _linear_mpc(10)
    x0s = jnp.array([[0.5, -0.2, 0.3]])
    state = mpc.reset(x0s)
    _, vs, _, _ = mpc.plan(x0s, state["v"])
    _, new_state = mpc.act(state, x0s)
    np.testing.assert_allclose(np.asarray(new_state["v"][:, :-1]), np.asarray(vs[:, 1:]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(new_state["v"][:, -1]), 0.0)


@pytest.mark.parametrize("constraint", ["squash", "none"])
def test_mpc_inputs_never_leave_u(constraint):
    car = Car()
    # A model that rewards huge inputs: the unconstrained optimum lies far outside U.
    model = lambda x, u: car.step(x, 50.0 * u)  # noqa: E731
    mpc = MPCController.for_system(car, model, MPCConfig(horizon=8, max_iter=4, constraint=constraint))
    lo, hi = np.asarray(car.state_box.low), np.asarray(car.state_box.high)
    x0s = jnp.asarray(lo + (hi - lo) * np.random.default_rng(0).uniform(size=(6, car.n)))
    traj = rollout(car.step, mpc, x0s, 12)
    u = traj.controls
    assert np.isfinite(u).all()
    assert (u >= np.asarray(car.control_box.low)).all() and (u <= np.asarray(car.control_box.high)).all()
