"""Certificates (the paper's Section 5): what a trained contraction policy guarantees on the real system.

All quantities are in box-scaled units: states z = (x - c_X) / h_X and inputs w = (u - c_U) / h_U, the
coordinates in which lambda, Theta and the contraction rate are defined. So e_max, D, epsilon and every
Lipschitz constant below are dimensionless and comparable.

* Data fit: e_max = max ||z_{t+1} - f'(x_t, u_t)|| on the training and on the held-out episodes.
* Coverage: D = max over (x, u) in X x U of the distance to the nearest data point, from a dense uniform
  sample queried with a KD-tree, then refined by local maximisation. It is a *sampled lower bound*.
* Lipschitz constants (:mod:`contractlearn.lipschitz`) of f - f' (data-pair slopes), f', u,
  g = f'(x, u(x)), each Theta_ij (tau = sqrt(sum L_ij^2)) and C.
* gamma = max |Theta_ij| and epsilon = e_max + L_{f-f'} D (Lemma 1).
* Contraction on the data and on a uniform sample of X: the paper's criterion E_Delta[C] < 0 and the
  exact rate rho(x) = sigma_max(Theta(g(x)) J(x) Theta(x)^+), which decides contraction.
* zeta and Proposition 2's left-hand side, zeta + lambda (eps tau L_g + (eps tau + ||Theta||_F) L_{f-f'} (1 + L_u)),
  with ||Theta||_F <= sqrt(n^2 gamma^2 + n w_lb^2) for our 2n x n metric (the paper's n gamma is for n x n),
  with a verdict for each choice of Lipschitz estimate, and the largest L_{f-f'} that would still pass.

Proposition 2 certifies E_Delta[C] < 0 on the true system, the paper's averaged criterion, which does
not imply contraction; the rho figures say whether the metric certifies contraction of the learned
closed loop. Neither is a proof about the true system: D is a sampled lower bound and every
Lipschitz value but the naive bounds is an estimate.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .config import FrozenConfig
from .angles import angles_of, difference, on_torus, periodic, periodic_tree, periods_in_scaled_units
from .contraction import LAPACK_CHUNK, closed_loop, contraction_rates, contraction_terms, sample_ball
from .dynamics import DTYPE, LearnedDynamics
from .lipschitz import (CHOICES, MIN_PAIR_DISTANCE, LipschitzEstimate, NaiveBound, mlp_bound, pair_slopes, reverse_weibull,
                        spectral_norms)
from .policy import cast_floats
from .policy import ContractionMetric, Policy
from .scaling import StateScaling



@dataclasses.dataclass(frozen=True)
class CertifyConfig(FrozenConfig):
    """Sample sizes of :func:`certify`."""

    #: Uniform samples of X x U for the coverage D, and of X for contraction and Jacobian norms.
    coverage_samples: int = 50000
    refine_top: int = 32
    refine_steps: int = 50
    state_samples: int = 4096
    #: Data points at which C and rho are evaluated (all of them if fewer).
    data_points: int = 4096
    #: Displacements per point for E_Delta[C].
    displacements: int = 16
    lambda_: float = 0.1
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class Certificate:
    """The contents of ``certificate.json`` (see the module docstring for each figure)."""

    data_fit: dict[str, float]
    coverage: dict[str, Any]
    lipschitz: dict[str, dict[str, Any]]
    gamma: float
    tau: dict[str, float | None]
    epsilon: dict[str, float | None]
    contraction: dict[str, dict[str, Any]]
    zeta: dict[str, float | None]
    proposition2: dict[str, dict[str, Any]]
    verdict: dict[str, str]
    settings: dict[str, Any]
    time_s: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def theta_frobenius_bound(n: int, gamma: float, w_lb: float) -> float:
    """sup ||Theta||_F for the 2n x n metric [gamma tanh(A); w_lb I]: sqrt(n^2 gamma^2 + n w_lb^2).

    The paper's n gamma bounds an n x n Theta with entries up to gamma; ours has the extra w_lb I block."""
    return math.sqrt(n * n * gamma**2 + n * w_lb**2)


def proposition2(zeta: float, lam: float, eps: float, tau: float, l_g: float, l_ffp: float, l_u: float,
                 theta_f: float) -> dict[str, float | bool]:
    """Proposition 2's left-hand side and its terms (a pure function, so it can be checked by hand).
    ``theta_f`` bounds ||Theta||_F (:func:`theta_frobenius_bound`)."""
    term_metric = lam * eps * tau * l_g
    term_model = lam * (eps * tau + theta_f) * l_ffp * (1.0 + l_u)
    lhs = zeta + term_metric + term_model
    return {"zeta": zeta, "lambda_eps_tau_Lg": term_metric, "lambda_(eps_tau+Theta_F)_Lffp_(1+Lu)": term_model,
            "lhs": lhs, "margin": -lhs, "holds": bool(lhs < 0)}


def largest_passing_l_ffp(zeta: float, lam: float, e_max: float, d: float, tau: float, l_g: float, l_u: float,
                          theta_f: float) -> float | None:
    """The largest L_{f-f'} for which Proposition 2 would hold, with epsilon = e_max + L D.

    The left-hand side is a L^2 + b L + c with a = lam D tau (1 + L_u),
    b = lam (D tau L_g + (e_max tau + theta_f)(1 + L_u)), c = zeta + lam e_max tau L_g; ``None`` if c >= 0.
    """
    a = lam * d * tau * (1.0 + l_u)
    b = lam * (d * tau * l_g + (e_max * tau + theta_f) * (1.0 + l_u))
    c = zeta + lam * e_max * tau * l_g
    if c >= 0:
        return None
    if a == 0:
        return -c / b if b > 0 else math.inf
    return (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)


def _scaled_input(system):
    hx = np.asarray(system.state_box.half_width)
    hu = np.asarray(system.control_box.half_width)
    cx = np.asarray(system.state_box.center)
    cu = np.asarray(system.control_box.center)
    return cx, hx, cu, hu


def dynamics_bound(model: LearnedDynamics, system) -> float | None:
    """A valid upper bound on the Lipschitz constant of (z, w) -> z' for the learned model (``None`` for
    a model that is not a :class:`LearnedDynamics`)."""
    if not isinstance(model, LearnedDynamics):
        return None
    cx, hx, cu, hu = _scaled_input(system)
    fstd = np.asarray(model.feature_std, np.float64)
    # features: non-angle states, then sin and cos of each angle, then the inputs; each feature
    # depends on one input coordinate, so the input map's norm is its largest column norm
    keep = [i for i in range(model.n) if i not in model.angle_indices]
    col = np.zeros(model.n + model.m)
    for f, i in enumerate(keep):
        col[i] = hx[i] / fstd[f]
    na = len(model.angle_indices)
    for a, i in enumerate(model.angle_indices):
        col[i] = hx[i] * max(1.0 / fstd[len(keep) + a], 1.0 / fstd[len(keep) + na + a])
    for j in range(model.m):
        col[model.n + j] = hu[j] / fstd[len(keep) + 2 * na + j]
    l_in = float(col.max())
    l_out = float(np.max(np.asarray(model.delta_std, np.float64) / hx))
    return 1.0 + l_out * mlp_bound(model.mlp, model.activation) * l_in


def certify_policy(system, model: LearnedDynamics, policy: Policy, metric: ContractionMetric, train, held_out,
            config: CertifyConfig = CertifyConfig(), *, progress: Callable[[str], None] | None = None) -> Certificate:
    """Compute the certificate of ``policy`` with ``metric`` on ``model`` (see the module docstring).

    ``train`` and ``held_out`` are :class:`~contractlearn.data.Dataset` splits (the model's).
    """
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    rng = np.random.default_rng(config.seed)
    key = jax.random.PRNGKey(config.seed)
    n, m = system.n, system.m
    cx, hx, cu, hu = _scaled_input(system)
    scaling = StateScaling.from_box(system.state_box)
    lam = config.lambda_
    # the residuals in float64: float32 rounding of near-identical states would set L_{f-f'} (verify/transfer.py)
    model64 = cast_floats(model, jnp.float64)
    f_b = jax.jit(jax.vmap(lambda x, u: model64(x, u)))
    g = closed_loop(model, policy)

    # --- data fit ---------------------------------------------------------------------------------
    say("data fit")
    fit = {}
    residuals = {}
    for label, ds in (("train", train), ("held_out", held_out)):
        pred = np.asarray(f_b(jnp.asarray(ds.states, jnp.float64), jnp.asarray(ds.controls, jnp.float64)), np.float64)
        r = difference(ds.next_states, pred, angles_of(system)) / hx
        residuals[label] = r
        fit[f"e_max_{label}"] = float(np.linalg.norm(r, axis=1).max())
    e_max = max(fit["e_max_train"], fit["e_max_held_out"])

    # --- coverage D ------------------------------------------------------------------------------
    say("coverage")
    data_zw = np.concatenate([(np.concatenate([train.states, held_out.states]) - cx) / hx,
                              (np.concatenate([train.controls, held_out.controls]) - cu) / hu], axis=1)
    # angles are on a circle: distances in X x U go the short way round (no period for the inputs)
    period_zw = periods_in_scaled_units(angles_of(system), hx, extra=m)
    nearest = nearest_distance(data_zw, period=period_zw)
    samples = rng.uniform(-1, 1, (config.coverage_samples, n + m))
    dist = nearest(samples)
    sampled_d = float(dist.max())
    top = samples[np.argsort(dist)[-config.refine_top:]]
    best = dist[np.argsort(dist)[-config.refine_top:]]
    step = 0.1
    for _ in range(config.refine_steps):
        trial = np.clip(top + step * rng.normal(size=top.shape), -1, 1)
        d_trial = nearest(trial)
        better = d_trial > best
        top[better], best[better] = trial[better], d_trial[better]
        step *= 0.95
    coverage = {"D": float(best.max()), "D_before_refinement": sampled_d, "samples": config.coverage_samples,
                "kind": "sampled lower bound (uniform sample of X x U, refined by local maximisation)",
                "worst_point_scaled": top[int(np.argmax(best))].tolist()}

    # --- Lipschitz constants -------------------------------------------------------------------
    say("Lipschitz constants")
    xs_u = cx + hx * rng.uniform(-1, 1, (config.state_samples, n))
    us_u = cu + hu * rng.uniform(-1, 1, (config.state_samples, m))
    lips: dict[str, LipschitzEstimate] = {}
    lips["f_minus_fprime"] = reverse_weibull(rng.permutation(pair_slopes(
        data_zw[: len(train.states)], residuals["train"], seed=config.seed, period=period_zw,
        min_distance=MIN_PAIR_DISTANCE)), seed=config.seed)

    def f_scaled(zw):
        x = jnp.asarray(cx, DTYPE) + jnp.asarray(hx, DTYPE) * zw[:n]
        u = jnp.asarray(cu, DTYPE) + jnp.asarray(hu, DTYPE) * zw[n:]
        return (model(x, u) - jnp.asarray(cx, DTYPE)) / jnp.asarray(hx, DTYPE)

    zw_u = np.concatenate([(xs_u - cx) / hx, (us_u - cu) / hu], axis=1)
    j_f = np.asarray(jax.jit(jax.vmap(jax.jacfwd(f_scaled)))(jnp.asarray(zw_u, DTYPE)))
    l_f_naive = dynamics_bound(model, system)
    lips["fprime"] = reverse_weibull(spectral_norms(j_f), seed=config.seed, naive_bound=l_f_naive)

    def u_scaled(z):
        return (policy(scaling.from_scaled(z)) - policy.u_center) / policy.u_half

    zs_u = jnp.asarray((xs_u - cx) / hx, DTYPE)
    j_u = np.asarray(jax.jit(jax.vmap(jax.jacfwd(u_scaled)))(zs_u))
    l_u_naive = mlp_bound(policy.mlp, "tanh")
    lips["u"] = reverse_weibull(spectral_norms(j_u), seed=config.seed, naive_bound=l_u_naive)

    def g_scaled(z):
        return scaling.to_scaled(g(scaling.from_scaled(z)))

    j_g = np.asarray(jax.jit(jax.vmap(jax.jacfwd(g_scaled)))(zs_u))
    lips["g"] = reverse_weibull(spectral_norms(j_g), seed=config.seed,
                                naive_bound=None if l_f_naive is None else l_f_naive * math.sqrt(1.0 + l_u_naive**2))

    def theta_scaled(z):
        return metric(scaling.from_scaled(z))[:n].reshape(-1)  # the constant w_lb I block has L = 0

    j_t = np.asarray(jax.jit(jax.vmap(jax.jacfwd(theta_scaled)))(zs_u))  # [N, n*n, n]
    entry_norms = np.linalg.norm(j_t, axis=2)  # gradient norm of each entry, [N, n*n]
    entry_sampled = entry_norms.max(axis=0)
    # 20 bootstrap refits per entry: with n^2 = 100 entries on the drone, 100 refits each took minutes
    entry_evt = np.array([reverse_weibull(entry_norms[:, e], seed=config.seed, bootstrap=20).evt_upper
                          for e in range(n * n)])
    entry_naive = np.array([metric.gamma * mlp_bound(metric.mlp, "tanh", rows=e) for e in range(n * n)])
    entry_evt = np.minimum(entry_evt, entry_naive)  # the naive bound is valid; an EVT value above it is not
    tau = {choice.kind: float(np.sqrt(np.sum(entries**2)))
           for choice, entries in zip(CHOICES, (entry_sampled, entry_evt, entry_naive))}
    theta_entries = {"sampled_max": entry_sampled.reshape(n, n).tolist(), "evt_upper": entry_evt.reshape(n, n).tolist(),
                     "naive_bound": entry_naive.reshape(n, n).tolist(),
                     "note": "Lipschitz constants of the entries Theta_ij of the top block; the w_lb I block is constant"}

    # --- contraction on the data and on X --------------------------------------------------------
    say("contraction (C and rho)")
    data_states = np.concatenate([train.states, held_out.states])
    pick = rng.choice(len(data_states), min(config.data_points, len(data_states)), replace=False)
    points = {"data": data_states[pick], "uniform_X": xs_u}

    def expected_c(x, k):
        dz = sample_ball(k, (config.displacements,), n, lam)
        after, before = jax.vmap(lambda d: contraction_terms(metric, g, scaling, x, d, angles_of(model)))(dz)
        return jnp.mean(after - before)

    ec_b = jax.jit(jax.vmap(expected_c))
    rho_b = jax.jit(lambda p: contraction_rates(metric, g, scaling, p))
    smin_b = jax.jit(lambda p: jax.lax.map(
        lambda x: jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(metric(x).T @ metric(x))[0], 0.0)), p,
        batch_size=LAPACK_CHUNK))
    contraction: dict[str, dict[str, Any]] = {}
    c_data = None
    for label, xs in points.items():
        xj = jnp.asarray(xs, DTYPE)
        ec = np.asarray(ec_b(xj, jax.random.split(jax.random.fold_in(key, len(contraction)), len(xs))), np.float64)
        rho = np.asarray(rho_b(xj), np.float64)
        worst = int(np.argmax(rho))
        contraction[label] = {
            "points": int(len(xs)),
            "C_neg_fraction": float(np.mean(ec < 0)), "C_max": float(ec.max()), "C_p95": float(np.quantile(ec, 0.95)),
            "rho_lt_1_fraction": float(np.mean(rho < 1)), "rho_max": float(rho.max()),
            "rho_p95": float(np.quantile(rho, 0.95)), "rho_median": float(np.median(rho)),
            "rho_worst_x": xs[worst].tolist(),
            "sigma_min_theta": float(np.asarray(smin_b(xj)).min()),
        }
        if label == "data":
            c_data = (xs, ec)

    def c_of_x(z):
        x = scaling.from_scaled(z)
        return expected_c(x, jax.random.PRNGKey(config.seed + 17))

    grad_c = np.asarray(jax.jit(jax.vmap(jax.grad(c_of_x)))(zs_u[: min(1024, len(zs_u))]))
    c_norms = np.linalg.norm(grad_c, axis=1)
    gamma = float(max(metric.gamma, metric.w_lb))
    theta_f = theta_frobenius_bound(n, metric.gamma, metric.w_lb)
    l_g_naive = lips["g"].naive_bound
    l_c_naive = (None if l_g_naive is None else
                 tau[NaiveBound.kind] * lam * l_g_naive**2 + 2 * theta_f * l_g_naive + tau[NaiveBound.kind] * lam)
    lips["C"] = reverse_weibull(c_norms, batch=20, seed=config.seed, naive_bound=l_c_naive)

    # --- zeta, epsilon, Proposition 2 -------------------------------------------------------------
    say("Proposition 2")
    d_cov = coverage["D"]
    zs_data = (c_data[0] - cx) / hx
    zs_check = np.concatenate([rng.uniform(-1, 1, (config.state_samples, n)), zs_data])
    zeta, epsilon, prop2, verdict = {}, {}, {}, {}
    for choice in CHOICES:
        which = choice.kind
        l_c = choice.of(lips["C"])
        l_ffp = choice.of_model_error(lips["f_minus_fprime"])
        if l_c is None:
            zeta[which], epsilon[which], prop2[which] = None, None, {"holds": None}
            continue
        zeta[which] = _zeta(zs_check, zs_data, c_data[1], l_c, period_zw[:n])
        epsilon[which] = e_max + l_ffp * d_cov
        l_g, l_u = choice.of(lips["g"]), choice.of(lips["u"])
        if l_g is None:
            prop2[which] = {"holds": None}
            continue
        prop2[which] = {
            **proposition2(zeta[which], lam, epsilon[which], tau[which], l_g, l_ffp, l_u, theta_f),
            "L_f_minus_fprime_used": l_ffp,
            "largest_passing_L_f_minus_fprime": largest_passing_l_ffp(zeta[which], lam, e_max, d_cov, tau[which],
                                                                       l_g, l_u, theta_f),
        }
    for choice in CHOICES:
        holds = prop2[choice.kind].get("holds")
        # zeta is a maximum over sampled points, a lower bound on the true sup: a pass is evidence only
        verdict[f"proposition2_{choice.kind}"] = (
            ("holds at the sampled estimates, which is no guarantee: zeta is a sampled lower bound, "
             f"{choice.caveat}" if holds else "does not hold, " + choice.caveat) if holds is not None else "not computed")
    rho_ok = contraction["data"]["rho_lt_1_fraction"] == 1.0 and contraction["uniform_X"]["rho_lt_1_fraction"] == 1.0
    verdict["contraction_of_learned_closed_loop"] = (
        "contracting at every checked point (rho < 1)" if rho_ok else
        f"NOT contracting: rho >= 1 at {1 - contraction['data']['rho_lt_1_fraction']:.1%} of data points and "
        f"{1 - contraction['uniform_X']['rho_lt_1_fraction']:.1%} of uniform samples of X")
    verdict["paper_criterion_on_data"] = (
        f"E[C] < 0 at {contraction['data']['C_neg_fraction']:.1%} of data points "
        "(the averaged criterion; it does not imply contraction)")
    return Certificate(
        data_fit=fit, coverage=coverage,
        lipschitz={**{k: v.to_json() for k, v in lips.items()}, "theta_entries": theta_entries}, gamma=gamma, tau=tau,
        epsilon=epsilon, contraction=contraction, zeta=zeta, proposition2=prop2, verdict=verdict,
        settings={**config.to_json(), "units": "box-scaled states z and inputs w", "n": n, "m": m},
        time_s=time.perf_counter() - t0)


def nearest_distance(data: np.ndarray, low_dim: int = 8, period: np.ndarray | None = None):
    """Exact distance from query points to their nearest data point, the short way round in the
    coordinates of positive ``period`` (angles).

    scipy's KD-tree below ``low_dim`` dimensions (toroidal in the angles). Above that (the drone's X x U
    has 14), queries far from the data visit nearly every node, and a 50000-point query ran for
    minutes. There, a chunked brute-force pass is used instead.
    """
    if data.shape[1] <= low_dim:
        tree = periodic_tree(data, period)
        return lambda q: tree.query(on_torus(q, period))[0]
    d = jnp.asarray(data, jnp.float64)
    chunk = jax.jit(lambda q: jnp.min(_distances(q, d, period), axis=1))
    return lambda q: _rowwise(chunk, q)


def _zeta(zs_check: np.ndarray, zs_data: np.ndarray, c_values: np.ndarray, l_c: float,
          period: np.ndarray | None = None) -> float:
    """max over checked x of min over data x_t of (C(x_t) + L_C ||x_t - x||), exactly (chunked brute force)."""
    d = jnp.asarray(zs_data, jnp.float64)
    c = jnp.asarray(c_values, jnp.float64)
    chunk = jax.jit(lambda q: jnp.min(c[None] + l_c * _distances(q, d, period), axis=1))
    return float(_rowwise(chunk, zs_check).max())


def _distances(q, d, period: np.ndarray | None = None):
    """All pairwise Euclidean distances [len(q), len(d)]: |a|^2 + |b|^2 - 2 a.b over the open
    coordinates, and each coordinate of positive ``period`` the short way round its circle."""
    open_ = np.ones(q.shape[1], bool) if period is None else np.asarray(period) <= 0
    qo, do = q[:, open_], d[:, open_]
    sq = jnp.sum(qo * qo, axis=1, keepdims=True) + jnp.sum(do * do, axis=1)[None] - 2.0 * qo @ do.T
    for i in np.flatnonzero(~open_):
        sq = sq + periodic(q[:, i, None] - d[None, :, i], period[i]) ** 2
    return jnp.sqrt(jnp.maximum(sq, 0.0))


def _rowwise(fn, q: np.ndarray, rows: int = 1024) -> np.ndarray:
    """``fn`` over ``q`` in chunks of ``rows``, each padded to one compiled shape."""
    q = np.asarray(q, np.float64)
    out = []
    for i in range(0, len(q), rows):
        part = q[i:i + rows]
        padded = part if len(part) == rows else np.concatenate([part, np.repeat(part[-1:], rows - len(part), axis=0)])
        out.append(np.asarray(fn(jnp.asarray(padded)))[: len(part)])
    return np.concatenate(out) if out else np.zeros(0)
