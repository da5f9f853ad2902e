"""Verdicts across training seeds: the paper's claims as paired tests over full replicates.

A claim compares the contraction policy with the paper's ablation (the same loss without the
penalty). Within one replicate the 256 starts give a standard error, but that ignores the variation
between training runs, which is the larger one. So each claim here takes one number per seed and
method (the RMSE, say), pairs the two methods seed by seed, and tests the differences:

* the **paired t test** (two-sided, 5%) gives the verdict; with K seeds it has K - 1 degrees of
  freedom;
* one claim per system is **primary**, named before any run: lower tracking RMSE on the nominal
  model. It is tested at 5% as it stands. Every other claim is secondary, and their p-values are
  adjusted together by **Holm's** method (:func:`contractlearn.paired.holm`), so that a family of 14
  tests does not find something by chance;
* the **Wilcoxon signed-rank test** is reported beside it. It assumes less, but with 5 seeds its
  smallest two-sided p-value is 2/32 = 0.0625, so alone it could never reach 5%;
* the mean difference has a 95% t interval and a 95% percentile **bootstrap** interval over seeds;
  with 5 or more seeds each method's **interquartile mean** over seeds is shown too; the per-start
  spread (the mean over seeds of the RMSE's standard deviation over starts) is shown beside the RMSE.

Converged errors span decades, so they are compared as log10 of each seed's median. Degradation
with model error is compared model by model, by the stabilised fraction and the RMSE. Where both
methods are N/A in every seed, the RMSE's verdict is "both fail", not a comparison; the stabilised
fractions are compared all the same (84% against 3% is a finding even where both are N/A). Where every
seed gives the same difference (stabilised fractions move in steps of 1/256), there is no spread to
test it against: the verdict is "untestable", with no t or p.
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
    #: whether this is the system's primary claim (tested alone) or a secondary one (Holm-adjusted)
    primary: bool = False
    #: the t test's p adjusted by Holm over the secondary claims; None for the primary claim or no test
    holm_p: float | None = None
    bootstrap: tuple[float, float] = (math.nan, math.nan)
    #: each method's interquartile mean over seeds, with 5 seeds or more
    iqm_a: float | None = None
    iqm_b: float | None = None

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
    from .paired import bootstrap_interval, iqm

    iqms = (iqm(a), iqm(b)) if k >= 5 else (None, None)
    return PairedTest(claim, tuple(a), tuple(b), mean, (mean - half, mean + half), t_stat, t_p, w_stat, w_p,
                      _verdict(t_p, mean, k, alpha), detail, bootstrap=bootstrap_interval(d), iqm_a=iqms[0],
                      iqm_b=iqms[1])


def _verdict(p: float, mean: float, k: int, alpha: float = 0.05, adjusted: bool = False) -> str:
    which = "Holm-adjusted p" if adjusted else "paired t p"
    return ("holds" if p < alpha and mean > 0 else "does not hold" if p < alpha and mean < 0 else
            f"not distinguishable ({which} = {p:.2g} over {k} seeds)")


def with_holm(tests: Sequence[PairedTest], alpha: float = 0.05) -> list[PairedTest]:
    """The first test primary, the rest secondary: their t p-values Holm-adjusted together, and their
    verdicts read from the adjusted p."""
    from .paired import holm

    if not tests:
        return []
    out = [dataclasses.replace(tests[0], primary=True)]
    rest = list(tests[1:])
    tested = [i for i, t in enumerate(rest) if t.t_p is not None]
    adjusted = holm([rest[i].t_p for i in tested]) if tested else []
    for i, p in zip(tested, adjusted):
        t = rest[i]
        rest[i] = dataclasses.replace(t, holm_p=p, verdict=_verdict(p, t.difference, len(t.a), alpha, adjusted=True))
    return out + rest


def _both_fail(claim: str, ra: Sequence[MethodResult], rb: Sequence[MethodResult], detail: str) -> PairedTest | None:
    if any(r.stabilizing for r in ra) or any(r.stabilizing for r in rb):
        return None
    nan = math.nan
    return PairedTest(claim, tuple(r.rmse_mean for r in ra), tuple(r.rmse_mean for r in rb), nan, (nan, nan), None,
                      None, None, None, "both fail (N/A in every seed): no comparison", detail)


def seed_claims(replicates: Sequence[SystemResult]) -> list[PairedTest]:
    """The claims of one system over its replicates (one :class:`SystemResult` per seed), the first
    (lower RMSE) primary and the rest Holm-adjusted (:func:`with_holm`)."""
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
            out.append(paired_test(f"{label}: stabilises more starts", [-x.stabilized_fraction for x in ci],
                                   [-x.stabilized_fraction for x in nci]))
    return with_holm(out)


def claims_table(system: str, tests: Sequence[PairedTest]) -> list[str]:
    """Markdown rows: claim, per-seed values, mean difference with its intervals, the tests, verdict."""
    lines = [f"### {system}: the claims across seeds", "",
             "Each row pairs contraction (a) with the paper's ablation (b) seed by seed; lower is better, and "
             "the difference is mean(b - a) with its 95% t and bootstrap intervals over seeds (positive favours "
             "contraction). Fractions enter with their sign turned, so that lower is better there too. The "
             "first claim is primary and tested alone; the rest are Holm-adjusted together.", "",
             "| claim | a per seed | b per seed | IQM a / b | mean(b - a) [95% t] [95% bootstrap] | paired t (p) | "
             "Holm p | Wilcoxon W (p) | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda v: "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3g}"  # noqa: E731
    for t in tests:
        vals = lambda xs: ", ".join(f"{x:.3g}" for x in xs)  # noqa: E731
        iqm = "—" if t.iqm_a is None else f"{fmt(t.iqm_a)} / {fmt(t.iqm_b)}"
        claim = f"**{t.claim}** (primary)" if t.primary else t.claim
        lines.append(f"| {claim} | {vals(t.a)} | {vals(t.b)} | {iqm} | {fmt(t.difference)} [{fmt(t.interval[0])}, "
                     f"{fmt(t.interval[1])}] [{fmt(t.bootstrap[0])}, {fmt(t.bootstrap[1])}] | "
                     f"{fmt(t.t_statistic)} ({fmt(t.t_p)}) | {'—' if t.primary else fmt(t.holm_p)} | "
                     f"{fmt(t.wilcoxon_statistic)} ({fmt(t.wilcoxon_p)}) | {t.verdict}"
                     f"{'; ' + t.detail if t.detail else ''} |")
    return lines + [""]
