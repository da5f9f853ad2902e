"""Each bound rule of `verify`, sampled against the exact function, through both interpreters (the
mean-value enclosures and the Taylor models): integer powers -3 to 4, reciprocals and divisions whose
denominators cross 0, sin and cos on boxes beyond +-pi, silu and a function that only has its name,
and random compositions of them. A rule that is wrong fails here at a sampled point."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contractlearn  # noqa: F401  (float64 on)
from contractlearn import networks
from contractlearn.verify import ClosedLoop, enclose, mean_value_rate_bound, rate_bound
from contractlearn.verify.enclosure import F64
from contractlearn.verify.taylor_model import taylor_models

#: boxes [lo, hi] of one variable: positive, negative, crossing 0, touching 0, and wide ones beyond +-pi
BOXES = [(1.5, 2.5), (-2.5, -1.5), (-0.5, 0.7), (0.0, 1.0), (-1.0, 0.0), (0.3, 0.31), (-7.0, 9.0), (2.0, 11.0)]


def _points(lo, hi, n=2001):
    return jnp.linspace(lo, hi, n, dtype=F64)


def _boxes(boxes):
    lo, hi = np.asarray(boxes, float).T
    return jnp.asarray(0.5 * (lo + hi), F64)[:, None], jnp.asarray(0.5 * (hi - lo), F64)[:, None]


def _check_enclosures(fn, boxes):
    """Mean-value form, on each box at once: values within [lo, hi] and derivatives within
    [jc - jr, jc + jr] at every sampled point; a pole inside a box leaves it unbounded."""
    c, r = _boxes(boxes)
    e = jax.jit(jax.vmap(lambda cc, rr: enclose(lambda z: fn(z[0]), cc, rr)))(c, r)
    elo, ehi, jc, jr = (np.asarray(x).reshape(len(boxes)) for x in (e.lo, e.hi, e.jc, e.jac_radius))
    for i, (lo, hi) in enumerate(boxes):
        assert elo[i] <= ehi[i], (lo, hi, elo[i], ehi[i])
        zs = _points(lo, hi)
        vals, slopes = np.asarray(jax.vmap(fn)(zs)), np.asarray(jax.vmap(jax.grad(fn))(zs))
        finite, ok = np.isfinite(vals), np.isfinite(slopes)
        assert np.all(vals[finite] >= elo[i] - 1e-9 * (1 + abs(elo[i])))
        assert np.all(vals[finite] <= ehi[i] + 1e-9 * (1 + abs(ehi[i])))
        assert np.all(np.abs(slopes[ok] - jc[i]) <= jr[i] * (1 + 1e-9) + 1e-9)
        if not np.all(finite):  # a pole inside the box: nothing finite may be claimed
            assert ehi[i] == np.inf or elo[i] == -np.inf


def _check_taylor_models(fn, boxes):
    """Taylor models, on each box at once: values within [lo, hi] and within the remainder of the
    polynomial at every sampled point; no finite remainder over a pole."""
    c, r = _boxes(boxes)
    t = jax.jit(jax.vmap(lambda cc, rr: taylor_models(lambda z: fn(z[0]), cc, rr)))(c, r)
    tc, tlo, thi, te = (np.asarray(x).reshape(len(boxes)) for x in (t.c, t.lo, t.hi, t.e))
    tg, tH = np.asarray(t.g).reshape(len(boxes)), np.asarray(t.H).reshape(len(boxes))
    for i, (lo, hi) in enumerate(boxes):
        assert tlo[i] <= thi[i], (lo, hi, tlo[i], thi[i])
        zs = _points(lo, hi)
        vals = np.asarray(jax.vmap(fn)(zs))
        d = np.asarray(zs) - 0.5 * (lo + hi)
        finite = np.isfinite(vals)
        assert np.all(vals[finite] >= tlo[i] - 1e-9 * (1 + abs(tlo[i])))
        assert np.all(vals[finite] <= thi[i] + 1e-9 * (1 + abs(thi[i])))
        if np.isfinite(te[i]):
            assert np.all(finite)  # a finite remainder over a pole would be a false claim
            poly = tc[i] + tg[i] * d + 0.5 * tH[i] * d**2
            assert np.all(np.abs(vals - poly) <= te[i] * (1 + 1e-9) + 1e-9)


FUNCTIONS = {
    **{f"x**{k}": (lambda k: lambda x: jax.lax.integer_pow(x, k))(k) for k in range(-3, 5)},
    "reciprocal": lambda x: jax.lax.reciprocal(x),
    "2 / x": lambda x: 2.0 / x,
    "x / (x^2 - x + 0.3)": lambda x: x / (x**2 - x + 0.3),
    "1 / (x - 0.35)": lambda x: 1.0 / (x - 0.35),
    "sin": jnp.sin,
    "cos": jnp.cos,
    "sin(3x) cos(x)": lambda x: jnp.sin(3 * x) * jnp.cos(x),
    "silu": jax.nn.silu,
    # the library's activations and their slopes, each call enclosed as one function (networks.py)
    "networks.silu": lambda x: networks.silu(x),
    "networks.tanh": lambda x: networks.tanh(x),
    "d/dx networks.silu(2x - 1)": lambda x: jax.grad(lambda y: networks.silu(2.0 * y - 1.0))(x),
    "d/dx networks.tanh(x^2)": lambda x: jax.grad(lambda y: networks.tanh(y * y))(x),
}


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_every_primitive_rule_holds_at_sampled_points_through_both_interpreters(name):
    _check_enclosures(FUNCTIONS[name], BOXES)
    _check_taylor_models(FUNCTIONS[name], BOXES)


def test_negative_powers_of_a_positive_box_are_finite_and_ordered():
    """On [1.5, 2.5], x^-1 lies in [0.4, 0.667]: the bound is finite, ordered, and holds the range."""
    e = enclose(lambda z: z[0] ** -1, jnp.asarray([2.0], F64), jnp.asarray([0.5], F64))
    assert 0.4 - 1e-12 <= float(e.lo) <= 0.4 + 1e-9 and 2 / 3 - 1e-9 <= float(e.hi) <= 2 / 3 + 1e-12


def _rate_loop(g, theta):
    return ClosedLoop(g, lambda z: jnp.asarray(theta, F64) + 0.0 * z[0], 1)


def test_a_map_whose_rate_exceeds_one_is_never_verified():
    """g(z) = 0.5 z + 0.01 / (z^2 - z + 0.3) with a constant metric on [0, 1]: the sampled rho reaches
    1.08 near z = 0.37, so no sound bound over the box may fall below it."""
    g = lambda z: 0.5 * z + 0.01 / (z**2 - z + 0.3)  # noqa: E731
    loop = _rate_loop(g, [[1.0], [0.1]])
    zs = _points(0.0, 1.0)[:, None]
    rho = np.abs(np.asarray(jax.vmap(lambda z: jax.jacfwd(g)(z)[0, 0])(zs)))  # a constant metric: |g'(z)|
    assert rho.max() > 1.05
    c, r = jnp.asarray([0.5], F64), jnp.asarray([0.5], F64)
    for bound in (mean_value_rate_bound(loop, c, r), rate_bound(loop, c, r, taylor_model=True).bound):
        assert float(bound) >= rho.max() * (1 - 1e-9)


def test_an_image_that_a_negative_power_makes_is_ordered_and_holds_the_true_image():
    """g(z) = ((z + 2) / 3.5)^-1 + 0.1 z - 1.6 on [0, 1]: its image lies in [0.15, 0.25]; the enclosure
    of g(box) that forward invariance reads must hold it, with lo <= hi."""
    g = lambda z: ((z + 2.0) / 3.5) ** -1 + 0.1 * z - 1.6  # noqa: E731
    loop = _rate_loop(g, [[1.0]])
    out = rate_bound(loop, jnp.asarray([0.5], F64), jnp.asarray([0.5], F64))
    image = np.asarray(jax.vmap(g)(_points(0.0, 1.0)[:, None]))
    assert float(out.g_lo[0]) <= float(out.g_hi[0])
    assert float(out.g_lo[0]) <= image.min() + 1e-12 and image.max() <= float(out.g_hi[0]) + 1e-12


def test_a_users_function_named_silu_is_enclosed_as_what_it_computes():
    @jax.jit
    def silu(x):  # not jax.nn.silu: x tanh(x)
        return x * jnp.tanh(x)

    boxes = [(-3.0, -1.0), (-0.5, 2.0), (1.0, 4.0)]
    _check_enclosures(silu, boxes)
    _check_taylor_models(silu, boxes)


def test_a_slope_is_enclosed_as_one_function_only_where_its_body_is_the_slope():
    """The slope rules take a call as silu' or tanh' only where its jaxpr is, equation by equation, the
    library's slope; a function named like it that computes something else is enclosed as what it
    computes, and both hold at sampled points."""
    from contractlearn.verify.ranges import same_computation

    def silu_slope_body(x):  # the library's name, another body: s (1 + x s)
        s = jax.nn.sigmoid(x)
        return s * (1.0 + x * s)

    def body(fn):
        return jax.make_jaxpr(jax.jit(fn))(jnp.ones(3)).jaxpr.eqns[0].params["jaxpr"].jaxpr
    assert same_computation(body(networks.silu_slope_body), networks.silu_slope_body)
    assert same_computation(body(networks.tanh_slope_body), networks.tanh_slope_body)
    assert not same_computation(body(silu_slope_body), networks.silu_slope_body)
    assert not same_computation(body(networks.tanh_slope_body), networks.silu_slope_body)
    # the rule is used: over [-0.5, 2] the library's silu' is enclosed as its exact range, silu' at the ends
    e = enclose(lambda z: networks.silu_slope(z), jnp.asarray([0.75], F64), jnp.asarray([1.25], F64))
    ends = np.asarray(networks.silu_slope_body(jnp.asarray([-0.5, 2.0], F64)))
    assert float(e.lo[0]) == pytest.approx(ends[0], abs=1e-12) and float(e.hi[0]) == pytest.approx(ends[1], abs=1e-12)
    boxes = [(-3.0, -1.0), (-0.5, 2.0), (1.0, 4.0)]
    for fn in (jax.jit(silu_slope_body), networks.silu_slope, networks.tanh_slope):
        _check_enclosures(fn, boxes)
        _check_taylor_models(fn, boxes)


def test_a_vector_over_a_scalar_and_the_derivative_of_log_are_enclosed():
    """A constant numerator of another shape than its denominator (jacfwd of log, a vector / scalar)."""
    c, r = jnp.asarray([1.5, 0.5], F64), jnp.asarray([0.2, 0.1], F64)
    fns = {"vector / scalar": lambda z: jnp.asarray([1.0, 2.0, 3.0], F64) / z[0],
           "jacfwd of log": lambda z: jax.jacfwd(lambda w: jnp.log(w[0]) * w)(z)}
    rng = np.random.default_rng(0)
    zs = jnp.asarray(c + r * rng.uniform(-1, 1, (500, 2)), F64)
    for name, fn in fns.items():
        for enc in (enclose(fn, c, r), taylor_models(fn, c, r)):
            vals = np.asarray(jax.vmap(fn)(zs))
            assert np.all(vals >= np.asarray(enc.lo)[None] - 1e-9), name
            assert np.all(vals <= np.asarray(enc.hi)[None] + 1e-9), name


@pytest.mark.parametrize("seed", range(6))
def test_random_compositions_of_the_rules_hold_at_sampled_points(seed):
    """Random networks of 2 inputs (6 of them): layers drawn from tanh, silu (JAX's and the library's, whose
    Jacobians call their slopes), sin, integer powers, reciprocals of a shifted square and sums; their values and Jacobians are held by both interpreters at 400 points, and
    each Taylor model holds the values within its remainder of its polynomial."""
    rng = np.random.default_rng(seed)
    widths = [2, *rng.integers(2, 5, size=2), 2]
    weights = [jnp.asarray(rng.normal(size=(b, a)) / np.sqrt(a), F64) for a, b in zip(widths, widths[1:])]
    acts = [rng.choice(["tanh", "silu", "net_tanh", "net_silu", "sin", "square", "cube", "recip", "inv2"])
            for _ in weights]
    table = {"tanh": jnp.tanh, "silu": jax.nn.silu, "net_tanh": networks.tanh, "net_silu": networks.silu,
             "sin": jnp.sin, "square": lambda x: x**2,
             "cube": lambda x: x**3, "recip": lambda x: 1.0 / (x**2 + 0.5), "inv2": lambda x: (x**2 + 1.0) ** -2}

    def fn(z):
        for w, a in zip(weights, acts):
            z = table[a](w @ z)
        return z

    c = jnp.asarray(rng.uniform(-1, 1, 2), F64)
    r = jnp.asarray(10 ** rng.uniform(-2, -0.3, 2), F64)
    zs = c + r * jnp.asarray(rng.uniform(-1, 1, (400, 2)), F64)
    vals, jacs = np.asarray(jax.vmap(fn)(zs)), np.asarray(jax.vmap(jax.jacfwd(fn))(zs))
    e = enclose(fn, c, r)
    je = enclose(jax.jacfwd(fn), c, r)
    t = taylor_models(fn, c, r)
    for lo, hi, v in ((e.lo, e.hi, vals), (je.lo, je.hi, jacs), (t.lo, t.hi, vals)):
        assert np.all(np.asarray(lo) <= np.asarray(hi))
        assert np.all(v >= np.asarray(lo)[None] - 1e-9) and np.all(v <= np.asarray(hi)[None] + 1e-9)
    assert np.all(np.abs(jacs - np.asarray(e.jc)[None]) <= np.asarray(e.jac_radius)[None] * (1 + 1e-9) + 1e-9)
    # each Taylor model holds the function within its remainder of its polynomial
    d = np.asarray(zs - c)
    poly = (np.asarray(t.c)[None] + np.einsum("ki,pi->pk", np.asarray(t.g), d)
            + 0.5 * np.einsum("kij,pi,pj->pk", np.asarray(t.H), d, d))
    ok = np.isfinite(np.asarray(t.e))
    assert np.all((np.abs(vals - poly) <= np.asarray(t.e)[None] * (1 + 1e-9) + 1e-10)[:, ok])


def test_a_range_out_of_order_by_rounding_keeps_its_bound_and_one_out_of_order_by_more_gets_none():
    """A point (zero radius) can come out with lo an ulp above hi from float64 rounding; that is rounding,
    which the bounds do not enclose, not a wrong rule, and the box keeps its bound. A range out of order
    by more than rounding gets no bound and an unbounded image."""
    from types import SimpleNamespace

    from contractlearn.verify.rate import BoxBound, _checked

    out = BoxBound(jnp.asarray(0.9), jnp.asarray([0.2]), jnp.asarray([0.2]), jnp.asarray([1.0]))
    hi = 0.17918195591555364
    rounding = SimpleNamespace(lo=jnp.asarray([hi + 1.7e-16]), hi=jnp.asarray([hi]))
    assert float(_checked(out, rounding).bound) == 0.9
    wrong = SimpleNamespace(lo=jnp.asarray([0.667]), hi=jnp.asarray([0.4]))  # x^-1 on [1.5, 2.5], as once enclosed
    checked = _checked(out, rounding, wrong)
    assert float(checked.bound) == np.inf and float(checked.g_hi[0]) == np.inf and float(checked.g_lo[0]) == -np.inf


def test_a_fixed_point_that_cannot_be_located_gives_no_guaranteed_ball_and_no_error():
    """Where g is unbounded at the estimate (its enclosure at a point is infinite), the fixed point's
    distance D is infinite, so no ball of starts is claimed; the Jacobian norms of such points are NaN."""
    from contractlearn.lipschitz import spectral_norms
    from contractlearn.verify.basin import estimate_fixed_point

    loop = ClosedLoop(lambda z: 0.5 * z, lambda z: jnp.eye(2, dtype=F64) + 0.0 * z[0], 2)
    est = estimate_fixed_point(loop, np.zeros(2), point_map=lambda z: np.full(2, np.inf))
    assert est.e == np.inf
    assert estimate_fixed_point(loop, np.zeros(2)).e == pytest.approx(0.0, abs=1e-12)  # g(0) = 0 is the point
    norms = spectral_norms(np.stack([np.diag([3.0, 1.0]), np.full((2, 2), np.nan)]))
    assert norms[0] == pytest.approx(3.0) and np.isnan(norms[1])
