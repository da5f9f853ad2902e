"""Paired tests of the paper's claims over the same starts (one training seed) and their corrections.

Every method of a study runs from the same starts, so the contraction policy (a) and the paper's
ablation (b) pair start by start. Within one training seed these tests say what this run shows about
these two trained policies, not about the method: the variation between training runs is larger
(:mod:`contractlearn.seed_tests` pairs seeds). So a one-seed report gives the statistics below under
"one training seed: this run only", with no verdict on the claim.

* RMSE and converged error (its log10; converged errors span decades): the Wilcoxon signed-rank test
  of b - a, two-sided. It assumes no normality: the per-start errors are heavy-tailed.
* Variance over starts: a paired permutation test of log(std b / std a), which swaps a and b within
  each start (so the pairing is kept); an F-test would treat the two samples as independent and normal.
* Stabilised starts: McNemar's exact test, a binomial test on the starts only one method stabilises.

:func:`holm` adjusts a family of p-values (Holm 1979); :func:`bootstrap_interval` and :func:`iqm`
serve the tests across seeds.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class StartTest:
    """One claim tested over the starts of one run: ``a`` is the contraction policy, ``b`` the ablation.
    ``effect`` is what the test compares (the median of b - a, or the ratio of standard deviations, or
    the starts only one method stabilises), positive where it favours a."""

    claim: str
    test: str
    statistic: float | None
    p: float | None
    effect: str
    n: int

    def to_json(self) -> dict[str, Any]:
        clean = lambda v: None if isinstance(v, float) and not math.isfinite(v) else v  # noqa: E731
        return {k: clean(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> "StartTest":
        return cls(str(doc["claim"]), str(doc["test"]), doc.get("statistic"), doc.get("p"), str(doc["effect"]),
                   int(doc["n"]))

    def text(self) -> str:
        if self.p is None:
            return f"{self.effect}; {self.test}: untestable"
        return f"{self.effect}; {self.test} {self.statistic:.4g}, p = {self.p:.2g} (n = {self.n})"


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment: the i-th smallest of m p-values times (m - i), made monotone, at most 1.
    Rejecting where the adjusted p < alpha controls the family-wise error rate at alpha."""
    p = np.asarray(pvalues, np.float64)
    m = len(p)
    order = np.argsort(p, kind="stable")
    adjusted = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        adjusted[i] = running
    return adjusted.tolist()


def bootstrap_interval(d: Sequence[float], seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """A percentile bootstrap interval of the mean of ``d`` (9999 resamples); (nan, nan) below 2 values."""
    from scipy import stats

    d = np.asarray(d, np.float64)
    if len(d) < 2 or np.all(d == d[0]):
        return (math.nan, math.nan) if len(d) < 2 else (float(d[0]), float(d[0]))
    res = stats.bootstrap((d,), np.mean, confidence_level=level, n_resamples=9999, method="percentile",
                          rng=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def iqm(x: Sequence[float]) -> float:
    """The interquartile mean: the mean of the middle half (robust to one runaway seed)."""
    from scipy import stats

    return float(stats.trim_mean(np.asarray(x, np.float64), 0.25))


def wilcoxon_test(claim: str, a: np.ndarray, b: np.ndarray, unit: str = "") -> StartTest:
    """Wilcoxon signed-rank of b - a over paired starts (lower is better, so positive favours a)."""
    from scipy import stats

    d = np.asarray(b, np.float64) - np.asarray(a, np.float64)
    effect = f"median(b - a) = {np.median(d):.3g}{unit}"
    if np.all(d == 0):
        return StartTest(claim, "Wilcoxon signed-rank", None, None, effect + " (identical)", len(d))
    w = stats.wilcoxon(b, a)
    return StartTest(claim, "Wilcoxon signed-rank", float(w.statistic), float(w.pvalue), effect, len(d))


def variance_test(claim: str, a: np.ndarray, b: np.ndarray, seed: int = 0) -> StartTest:
    """Paired permutation test of log(std b / std a): under equal spread, a and b are exchangeable within
    each start."""
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    stat = lambda x, y, axis=-1: np.log(np.std(y, axis=axis) / np.maximum(np.std(x, axis=axis), 1e-300))  # noqa: E731
    ratio = float(np.std(b) / max(np.std(a), 1e-300))
    effect = f"std b / std a = {ratio:.3g}"
    if np.array_equal(a, b):
        return StartTest(claim, "paired permutation", None, None, effect + " (identical)", len(a))
    res = stats.permutation_test((a, b), stat, permutation_type="samples", n_resamples=9999, vectorized=True,
                                 rng=np.random.default_rng(seed))
    return StartTest(claim, "paired permutation of log std ratio", float(res.statistic), float(res.pvalue), effect,
                     len(a))


def mcnemar_test(claim: str, stabilised_a: np.ndarray, stabilised_b: np.ndarray) -> StartTest:
    """McNemar's exact test on the starts that exactly one of the two stabilises."""
    from scipy import stats

    a, b = np.asarray(stabilised_a, bool), np.asarray(stabilised_b, bool)
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    effect = f"starts only one stabilises: only a {only_a}, only b {only_b}"
    if only_a + only_b == 0:
        return StartTest(claim, "McNemar exact", None, None, effect, len(a))
    res = stats.binomtest(only_a, only_a + only_b, 0.5)
    return StartTest(claim, "McNemar exact", float(only_a), float(res.pvalue), effect, len(a))


def start_claims(curves_a: dict[str, Any], curves_b: dict[str, Any], ratio: float, seed: int = 0) -> list[StartTest]:
    """The claims over the starts of one run, from two methods' evaluation curves (the same starts):
    ``error`` [B, T+1], ``initial`` and ``converged`` [B]; ``ratio`` is the criterion's stabilised ratio."""
    rmse = [np.sqrt(np.mean(np.asarray(c["error"], np.float64) ** 2, axis=1)) for c in (curves_a, curves_b)]
    conv = [np.log10(np.maximum(np.asarray(c["converged"], np.float64), 1e-300)) for c in (curves_a, curves_b)]
    stab = [np.asarray(c["converged"]) < ratio * np.asarray(c["initial"]) for c in (curves_a, curves_b)]
    return [wilcoxon_test("lower tracking RMSE than no contraction", *rmse),
            wilcoxon_test("lower converged error", *conv, " (log10)"),
            variance_test("lower variance over starts (RMSE std)", *rmse, seed=seed),
            mcnemar_test("stabilises more starts", *stab)]
