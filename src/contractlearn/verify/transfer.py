"""What carries a guarantee of the learned closed loop over to the true system: the model's error there.

`verify --dynamics learned` proves rho <= beta for g'(z) = f'(z, u(z)), the closed loop on the learned
model, and a ball of starts B (radius r about p, :mod:`.basin`) inside a verified set that holds the
E-ball of radius R_p = (b / a) r + D about p. The robot runs g = g' + d instead, with d(z) the model's
error at (z, u(z)). f is unknown, so d is known only through the data: these are estimates, and the
result says which.

Model error (Lemma 1's epsilon, on the ball). On data transitions whose state lies in the R_p ball the
one-step residual is at most e_max (box-scaled units), and its Lipschitz constant L_{f-f'} in X x U is
estimated from pairs of them (sampled maximum: a lower bound; reverse Weibull: an estimate). The closed
loop asks for the error at (z, u(z)), which the data do not hold: D is the largest distance, over
sampled states of the ball, from (z, w(z)) to the nearest data point. Lemma 1 at each sampled state bounds
||d(z)|| by its nearest data point's residual plus L times the distance to it; eps is the largest (at most
e_max' + L D, with e_max' the largest residual among those nearest points).

1. Contraction carries over (Proposition 2's terms, on the ball). With J, J' the Jacobians of g, g',
   ||J - J'|| <= L_{f-f'} (1 + L_u), and the metric's change from g'(z) to g(z) at most L_Theta eps:

       rho_true <= beta + (b / a) kappa L_{f-f'} (1 + L_u) + L_Theta eps ||L^-T|| (||J'|| + L_{f-f'} (1 + L_u)) / a

   with kappa = ||L^T|| ||L^-T||, the E-norm against the scaled Euclidean one. Below 1, the true closed
   loop contracts on B too. L_Theta = 0 for a constant metric.
2. A disturbed contraction (the tube of docs/robustness.md). Let delta = ||L^T|| eps bound ||d||_E on the
   R_p ball. Join z* (the learned loop's fixed point) to x_t by a curve of metric length l_t inside the
   ball; its image under g' has length <= beta l_t, and the step d_t adds at most b delta, so
   l_t <= beta^t l_0 + b delta / (1 - beta), and the curve stays in the ball while l_t / a + D <= R_p.
   So every true trajectory from the E-ball of radius ``r - D - delta / (1 - beta)`` about p stays in the
   verified set and ends within E-distance ``(b / a) delta / (1 - beta)`` of z*.

Both rest on the estimates above holding for the real robot; neither is sound the way the bound on rho
is. A sampled value that already fails says the argument cannot carry the guarantee over.

With a confidence (``calibration``: held-out transitions the model was not fitted on). Split conformal
prediction (:mod:`contractlearn.conformal`) of the residual's norm on the held-out transitions whose state
lies in the R_p ball gives q, with P(||residual|| <= q) >= 1 - delta for a new transition drawn as they
were. States of the closed loop away from the data add the Lipschitz term: eps = q + L_{f-f'} D (at the
reverse-Weibull L). It assumes exchangeability of the robot's transitions with the held-out ones, holds
per transition (a trajectory of T steps by the union bound, 1 - T delta), and is as good as L and D are.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..angles import angles_of, difference, on_torus, periodic_tree, periods_in_scaled_units
from ..certify import _scaled_input
from ..conformal import conformal_quantile
from ..lipschitz import MIN_PAIR_DISTANCE, pair_slopes, reverse_weibull, spectral_norms
from ..tube import ultimate_bound
from .basin import Basin
from .enclosure import F64
from .rate import ClosedLoop

#: the estimates reported side by side: the sampled Lipschitz value, the reverse-Weibull one (the naive
#: product of layer norms needs f, which is unknown), and the split-conformal bound with the latter's L
KINDS = ("sampled", "evt", "conformal")


@dataclasses.dataclass(frozen=True)
class ModelErrorData:
    """The data's transitions in box-scaled units: inputs (z, w) and one-step residuals of f'."""

    inputs: np.ndarray     # [N, n + m]
    residuals: np.ndarray  # [N, n]
    period: np.ndarray     # [n + m]: 2 pi / h for an angle, 0 otherwise (distances go the short way round)

    @classmethod
    def of(cls, system, predict: Callable, states, controls, next_states) -> "ModelErrorData":
        """From a data set's arrays and ``predict(x, u)``, the learned model's next state (one transition),
        evaluated in float64 (cast a float32 model with :func:`~contractlearn.policy.cast_floats`: the
        verified loop is the stored weights' real-number function, and float32 would add its own error)."""
        states, controls, next_states = (np.asarray(a, np.float64) for a in (states, controls, next_states))
        cx, hx, cu, hu = _scaled_input(system)  # certify's units: the same residuals, the same L_{f-f'}
        pred = np.asarray(jax.jit(jax.vmap(predict))(jnp.asarray(states, jnp.float64),
                                                    jnp.asarray(controls, jnp.float64)), np.float64)
        angles = angles_of(system)
        return cls(np.concatenate([(states - cx) / hx, (controls - cu) / hu], axis=1),
                   difference(next_states, pred, angles) / hx,
                   periods_in_scaled_units(angles, hx, extra=len(cu)))


@dataclasses.dataclass(frozen=True)
class Transfer:
    """What carries the learned loop's guarantee to the true system (module docstring). Per estimate
    (``sampled``, ``evt``); a value is None where it could not be computed."""

    set_radius: float                  # R_p: the E-ball about p inside the learned loop's verified set
    data_points: int                   # transitions whose state lies in it
    e_max: float | None                # the largest one-step residual there (scaled, Euclidean)
    coverage: float | None             # D: sampled max distance from (z, w(z)) to the data (scaled X x U)
    lipschitz_u: float                 # L_u, sampled on the ball (scaled)
    lipschitz_metric: float            # L_Theta, sampled (0 for a constant metric)
    lipschitz_model_error: dict[str, float | None]  # L_{f-f'}
    lipschitz_note: str                # what the reverse-Weibull fit of L_{f-f'} said of itself ("": a good fit)
    epsilon: dict[str, float | None]   # max over sampled states of (nearest residual + L_{f-f'} distance)
    rate_true: dict[str, float | None]  # the estimate of rho on the true loop over the ball
    ultimate_radius: dict[str, float | None]  # (b / a) delta / (1 - beta), E-norm about z*
    starts_radius: dict[str, float | None]    # r - D - delta / (1 - beta): the starts it covers (E-norm)
    verdict: str
    #: the split-conformal bound on the residual's norm: confidence 1 - delta, held-out transitions in the
    #: ball, and q; None where no calibration data were given
    conformal: dict[str, Any] | None = None
    #: what stops each statement, per estimate: the tube's starts need ``epsilon`` below ``epsilon_needed``
    #: (``times`` is their ratio; ``from_residual`` and ``from_distance`` split epsilon into the residual and
    #: L_{f-f'} D), and contraction carrying over needs ``rate_model_term`` below ``rate_room`` = 1 - beta
    stops: dict[str, dict[str, float] | None] | None = None

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def transfer_terms(loop: ClosedLoop, u_scaled: Callable, data: ModelErrorData, basin: Basin, lt: np.ndarray, *,
                   constant_metric: bool, samples: int = 4096, seed: int = 0,
                   calibration: ModelErrorData | None = None, delta: float = 0.05) -> Transfer:
    """The estimates and the two statements of the module docstring for ``basin`` (the learned loop's ball
    of starts, E-norm factor ``lt``). ``u_scaled(z)``: the policy's input, box-scaled (w in [-1, 1]).
    ``calibration``: held-out transitions for the split-conformal bound, at confidence ``1 - delta``."""
    n = loop.n
    lt = np.asarray(lt, np.float64)
    p = np.asarray(basin.centre, np.float64)
    a, b, beta = basin.metric_low, basin.metric_high, basin.rate
    big = (b / a) * basin.radius + basin.fixed_point_within  # R_p
    l_inv_t = np.linalg.inv(lt)                              # L^-T: E-ball points are p + L^-T v, |v| <= R_p
    norm_lt, norm_inv = np.linalg.norm(lt, 2), np.linalg.norm(l_inv_t, 2)
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(samples, n))
    v *= big * rng.uniform(size=(samples, 1)) ** (1.0 / n) / np.linalg.norm(v, axis=1, keepdims=True)
    zs = p + v @ l_inv_t.T
    zj = jnp.asarray(zs, F64)

    w = np.asarray(jax.jit(jax.vmap(u_scaled))(zj), np.float64)
    l_u = float(np.max(spectral_norms(np.asarray(jax.jit(jax.vmap(jax.jacfwd(u_scaled)))(zj)))))
    j_norm = float(np.max(spectral_norms(np.asarray(jax.jit(jax.vmap(jax.jacfwd(loop.g)))(zj)))))
    l_theta = 0.0
    if not constant_metric:
        dtheta = np.asarray(jax.jit(jax.vmap(jax.jacfwd(loop.theta)))(zj))  # [N, 2n, n, n]: d Theta / d z_i
        per_axis = np.stack([spectral_norms(dtheta[..., i]) for i in range(n)], axis=1)
        l_theta = float(np.max(np.sqrt(np.sum(per_axis**2, axis=1))))

    inside = np.linalg.norm((data.inputs[:, :n] - p) @ lt.T, axis=1) <= big
    none = {k: None for k in KINDS}
    if np.count_nonzero(inside) < 2:
        return Transfer(big, int(np.count_nonzero(inside)), None, None, l_u, l_theta, none, "", none, none, none, none,
                        "not estimated: fewer than 2 data transitions lie in the learned loop's verified ball")
    tree = periodic_tree(data.inputs, data.period)
    dist, nearest = tree.query(on_torus(np.concatenate([zs, w], axis=1), data.period))
    r_near = np.linalg.norm(data.residuals[nearest], axis=1)
    # the pairs for L_{f-f'}: the data in the ball and each sampled state's nearest data point
    used = np.union1d(np.flatnonzero(inside), nearest)
    zw, res = data.inputs[used], data.residuals[used]
    e_max = float(np.max(np.linalg.norm(data.residuals[inside], axis=1)))
    slopes = pair_slopes(zw, res, seed=seed, period=data.period, min_distance=MIN_PAIR_DISTANCE)
    lips = {"sampled": float(np.max(slopes)) if slopes.size else None, "evt": None}
    note = "no pairs"
    if slopes.size:
        fit = reverse_weibull(rng.permutation(slopes), seed=seed)
        lips["evt"], note = max(float(fit.evt_upper), lips["sampled"]), fit.note
    kappa = norm_lt * norm_inv
    conformal = None
    if calibration is not None:
        held = np.linalg.norm((calibration.inputs[:, :n] - p) @ lt.T, axis=1) <= big
        q = conformal_quantile(np.linalg.norm(calibration.residuals[held], axis=1), delta)
        conformal = {"confidence": 1.0 - delta, "held_out_points": int(np.count_nonzero(held)), "q": q}
    eps, rate, ultimate, starts, stops = {}, {}, {}, {}, {}
    for kind in KINDS:
        lip = lips["evt" if kind == "conformal" else kind]
        if lip is None or (kind == "conformal" and (conformal is None or not np.isfinite(conformal["q"]))):
            eps[kind] = rate[kind] = ultimate[kind] = starts[kind] = stops[kind] = None
            continue
        d_j = lip * (1.0 + l_u)
        # Lemma 1 at each sampled state: its nearest data point's residual (or the conformal bound on a
        # residual), plus L times the distance to it
        if kind == "conformal":
            residual, far = conformal["q"], lip * float(np.max(dist))
        else:
            worst = int(np.argmax(r_near + lip * dist))
            residual, far = float(r_near[worst]), lip * float(dist[worst])
        eps[kind] = residual + far
        model_term = (b / a) * kappa * d_j
        rate[kind] = beta + model_term + l_theta * eps[kind] * norm_inv * (j_norm + d_j) / a
        push = norm_lt * eps[kind]  # the disturbance's E-norm per step
        ultimate[kind] = ultimate_bound(beta, push, sigma_hi=b, sigma_lo=a)  # in the E-norm, about z*
        room = basin.radius - basin.fixed_point_within
        starts[kind] = room - push / (1.0 - beta)
        needed = max(room, 0.0) * (1.0 - beta) / norm_lt
        stops[kind] = {"epsilon": eps[kind], "epsilon_needed": needed,
                       "times": eps[kind] / needed if needed > 0 else float("inf"), "from_residual": residual,
                       "from_distance": far, "rate_model_term": model_term, "rate_room": 1.0 - beta}
    return Transfer(big, int(np.count_nonzero(inside)), e_max, float(np.max(dist)), l_u, l_theta, lips, note, eps, rate,
                    ultimate, starts, _verdict(rate, starts, ultimate, note, conformal, stops), conformal, stops)


def _verdict(rate: dict, starts: dict, ultimate: dict, note: str, conformal: dict | None = None,
             stops: dict | None = None) -> str:
    def one(kind, label):
        if rate[kind] is None:
            return f"{label}: not estimated"
        contracts = (f"rho on the true loop <= {rate[kind]:.4g} over the ball, "
                     + ("so it contracts there too" if rate[kind] < 1 else "which does not show contraction"))
        tube = (f"true trajectories from the E-ball of radius {starts[kind]:.3g} stay in the verified set and end "
                f"within E-distance {ultimate[kind]:.3g} of the learned loop's fixed point" if starts[kind] > 0 else
                "the model error is too large for the ball to hold the true trajectories")
        return f"{label}: {contracts}; {tube}"
    parts = [one("sampled", "at the sampled values, lower bounds (a failure here is final for this argument)"),
             one("evt", "at the reverse-Weibull estimates" + (f" ({note})" if note else ""))]
    if conformal is not None:
        label = (f"with confidence {conformal['confidence']:.0%} per transition (split conformal on "
                 f"{conformal['held_out_points']} held-out transitions in the ball, q = {conformal['q']:.3g}, plus the "
                 "reverse-Weibull L times the distance to the data; assumes the robot's transitions exchangeable "
                 "with the held-out ones)")
        parts.append(one("conformal", label) if rate["conformal"] is not None else
                     f"{label}: not estimated (too few held-out transitions in the ball for that confidence)")
    text = "if the model's error on the robot is as the data show (estimates, not bounds): " + "; ".join(parts)
    # what stops it, at the estimate with a confidence where there is one
    kind = next((k for k in ("conformal", "evt", "sampled") if stops and stops.get(k)), None)
    if kind is None:
        return text
    st, said = stops[kind], []
    if starts[kind] <= 0:
        said.append(f"the tube needs epsilon below {st['epsilon_needed']:.3g} and it is {st['epsilon']:.3g} "
                    f"({st['times']:.3g} times), of which the residual is {st['from_residual']:.3g} and L_{{f-f'}} "
                    f"times the distance to the data {st['from_distance']:.3g}")
    if rate[kind] >= 1:
        said.append(f"contraction carrying over needs (b / a) kappa L_{{f-f'}} (1 + L_u) below 1 - beta = "
                    f"{st['rate_room']:.3g} and it is {st['rate_model_term']:.3g}")
    return text + (f". What stops it ({kind}): " + "; ".join(said) if said else "")
