"""Certificates: estimators and arithmetic with known answers, and the counterexample the paper's
criterion misses."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401
from contractlearn.certify import CertifyConfig, certify_policy, largest_passing_l_ffp, proposition2, theta_frobenius_bound
from contractlearn.data import Dataset
from contractlearn.dynamics import DTYPE
from contractlearn.lipschitz import mlp_bound, pair_slopes, reverse_weibull, spectral_norms
from contractlearn.policy import ContractionMetric, Policy
from contractlearn.systems import Box


def test_lipschitz_estimators_recover_the_norm_of_a_linear_map():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 4))
    true = np.linalg.norm(a, 2)
    x = rng.uniform(-1, 1, (4000, 4))
    est = reverse_weibull(rng.permutation(pair_slopes(x, x @ a.T)))
    # the slopes of a linear map never exceed ||A||, and their maximum comes close to it
    assert 0.9 * true <= est.sampled_max <= true * (1 + 1e-9)
    assert abs(est.evt_location - true) <= 0.1 * true  # the reverse-Weibull fit recovers ||A||
    # Jacobian norms of a linear map are all ||A||
    np.testing.assert_allclose(spectral_norms(np.broadcast_to(a, (5, 3, 4))), true, rtol=1e-10)


def test_naive_bound_is_the_product_of_layer_norms():
    """One layer: exactly ||W||. Two layers through tanh (Lipschitz 1): ||W2|| ||W1||, which a map can
    come short of but never exceed."""
    rng = np.random.default_rng(1)
    w1, w2 = rng.normal(size=(5, 4)), rng.normal(size=(3, 5))
    one = eqx.nn.MLP(4, 5, 8, 0, key=jax.random.PRNGKey(0))
    one = eqx.tree_at(lambda m: m.layers[0].weight, one, jnp.asarray(w1, one.layers[0].weight.dtype))
    np.testing.assert_allclose(mlp_bound(one, "tanh"), np.linalg.norm(w1, 2), rtol=1e-5)
    two = eqx.nn.MLP(4, 3, 5, 1, activation=jnp.tanh, key=jax.random.PRNGKey(0))
    two = eqx.tree_at(lambda m: (m.layers[0].weight, m.layers[1].weight), two,
                      (jnp.asarray(w1, jnp.float32), jnp.asarray(w2, jnp.float32)))
    np.testing.assert_allclose(mlp_bound(two, "tanh"), np.linalg.norm(w1, 2) * np.linalg.norm(w2, 2), rtol=1e-5)
    # and it bounds the network's Jacobian norms, sampled
    jac = jax.vmap(jax.jacfwd(two))(jnp.asarray(rng.uniform(-3, 3, (500, 4)), jnp.float32))
    assert spectral_norms(np.asarray(jac)).max() <= mlp_bound(two, "tanh") * (1 + 1e-5)


def test_proposition2_arithmetic_by_hand():
    zeta, lam, eps, tau, l_g, l_ffp, l_u = -0.5, 0.1, 0.02, 3.0, 1.5, 0.8, 2.0
    # the 8 x 4 metric [gamma tanh(A); w_lb I] with gamma = 1, w_lb = 0.5: ||Theta||_F <= sqrt(16 + 4 * 0.25)
    theta_f = theta_frobenius_bound(4, 1.0, 0.5)
    assert theta_f == pytest.approx(np.sqrt(17.0))
    out = proposition2(zeta, lam, eps, tau, l_g, l_ffp, l_u, theta_f)
    # 0.1 * 0.02 * 3 * 1.5 = 0.009;  0.1 * (0.06 + sqrt(17)) * 0.8 * 3 = 1.00392...
    assert out["lambda_eps_tau_Lg"] == pytest.approx(0.009)
    assert out["lambda_(eps_tau+Theta_F)_Lffp_(1+Lu)"] == pytest.approx(0.1 * (0.06 + np.sqrt(17.0)) * 0.8 * 3)
    assert out["lhs"] == pytest.approx(-0.5 + 0.009 + 0.1 * (0.06 + np.sqrt(17.0)) * 0.8 * 3) and not out["holds"]
    # the largest passing L_{f-f'} (with eps = e_max + L D): the positive root, by hand, of the quadratic
    # zeta + lam (e_max + L d) tau l_g + lam ((e_max + L d) tau + Theta_F) L (1 + l_u) = 0 in L
    e_max, d = 0.01, 0.2
    quad = lam * d * tau * (1 + l_u)
    lin = lam * tau * l_g * d + lam * (e_max * tau + theta_f) * (1 + l_u)
    const = zeta + lam * e_max * tau * l_g
    want = (-lin + np.sqrt(lin**2 - 4 * quad * const)) / (2 * quad)
    l_star = largest_passing_l_ffp(zeta, lam, e_max, d, tau, l_g, l_u, theta_f)
    assert l_star == pytest.approx(want, rel=1e-9)
    at = proposition2(zeta, lam, e_max + l_star * d, tau, l_g, l_star, l_u, theta_f)
    assert at["lhs"] == pytest.approx(0.0, abs=1e-12)
    assert largest_passing_l_ffp(0.3, lam, e_max, d, tau, l_g, l_u, theta_f) is None  # zeta > 0: nothing passes
    # the Frobenius bound is attained: all entries of the tanh block at gamma
    theta = np.vstack([np.full((4, 4), 1.0), 0.5 * np.eye(4)])
    assert np.linalg.norm(theta) == pytest.approx(theta_f)


class _Plane(eqx.Module):
    state_box: Box = eqx.field(default_factory=lambda: Box([-1.0, -1.0], [1.0, 1.0]))
    control_box: Box = eqx.field(default_factory=lambda: Box([-1.0], [1.0]))
    initial_box: Box = eqx.field(default_factory=lambda: Box([-0.5, -0.5], [0.5, 0.5]))
    x_ref: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(2))
    u_ref: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(1))
    n: int = 2
    m: int = 1


class _Diag(eqx.Module):
    def __call__(self, x, u):
        return jnp.array([1.2, 0.5], x.dtype) * x


def _constant_metric(system, c=0.5):
    metric = ContractionMetric(system, width=4, depth=1, gamma=1.0, w_lb=0.1, key=jax.random.PRNGKey(0))
    last = metric.mlp.layers[-1]
    bias = jnp.arctanh(c) * jnp.eye(2, dtype=DTYPE).reshape(-1)  # gamma tanh(A) = c I, so Theta ~ I
    return eqx.tree_at(lambda mt: (mt.mlp.layers[-1].weight, mt.mlp.layers[-1].bias), metric,
                       (jnp.zeros_like(last.weight), bias))


def test_certificate_says_not_contracting_where_the_averaged_criterion_passes():
    system = _Plane()
    model = _Diag()
    policy = Policy(system, width=4, depth=1, key=jax.random.PRNGKey(1))
    policy = eqx.tree_at(lambda p: p.mlp.layers[-1].weight, policy, jnp.zeros_like(policy.mlp.layers[-1].weight))
    metric = _constant_metric(system)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.8, 0.8, (40, 11, 2))
    u = np.zeros((40, 10, 1))
    for t in range(10):
        x[:, t + 1] = np.array([1.2, 0.5]) * x[:, t]
    keep = np.abs(x).max(axis=(1, 2)) < 1.0
    ds = Dataset.from_episodes(x[keep], u[keep])
    train, val, test = ds.split()
    # 1600 state samples: 32 batch maxima per Jacobian-norm fit, enough for the fast bootstrap (FEW_MAXIMA)
    cert = certify_policy(system, model, policy, metric, train, val, CertifyConfig(coverage_samples=2000, state_samples=1600,
                                                                          data_points=500, refine_steps=5))
    data = cert.contraction["data"]
    assert data["C_neg_fraction"] > 0.9  # the paper's criterion is met
    assert data["rho_median"] == pytest.approx(1.2, rel=1e-4) and data["rho_lt_1_fraction"] == 0.0
    assert cert.verdict["contraction_of_learned_closed_loop"].startswith("NOT contracting")
    assert cert.data_fit["e_max_train"] < 1e-5  # the "learned" model is exact here
    assert cert.lipschitz["fprime"]["sampled_max"] == pytest.approx(1.2, rel=1e-5)


def test_nearest_distance_brute_force_matches_kdtree():
    from scipy.spatial import cKDTree

    from contractlearn.certify import nearest_distance

    rng = np.random.default_rng(2)
    data, queries = rng.uniform(-1, 1, (700, 14)), rng.uniform(-1, 1, (1500, 14))
    exact = cKDTree(data).query(queries)[0]
    np.testing.assert_allclose(nearest_distance(data)(queries), exact, rtol=1e-9, atol=1e-9)


def test_distances_go_the_short_way_round_an_angle():
    """Coordinate 0 an angle of period 2 (scaled units of a [-pi, pi] box): 0.99 and -0.99 are 0.02 apart.
    The toroidal KD-tree and the brute-force pass agree with the minimum over the shifted copies."""
    from contractlearn.certify import nearest_distance

    period = np.array([2.0, 0.0, 0.0])
    assert nearest_distance(np.array([[0.99, 0.0, 0.0]]), period=period)(np.array([[-0.99, 0.0, 0.0]]))[0] == \
        pytest.approx(0.02)
    rng = np.random.default_rng(3)
    data, queries = rng.uniform(-1, 1, (300, 3)), rng.uniform(-1, 1, (400, 3))
    shifted = np.concatenate([data + [s, 0.0, 0.0] for s in (-2.0, 0.0, 2.0)])
    exact = np.min(np.linalg.norm(queries[:, None] - shifted[None], axis=2), axis=1)
    np.testing.assert_allclose(nearest_distance(data, period=period)(queries), exact, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(nearest_distance(data, low_dim=2, period=period)(queries), exact, rtol=1e-9, atol=1e-9)
    # without the period, some queries near +-1 are farther: the wrapped distance never exceeds the plain one
    plain = nearest_distance(data)(queries)
    assert np.all(exact <= plain + 1e-12) and np.any(exact < plain - 1e-3)
