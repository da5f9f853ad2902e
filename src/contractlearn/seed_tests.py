"""Verdicts across training seeds: the paper's claims as paired tests over full replicates.

A claim compares the contraction policy with the no-contraction ablation. Within one replicate the
256 starts give a standard error, but that ignores the variation between training runs, which is the
larger one. So each claim here takes one number per seed and method (the RMSE, say), pairs the two
methods seed by seed, and tests the differences:

* the **paired t test** (two-sided, 5%) gives the verdict; with K seeds it has K - 1 degrees of
  freedom;
* the **Wilcoxon signed-rank test** is reported beside it. It assumes less, but with 5 seeds its
  smallest two-sided p-value is 2/32 = 0.0625, so alone it could never reach 5%;
* the mean difference has a 95% t interval over seeds, and the per-start spread (the mean over seeds
  of the RMSE's standard deviation over starts) is shown beside it.

Converged errors span decades, so they are compared as log10 of each seed's median. Degradation
with model error is compared model by model, by the stabilised fraction and the RMSE. Where both
methods are N/A in every seed, the verdict is "both fail", not a comparison. Where every seed gives
the same difference (stabilised fractions move in steps of 1/256), there is no spread to test it
against: the verdict is "untestable", with no t or p.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from .methods import CONTRACTION, NO_CONTRACTION
from .results import MethodResult, SystemResult


@dataclasses.dataclass(frozen=True)
class PairedTest:
    """One claim over seeds: ``a`` (contraction) against ``b`` (the ablation), one value per seed,
    where lower is better. ``difference`` is mean(b - a): positive favours contraction."""

    claim: str
    a: tuple[float, ...]
    b: tuple[float, ...]
    difference: float
    interval: tuple[float, float]
    t_statistic: float | None
    t_p: float | None
    wilcoxon_statistic: float | None
    wilcoxon_p: float | None
    verdict: str
    detail: str = ""

    def to_json(self) -> dict[str, Any]:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, tuple):
                return [clean(x) for x in v]
            return v

        return {k: clean(v) for k, v in dataclasses.asdict(self).items()}


def paired_test(claim: str, a: Sequence[float], b: Sequence[float], detail: str = "",
                alpha: float = 0.05) -> PairedTest:
    """Paired t (the verdict) and Wilcoxon signed-rank tests of ``b - a`` over seeds; lower is better."""
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = b - a
    k = len(d)
    mean = float(np.mean(d))
    if k < 2:
        return PairedTest(claim, tuple(a), tuple(b), mean, (math.nan, math.nan), None, None, None, None,
                          "not tested (one seed; run reproduce --seeds K)", detail)
    sd = float(np.std(d, ddof=1))
    half = float(stats.t.ppf(1 - alpha / 2, k - 1) * sd / math.sqrt(k))
    if sd <= 1e-12 * max(abs(mean), 1e-300):
        # identical differences (easy with fractions in steps of 1/256): no spread to test against, so
        # nothing is shown; t would be infinite and p = 0, a verdict no test supports
        return PairedTest(claim, tuple(a), tuple(b), mean, (mean, mean), None, None, None, None,
                          f"untestable (the same difference, {mean:.3g}, in every one of {k} seeds: no spread "
                          "to test it against)", detail)
    res = stats.ttest_rel(b, a)
    t_stat, t_p = float(res.statistic), float(res.pvalue)
    if np.all(d == 0):
        w_stat, w_p = None, 1.0
    else:
        w = stats.wilcoxon(b, a)
        w_stat, w_p = float(w.statistic), float(w.pvalue)
    verdict = ("holds" if t_p < alpha and mean > 0 else "does not hold" if t_p < alpha and mean < 0 else
               f"not distinguishable (paired t p = {t_p:.2g} over {k} seeds)")
    return PairedTest(claim, tuple(a), tuple(b), mean, (mean - half, mean + half), t_stat, t_p, w_stat, w_p, verdict,
                      detail)


def _both_fail(claim: str, ra: Sequence[MethodResult], rb: Sequence[MethodResult], detail: str) -> PairedTest | None:
    if any(r.stabilizing for r in ra) or any(r.stabilizing for r in rb):
        return None
    nan = math.nan
    return PairedTest(claim, tuple(r.rmse_mean for r in ra), tuple(r.rmse_mean for r in rb), nan, (nan, nan), None,
                      None, None, None, "both fail (N/A in every seed): no comparison", detail)


def seed_claims(replicates: Sequence[SystemResult]) -> list[PairedTest]:
    """The claims of one system over its replicates (one :class:`SystemResult` per seed)."""
    if not replicates or any(NO_CONTRACTION.name not in r.methods for r in replicates):
        return []
    c = [r.methods[CONTRACTION.name] for r in replicates]
    nc = [r.methods[NO_CONTRACTION.name] for r in replicates]
    spread = (f"per-start RMSE std, mean over seeds: {np.mean([x.rmse_std for x in c]):.3g} vs "
              f"{np.mean([x.rmse_std for x in nc]):.3g}")
    out = [_both_fail("lower tracking RMSE than no contraction", c, nc, spread)
           or paired_test("lower tracking RMSE than no contraction", [x.rmse_mean for x in c],
                          [x.rmse_mean for x in nc], spread)]
    out.append(paired_test("lower converged error (log10 of the median)",
                           [math.log10(max(x.converged_error_median, 1e-300)) for x in c],
                           [math.log10(max(x.converged_error_median, 1e-300)) for x in nc]))
    out.append(paired_test("lower variance over starts (RMSE std)", [x.rmse_std for x in c], [x.rmse_std for x in nc]))
    # stabilised fraction: higher is better, so the test's "lower is better" takes its negative
    out.append(paired_test("stabilises more starts", [-x.stabilized_fraction for x in c],
                           [-x.stabilized_fraction for x in nc]))
    families = [r.model_family for r in replicates]
    if all(families) and len({len(f) for f in families}) == 1:
        for i in range(len(families[0])):
            ci = [f[i].methods[CONTRACTION.name] for f in families]
            nci = [f[i].methods[NO_CONTRACTION.name] for f in families]
            label = f"model {i + 1} of the family"
            out.append(_both_fail(f"{label}: lower RMSE", ci, nci, "") or
                       paired_test(f"{label}: lower RMSE", [x.rmse_mean for x in ci], [x.rmse_mean for x in nci]))
            out.append(_both_fail(f"{label}: stabilises more starts", ci, nci, "") or
                       paired_test(f"{label}: stabilises more starts", [-x.stabilized_fraction for x in ci],
                                   [-x.stabilized_fraction for x in nci]))
    return out


def claims_table(system: str, tests: Sequence[PairedTest]) -> list[str]:
    """Markdown rows: claim, per-seed values, mean difference with its interval, both tests, verdict."""
    lines = [f"### {system}: the claims across seeds", "",
             "Each row pairs contraction (a) with no contraction (b) seed by seed; lower is better, and the "
             "difference is mean(b - a) with its 95% t interval over seeds (positive favours contraction). "
             "Fractions enter with their sign turned, so that lower is better there too.", "",
             "| claim | a per seed | b per seed | mean(b - a) [95% CI] | paired t (p) | Wilcoxon W (p) | verdict |",
             "|---|---|---|---|---|---|---|"]
    fmt = lambda v: "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3g}"  # noqa: E731
    for t in tests:
        vals = lambda xs: ", ".join(f"{x:.3g}" for x in xs)  # noqa: E731
        lines.append(f"| {t.claim} | {vals(t.a)} | {vals(t.b)} | {fmt(t.difference)} [{fmt(t.interval[0])}, "
                     f"{fmt(t.interval[1])}] | {fmt(t.t_statistic)} ({fmt(t.t_p)}) | "
                     f"{fmt(t.wilcoxon_statistic)} ({fmt(t.wilcoxon_p)}) | {t.verdict}"
                     f"{'; ' + t.detail if t.detail else ''} |")
    return lines + [""]
