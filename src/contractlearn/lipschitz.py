"""Lipschitz-constant estimates, reported side by side because none of them alone is trustworthy.

* ``sampled_max``: the largest Jacobian spectral norm (or data-pair slope) seen. The Lipschitz
  constant on a convex set is the supremum of ||J||, so this is a hard *lower* bound.
* Reverse Weibull (Wood and Zhang 1996): the maxima of batches of samples are fitted by
  ``scipy.stats.weibull_max``; its location estimates the supremum. The location is *not* an upper
  bound (it falls below the true constant in many fits), so the report adds an upper value, the
  location plus 1.96 bootstrap standard errors, clamped to at least the sampled maximum, and the fit's
  shape and Kolmogorov-Smirnov p-value. A poor fit falls back to the sampled maximum, with a note.
* ``naive_bound``: the product of layer spectral norms (times the activations' Lipschitz constants
  and the input and output scalings), a valid upper bound for a network, usually a loose one.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, ClassVar

import numpy as np
import scipy.stats

from .config import Strategy

#: Lipschitz constants of the activations used by the networks (silu: max of its derivative).
ACTIVATION_LIPSCHITZ = {"tanh": 1.0, "relu": 1.0, "silu": 1.0998}


@dataclasses.dataclass(frozen=True)
class LipschitzEstimate:
    sampled_max: float
    evt_location: float | None
    evt_shape: float | None
    evt_ks_pvalue: float | None
    evt_upper: float
    naive_bound: float | None
    n_samples: int
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class LipschitzChoice(Strategy):
    """Which of an estimate's values a verdict uses: the field ``attribute`` of a
    :class:`LipschitzEstimate`. ``kind`` names the choice in the certificate, ``caveat`` says what a
    verdict on these values is worth, and ``model_error_fallback`` names the field L_{f-f'} takes where
    this kind has no value for it (f is unknown, so f - f' has no naive bound)."""

    attribute: ClassVar[str]
    caveat: ClassVar[str]
    model_error_fallback: ClassVar[str | None] = None

    def of(self, estimate: LipschitzEstimate) -> float | None:
        """The chosen value of ``estimate`` (``None`` where this kind has none)."""
        return getattr(estimate, self.attribute)

    def of_model_error(self, estimate: LipschitzEstimate) -> float | None:
        """The value for L_{f-f'}, which is known only through data pairs."""
        value = self.of(estimate)
        if value is None and self.model_error_fallback is not None:
            return getattr(estimate, self.model_error_fallback)
        return value


@dataclasses.dataclass(frozen=True)
class SampledMax(LipschitzChoice):
    """The sampled maximum: a hard lower bound."""

    kind: ClassVar[str] = "sampled"
    attribute: ClassVar[str] = "sampled_max"
    caveat: ClassVar[str] = "and so is every Lipschitz value (sampled maxima)"


@dataclasses.dataclass(frozen=True)
class ReverseWeibullUpper(LipschitzChoice):
    """The reverse-Weibull location plus 1.96 bootstrap standard errors: an estimate, not a bound."""

    kind: ClassVar[str] = "evt"
    attribute: ClassVar[str] = "evt_upper"
    caveat: ClassVar[str] = "and the reverse-Weibull values are estimates, not bounds"


@dataclasses.dataclass(frozen=True)
class NaiveBound(LipschitzChoice):
    """The product of layer norms: a valid upper bound for a network."""

    kind: ClassVar[str] = "naive"
    attribute: ClassVar[str] = "naive_bound"
    caveat: ClassVar[str] = ("with layer-norm upper bounds for f', u, g and C; L_{f-f'} has none (f is unknown) "
                             "and takes its reverse-Weibull estimate")
    model_error_fallback: ClassVar[str | None] = "evt_upper"


#: The three choices a certificate reports side by side, in this order.
CHOICES: tuple[LipschitzChoice, ...] = (SampledMax(), ReverseWeibullUpper(), NaiveBound())


def spectral_norms(jacobians: np.ndarray) -> np.ndarray:
    """||J||_2 of a stack [N, k, d], via eigvalsh of the small symmetric J^T J (no SVD under jit)."""
    j = np.asarray(jacobians, np.float64)
    if j.ndim == 2:
        j = j[:, None, :]
    gram = np.einsum("nki,nkj->nij", j, j) if j.shape[1] >= j.shape[2] else np.einsum("nik,njk->nij", j, j)
    # a non-finite Jacobian has no norm: NaN, without LAPACK (whose eigvalsh raises on it)
    finite = np.all(np.isfinite(gram), axis=(1, 2))
    out = np.full(len(gram), np.nan)
    if finite.any():
        out[finite] = np.sqrt(np.maximum(np.linalg.eigvalsh(gram[finite])[:, -1], 0.0))
    return out


#: Below this many batch maxima, bootstrap refits start from the spread of locations too (see the body).
FEW_MAXIMA = 30


def reverse_weibull(values: np.ndarray, *, batch: int = 50, bootstrap: int = 50, seed: int = 0,
                    naive_bound: float | None = None) -> LipschitzEstimate:
    """Fit the batch maxima of ``values`` (slopes or Jacobian norms) with a reverse Weibull."""
    values = np.asarray(values, np.float64).ravel()
    values = values[np.isfinite(values)]
    if values.size == 0:
        raise ValueError("no finite samples to estimate a Lipschitz constant from")
    sampled = float(values.max())
    n_batches = values.size // batch
    if n_batches < 10:
        return LipschitzEstimate(sampled, None, None, None, sampled, naive_bound, int(values.size),
                                 f"too few samples for a fit ({n_batches} batches of {batch}); upper value = sampled max")
    rng = np.random.default_rng(seed)
    maxima = values[: n_batches * batch].reshape(n_batches, batch).max(axis=1)
    fit = _fit(maxima)
    if fit is None:
        return LipschitzEstimate(sampled, None, None, None, sampled, naive_bound, int(values.size),
                                 "reverse-Weibull fit failed; upper value = sampled max")
    c, loc, scale = fit
    p = float(scipy.stats.kstest(maxima, "weibull_max", args=(c, loc, scale)).pvalue)
    locs = []
    # A resample's optimum lies near the full sample's, so it starts there alone (the four starts of a
    # first fit were most of certify's time) unless the maxima are few: their likelihood can be flat
    # far out, and only the spread of starts finds that the location is unidentified.
    alone = maxima.size >= FEW_MAXIMA
    for _ in range(bootstrap):
        resample = rng.choice(maxima, maxima.size, replace=True)
        refit = (alone and _fit(resample, start=(c, loc, scale), alone=True)) or _fit(resample, start=(c, loc, scale))
        if refit is not None:
            locs.append(refit[1])
    se = float(np.std(locs)) if len(locs) > 1 else float("inf")
    upper = max(sampled, loc + 1.96 * se) if np.isfinite(se) else sampled
    note = ""
    if p < 0.05:
        note = f"poor reverse-Weibull fit (KS p = {p:.3g}); upper value = sampled max"
        upper = sampled
    elif not np.isfinite(se) or se > 0.5 * abs(loc):
        # a flat tail leaves the location unidentified: the bootstrap scatters it over orders of magnitude
        note = f"unstable location (bootstrap s.e. {se:.3g} for location {loc:.3g}); upper value = location"
        upper = max(sampled, float(loc))
    if naive_bound is not None and upper > naive_bound:
        note = (note + "; " if note else "") + "clamped to the naive bound, which is valid"
        upper = float(naive_bound)
    return LipschitzEstimate(sampled, float(loc), float(c), p, float(upper), naive_bound, int(values.size), note)


def _fit(maxima: np.ndarray, start=None, alone: bool = False):
    """Maximum-likelihood fit of weibull_max from several starting locations, or from ``start``
    ``alone``; the best one wins."""
    top = float(maxima.max())
    spread = float(np.std(maxima)) or abs(top) * 1e-3 or 1e-6
    starts = [start] if start is not None else []
    if not alone:
        starts += [(2.0, top + f * spread, spread) for f in (0.01, 0.5, 2.0)]
    best, best_ll = None, -np.inf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for c0, loc0, scale0 in starts:
            try:
                c, loc, scale = scipy.stats.weibull_max.fit(maxima, c0, loc=loc0, scale=scale0)
            except (ValueError, RuntimeError, FloatingPointError):
                continue
            if not (np.isfinite(loc) and scale > 0 and c > 0) or loc < top:
                continue
            ll = float(np.sum(scipy.stats.weibull_max.logpdf(maxima, c, loc, scale)))
            if np.isfinite(ll) and ll > best_ll:
                best, best_ll = (float(c), float(loc), float(scale)), ll
    return best


def mlp_bound(mlp, activation: str, rows: np.ndarray | None = None) -> float:
    """Product of the layer spectral norms of an equinox MLP, times the activation's constant per
    hidden layer. ``rows`` restricts the last layer to some outputs (one metric entry, say)."""
    weights = [np.asarray(layer.weight, np.float64) for layer in mlp.layers]
    if rows is not None:
        weights[-1] = weights[-1][np.atleast_1d(rows)]
    bound = 1.0
    for w in weights:
        bound *= float(np.linalg.norm(w, 2))
    return bound * ACTIVATION_LIPSCHITZ[activation] ** (len(weights) - 1)


#: Pairs of data closer than this (box-scaled X x U) give no slope: a data set stored in float32 rounds its
#: states by about 1e-7, which alone would make slopes of 1e-3 there, as large as a model error's own
#: (converged trajectories put many near-identical states at x_r).
MIN_PAIR_DISTANCE = 1e-4


def pair_slopes(inputs: np.ndarray, outputs: np.ndarray, *, neighbours: int = 8, random_pairs: int = 20000,
                seed: int = 0, period: np.ndarray | None = None, min_distance: float = 1e-12) -> np.ndarray:
    """Slopes ||F(a) - F(b)|| / ||a - b|| over pairs of samples: each point with its nearest
    neighbours (scipy KD-tree) and uniformly random pairs. For a function known only at data points.
    Input coordinates with a positive ``period`` (angles, :func:`~contractlearn.angles.periodic`) are
    on a circle: their distances go the short way round. Pairs closer than ``min_distance`` are left
    out: there the outputs' rounding, not F, sets the slope."""
    from .angles import on_torus, periodic, periodic_tree

    a = np.asarray(inputs, np.float64)
    f = np.asarray(outputs, np.float64)
    rng = np.random.default_rng(seed)
    k = min(neighbours + 1, len(a))
    _, idx = periodic_tree(a, period).query(on_torus(a, period), k=k)
    i = np.repeat(np.arange(len(a)), k - 1)
    j = idx[:, 1:].ravel()
    ri, rj = rng.integers(0, len(a), random_pairs), rng.integers(0, len(a), random_pairs)
    i, j = np.concatenate([i, ri]), np.concatenate([j, rj])
    dist = np.linalg.norm(periodic(a[i] - a[j], period), axis=1)
    keep = dist > min_distance
    return np.linalg.norm(f[i[keep]] - f[j[keep]], axis=1) / dist[keep]
