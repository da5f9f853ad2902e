"""What carries a learned-loop guarantee to the true system (contractlearn.verify.transfer): a linear robot
whose model is wrong by a known linear map and offset, so every estimate has a known answer."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

import contractlearn  # noqa: F401  (float64 on)
from contractlearn.systems.base import Box
from contractlearn.verify import Basin, ClosedLoop, ModelErrorData, transfer_terms

A = np.array([[0.6, 0.2], [-0.1, 0.5]])
B = np.array([[0.1], [0.3]])
K = np.array([[-0.5, -0.4]])             # u = K x
E_A = np.array([[0.002, 0.0], [0.01, 0.004]])  # the model's error: A' = A - E_A, B' = B - E_B, offset -c
E_B = np.array([[0.0], [0.01]])
C = np.array([0.003, -0.004])


def _robot():
    """Boxes of half-width 1 about 0, so box-scaled coordinates are the system's own."""
    return types.SimpleNamespace(state_box=Box(low=jnp.array([-1.0, -1.0]), high=jnp.array([1.0, 1.0])),
                                 control_box=Box(low=jnp.array([-1.0]), high=jnp.array([1.0])))


def _setting(radius=0.3, points=4000):
    a_m, b_m = A - E_A, B - E_B
    a_cl = a_m + b_m @ K                        # the learned closed loop: g'(z) = A'_cl z + C
    z_star = np.linalg.solve(np.eye(2) - a_cl, C)
    p_mat = solve_discrete_lyapunov(a_cl.T, np.eye(2))  # A'^T P A' - P = -I: contracting in P
    lt = np.linalg.cholesky(p_mat).T
    theta = np.concatenate([np.linalg.cholesky(p_mat - 0.01 * np.eye(2)).T, 0.1 * np.eye(2)])
    np.testing.assert_allclose(theta.T @ theta, p_mat, atol=1e-12)
    beta = np.linalg.norm(lt @ a_cl @ np.linalg.inv(lt), 2)  # rho of the learned loop, everywhere
    assert beta < 1
    loop = ClosedLoop(lambda z: jnp.asarray(a_cl) @ z + jnp.asarray(C), lambda z: jnp.asarray(theta) + 0.0 * z[0], 2)
    basin = Basin(rate=float(beta), metric_low=1.0, metric_high=1.0, centre=z_star.tolist(), centre_offset=0.0,
                  step_at_centre=0.0, fixed_point_within=0.0, radius=radius, box_fraction=0.0, volume_fraction=0.0,
                  contains_region=False)
    rng = np.random.default_rng(0)
    xs = rng.uniform(-0.4, 0.4, (points, 2))
    us = rng.uniform(-1.0, 1.0, (points, 1))
    data = ModelErrorData.of(_robot(), lambda x, u: jnp.asarray(a_m) @ x + jnp.asarray(b_m) @ u + jnp.asarray(C), xs, us,
                             xs @ A.T + us @ B.T)
    return loop, basin, lt, data, (xs, us, a_cl, z_star, beta)


def test_the_estimates_recover_the_known_model_error_and_policy_gain():
    loop, basin, lt, data, (xs, us, a_cl, z_star, beta) = _setting()
    out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True)
    assert out.set_radius == pytest.approx(basin.radius)  # a = b, D = 0: R_p = r
    assert out.lipschitz_u == pytest.approx(np.linalg.norm(K, 2), rel=1e-9)
    assert out.lipschitz_metric == 0.0
    # the residual next - f'(x, u) = E_A x + E_B u - C, by hand, at the data in the ball
    inside = np.linalg.norm((xs - z_star) @ lt.T, axis=1) <= basin.radius
    assert out.data_points == int(inside.sum()) > 100
    by_hand = np.linalg.norm(xs[inside] @ E_A.T + us[inside] @ E_B.T - C, axis=1).max()
    assert out.e_max == pytest.approx(by_hand, rel=1e-12)
    # L_{f-f'} is ||[E_A E_B]||: the sampled maximum is a lower bound, and close on data this dense
    exact_l = np.linalg.norm(np.concatenate([E_A, E_B], axis=1), 2)
    sampled = out.lipschitz_model_error["sampled"]
    assert 0.95 * exact_l <= sampled <= exact_l * (1 + 1e-4)
    assert out.lipschitz_model_error["evt"] >= sampled
    # statement 1's arithmetic, and its conclusion: the true loop's exact rho (the same everywhere) is below it
    kappa = np.linalg.norm(lt, 2) * np.linalg.norm(np.linalg.inv(lt), 2)
    for kind in ("sampled", "evt"):
        lip = out.lipschitz_model_error[kind]
        assert out.rate_true[kind] == pytest.approx(beta + kappa * lip * (1 + out.lipschitz_u), rel=1e-12)
    rho_true = np.linalg.norm(lt @ (A + B @ K) @ np.linalg.inv(lt), 2)
    assert rho_true <= out.rate_true["sampled"] and out.rate_true["sampled"] > beta


def test_true_trajectories_from_the_reported_starts_end_where_the_tube_says():
    """The true loop's fixed point is 0, the learned loop's z* != 0: true trajectories from the E-ball of the
    reported radius about z* stay within R_p of it and end within the reported ultimate radius, which must
    therefore reach as far as 0."""
    loop, basin, lt, data, (_, _, _, z_star, _) = _setting()
    out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True)
    # Lemma 1 at the sampled states bounds the true error there: d(z) = (E_A + E_B K) z - C
    # (its norm is convex, so its largest over the ball is on the edge: z* + L^-T v, |v| = R_p)
    t = np.linspace(0, 2 * np.pi, 721)
    edge = z_star + basin.radius * np.stack([np.cos(t), np.sin(t)], axis=1) @ np.linalg.inv(lt).T
    d_sup = np.max(np.linalg.norm(edge @ (E_A + E_B @ K).T - C, axis=1))
    assert out.epsilon["sampled"] >= 0.99 * d_sup
    start_r, ultimate = out.starts_radius["evt"], out.ultimate_radius["evt"]
    assert 0 < start_r < basin.radius
    dist0 = np.linalg.norm(lt @ (np.zeros(2) - z_star))
    assert ultimate >= dist0  # it must hold the true fixed point
    rng = np.random.default_rng(1)
    v = rng.normal(size=(2000, 2))
    v *= start_r / np.linalg.norm(v, axis=1, keepdims=True)   # on the edge of the starts' ball
    x = z_star + v @ np.linalg.inv(lt).T
    a_true = A + B @ K
    for _ in range(300):
        x = x @ a_true.T
        assert np.all(np.linalg.norm((x - z_star) @ lt.T, axis=1) <= out.set_radius * (1 + 1e-9))
    assert np.all(np.linalg.norm((x - z_star) @ lt.T, axis=1) <= ultimate)
    assert "stay in the verified set" in out.verdict


def test_a_model_too_wrong_for_the_ball_says_so():
    """An offset 30 times larger: its fixed-point shift alone exceeds the ball, so the tube holds no start."""
    global C
    saved, C = C, 30 * C
    try:
        loop, basin, lt, data, _ = _setting()
        out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True)
    finally:
        C = saved
    assert out.starts_radius["sampled"] < 0 and out.starts_radius["evt"] < 0
    assert "too large for the ball" in out.verdict
    # what stops it: epsilon, by the factor printed
    st = out.stops["evt"]
    assert st["times"] > 1 and f"({st['times']:.3g} times)" in out.verdict
    assert "What stops it (evt): the tube needs epsilon below" in out.verdict


def test_the_epsilon_the_tube_needs_is_the_one_that_closes_it():
    """Statement 2 holds starts exactly when epsilon < (r - D) (1 - beta) / ||L^T||: the shortfall's
    arithmetic by hand, its split of epsilon into residual and distance terms, and its sign against the
    tube's own radius of starts, for the model that closes and for one with an error 4 times larger."""
    global C
    for scale in (1.0, 4.0):
        saved, C = C, scale * C
        try:
            loop, basin, lt, data, _ = _setting()
            out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True)
        finally:
            C = saved
        for kind in ("sampled", "evt"):
            st = out.stops[kind]
            needed = (basin.radius - basin.fixed_point_within) * (1 - basin.rate) / np.linalg.norm(lt, 2)
            assert st["epsilon_needed"] == pytest.approx(needed, rel=1e-12)
            assert st["from_residual"] + st["from_distance"] == pytest.approx(out.epsilon[kind], rel=1e-12)
            assert (st["times"] < 1) == (out.starts_radius[kind] > 0)
            assert st["rate_room"] == pytest.approx(1 - basin.rate)
        assert ("What stops it" in out.verdict) == (out.starts_radius["evt"] <= 0 or out.rate_true["evt"] >= 1)


def test_too_few_data_in_the_ball_are_not_estimated():
    loop, basin, lt, data, _ = _setting()
    far = ModelErrorData(data.inputs + 5.0, data.residuals, data.period)
    out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, far, basin, lt, constant_metric=True)
    assert out.data_points == 0 and out.rate_true == {"sampled": None, "evt": None, "conformal": None}
    assert out.verdict.startswith("not estimated")


def test_the_conformal_bound_is_the_order_statistic_of_held_out_residuals_and_covers_new_transitions():
    """The robot's next state carries noise N(0, 0.002^2 I) beside the model's known linear error. The
    held-out transitions in the ball give q, the k-th smallest residual norm, k = ceil((n + 1) 0.95), by
    hand; fresh transitions drawn as they were fall under q at 95% within two standard errors; and the
    conformal eps is q plus the reverse-Weibull L times the data's distance to the loop's states."""
    loop, basin, lt, data, (_, _, _, z_star, _) = _setting()
    rng = np.random.default_rng(5)

    def transitions(count):
        xs = rng.uniform(-0.4, 0.4, (count, 2))
        us = rng.uniform(-1.0, 1.0, (count, 1))
        nxt = xs @ A.T + us @ B.T + 0.002 * rng.normal(size=(count, 2))
        model = lambda x, u: jnp.asarray(A - E_A) @ x + jnp.asarray(B - E_B) @ u + jnp.asarray(C)  # noqa: E731
        return ModelErrorData.of(_robot(), model, xs, us, nxt)
    held = transitions(3000)
    out = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True,
                         calibration=held, delta=0.05)
    inside = np.linalg.norm((held.inputs[:, :2] - z_star) @ lt.T, axis=1) <= out.set_radius
    scores = np.sort(np.linalg.norm(held.residuals[inside], axis=1))
    k = int(np.ceil((scores.size + 1) * 0.95))
    assert out.conformal == {"confidence": 0.95, "held_out_points": int(inside.sum()), "q": pytest.approx(scores[k - 1])}
    fresh = transitions(40000)
    near = np.linalg.norm((fresh.inputs[:, :2] - z_star) @ lt.T, axis=1) <= out.set_radius
    covered = np.linalg.norm(fresh.residuals[near], axis=1) <= out.conformal["q"]
    se = np.sqrt(0.95 * 0.05 / covered.size)
    assert abs(covered.mean() - 0.95) <= 2 * se + 1.0 / (scores.size + 1)
    assert out.epsilon["conformal"] == pytest.approx(out.conformal["q"] + out.lipschitz_model_error["evt"] * out.coverage)
    assert "with confidence 95% per transition" in out.verdict
    # too few held-out transitions for the confidence asked: no conformal estimate, said so
    few = transfer_terms(loop, lambda z: jnp.asarray(K) @ z, data, basin, lt, constant_metric=True,
                         calibration=transitions(40), delta=0.001)
    assert few.epsilon["conformal"] is None and "too few held-out transitions" in few.verdict


def test_verify_reports_the_transfer_of_a_learned_loop_whose_model_is_off_by_a_constant():
    """`verify_policy` on a learned loop with the model's error on the data: the rotating contraction of
    tests/test_verify.py, learned with a constant offset c. The residual is -c everywhere, so L_{f-f'} = 0,
    eps is |c| in scaled units (the state box's half-width is 2), the true loop's rate estimate is the
    learned loop's own, and the tube's radius is delta / (1 - beta) in the E-norm."""
    from test_verify import _rotation_system
    from contractlearn.verify.verify import VerifyConfig, verify_policy

    system, step, _, metric, policy = _rotation_system()
    c = jnp.asarray([0.004, -0.002])
    model = lambda x, u: step(x, u) + c.astype(x.dtype)  # noqa: E731
    rng = np.random.default_rng(0)
    # most of the data near x_r, where trajectories converge (the guaranteed ball is small here)
    xs = np.asarray(system.x_ref) + np.concatenate([rng.uniform(-0.03, 0.03, (2000, 2)), rng.uniform(-0.6, 0.6, (1000, 2))])
    us = rng.uniform(-1.0, 1.0, (3000, 1))
    nxt = np.asarray(jax.vmap(step)(jnp.asarray(xs), jnp.asarray(us)))
    data = ModelErrorData.of(system, model, xs, us, nxt)
    result, _ = verify_policy(system, model, policy, metric, dynamics="learned", data=data,
                              config=VerifyConfig(boxes=4000, centred_boxes=256, x0_ball=False, lyapunov=False,
                                                  starts=16))
    tr, basin = result.transfer, result.guaranteed_starts
    assert tr is not None and tr["data_points"] > 10
    assert tr["lipschitz_model_error"]["sampled"] < 1e-9           # float64 rounding only
    assert tr["e_max"] == pytest.approx(float(np.linalg.norm(c)) / 2, rel=1e-4)
    assert tr["epsilon"]["sampled"] == pytest.approx(float(np.linalg.norm(c)) / 2, rel=1e-3)
    assert tr["rate_true"]["sampled"] == pytest.approx(basin["rate"], abs=1e-3)
    theta = np.asarray(metric(jnp.zeros(2, jnp.float32)), np.float64)
    norm_lt = np.linalg.norm(np.linalg.cholesky(theta.T @ theta).T, 2)
    delta = norm_lt * tr["epsilon"]["sampled"]
    ratio = basin["metric_high"] / basin["metric_low"]
    assert tr["ultimate_radius"]["sampled"] == pytest.approx(ratio * delta / (1 - basin["rate"]), rel=1e-6)  # float32 metric
    assert result.to_json()["transfer"] == tr
    # the true loop: no transfer (nothing to carry over)
    true_result, _ = verify_policy(system, None, policy, metric, dynamics="true", data=data,
                                   config=VerifyConfig(boxes=1000, centred_boxes=128, x0_ball=False, lyapunov=False,
                                                       starts=16))
    assert true_result.transfer is None
