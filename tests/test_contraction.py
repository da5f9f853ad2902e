import jax
import jax.numpy as jnp
import numpy as np
import pytest
import equinox as eqx
import scipy.linalg
import scipy.stats

import contractlearn  # noqa: F401
from contractlearn.contraction import contraction_terms, rate_from_parts, sample_ball
from contractlearn.dynamics import DTYPE
from contractlearn.policy import ContractionMetric, Policy
from contractlearn.scaling import StateScaling
from contractlearn.systems import Drone


def _map_weights(module, fn):
    arrays, static = eqx.partition(module, eqx.is_inexact_array)
    return eqx.combine(jax.tree.map(lambda a: fn(a) if a.dtype == DTYPE else a, arrays), static)


def test_ball_sampler_is_uniform_in_the_ball():
    n, radius = 5, 0.3
    z = np.asarray(sample_ball(jax.random.PRNGKey(0), (20000,), n, radius), np.float64)
    r = np.linalg.norm(z, axis=1)
    assert r.max() < radius
    # radial CDF (r / radius)^n: (r / radius)^n is uniform on [0, 1]
    assert scipy.stats.kstest((r / radius) ** n, "uniform").pvalue > 1e-3
    # isotropic: the mean direction vanishes and the second moment is I / n
    d = z / r[:, None]
    assert np.abs(d.mean(0)).max() < 0.03
    np.testing.assert_allclose(d.T @ d / len(d), np.eye(n) / n, atol=0.01)


def test_metric_bounds_hold_at_adversarial_inputs():
    s = Drone()
    metric = ContractionMetric(s, gamma=1.0, w_lb=0.1, key=jax.random.PRNGKey(0))
    metric = eqx.tree_at(lambda mt: mt.mlp, metric, _map_weights(metric.mlp, lambda a: a * 50.0))
    xs = jnp.asarray(np.random.default_rng(0).normal(size=(64, 10)) * 1e4, DTYPE)
    thetas = jax.vmap(metric)(xs)
    assert float(jnp.max(jnp.abs(thetas))) <= 1.0 + 1e-6
    sig_min = jnp.min(jnp.linalg.svd(thetas.astype(jnp.float64), compute_uv=False), axis=-1)
    assert float(jnp.min(sig_min)) >= 0.1 - 1e-6


@pytest.mark.parametrize("name", ["drone", "pendulum"])
def test_policy_stays_in_box_and_hits_equilibrium(name):
    """u(x_r) = u_r exactly, and u in U everywhere. The pendulum's u_r (0.81, 0.28) is off the centre of
    U, so a policy that merely returned U's centre at x_r (the drone's u_r) would fail there."""
    from contractlearn.systems import make_system

    s = make_system(name)
    assert name == "drone" or np.abs(np.asarray(s.u_ref) - np.asarray(s.control_box.center)).max() > 0.2
    pol = Policy(s, key=jax.random.PRNGKey(0))
    pol = eqx.tree_at(lambda p: p.mlp, pol, _map_weights(pol.mlp, lambda a: a * 100.0))
    us = jax.vmap(pol)(jnp.asarray(np.random.default_rng(1).normal(size=(64, s.n)) * 100, DTYPE))
    assert bool(jnp.all(us <= s.control_box.high)) and bool(jnp.all(us >= s.control_box.low))
    np.testing.assert_allclose(np.asarray(pol(jnp.asarray(s.x_ref, DTYPE))), np.asarray(s.u_ref), atol=1e-5)


def test_rate_of_linear_map_equals_analytic():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3)) * 0.4
    m = rng.normal(size=(3, 3))
    p = m @ m.T + np.eye(3)
    p_half = np.real(scipy.linalg.sqrtm(p))
    rho = float(rate_from_parts(jnp.asarray(p_half), jnp.asarray(p_half), jnp.asarray(a)))
    expected = np.linalg.norm(p_half @ a @ np.linalg.inv(p_half), 2)
    assert rho == pytest.approx(expected, rel=1e-8)


def test_averaged_criterion_passes_where_rate_exposes_expansion():
    # J = diag(1.2, 0.5), Theta = I: E[C] < 0 over the ball, but rho = 1.2 > 1
    j = jnp.diag(jnp.array([1.2, 0.5]))
    theta = jnp.eye(2)
    dz = sample_ball(jax.random.PRNGKey(0), (20000,), 2, 0.1).astype(jnp.float64)
    c = jnp.linalg.norm(dz @ j.T, axis=1) - jnp.linalg.norm(dz, axis=1)
    assert float(jnp.mean(c)) < 0
    assert float(rate_from_parts(theta, theta, j)) == pytest.approx(1.2)


def test_contraction_terms_hand_computation():
    class _Sys:
        n = 2
        from contractlearn.systems import Box
        state_box = Box([-1.0, -1.0], [1.0, 1.0])

    metric = ContractionMetric(_Sys(), gamma=1.0, w_lb=0.5, key=jax.random.PRNGKey(0))
    metric = eqx.tree_at(lambda mt: mt.mlp, metric, _map_weights(metric.mlp, jnp.zeros_like))  # Theta = [0; 0.5 I]
    scaling = StateScaling.from_box(_Sys.state_box)
    g = lambda x: 0.5 * x  # noqa: E731
    dz = jnp.array([0.1, 0.0], DTYPE)
    after, before = contraction_terms(metric, g, scaling, jnp.zeros(2, DTYPE), dz)
    assert float(before) == pytest.approx(0.05) and float(after) == pytest.approx(0.025)


def test_contraction_terms_take_theta_at_x_and_at_the_image():
    """A metric that varies with x: Theta(x) = [tanh(c z_1) I; w I]. ||Theta delta|| must use Theta at x_t
    and ||Theta' delta'|| Theta at x'_{t+1} = g(x_t); swapping either changes the numbers."""
    class _Sys:
        n = 2
        from contractlearn.systems import Box
        state_box = Box([-1.0, -1.0], [1.0, 1.0])

    c, w = 2.0, 0.5
    metric = ContractionMetric(_Sys(), width=4, depth=0, gamma=1.0, w_lb=w, key=jax.random.PRNGKey(0))
    weight = jnp.zeros((4, 2), DTYPE).at[0, 0].set(c).at[3, 0].set(c)  # A(z) = diag(c z_1, c z_1)
    metric = eqx.tree_at(lambda mt: (mt.mlp.layers[0].weight, mt.mlp.layers[0].bias), metric,
                         (weight, jnp.zeros(4, DTYPE)))
    scaling = StateScaling.from_box(_Sys.state_box)
    g = lambda x: 0.5 * x  # noqa: E731
    x, dz = jnp.array([0.4, 0.0], DTYPE), jnp.array([0.1, 0.0], DTYPE)
    after, before = contraction_terms(metric, g, scaling, x, dz)
    assert float(before) == pytest.approx(0.1 * np.hypot(np.tanh(c * 0.4), w), rel=1e-6)
    assert float(after) == pytest.approx(0.05 * np.hypot(np.tanh(c * 0.2), w), rel=1e-6)


class _DoubleIntegrator(eqx.Module):
    """x' = [v, a]: open-loop it does not contract (rho of the Euler map is > 1 in every metric)."""

    from contractlearn.systems import Box as _Box

    state_box: _Box = eqx.field(default_factory=lambda: _DoubleIntegrator._Box([-2.0, -2.0], [2.0, 2.0]))
    control_box: _Box = eqx.field(default_factory=lambda: _DoubleIntegrator._Box([-5.0], [5.0]))
    initial_box: _Box = eqx.field(default_factory=lambda: _DoubleIntegrator._Box([-1.0, -1.0], [1.0, 1.0]))
    x_ref: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(2))
    u_ref: jax.Array = eqx.field(default_factory=lambda: jnp.zeros(1))
    dt: float = 0.1
    n: int = 2
    m: int = 1
    name = "double_integrator"


class _LinearModel(eqx.Module):
    a: jax.Array
    b: jax.Array

    def __call__(self, x, u):
        return self.a @ x + self.b @ u


A_DI = np.array([[1.0, 0.1], [0.0, 1.0]])
B_DI = np.array([[0.005], [0.1]])


def test_rate_variant_learns_a_certificate_on_a_linear_system():
    from contractlearn.contraction import PolicyConfig, RateLoss, closed_loop, contraction_rate, train_policy

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    scaling = StateScaling.from_box(system.state_box)
    xs = jax.random.uniform(jax.random.PRNGKey(0), (512, 2), DTYPE, -1.5, 1.5)
    # margin 0.1, not the default 0.02: the hinge then stops at rho 0.9, so the 95% below holds with room
    # (at 400 steps, seeds 0-2: 99.8% to 100%; with 0.02 it was 93% to 99%, a coin toss at the threshold)
    cfg = PolicyConfig(objective=RateLoss(margin=0.1), steps=400, batch_size=256, k=10, n_starts=16, policy_width=32,
                       metric_width=32, log_every=100, checkpoint_every=10**9)
    res = train_policy(system, model, np.asarray(xs), cfg)
    g = closed_loop(model, res.policy)
    rho = np.asarray(jax.vmap(lambda x: contraction_rate(res.metric, g, scaling, x))(xs))
    assert np.mean(rho < 1.0) >= 0.95, np.quantile(rho, [0.05, 0.5, 0.95])
    # the rate at one point, recomputed by hand: J = D^-1 (A + B du/dx) D in scaled coordinates
    x = xs[3]
    k = np.asarray(jax.jacfwd(res.policy)(x))
    d = np.diag(np.asarray(scaling.half_width))
    j = np.linalg.inv(d) @ (A_DI + B_DI @ k) @ d
    th, th_next = np.asarray(res.metric(x)), np.asarray(res.metric(g(x)))
    expected = np.linalg.norm(th_next @ j @ np.linalg.pinv(th), 2)
    assert rho[3] == pytest.approx(expected, rel=1e-4)
    # open loop, no metric makes the double integrator contract: the identity metric gives rho > 1
    assert float(rate_from_parts(jnp.eye(2), jnp.eye(2), jnp.asarray(np.linalg.inv(d) @ A_DI @ d))) > 1.0


def test_policy_training_resumes_from_its_checkpoint(tmp_path):
    from contractlearn.contraction import PolicyConfig, RateLoss, train_policy

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (256, 2), DTYPE, -1.5, 1.5))
    cfg = PolicyConfig(objective=RateLoss(), steps=120, batch_size=64, k=5, n_starts=8, policy_width=16, metric_width=16,
                       log_every=20, checkpoint_every=40)
    whole = train_policy(system, model, xs, cfg)

    class Killed(Exception):
        pass

    def kill_at_100(step, total, info):
        if step == 100:  # after the checkpoint at step 80: at most one interval (20 steps) is lost
            raise Killed

    with pytest.raises(Killed):
        train_policy(system, model, xs, cfg, checkpoint_dir=tmp_path, progress=kill_at_100)
    import json as _json

    assert _json.loads((tmp_path / "policy_train.json").read_text())["step"] == 80
    seen = []
    resumed = train_policy(system, model, xs, cfg, checkpoint_dir=tmp_path, progress=lambda s, t, i: seen.append(s))
    assert seen == [100, 120]  # it continued from step 80, not from 0
    for a, b in zip(jax.tree.leaves(eqx.filter(whole.policy, eqx.is_array)), jax.tree.leaves(eqx.filter(resumed.policy, eqx.is_array))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [e["step"] for e in resumed.log] == [20, 40, 60, 80, 100, 120]


def test_tracking_horizons_are_times_of_the_system():
    """k and the ablation's horizon default to 4 s and 6 s of the system's time: 40 and 60 steps at dt
    0.1 s (the built-in systems), 80 and 120 at 0.05 s; a count given in steps stays as given."""
    from contractlearn.contraction import PolicyConfig, TrackingOnly

    assert PolicyConfig().resolved(0.1).k == 40 and PolicyConfig().resolved(0.05).k == 80
    ablation = PolicyConfig(objective=TrackingOnly())
    assert ablation.resolved(0.1).objective.horizon == 60 and ablation.resolved(0.05).objective.horizon == 120
    given = PolicyConfig(k=7, objective=TrackingOnly(horizon=9)).resolved(0.05)
    assert (given.k, given.objective.horizon) == (7, 9)
    # the resolved settings survive the config's JSON (what policy.json records)
    assert PolicyConfig.from_json(PolicyConfig().resolved(0.05).to_json()).k == 80


def test_a_checkpoint_of_other_data_is_not_resumed(tmp_path):
    """The same settings on other data start again: a finished checkpoint of the first data must not
    come back as the second data's policy (a changed X0 once did, through the stage's rerun)."""
    from contractlearn.contraction import PaperLoss, PolicyConfig, train_policy

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    cfg = PolicyConfig(objective=PaperLoss(), steps=40, batch_size=64, k=5, n_starts=8, policy_width=16,
                       metric_width=16, log_every=20, checkpoint_every=20)
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (256, 2), DTYPE, -1.5, 1.5))
    train_policy(system, model, xs, cfg, checkpoint_dir=tmp_path)
    seen = []
    train_policy(system, model, xs * 0.5, cfg, checkpoint_dir=tmp_path, progress=lambda s, t, i: seen.append(s))
    assert seen == [20, 40]  # trained from step 0
    seen.clear()
    train_policy(system, model, xs * 0.5, cfg, checkpoint_dir=tmp_path, progress=lambda s, t, i: seen.append(s))
    assert seen == []  # the same inputs again: the finished checkpoint is this run's


def test_each_network_is_clipped_by_its_own_gradient_norm():
    """The policy's updates do not depend on the metric's gradient: with a metric gradient 1e4 times
    the policy's at the first step, the policy moves as it would alone (a clip over both would shrink
    its first step, and through Adam's moments, the next)."""
    import optax

    from contractlearn.policy_training import PolicyConfig, _optimiser

    cfg = PolicyConfig(steps=10)
    opt = _optimiser(cfg)
    params = (jnp.ones(3, DTYPE), jnp.ones(2, DTYPE))
    g_policy = [jnp.asarray([0.3, -0.2, 0.1], DTYPE), jnp.asarray([-0.1, 0.4, 0.2], DTYPE)]
    g_metric = [jnp.asarray([1e4, -1e4], DTYPE), jnp.asarray([0.1, 0.1], DTYPE)]
    state = opt.init(params)
    alone = optax.chain(optax.clip_by_global_norm(1.0),
                        optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, 0.05)))
    alone_state = alone.init(params[0])
    for gp, gm in zip(g_policy, g_metric):
        (up, um), state = opt.update((gp, gm), state, params)
        ua, alone_state = alone.update(gp, alone_state, params[0])
        np.testing.assert_allclose(np.asarray(up), np.asarray(ua), rtol=1e-6)
    # and the metric is clipped too: its first step is Adam's on a gradient of norm 1, not 1e4
    assert np.all(np.abs(np.asarray(um)) < 10 * cfg.learning_rate)


def _double_integrator_batch(seed: int):
    """Untrained networks on the double integrator, and one batch of D' for them."""
    from types import SimpleNamespace

    system = _DoubleIntegrator()
    scaling = StateScaling.from_box(system.state_box)
    key = jax.random.PRNGKey(seed)
    return SimpleNamespace(
        system=system, model=_LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE)), scaling=scaling,
        policy=Policy(system, width=16, key=key),
        metric=ContractionMetric(system, width=16, key=jax.random.fold_in(key, 1)),
        xs=jax.random.uniform(key, (32, 2), DTYPE, -1.0, 1.0),
        dz=sample_ball(jax.random.fold_in(key, 2), (32,), 2, 0.1),
        z_ref=scaling.to_scaled(jnp.zeros(2, DTYPE)))


def test_tracking_loss_is_the_final_or_the_mean_error_of_each_rollout():
    """L_tr, recomputed by hand from the k-step rollouts: the mean over Y of the scaled error after k
    steps (the paper's), or with ``tracking="mean"`` the mean over Y and the k steps."""
    from contractlearn.contraction import RateLoss
    from contractlearn.policy_training import PolicyConfig, policy_losses

    b = _double_integrator_batch(4)
    model, scaling, policy, metric, xs, dz, z_ref = b.model, b.scaling, b.policy, b.metric, b.xs, b.dz, b.z_ref
    x0s = np.asarray(xs[:5], np.float64)
    errors = []  # errors[t][i]: start i after t + 1 steps, in scaled units (half-widths 2)
    x = x0s
    for _ in range(6):
        u = np.asarray(jax.vmap(policy)(jnp.asarray(x, DTYPE)), np.float64)
        x = x @ A_DI.T + u @ B_DI.T
        errors.append(np.linalg.norm(x / 2.0, axis=1))
    errors = np.asarray(errors)
    for tracking, expected in [("final", errors[-1].mean()), ("mean", errors.mean())]:
        cfg = PolicyConfig(objective=RateLoss(), k=6, tracking=tracking)
        _, info = policy_losses((policy, metric), model, scaling, z_ref, xs, xs[:5], dz, cfg)
        assert float(info["L_tr"]) == pytest.approx(expected, rel=1e-4), tracking
    assert abs(errors[-1].mean() - errors.mean()) > 1e-3  # the two differ here, so each is checked
    with pytest.raises(Exception, match="tracking"):
        PolicyConfig.from_json({"tracking": "sum"})


def test_an_ensemble_of_models_trains_on_the_mean_of_their_losses():
    """With a tuple of models (an ensemble of learned models of the same data) the loss and each of its
    parts are the means of the single-model ones, so the rate hinge acts on every model's loop."""
    from contractlearn.contraction import RateLoss
    from contractlearn.policy_training import PolicyConfig, policy_losses

    b = _double_integrator_batch(6)
    other = _LinearModel(jnp.asarray(A_DI * 1.05, DTYPE), jnp.asarray(B_DI * 0.8, DTYPE))
    cfg = PolicyConfig(objective=RateLoss(margin=0.3), k=4)
    args = (b.scaling, b.z_ref, b.xs, b.xs[:5], b.dz, cfg)
    one, info_one = policy_losses((b.policy, b.metric), b.model, *args)
    two, info_two = policy_losses((b.policy, b.metric), other, *args)
    both, info = policy_losses((b.policy, b.metric), (b.model, other), *args)
    assert abs(float(one) - float(two)) > 1e-4  # the models' losses differ, so the mean is tested
    assert float(both) == pytest.approx(0.5 * (float(one) + float(two)), rel=1e-5)
    for key in ("L_tr", "frac_rho_lt_1"):
        assert float(info[key]) == pytest.approx(0.5 * (float(info_one[key]) + float(info_two[key])), rel=1e-5)


def test_falsifier_climbs_rho_and_stays_in_the_state_box():
    """g(x) = (0.5 x1 + 0.4 x1^3, 0.5 x2) with a constant metric: rho(x) = 0.5 + 1.2 x1^2, so signed
    gradient ascent moves x1 away from 0 by ``size`` a step, x2 not at all (rho does not depend on it,
    and sign(0) is 0), until the box edge stops it."""
    from contractlearn.contraction import falsify

    scaling = StateScaling(jnp.zeros(2, DTYPE), jnp.ones(2, DTYPE))
    theta = jnp.asarray(np.concatenate([np.eye(2), 0.1 * np.eye(2)]), DTYPE)
    g = lambda x: jnp.stack([0.5 * x[0] + 0.4 * x[0] ** 3, 0.5 * x[1]])  # noqa: E731
    xs = jnp.asarray([[0.1, 0.3], [-0.2, -0.5], [0.95, 0.0]], DTYPE)
    out = np.asarray(falsify(lambda x: theta, g, scaling, xs, steps=4, size=0.02))
    np.testing.assert_allclose(out[:, 0], [0.18, -0.28, 1.0], atol=1e-6)
    np.testing.assert_allclose(out[:, 1], np.asarray(xs)[:, 1], atol=1e-7)


def test_focus_points_add_the_rate_hinge_at_exactly_those_points():
    """The loss with focus points is the loss without them plus mean(relu(rho^2 - (1 - margin)^2)) over
    them, rho computed here point by point: nothing else of the step changes."""
    from contractlearn.contraction import (PolicyConfig, RateLoss, closed_loop, contraction_rate,
                                           policy_losses)

    b = _double_integrator_batch(5)
    model, scaling, policy, metric, xs, dz, z_ref = b.model, b.scaling, b.policy, b.metric, b.xs, b.dz, b.z_ref
    focus = jax.random.uniform(jax.random.fold_in(jax.random.PRNGKey(5), 3), (6, 2), DTYPE, -1.5, 1.5)
    cfg = PolicyConfig(objective=RateLoss(margin=0.02), k=4)
    base, _ = policy_losses((policy, metric), model, scaling, z_ref, xs, xs[:5], dz, cfg)
    with_focus, info = policy_losses((policy, metric), model, scaling, z_ref, xs, xs[:5], dz, cfg, focus)
    g = closed_loop(model, policy)
    rho = np.array([float(contraction_rate(metric, g, scaling, x)) for x in focus])
    hinge = np.mean(np.maximum(rho**2 - 0.98**2, 0.0))
    assert hinge > 0  # some focus point is above the margin here, so the term is tested
    assert float(with_focus) - float(base) == pytest.approx(hinge, rel=1e-4, abs=1e-6)
    assert float(info["frac_rho_lt_1_focus"]) == pytest.approx(np.mean(rho < 1.0))


@pytest.mark.slow  # about 45 s; the focus set's hinge and its one compilation are checked in the default suite
def test_verifier_rounds_refocus_at_round_ends_and_resume_to_the_same_networks(tmp_path):
    """With ``refocus`` the run trains in rounds: the set is asked for at step 40 of 80 (rounds of 40),
    with the networks of that step; refocus time counts as training time; and a run killed at step 60
    resumes from the round's checkpoint (step 40) to networks bit-identical to an uninterrupted run's.
    Only the rate objective takes a focus set."""
    import time

    from contractlearn.contraction import (PaperLoss, PolicyConfig, RateLoss, closed_loop, contraction_rates,
                                           train_policy)

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    scaling = StateScaling.from_box(system.state_box)
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (256, 2), DTYPE, -1.5, 1.5))
    cfg = PolicyConfig(objective=RateLoss(focus_points=8), steps=80, batch_size=64, k=5, n_starts=8,
                       policy_width=16, metric_width=16, log_every=20, checkpoint_every=10**9)
    point = np.array([[0.7, -0.4]])

    def make_refocus(calls):
        def refocus(policy, metric):
            rho = contraction_rates(metric, closed_loop(model, policy), scaling, jnp.asarray(point, DTYPE))
            calls.append(float(rho[0]))
            time.sleep(0.05)
            return np.repeat(point, 3, axis=0)
        return refocus

    calls: list[float] = []
    whole = train_policy(system, model, xs, cfg, refocus=make_refocus(calls), refocus_every=40)
    assert len(calls) == 1
    assert whole.train_time_s >= 0.1 and whole.log[-1]["refocus_s"] >= 0.1
    assert all("frac_rho_lt_1_focus" in e for e in whole.log)

    class Killed(Exception):
        pass

    def kill_at_60(step, total, info):
        if step == 60:
            raise Killed

    with pytest.raises(Killed):
        train_policy(system, model, xs, cfg, checkpoint_dir=tmp_path, progress=kill_at_60,
                     refocus=make_refocus([]), refocus_every=40)
    again: list[float] = []
    resumed = train_policy(system, model, xs, cfg, checkpoint_dir=tmp_path, refocus=make_refocus(again),
                           refocus_every=40)
    assert again == [pytest.approx(calls[0], rel=1e-6)]  # once, at step 40's networks
    for a, b in zip(jax.tree.leaves(eqx.filter(whole.policy, eqx.is_array)),
                    jax.tree.leaves(eqx.filter(resumed.policy, eqx.is_array))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [e["step"] for e in resumed.log] == [20, 40, 60, 80]
    with pytest.raises(ValueError, match="RateLoss"):
        train_policy(system, model, xs, cfg.replace(objective=PaperLoss()), refocus=make_refocus([]))


def test_paper_ablation_is_the_paper_loss_with_its_penalty_weighted_zero_to_the_bit():
    """The paper's ablation (NoContraction) trains the policy that the paper loss trains with its penalty
    weight set to 0, bit for bit: the same L_tr, k, Y, initial weights and optimiser. With the penalty
    (weight 1) the policy differs, so the comparison isolates the penalty."""
    from contractlearn.contraction import NoContraction, PaperLoss, PolicyConfig, train_policy

    system = _DoubleIntegrator()
    model = _LinearModel(jnp.asarray(A_DI, DTYPE), jnp.asarray(B_DI, DTYPE))
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (256, 2), DTYPE, -1.5, 1.5))
    base = PolicyConfig(steps=60, batch_size=64, k=5, n_starts=8, policy_width=16, metric_width=16, log_every=20)

    def policy_leaves(objective):
        res = train_policy(system, model, xs, base.replace(objective=objective))
        return res, [np.asarray(a) for a in jax.tree.leaves(eqx.filter(res.policy, eqx.is_array))]

    ablation, a = policy_leaves(NoContraction())
    _, b = policy_leaves(PaperLoss(penalty_weight=0.0))
    paper, c = policy_leaves(PaperLoss())
    assert ablation.metric is None and paper.metric is not None
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(a, c))
    assert [e["L_tr"] for e in ablation.log] != [e["L_tr"] for e in paper.log]
    assert NoContraction().to_json() == {"kind": "no_contraction"}
