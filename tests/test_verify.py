"""Verified contraction (contractlearn.verify): soundness tests with known answers, at small sizes."""

from __future__ import annotations

import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import contractlearn  # noqa: F401  (float64 on)
from contractlearn.contraction import rate_from_parts
from contractlearn.verify import (ClosedLoop, Partition, SearchSettings, bounder, enclose, mean_value_rate_bound,
                                  rate_bound, search, taylor_rate_bound)
from contractlearn.verify.branch import FALSIFIED, UNDECIDED, VERIFIED
from contractlearn.verify.rate import taylor_model_rate_bound
from contractlearn.verify.taylor_model import taylor_models

F64 = jnp.float64


def _theta_const(theta):
    return lambda z: jnp.asarray(theta, F64) + 0.0 * z[0]


def test_linear_closed_loop_bound_is_the_exact_rate_on_any_box():
    """x+ = A x with a constant Theta: rho = sigma_max(Theta A Theta^+) everywhere, and the bound is it."""
    rng = np.random.default_rng(0)
    n = 3
    a = rng.normal(size=(n, n)) * 0.4
    theta = np.concatenate([np.tanh(rng.normal(size=(n, n))), 0.1 * np.eye(n)])
    exact = np.linalg.svd(theta @ a @ np.linalg.pinv(theta), compute_uv=False)[0]
    loop = ClosedLoop(lambda z: jnp.asarray(a) @ z, _theta_const(theta), n)
    for centre, radius in [(np.zeros(n), np.full(n, 1e-3)), (rng.normal(size=n), np.full(n, 0.7)),
                           (rng.normal(size=n), rng.uniform(0.1, 3.0, n))]:
        out = rate_bound(loop, jnp.asarray(centre), jnp.asarray(radius))
        assert abs(float(out.bound) - exact) < 1e-6 * exact
        tm = rate_bound(loop, jnp.asarray(centre), jnp.asarray(radius), taylor_model=True)
        assert abs(float(tm.bound) - exact) < 1e-6 * exact
        np.testing.assert_allclose(tm.g_hi, a @ centre + np.abs(a) @ radius, rtol=1e-10, atol=1e-12)
        # the image box of a linear map: A c +- |A| r, exactly
        np.testing.assert_allclose(out.g_hi, a @ centre + np.abs(a) @ radius, rtol=1e-10, atol=1e-12)


def _net(params, z):
    """A small closed loop with everything the real ones use: tanh, silu, sin/cos, a division and a wrap."""
    w1, b1, w2, wt = params
    h = jax.nn.silu(w1 @ z + b1)
    step = z + 0.3 * jnp.tanh(w2 @ h) + 0.05 * jnp.sin(z) * jnp.cos(z[::-1])
    step = step / (1.5 + 0.25 * jnp.tanh(z) ** 2)
    wrapped = jnp.where(step < 3.0, step, jnp.mod(step + math.pi, 2 * math.pi) - math.pi)
    theta = jnp.concatenate([jnp.tanh((wt @ jnp.tanh(z)).reshape(2, 2)), 0.2 * jnp.eye(2)])
    return wrapped, theta


N_CASES = 25


@pytest.mark.heavy(seconds=120)
@settings(max_examples=N_CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), log_r=st.floats(-4.0, -0.5))
def test_bound_is_never_below_the_exact_rate_at_sampled_points(seed, log_r):
    """Random small networks and boxes (25 cases): the bound on rho, and the enclosures of the values
    and Jacobians, hold at 1000 points sampled in the box (corners included)."""
    rng = np.random.default_rng(seed)
    params = (rng.normal(size=(6, 2)), rng.normal(size=6), rng.normal(size=(2, 6)) * 0.5, rng.normal(size=(4, 2)))
    params = tuple(jnp.asarray(p, F64) for p in params)
    centre = jnp.asarray(rng.uniform(-1.5, 1.5, 2), F64)
    radius = jnp.asarray(10 ** log_r * rng.uniform(0.3, 1.0, 2), F64)
    bound, taylor, mean_value, tm, enc_g, enc_j = _bound_and_enclosures(params, centre, radius)
    signs = jnp.asarray(rng.choice([-1.0, 1.0], size=(1000, 2)), F64)
    u = jnp.asarray(rng.uniform(-1, 1, (1000, 2)), F64)
    zs = centre + radius * jnp.where(jnp.arange(1000)[:, None] < 100, signs, u)
    rho, gs, js = _exact(params, zs)
    assert np.all(np.asarray(rho) <= float(bound) * (1 + 1e-9) + 1e-12)
    assert np.all(np.asarray(rho) <= float(taylor) * (1 + 1e-9) + 1e-12)  # the second-order form on its own
    assert np.all(np.asarray(rho) <= float(mean_value) * (1 + 1e-9) + 1e-12)  # the mean-value form on its own
    assert np.all(np.asarray(rho) <= float(tm) * (1 + 1e-9) + 1e-12)  # the Taylor-model form
    for e, v in ((enc_g, gs), (enc_j, js)):
        assert np.all(np.asarray(v) >= np.asarray(e.lo) - 1e-9) and np.all(np.asarray(v) <= np.asarray(e.hi) + 1e-9)


@jax.jit
def _bound_and_enclosures(params, centre, radius):
    loop = ClosedLoop(lambda z: _net(params, z)[0], lambda z: _net(params, z)[1], 2)
    g_enc, j_enc = enclose(lambda z: (loop.g(z), jax.jacfwd(loop.g)(z)), centre, radius)
    return (rate_bound(loop, centre, radius).bound, taylor_rate_bound(loop, centre, radius),
            mean_value_rate_bound(loop, centre, radius), taylor_model_rate_bound(loop, centre, radius), g_enc, j_enc)


@pytest.mark.slow  # 50 to 80 s; the same rules' remainders are sampled per primitive and on random compositions in test_soundness.py
@settings(max_examples=N_CASES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), log_r=st.floats(-4.0, -0.3))
def test_taylor_models_hold_their_polynomial_within_the_remainder_at_sampled_points(seed, log_r):
    """Random small networks and boxes (25 cases): at 1000 points of the box (corners included), every
    entry of g and of its Jacobian lies within its Taylor model's remainder of the model's polynomial,
    and within its bounds. The constant term is the exact value at the centre; on boxes small enough
    that no value falls back to its range alone, the coefficients are the exact Jacobian and Hessian."""
    rng = np.random.default_rng(seed)
    params = (rng.normal(size=(6, 2)), rng.normal(size=6), rng.normal(size=(2, 6)) * 0.5, rng.normal(size=(4, 2)))
    params = tuple(jnp.asarray(p, F64) for p in params)
    centre = jnp.asarray(rng.uniform(-1.5, 1.5, 2), F64)
    radius = jnp.asarray(10 ** log_r * rng.uniform(0.3, 1.0, 2), F64)
    signs = jnp.asarray(rng.choice([-1.0, 1.0], size=(1000, 2)), F64)
    u = jnp.asarray(rng.uniform(-1, 1, (1000, 2)), F64)
    zs = centre + radius * jnp.where(jnp.arange(1000)[:, None] < 100, signs, u)
    models, values, exact_c = _models_and_values(params, centre, radius, zs)
    delta = zs - centre
    for t, v, (v0, d1, d2) in zip(models, values, exact_c):
        poly = (t.c[None] + jnp.einsum("...i,pi->p...", t.g, delta)
                + 0.5 * jnp.einsum("...ij,pi,pj->p...", t.H, delta, delta))
        ok = np.isfinite(np.asarray(t.e))
        assert np.all((np.abs(np.asarray(v - poly)) <= np.asarray(t.e)[None] * (1 + 1e-9) + 1e-10)[:, ok])
        assert np.all(np.asarray(v) >= np.asarray(t.lo)[None] - 1e-9) and np.all(np.asarray(v) <= np.asarray(t.hi)[None] + 1e-9)
        np.testing.assert_allclose(t.c, v0, rtol=1e-12, atol=1e-12)
        if log_r > -2.5:
            continue
        np.testing.assert_allclose(np.where(ok[..., None], t.g, 0.0), np.where(ok[..., None], d1, 0.0), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.where(ok[..., None, None], t.H, 0.0), np.where(ok[..., None, None], d2, 0.0),
                                   rtol=1e-9, atol=1e-9)


@jax.jit
def _models_and_values(params, centre, radius, zs):
    def fn(z):
        g = lambda w: _net(params, w)[0]  # noqa: E731
        return g(z), jax.jacfwd(g)(z)
    models = taylor_models(fn, centre, radius)
    values = jax.vmap(fn)(zs)
    exact_c = [(v0, d1, d2) for v0, d1, d2 in zip(fn(centre), jax.jacfwd(fn)(centre), jax.hessian(fn)(centre))]
    return models, values, exact_c


@jax.jit
def _exact(params, zs):
    def one(z):
        g = lambda w: _net(params, w)[0]  # noqa: E731
        jac = jax.jacfwd(g)(z)
        return rate_from_parts(_net(params, z)[1], _net(params, g(z))[1], jac), g(z), jac
    return jax.vmap(one)(zs)


def _partly_contracting():
    """g(z) = (0.5 z1 + 0.4 z1^3, 0.5 z2), Theta constant: rho = max(|0.5 + 1.2 z1^2|, 0.5 ...) in the
    metric; with Theta = [I; 0.1 I] scaled, rho(z) = 0.5 + 1.2 z1^2, below 1 exactly where |z1| < sqrt(5/12)."""
    theta = np.concatenate([np.eye(2), 0.1 * np.eye(2)])
    loop = ClosedLoop(lambda z: jnp.stack([0.5 * z[0] + 0.4 * z[0] ** 3, 0.5 * z[1]]), _theta_const(theta), 2)
    exact = lambda z: 0.5 + 1.2 * z[0] ** 2  # noqa: E731
    return loop, exact


@pytest.mark.parametrize("centre", [0.0, 0.3, -0.45])
def test_taylor_form_is_exact_where_rho_is_quadratic(centre):
    """rho(z) = 0.5 + 1.2 z1^2 (a cubic map, constant metric): over z1 in c +- r its supremum is
    0.5 + 1.2 (|c| + r)^2, and the second-order form reaches it exactly (its remainder, 1.2 r^2, is the
    quadratic term itself), on small boxes and on large ones."""
    loop, _ = _partly_contracting()
    for r in (0.01, 0.1, 0.4):
        c, rad = jnp.asarray([centre, 0.2], F64), jnp.asarray([r, r], F64)
        exact = 0.5 + 1.2 * (abs(centre) + r) ** 2
        taylor = float(taylor_rate_bound(loop, c, rad))
        assert taylor == pytest.approx(exact, rel=1e-8)
        assert float(rate_bound(loop, c, rad).bound) == pytest.approx(exact, rel=1e-8)


@pytest.mark.parametrize("centre", [0.0, 0.3, -0.45])
def test_mean_value_form_exceeds_the_exact_rate_by_its_remainder_alone(centre):
    """The same cubic map: A's Jacobian over z1 in c +- r is 2.4 z1 in 2.4 c +- 2.4 r, enclosed exactly, so
    the vertices give 0.5 + 1.2 c^2 + 2.4 |c| r and the remainder 2.4 r^2: the bound is the exact
    supremum 0.5 + 1.2 (|c| + r)^2 plus 1.2 r^2. The midpoint-radius bound of the same enclosure is
    looser wherever c != 0."""
    loop, _ = _partly_contracting()
    for r in (0.01, 0.1, 0.4):
        c, rad = jnp.asarray([centre, 0.2], F64), jnp.asarray([r, r], F64)
        exact = 0.5 + 1.2 * (abs(centre) + r) ** 2
        assert float(mean_value_rate_bound(loop, c, rad)) == pytest.approx(exact + 1.2 * r**2, rel=1e-8)
        assert float(rate_bound(loop, c, rad, taylor=False).bound) <= exact + 1.2 * r**2 + 1e-12


@pytest.mark.parametrize("centre", [0.0, 0.3, -0.45])
def test_taylor_model_form_is_exact_where_rho_is_quadratic(centre):
    """The same cubic map: A's entry 0.5 + 1.2 z1^2 is its own second-order Taylor model (remainder 0), so
    the vertices give 0.5 + 1.2 c^2 + 2.4 |c| r and the quadratic term 1.2 r^2: the exact supremum
    0.5 + 1.2 (|c| + r)^2, on small boxes and on large ones."""
    loop, _ = _partly_contracting()
    for r in (0.01, 0.1, 0.4):
        c, rad = jnp.asarray([centre, 0.2], F64), jnp.asarray([r, r], F64)
        exact = 0.5 + 1.2 * (abs(centre) + r) ** 2
        assert float(taylor_model_rate_bound(loop, c, rad)) == pytest.approx(exact, rel=1e-8)


def test_branch_and_bound_verifies_inside_and_falsifies_outside_the_contracting_part():
    loop, exact = _partly_contracting()
    beta = 0.95
    part, _ = search(bounder(loop, exact), np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
                     SearchSettings(beta=beta, budget_s=60.0, max_boxes=4000, batch=64))
    leaves = part.leaves
    edge = math.sqrt((beta - 0.5) / 1.2)  # rho <= beta exactly where |z1| <= edge
    ver = leaves[part.verdict[leaves] == VERIFIED]
    fal = leaves[part.verdict[leaves] == FALSIFIED]
    assert ver.size and fal.size
    assert np.all(np.maximum(np.abs(part.lo[ver, 0]), np.abs(part.hi[ver, 0])) <= edge + 1e-12)
    centres = 0.5 * (part.lo[fal, 0] + part.hi[fal, 0])
    assert np.all(np.abs(centres) >= math.sqrt(0.5 / 1.2) - 1e-12)
    # most of the contracting strip is found: |z1| < edge is edge of the width
    assert part.fraction(VERIFIED) > 0.8 * edge
    assert part.fraction(VERIFIED) + part.fraction(FALSIFIED) + part.fraction(UNDECIDED) == pytest.approx(1.0)
    # the largest verified box centred at 0 reaches to the strip's edge (in units of the half-width 1)
    assert 0.8 * edge < part.largest_centred(np.zeros(2)) <= edge + 1e-12


def test_a_work_budget_gives_the_same_partition_whatever_the_clock_and_a_cap_that_binds_says_so():
    """On the partly contracting map, a search of 301 bounded boxes splits 150 times (two children each)
    whether its cap is a minute or an hour: the same leaves and verdicts, not cut short. A cap that ends
    the search first reports it."""
    loop, exact = _partly_contracting()
    step = bounder(loop, exact)
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    runs = [search(step, lo, hi, SearchSettings(beta=0.95, boxes=301, budget_s=cap, batch=64)) for cap in (60.0, 3600.0)]
    (a, ta), (b, tb) = runs
    assert ta["bounded"] == tb["bounded"] == 301 and not ta["cut_short"] and not tb["cut_short"]
    np.testing.assert_array_equal(a.lo[a.leaves], b.lo[b.leaves])
    np.testing.assert_array_equal(a.verdict[a.leaves], b.verdict[b.leaves])
    assert a.leaves.size == 151  # a binary tree of 301 nodes
    _, tc = search(step, lo, hi, SearchSettings(beta=0.95, boxes=10**6, budget_s=1e-9, batch=64))
    assert tc["cut_short"] and tc["bounded"] < 10**6
    late = time.perf_counter() - 1.0  # a shared deadline already past caps the search as its own cap would
    _, td = search(step, lo, hi, SearchSettings(beta=0.95, boxes=10**6, budget_s=60.0, deadline=late, batch=64))
    assert td["cut_short"] and td["bounded"] == 1


def test_partition_locates_states_and_measures_the_centred_box():
    part = Partition.root([0.0, 0.0], [4.0, 2.0])
    kids = part.split(np.array([0]), np.array([0]))           # x < 2 | x > 2
    part.verdict[kids] = [VERIFIED, FALSIFIED]
    np.testing.assert_array_equal(part.locate(np.array([[1.0, 1.0], [3.0, 0.5], [5.0, 1.0]])), [kids[0], kids[1], -1])
    assert part.fraction(VERIFIED) == pytest.approx(0.5)
    # centred at (1, 1), half-widths (2, 1): the falsified half starts 1 away in x, i.e. 0.5 half-widths;
    # the region's edge is 0.5 half-widths away in x as well (and 1 in y)
    assert part.largest_centred(np.array([1.0, 1.0])) == pytest.approx(0.5)
    assert part.largest_centred(np.array([3.0, 1.0])) == 0.0


def test_focus_points_are_the_unverified_centres_falsified_first_then_worst_rho():
    """On the partly contracting map, the focus set is the centres of the boxes branch and bound left
    unverified: every falsified centre (rho >= 1 there) comes before every undecided one, each group by
    rho at the centre, worst first; a short set is cycled; with nothing left unverified, uniform points."""
    from contractlearn.verify.feedback import focus_points

    loop, exact = _partly_contracting()
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    part, _ = search(bounder(loop, exact), lo, hi, SearchSettings(beta=0.95, budget_s=60.0, max_boxes=300, batch=64))
    leaves = part.leaves
    open_ = leaves[part.verdict[leaves] != VERIFIED]
    n_fal = int(np.sum(part.verdict[open_] == FALSIFIED))
    assert n_fal and len(open_) - n_fal  # both kinds are there, so the order is tested
    z = focus_points(part, lo, hi, len(open_) + 3, np.random.default_rng(0))
    rho = 0.5 + 1.2 * z[:, 0] ** 2   # the exact rate at each returned centre
    assert np.all(rho[:n_fal] >= 1.0) and np.all(np.diff(rho[:n_fal]) <= 1e-12)
    assert np.all(rho[n_fal:len(open_)] < 1.0) and np.all(np.diff(rho[n_fal:len(open_)]) <= 1e-12)
    np.testing.assert_array_equal(z[len(open_):], z[:3])
    # a verified-everywhere partition gives uniform points of the region
    whole = Partition.root(lo, hi)
    whole.verdict[:] = VERIFIED
    u = focus_points(whole, lo, hi, 500, np.random.default_rng(1))
    assert u.shape == (500, 2) and np.all((u >= lo) & (u <= hi)) and abs(float(u.mean())) < 0.1


def test_verify_region_file_errors_name_the_file_and_field(tmp_path):
    from contractlearn.errors import InputError
    from contractlearn.systems import make_system
    from contractlearn.verify.command import _region

    system = make_system("pendulum")
    bad = tmp_path / "box.json"
    bad.write_text(json.dumps({"low": [0, 0, 0], "high": [1, 1, 1, 1]}))
    with pytest.raises(InputError, match="box.json: field 'low'.*4 numbers"):
        _region(str(bad), system)
    bad.write_text(json.dumps({"low": [0, 0, 0, 0], "high": [1, 1, 1, 9]}))
    with pytest.raises(InputError, match="inside the state box"):
        _region(str(bad), system)
    assert _region("x0", system) is system.initial_box


@pytest.mark.parametrize("name", ["tanh", "logistic", "silu", "silu_d", "tanh_d", "sin", "cos", "exp", "log", "sqrt"])
def test_elementwise_ranges_contain_the_function_and_its_slope(name):
    """Each rule's range of phi and of phi' over [l, u] holds at 2001 points of every interval, and is
    tight: it is reached within the sampling resolution (silu's minimum at -1.278 included)."""
    from contractlearn.verify.ranges import ELEMENTWISE

    phi, rng_, drng = ELEMENTWISE[name]
    rng = np.random.default_rng(1)
    low = 0.01 if name in ("log", "sqrt") else -6.0
    ends = np.sort(rng.uniform(low, 6.0, (200, 2)), axis=1)
    ends[0] = [-3.0, 0.0] if low < 0 else [0.5, 2.0]
    lo, hi = jnp.asarray(ends[:, 0]), jnp.asarray(ends[:, 1])
    pts = lo[:, None] + (hi - lo)[:, None] * jnp.linspace(0.0, 1.0, 2001)[None]
    vals = phi(pts)
    slopes = jax.vmap(jax.vmap(jax.grad(phi)))(pts)
    for (a, b), v in ((rng_(lo, hi), vals), (drng(lo, hi), slopes)):
        assert np.all(np.asarray(v.min(1)) >= np.asarray(a) - 1e-12)
        assert np.all(np.asarray(v.max(1)) <= np.asarray(b) + 1e-12)
        assert np.all(np.asarray(v.min(1)) - np.asarray(a) < 1e-3) and np.all(np.asarray(b) - np.asarray(v.max(1)) < 1e-3)
    # the Taylor models' third-derivative bound: it holds, and it is reached (for exp, log and sqrt, the
    # ends' values, which are the suprema of these monotone third derivatives)
    from contractlearn.verify.taylor_model import THIRD, _third
    third = np.abs(np.asarray(_third(phi)(pts))).max(1)
    sup = np.asarray(THIRD[name](lo, hi))
    assert np.all(third <= sup * (1 + 1e-12)) and np.all(sup - third < 1e-3 * np.maximum(1.0, sup))


@pytest.mark.slow  # 30 to 55 s; the same search and its verdicts run on the known systems above
def test_the_car_admits_no_verified_box_at_its_reference():
    """Brockett: no smooth static feedback makes the car's x_r exponentially stable. With x_r a fixed point
    (u(x_r) = u_r), the lateral position's row of the true closed loop's Jacobian is e_y whatever the
    policy, so J has the eigenvalue 1 and rho(x_r) >= 1 in any metric: no box holding x_r verifies."""
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems import make_system
    from contractlearn.verify.verify import closed_loop_of

    system = make_system("car")
    policy = Policy(system, key=jax.random.PRNGKey(0))
    metric = ContractionMetric(system, key=jax.random.PRNGKey(1))
    loop, exact = closed_loop_of(system, None, policy, metric, "true")
    z_ref = jnp.asarray(metric.scaling.to_scaled(system.x_ref), F64)
    jac = np.asarray(jax.jacfwd(loop.g)(z_ref))
    lateral = system.state_names.index("p_y")
    np.testing.assert_allclose(jac[lateral], np.eye(system.n)[lateral], atol=1e-9)
    assert float(exact(z_ref)) >= 1 - 1e-6
    # the first-order bound: any sound bound is at least rho(x_r) >= 1, and this one compiles fastest
    step = bounder(loop, exact, taylor=False)
    tiny, _ = step(jnp.tile(z_ref, (64, 1)), jnp.full((64, system.n), 1e-4))
    assert float(tiny.bound[0]) >= 1.0
    part, _ = search(step, np.asarray(z_ref) - 0.05, np.asarray(z_ref) + 0.05,
                     SearchSettings(budget_s=20.0, max_boxes=256, batch=64))
    assert part.verdict[part.locate(np.asarray(z_ref)[None])[0]] != VERIFIED


@pytest.mark.heavy(seconds=50)
def test_a_substep_loop_is_enclosed_as_its_unrolled_steps():
    """A system's substeps run in a loop (a scan; the pendulum's four RK4 substeps): its enclosure is the
    unrolled code's, in both forms, and it holds at sampled points. The Taylor-model form keeps the loop
    (one body to compile, not one per step; two steps here, since its unrolled program is the slow one to
    compile); the mean-value form, whose terms grow each step, unrolls it. A scan over sequences is
    refused, not guessed."""
    from contractlearn.verify.taylor_model import taylor_models

    def substep(z):
        return z + 0.1 * jnp.stack([jnp.sin(z[1]) * z[0], jnp.tanh(z[0] - z[1])])

    centre, radius = jnp.asarray([0.3, -0.8], F64), jnp.asarray([0.1, 0.2], F64)
    zs = centre + radius * jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (1000, 2)), F64)
    for form, steps, keeps_loop in ((enclose, 4, False), (taylor_models, 2, True)):
        def looped(z):
            return jax.lax.scan(lambda z, _: (substep(z), None), z, None, length=steps)[0]

        def unrolled(z):
            for _ in range(steps):
                z = substep(z)
            return z

        bound = jax.jit(lambda c, r: form(lambda z: (looped(z), jax.jacfwd(looped)(z)), c, r))
        a = bound(centre, radius)
        b = jax.jit(lambda c, r: form(lambda z: (unrolled(z), jax.jacfwd(unrolled)(z)), c, r))(centre, radius)
        for ea, eb in zip(a, b):
            np.testing.assert_allclose(ea.lo, eb.lo, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(ea.hi, eb.hi, rtol=1e-12, atol=1e-14)
        for e, v in zip(a, jax.vmap(lambda z: (looped(z), jax.jacfwd(looped)(z)))(zs)):
            assert np.all(np.asarray(v) >= np.asarray(e.lo) - 1e-12)
            assert np.all(np.asarray(v) <= np.asarray(e.hi) + 1e-12)
        assert ("while" in bound.lower(centre, radius).as_text()) == keeps_loop
    from contractlearn.verify import UnsupportedOperation

    with pytest.raises(UnsupportedOperation, match="scan over sequences"):
        enclose(lambda z: jax.lax.scan(lambda c, x: (c + x * z, c), z, jnp.ones((3, 2)))[0], centre, radius)


def test_verifier_focus_compiles_its_bound_once_for_every_round(caplog):
    """The networks are arguments of the compiled bound: a second round, with new weights, reuses the
    first round's compilation, and each round's points are centres inside X0."""
    import logging

    from contractlearn.dynamics import LearnedDynamics
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems import make_system
    from contractlearn.verify.feedback import verifier_focus

    system = make_system("car")
    model = LearnedDynamics(system.n, system.m, width=8, depth=1, key=jax.random.PRNGKey(0))
    reports = []
    refocus = verifier_focus(system, model, boxes=64, points=16, taylor=False, reports=reports)
    rounds = [(Policy(system, width=8, depth=1, key=jax.random.PRNGKey(k)),
               ContractionMetric(system, width=8, depth=1, key=jax.random.PRNGKey(10 + k))) for k in range(2)]
    caplog.set_level(logging.WARNING)
    with jax.log_compiles():
        points = [refocus(p, m) for p, m in rounds]
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage() and "bound_batch" in r.getMessage()]
    assert len(compiled) == 1, compiled
    lo, hi = np.asarray(system.initial_box.low), np.asarray(system.initial_box.high)
    for z in points:
        assert z.shape == (16, system.n) and np.all((z >= lo - 1e-9) & (z <= hi + 1e-9))
    assert len(reports) == 2 and all(r.boxes >= 1 for r in reports)


def _verified_box(loop, exact, lo, hi, beta=0.999):
    part, _ = search(bounder(loop, exact), np.asarray(lo, float), np.asarray(hi, float),
                     SearchSettings(beta=beta, budget_s=60.0, max_boxes=4000, batch=16))
    assert np.all(part.verdict[part.leaves] == VERIFIED)
    return part


def test_guaranteed_ball_of_an_affine_contraction_is_the_largest_metric_ball_about_its_fixed_point():
    """x+ = A x + c with a constant Theta, verified on a box S: a = b = 1 in the metric's own norm, the
    fixed point z* = (I - A)^-1 c, and the ball of guaranteed starts is the largest metric ball about z*
    inside S: radius min_i dist_i(z*, edge of S) / ||row i of L^-T||."""
    from contractlearn.verify.basin import guaranteed_starts
    a = np.array([[0.6, 0.2], [-0.1, 0.5]])
    c = np.array([0.05, -0.02])
    theta = np.concatenate([np.array([[1.0, 0.3], [0.0, 0.8]]), 0.2 * np.eye(2)])
    loop = ClosedLoop(lambda z: jnp.asarray(a) @ z + jnp.asarray(c), _theta_const(theta), 2)
    lt = np.linalg.cholesky(theta.T @ theta).T
    rho = np.linalg.svd(lt @ a @ np.linalg.inv(lt), compute_uv=False)[0]
    lo, hi = np.array([-0.5, -0.4]), np.array([0.7, 0.3])
    part = _verified_box(loop, lambda z: rho + 0.0 * z[0], lo, hi)
    basin = guaranteed_starts(loop, part, np.zeros(2), lo, hi)
    fixed = np.linalg.solve(np.eye(2) - a, c)
    np.testing.assert_allclose(basin.centre, fixed, atol=1e-12)
    assert basin.metric_low == pytest.approx(1.0, rel=1e-8) and basin.metric_high == pytest.approx(1.0, rel=1e-8)
    assert basin.rate == pytest.approx(rho, rel=1e-8)
    reach = np.linalg.norm(np.linalg.inv(lt), axis=1)
    expected = np.min(np.minimum(fixed - lo, hi - fixed) / reach)
    assert basin.radius == pytest.approx(expected, rel=1e-6)
    assert basin.fixed_point_within < 1e-12
    assert not basin.contains_region  # S's corners lie outside the ball


def test_guaranteed_starts_converge_and_stay_where_rho_is_verified():
    """The cubic map, verified on |z1| <= 0.6 (rho <= 0.932 there): every start sampled in the guaranteed
    ball converges to 0 and never leaves S; the ball is inside S, and the box at 0 inside the ball."""
    from contractlearn.verify.basin import guaranteed_starts
    loop, exact = _partly_contracting()
    lo, hi = np.array([-0.6, -0.6]), np.array([0.6, 0.6])
    part = _verified_box(loop, exact, lo, hi, beta=0.99)
    basin = guaranteed_starts(loop, part, np.zeros(2), lo, hi)
    assert basin is not None and basin.rate <= 0.99
    # Theta's top block is I, so the E-norm is sqrt(1.01) times the 2-norm: the ball is the disc of radius 0.6
    assert basin.radius == pytest.approx(0.6 * np.sqrt(1.01), rel=1e-8)
    assert basin.box_fraction == pytest.approx(1 / np.sqrt(2), rel=1e-8)  # the square inscribed in it
    assert basin.volume_fraction == pytest.approx(np.pi * 0.36 / 1.44, rel=1e-8)  # the disc over the square S
    rng = np.random.default_rng(0)
    u = rng.normal(size=(2000, 2))
    z = u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(0, 1, (2000, 1)) * basin.radius / np.sqrt(1.01)
    for _ in range(60):
        assert np.all(np.abs(z) <= 0.6)
        z = np.stack([0.5 * z[:, 0] + 0.4 * z[:, 0] ** 3, 0.5 * z[:, 1]], axis=1)
    assert np.max(np.abs(z)) < 1e-12


def test_no_ball_is_guaranteed_where_the_fixed_point_lies_outside_the_verified_box():
    from contractlearn.verify.basin import guaranteed_starts
    theta = np.concatenate([np.eye(2), 0.1 * np.eye(2)])
    loop = ClosedLoop(lambda z: 0.5 * z + jnp.asarray([0.4, 0.0]), _theta_const(theta), 2)  # z* = (0.8, 0)
    lo, hi = np.array([-0.5, -0.5]), np.array([0.5, 0.5])
    part = _verified_box(loop, lambda z: 0.5 + 0.0 * z[0], lo, hi)
    assert guaranteed_starts(loop, part, np.zeros(2), lo, hi) is None


def test_a_constant_metric_is_the_same_everywhere_and_its_linear_rate_is_bounded_exactly(tmp_path):
    """ContractionMetric(constant=True): Theta(x) is one matrix, it survives saving, and on a linear closed
    loop the verifier's bound over a wide box is sigma_max(Theta A Theta^+) exactly, A the map in scaled
    coordinates (no spread from Theta(x) or Theta(g(x)))."""
    from contractlearn.policy import ContractionMetric, Policy, load_policy, save_policy
    from contractlearn.systems import DoublePendulum
    system = DoublePendulum()
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(3))
    xs = system.state_box.sample(jax.random.PRNGKey(0), 8)
    thetas = np.asarray(jax.vmap(metric)(xs.astype(jnp.float32)))
    np.testing.assert_array_equal(thetas, np.broadcast_to(thetas[0], thetas.shape))
    policy = Policy(system, key=jax.random.PRNGKey(1))
    save_policy(tmp_path / "policy", policy, metric, system)
    _, loaded, header = load_policy(tmp_path / "policy", system)
    assert header["metric"]["constant"] is True
    np.testing.assert_array_equal(np.asarray(loaded(xs[0].astype(jnp.float32))), thetas[0])

    rng = np.random.default_rng(2)
    a_x = np.eye(4) + 0.1 * rng.normal(size=(4, 4))
    x_ref = np.asarray(system.x_ref)
    step = lambda x: jnp.asarray(x_ref) + jnp.asarray(a_x) @ (x - jnp.asarray(x_ref))  # noqa: E731
    loop = ClosedLoop.of(metric.scaling, step, metric, 4)
    h = np.asarray(metric.scaling.half_width, np.float64)
    a_z = np.diag(1 / h) @ a_x @ np.diag(h)
    theta = thetas[0].astype(np.float64)
    exact = np.linalg.svd(theta @ a_z @ np.linalg.pinv(theta), compute_uv=False)[0]
    out = rate_bound(loop, jnp.zeros(4), jnp.full(4, 0.5), taylor=False)
    assert float(out.bound) == pytest.approx(exact, rel=1e-6)


def test_the_report_shows_the_guaranteed_starts_or_none(tmp_path):
    from contractlearn.report import verified_section
    row = {"verified_fraction": 0.0, "falsified_fraction": 0.028, "undecided_fraction": 0.972,
           "largest_centred_box": 0.0759, "visited_in_verified": 0.0, "guarantee": None, "guaranteed_starts": None}
    basin = {"volume_fraction": 2.5e-9, "box_fraction": 0.0119, "contains_region": False}
    invariant = {"volume_fraction": 0.97, "rate": 0.998, "boxes": 10, "contains_x0": True}
    doc = {"a/true": {**row, "guarantee": "every start ...", "guaranteed_starts": basin, "invariant_set": invariant,
                      "x0_verified_fraction": 0.985},
           "b/learned": {**row, "transfer": {"data_points": 7992, "verdict": "if the model's error ... closes"}},
           "c/true": {**row, "guarantee": "every start in X0 ...", "x0_verified_fraction": 0.99,
                      "guaranteed_starts": {**basin, "contains_x0": True}},
           "d/true": {**row, "guarantee": "every start in the region ...", "guaranteed_starts":
                      {**basin, "contains_region": True, "contains_x0": False}},
           "e/true": {**row, "guarantee": "every start in X0 converges ...", "guaranteed_starts":
                      {**basin, "contains_x0": False}, "lyapunov": {"holds": True}},
           "f/true": {**row, "guaranteed_starts": {**basin, "contains_x0": False}, "lyapunov": {"holds": False}}}
    (tmp_path / "verification.json").write_text(json.dumps(doc))
    lines = verified_section(tmp_path)
    a_row = next(line for line in lines if line.startswith("| a/true"))
    b_row = next(line for line in lines if line.startswith("| b/learned"))
    assert "| all of X0 |" in next(line for line in lines if line.startswith("| c/true"))
    assert "| all of the region |" in next(line for line in lines if line.startswith("| d/true"))
    assert "| all of X0 (a Lyapunov function carries them to the ball) |" in next(
        line for line in lines if line.startswith("| e/true"))
    assert "| 2.5e-09 / 0.0119 |" in next(line for line in lines if line.startswith("| f/true"))
    assert "| 2.5e-09 / 0.0119 |" in a_row and "every start ..." in a_row
    assert a_row.startswith("| a/true | 98.50% |") and "| 97.0% / yes |" in a_row
    assert b_row.startswith("| b/learned | 0.00% |")
    assert [c.strip() for c in b_row.split("|")].count("none") == 3  # no starts, no invariant set, no guarantee
    # the learned loop's transfer to the robot, under the table
    assert "- **b/learned, to the robot** (7992 data transitions in the verified ball): if the model's error ... closes." in lines


def test_the_largest_verified_ball_reaches_where_rho_stays_below_beta():
    """The cubic map: rho = 0.5 + 1.2 z1^2, and the E-norm is sqrt(1.01) times the 2-norm, so the E-ball
    of radius R keeps rho <= beta exactly while R <= sqrt(1.01) sqrt((beta - 0.5) / 1.2). Boxes that miss
    the ball are left out, not bounded; the search finds R within its bisection's reach."""
    from contractlearn.verify.basin import guaranteed_starts, largest_verified_ball
    from contractlearn.verify.branch import OUTSIDE
    loop, exact = _partly_contracting()
    beta = 0.9
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    settings = SearchSettings(beta=beta, budget_s=60.0, max_boxes=4000, batch=16)
    radius, part = largest_verified_ball(bounder(loop, exact), loop, np.zeros(2), lo, hi, settings)
    best = np.sqrt(1.01) * np.sqrt((beta - 0.5) / 1.2)
    assert 0.85 * best < radius <= best + 1e-12
    assert np.all(np.isin(part.verdict[part.leaves], (VERIFIED, OUTSIDE)))
    basin = guaranteed_starts(loop, part, np.zeros(2), lo, hi, ball=radius)
    assert basin.radius == pytest.approx(radius, rel=1e-6) and basin.rate <= beta


def test_boxes_are_dropped_only_when_they_miss_the_ball():
    """meets_ball on 2000 random boxes about an anisotropic ellipse: every dropped box has no point in the
    ball (its nearest point, found by a dense grid, lies outside), and most boxes that miss it are dropped."""
    from contractlearn.verify.basin import meets_ball
    lt = np.array([[2.0, 0.7], [0.0, 0.5]])
    keep = meets_ball(lt, np.zeros(2), 1.0)
    rng = np.random.default_rng(0)
    c = rng.uniform(-4, 4, (2000, 2))
    r = rng.uniform(0.05, 0.8, (2000, 2))
    kept = keep(c - r, c + r)
    g = np.linspace(-1, 1, 41)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    pts = c[:, None, :] + r[:, None, :] * grid[None]
    hits = np.min(np.linalg.norm(pts @ lt.T, axis=-1), axis=1) <= 1.0
    assert not np.any(hits & ~kept)
    assert np.sum(~kept) > 0.95 * np.sum(~hits) - 20


def test_verify_policy_on_a_linear_true_loop_verifies_the_region_and_guarantees_it():
    """End to end: a discrete linear system x+ = x_r + A (x - x_r) (the input ignored) with a constant
    metric. rho = sigma_max(Theta A_z Theta^+) everywhere (A_z: A in scaled coordinates), so the first box,
    X0 itself, is verified with that bound, X0 maps into itself (|A| has row sums below 1), and every start
    in X0 is guaranteed; the guaranteed ball about the fixed point x_r has the same rate."""
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems.custom import define_system
    from contractlearn.verify.verify import VerifyConfig, verify_policy
    a = np.array([[0.5, 0.2], [-0.1, 0.4]])
    x_ref = np.array([0.2, -0.1])
    system = define_system("linear", lambda x, u: jnp.asarray(x_ref) + jnp.asarray(a) @ (x - jnp.asarray(x_ref)),
                           state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-1.0], [1.0]), x_ref=x_ref,
                           initial_box=([-0.8, -1.1], [1.2, 0.9]), discrete=True, horizon=20)
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(0))
    policy = Policy(system, key=jax.random.PRNGKey(1))
    result, part = verify_policy(system, None, policy, metric, dynamics="true",
                                 config=VerifyConfig(boxes=4000, centred_boxes=256, starts=16, taylor=False))
    theta = np.asarray(metric(jnp.zeros(2, jnp.float32)), np.float64)
    exact = np.linalg.svd(theta @ a @ np.linalg.pinv(theta), compute_uv=False)[0]  # the same A: X is a square
    assert result.verified_fraction == 1.0 and result.boxes == {"verified": 1, "falsified": 0, "undecided": 0}
    assert float(part.bound[0]) == pytest.approx(exact, rel=1e-6)
    assert result.forward_invariant and result.guarantee.startswith("every start in the region converges")
    assert result.invariant_set == {"volume_fraction": 1.0, "rate": pytest.approx(exact, rel=1e-6), "boxes": 1,
                                    "contains_x0": True}
    assert result.x0_verified_fraction == 1.0
    assert result.visited_in_verified == 1.0
    basin = result.guaranteed_starts
    assert basin["rate"] == pytest.approx(exact, rel=1e-6) and basin["fixed_point_within"] < 1e-12
    np.testing.assert_allclose(basin["centre"], np.asarray(metric.scaling.to_scaled(jnp.asarray(x_ref))), atol=1e-7)
    json.dumps(result.to_json())


def _unit_partition(verdicts, images):
    """The 1-D region [0, k] bisected into k unit leaves (k a power of 2), with the verdicts and image
    enclosures given, leaf by leaf from the left."""
    k = len(verdicts)
    part = Partition.root([0.0], [float(k)])
    while part.leaves.size < k:
        part.split(part.leaves, np.zeros(part.leaves.size, int))
    leaves = part.leaves[np.argsort(part.lo[part.leaves, 0])]
    for leaf, verdict, (g_lo, g_hi) in zip(leaves, verdicts, images):
        part.verdict[leaf], part.bound[leaf] = verdict, 0.5 if verdict == VERIFIED else np.inf
        part.g_lo[leaf, 0], part.g_hi[leaf, 0] = g_lo, g_hi
    return part, leaves


def test_forward_invariant_leaves_peel_every_chain_that_reaches_a_bad_leaf():
    """Unit leaves of [0, 8]. [3,4] is not verified and [7,8] maps outside. [2,3] maps onto [2.5, 3.2],
    meeting [3,4], and [1,2] onto [1.5, 2.5], meeting [2,3]: both peel, as does [6,7], meeting [7,8].
    [0,1] maps into itself, [4,5] and [5,6] each into themselves: U* is those three, in two components."""
    from contractlearn.verify.invariance import forward_invariant_leaves, invariant_component
    part, leaves = _unit_partition([VERIFIED, VERIFIED, VERIFIED, UNDECIDED, VERIFIED, VERIFIED, VERIFIED, VERIFIED],
                                   [(0.2, 0.8), (1.5, 2.5), (2.5, 3.2), (3.0, 3.5), (4.2, 4.8), (5.2, 5.8),
                                    (6.5, 7.5), (7.6, 8.4)])
    assert sorted(forward_invariant_leaves(part).tolist()) == sorted(leaves[[0, 4, 5]].tolist())
    found = invariant_component(part, np.array([0.5]))
    assert found.leaves.tolist() == [leaves[0]] and found.volume_fraction == pytest.approx(1 / 8)
    assert found.contains(part, [0.1], [0.9]) and not found.contains(part, [0.5], [1.5])
    pair = invariant_component(part, np.array([5.5]))
    assert sorted(pair.leaves.tolist()) == sorted(leaves[[4, 5]].tolist()) and pair.volume_fraction == 0.25
    assert pair.contains(part, [4.0], [6.0]) and not pair.contains(part, [4.0], [6.01])
    assert invariant_component(part, np.array([1.5])) is None  # peeled
    assert invariant_component(part, np.array([6.5])) is None
    none = part.meeting(np.zeros((0, 1)), np.zeros((0, 1)))
    assert none[0].shape == none[1].shape == (0,)
    part.verdict[leaves] = UNDECIDED  # nothing verified: no set at all
    assert forward_invariant_leaves(part).size == 0 and invariant_component(part, np.array([0.5])) is None


def test_an_invariant_component_must_map_into_itself():
    """[0,1] and [3,4] map into themselves, [1,2] and [2,3] into [3,4]: U* is all four, one component. A
    second case: [1,2] is not verified and [0,1] maps into [2,3]: [0,1] is in U* but alone in its
    component, which it maps out of, so no guarantee holds from it; [2,4] is one."""
    from contractlearn.verify.invariance import invariant_component
    part, leaves = _unit_partition([VERIFIED] * 4, [(0.2, 0.8), (3.1, 3.4), (3.2, 3.9), (3.3, 3.6)])
    found = invariant_component(part, np.array([0.5]))
    assert sorted(found.leaves.tolist()) == sorted(leaves.tolist()) and found.volume_fraction == 1.0
    part, leaves = _unit_partition([VERIFIED, UNDECIDED, VERIFIED, VERIFIED],
                                   [(2.2, 2.8), (0.0, 3.0), (3.2, 3.9), (3.3, 3.6)])
    assert invariant_component(part, np.array([0.5])) is None
    assert sorted(invariant_component(part, np.array([2.5])).leaves.tolist()) == sorted(leaves[2:].tolist())


def test_the_invariant_component_of_the_cubic_map_is_its_verified_strip_and_its_starts_converge():
    """The cubic map on [-1, 1]^2 with beta = 0.95: rho <= beta exactly on the strip |z1| <= 0.612, which
    g maps into |z1| <= 0.40, so every verified leaf is kept (their images lie well inside the strip):
    C is the verified share of the region. Starts sampled in C stay in C's leaves and converge to 0."""
    from contractlearn.verify.invariance import invariant_component
    loop, exact = _partly_contracting()
    part, _ = search(bounder(loop, exact), np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
                     SearchSettings(beta=0.95, budget_s=60.0, max_boxes=4000, batch=64))
    found = invariant_component(part, np.zeros(2))
    assert found is not None and found.rate <= 0.95
    assert found.volume_fraction == pytest.approx(part.fraction(VERIFIED), rel=1e-12)
    assert found.contains(part, np.array([-0.5, -1.0]), np.array([0.5, 1.0]))
    rng = np.random.default_rng(1)
    z = rng.uniform(-1, 1, (4000, 2))
    z = z[np.isin(part.locate(z), found.leaves)]
    assert len(z) > 1000
    for _ in range(60):
        assert np.all(np.isin(part.locate(z), found.leaves))
        z = np.stack([0.5 * z[:, 0] + 0.4 * z[:, 0] ** 3, 0.5 * z[:, 1]], axis=1)
    assert np.max(np.abs(z)) < 1e-12


def test_no_invariant_component_where_every_trajectory_leaves_the_region():
    """z+ = 0.5 z + (0.4, 0) on [-0.5, 0.5]^2: verified everywhere (rho = 0.5), but its fixed point (0.8, 0)
    lies outside, so every leaf's image chain leaves the region: U* is empty."""
    from contractlearn.verify.invariance import forward_invariant_leaves, invariant_component
    theta = np.concatenate([np.eye(2), 0.1 * np.eye(2)])
    loop = ClosedLoop(lambda z: 0.5 * z + jnp.asarray([0.4, 0.0]), _theta_const(theta), 2)
    part, _ = search(bounder(loop, lambda z: 0.5 + 0.0 * z[0]), np.array([-0.5, -0.5]), np.array([0.5, 0.5]),
                     SearchSettings(beta=0.999, budget_s=10.0, max_boxes=64, batch=16))
    part.split(part.leaves, np.zeros(part.leaves.size, int))  # more than one leaf, all verified below
    children = part.leaves
    out, _ = bounder(loop, lambda z: 0.5 + 0.0 * z[0])(jnp.asarray(0.5 * (part.lo[children] + part.hi[children])),
                                                       jnp.asarray(0.5 * (part.hi[children] - part.lo[children])))
    part.bound[children], part.g_lo[children], part.g_hi[children] = out.bound, out.g_lo, out.g_hi
    part.verdict[children] = VERIFIED
    assert forward_invariant_leaves(part).size == 0
    assert invariant_component(part, np.zeros(2)) is None


def test_the_ball_inside_the_searched_partition_reaches_its_nearest_unverified_leaf():
    """The cubic map on [-1, 1]^2, beta = 0.95. With Theta = [I; 0.1 I] the E-norm is sqrt(1.01) times the
    2-norm, so the largest E-ball about 0 that meets only verified leaves has radius sqrt(1.01) times the
    Euclidean distance from 0 to the nearest leaf not verified; the leaves that miss it become OUTSIDE."""
    from contractlearn.verify.basin import ball_in_partition, e_norm_factor
    from contractlearn.verify.branch import OUTSIDE
    loop, exact = _partly_contracting()
    part, _ = search(bounder(loop, exact), np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
                     SearchSettings(beta=0.95, budget_s=60.0, max_boxes=4000, batch=64))
    lt = e_norm_factor(loop, np.zeros(2))
    leaves = part.leaves
    bad = leaves[part.verdict[leaves] != VERIFIED]
    nearest = np.min(np.linalg.norm(np.clip(0.0, part.lo[bad], part.hi[bad]), axis=1))
    radius, ball = ball_in_partition(part, lt, np.zeros(2))
    assert radius == pytest.approx(np.sqrt(1.01) * nearest, rel=1e-6) and radius <= np.sqrt(1.01) * nearest
    kept = leaves[ball.verdict[leaves] != OUTSIDE]
    assert np.all(part.verdict[kept] == VERIFIED)
    gap = np.linalg.norm(np.clip(0.0, part.lo[leaves], part.hi[leaves]), axis=1) * np.sqrt(1.01)
    assert np.all(np.isin(leaves[gap < radius * (1 - 1e-6)], kept))  # every leaf the ball meets is kept


def test_the_metric_ball_holding_x0_carries_the_guarantee_where_x0_is_not_forward_invariant():
    """x+ = x_r + A (x - x_r) with A = 0.3 R(0.8) (a contraction that rotates) and a constant metric. X0
    lies off-centre about x_r, so its image leaves it: no union of its boxes is forward invariant. The
    metric ball about the fixed point x_r that holds X0 is: its radius is the largest metric distance
    from x_r to X0's corners (a = b and e = 0 here), it is verified whole, and so every start in X0 is
    guaranteed."""
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems.custom import define_system
    from contractlearn.verify.verify import VerifyConfig, verify_policy
    c, s = math.cos(0.8), math.sin(0.8)
    a = 0.3 * np.array([[c, -s], [s, c]])
    x_ref = np.array([0.05, -0.25])
    system = define_system("rotation", lambda x, u: jnp.asarray(x_ref) + jnp.asarray(a) @ (x - jnp.asarray(x_ref)),
                           state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-1.0], [1.0]), x_ref=x_ref,
                           initial_box=([0.0, -0.3], [1.0, 0.5]), discrete=True, horizon=20)
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(0))
    policy = Policy(system, key=jax.random.PRNGKey(1))
    theta = np.asarray(metric(jnp.zeros(2, jnp.float32)), np.float64)
    exact = np.linalg.svd(theta @ a @ np.linalg.pinv(theta), compute_uv=False)[0]
    assert exact < 0.9  # the metric's own rate, the same at every state
    result, _ = verify_policy(system, None, policy, metric, dynamics="true",
                              config=VerifyConfig(boxes=4000, centred_boxes=256, x0_ball_boxes=4000, starts=16))
    assert result.forward_invariant is False and result.invariant_set is None
    z = lambda x: np.asarray(metric.scaling.to_scaled(jnp.asarray(x, jnp.float64)), np.float64)  # noqa: E731
    corners = np.array([[x, y] for x in (0.0, 1.0) for y in (-0.3, 0.5)])
    farthest = max(np.linalg.norm(theta @ (z(k) - z(x_ref))) for k in corners)
    ball = result.x0_ball
    assert ball["verified"] and ball["radius"] == pytest.approx(farthest, rel=1e-5)
    assert ball["boxes"]["falsified"] == ball["boxes"]["undecided"] == 0
    basin = result.guaranteed_starts
    assert basin["contains_x0"] and basin["contains_region"]  # the region is X0; no ball inside X0 holds it
    assert basin["radius"] >= farthest and basin["rate"] == pytest.approx(exact, rel=1e-6)
    assert result.guarantee.startswith("every start in the region ")


def test_metric_ball_points_fill_the_smallest_metric_ball_about_x_ref_that_holds_the_box():
    """Theta = [[2, 1], [0, 1]] (2 x 2), x_r at the origin of a box [-1, 1]^2 state box: the ball's radius
    is the largest ||Theta c|| over the corners c of [low, high], every point lies in it, and points reach
    its edge."""
    from contractlearn.contraction import metric_ball_points, sample_ball
    from contractlearn.scaling import StateScaling
    from contractlearn.systems import Box
    theta = jnp.array([[2.0, 1.0], [0.0, 1.0]])
    scaling = StateScaling.from_box(Box([-1.0, -1.0], [1.0, 1.0]))
    low, high = jnp.array([-0.2, -0.1]), jnp.array([0.5, 0.3])
    unit = sample_ball(jax.random.PRNGKey(0), (4000,), 2, 1.0)
    pts = np.asarray(metric_ball_points(lambda x: theta, scaling, jnp.zeros(2), low, high, unit))
    corners = np.array([[x, y] for x in (-0.2, 0.5) for y in (-0.1, 0.3)])
    radius = np.max(np.linalg.norm(corners @ np.asarray(theta).T, axis=1))
    assert radius == pytest.approx(math.hypot(1.3, 0.3))
    norms = np.linalg.norm(pts @ np.asarray(theta).T, axis=1)
    assert np.max(norms) <= radius * (1 + 1e-5) and np.max(norms) > 0.99 * radius
    assert np.mean(norms < 0.5 * radius) == pytest.approx(0.25, abs=0.03)  # uniform: (1/2)^2 of the area


def _cubic_system(x0_high: float):
    """x1+ = 0.5 x1 + 0.6 x1^3, x2+ = 0.4 x2: rho = 0.5 + 1.8 x1^2 in the identity metric, above 1 beyond
    |x1| = 0.527, yet every start with |x1| < sqrt(0.5 / 0.6) = 0.913 converges to 0 and every start beyond
    diverges (+-0.913 are fixed points)."""
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems.custom import define_system
    import equinox as eqx

    def step(x, u):
        return jnp.stack([0.5 * x[0] + 0.6 * x[0] ** 3, 0.4 * x[1]])
    system = define_system("cubic", step, state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-1.0], [1.0]),
                           x_ref=[0.0, 0.0], initial_box=([-x0_high, -0.5], [x0_high, 0.5]), discrete=True,
                           horizon=30)
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(0))
    metric = eqx.tree_at(lambda m: m.mlp.layers[-1].bias, metric, jnp.zeros_like(metric.mlp.layers[-1].bias))
    return system, step, metric, Policy(system, key=jax.random.PRNGKey(1))


def _rotation_system():
    """x+ = x_r + A (x - x_r), A = 0.3 R(0.8), x_r near X0's corner (the tests above)."""
    from contractlearn.policy import ContractionMetric, Policy
    from contractlearn.systems.custom import define_system
    c, s = math.cos(0.8), math.sin(0.8)
    a = 0.3 * np.array([[c, -s], [s, c]])
    x_ref = np.array([0.05, -0.25])
    step = lambda x, u: jnp.asarray(x_ref) + jnp.asarray(a) @ (x - jnp.asarray(x_ref))  # noqa: E731
    system = define_system("rotation", step, state_box=([-2.0, -2.0], [2.0, 2.0]), control_box=([-1.0], [1.0]),
                           x_ref=x_ref, initial_box=([0.0, -0.3], [1.0, 0.5]), discrete=True, horizon=20)
    metric = ContractionMetric(system, constant=True, key=jax.random.PRNGKey(0))
    return system, step, a, metric, Policy(system, key=jax.random.PRNGKey(1))


def _lyapunov_values(cert, z):
    p, P = np.asarray(cert["centre"]), np.asarray(cert["P"])
    return np.einsum("ki,ij,kj->k", z - p, P, z - p)


def test_a_lyapunov_function_carries_x0_of_a_linear_loop_and_its_rate_is_no_better_than_the_exact_one():
    """The rotating contraction, with neither the metric ball that holds X0 nor the tubes searched: the
    guaranteed ball is small and inside X0. A quadratic V falls on all of {V <= 1}, which holds X0. For a
    linear map the largest V(g(z)) / V(z) is the same on every ray: the top eigenvalue of P^-1 A^T P A
    (A acts unchanged on scaled states, whose scale is the same on both axes). The proven rate^2 lies
    between it and the threshold the proof must meet, and every sampled start lies in the ball after the
    steps reported."""
    from contractlearn.verify.verify import VerifyConfig, verify_policy
    system, step, a, metric, policy = _rotation_system()
    result, _ = verify_policy(system, None, policy, metric, dynamics="true",
                              config=VerifyConfig(boxes=4000, centred_boxes=256, x0_ball=False,
                                                  lyapunov_cells=20_000, starts=16))
    basin, cert = result.guaranteed_starts, result.lyapunov
    assert not basin["contains_x0"] and cert["holds"] and cert["cells"]["undecided"] == 0
    assert result.guarantee.startswith("every start in X0 converges") and "V(z)" in result.guarantee
    P = np.asarray(cert["P"])
    exact = np.max(np.linalg.eigvals(np.linalg.solve(P, a.T @ P @ a)).real)
    assert exact - 1e-9 <= cert["rate"] ** 2 <= 1.0 - 0.5 * (1.0 - cert["fitted_rate"] ** 2) + 1e-12
    to_z = lambda x: np.asarray(metric.scaling.to_scaled(jnp.asarray(x, F64)), np.float64)  # noqa: E731
    corners = np.array([[x, y] for x in (0.0, 1.0) for y in (-0.3, 0.5)])
    assert np.all(_lyapunov_values(cert, to_z(corners)) <= 1.0 + 1e-9)
    xs = np.asarray(system.initial_box.sample(jax.random.PRNGKey(3), 2000), np.float64)
    for _ in range(cert["steps"]):
        xs = np.asarray(jax.vmap(lambda x: step(x, None))(jnp.asarray(xs)))
    theta = np.asarray(metric(jnp.zeros(2, jnp.float32)), np.float64)
    lt = np.linalg.cholesky(theta.T @ theta).T
    assert np.all(np.linalg.norm((to_z(xs) - np.asarray(basin["centre"])) @ lt.T, axis=1) <= basin["radius"])


def test_a_lyapunov_function_holds_x0_of_the_cubic_map_inside_its_converging_strip():
    """The cubic map with X0 = [-0.8, 0.8] x [-0.5, 0.5], where rho reaches 1.65: V falls on {V <= 1},
    which holds X0. Its states stay inside |x1| < 0.913, since V cannot fall at the fixed points +-0.913.
    At sampled states of {V <= 1} outside {V <= v_0}, V(g(z)) / V(z) never exceeds the proven rate^2."""
    from contractlearn.verify.lyapunov import sample_ellipsoid
    from contractlearn.verify.verify import VerifyConfig, verify_policy
    system, step, metric, policy = _cubic_system(0.8)
    result, _ = verify_policy(system, None, policy, metric, dynamics="true",
                              config=VerifyConfig(boxes=4000, centred_boxes=256, x0_ball=False,
                                                  lyapunov_cells=20_000, starts=16))
    cert = result.lyapunov
    assert result.falsified_fraction > 0 and not result.guaranteed_starts["contains_x0"]
    assert cert["holds"] and result.guarantee.startswith("every start in X0 converges")
    p, P = np.asarray(cert["centre"]), np.asarray(cert["P"])
    half = np.sqrt(np.diag(np.linalg.inv(P)))  # {V <= 1}'s half-widths, scaled (x = 2 z here)
    assert 0.8 <= 2 * half[0] < math.sqrt(0.5 / 0.6)
    z = sample_ellipsoid(p, P, 20000, np.random.default_rng(0))
    v = _lyapunov_values(cert, z)
    z = z[v > cert["inner_level"]]
    gz = np.asarray(metric.scaling.to_scaled(jax.vmap(lambda x: step(x, None))(metric.scaling.from_scaled(
        jnp.asarray(z, F64)))), np.float64)
    ratio = _lyapunov_values(cert, gz) / _lyapunov_values(cert, z)
    assert np.max(ratio) <= cert["rate"] ** 2


def test_no_lyapunov_function_is_proven_where_x0_holds_a_start_that_diverges():
    """X0 = [-0.95, 0.95] x [-0.5, 0.5] holds the fixed points +-0.913, where V cannot fall: whatever V the
    fit proposes, the proof does not hold."""
    from contractlearn.verify.verify import VerifyConfig, verify_policy
    system, _, metric, policy = _cubic_system(0.95)
    result, _ = verify_policy(system, None, policy, metric, dynamics="true",
                              config=VerifyConfig(boxes=4000, centred_boxes=256, x0_ball=False,
                                                  lyapunov_cells=4000, starts=16))
    assert not result.lyapunov["holds"] and result.lyapunov["rate"] is None
    assert not result.guarantee.startswith("every start in X0")


@pytest.mark.parametrize("field,value", [("beta", 1.0), ("delta", 0.0), ("delta", 1.0), ("boxes", 0),
                                         ("lyapunov_cells", -3)])
def test_a_verify_config_out_of_range_is_refused_naming_the_field(field, value):
    from contractlearn.errors import InputError
    from contractlearn.verify import VerifyConfig

    with pytest.raises(InputError, match=field):
        VerifyConfig(**{field: value})
