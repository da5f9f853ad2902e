"""Split conformal prediction (contractlearn.conformal) on scores whose distribution is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from contractlearn.conformal import conformal_quantile


def test_coverage_of_a_half_normal_score_is_one_minus_delta_within_two_standard_errors():
    """n = 99 calibration scores |N(0, 1)| and delta = 0.05: k = ceil(100 * 0.95) = 95, so the coverage
    of a new score is exactly 95/100 in expectation. Over 4000 independent calibrations, the exact
    conditional coverage 2 Phi(q) - 1 and the share of fresh scores under q both lie within two
    standard errors of 0.95."""
    rng = np.random.default_rng(0)
    trials, n = 4000, 99
    q = np.array([conformal_quantile(np.abs(rng.normal(size=n)), 0.05) for _ in range(trials)])
    exact = 2 * norm.cdf(q) - 1
    assert abs(exact.mean() - 0.95) <= 2 * exact.std(ddof=1) / math.sqrt(trials)
    hits = np.abs(rng.normal(size=trials)) <= q
    assert abs(hits.mean() - 0.95) <= 2 * math.sqrt(0.95 * 0.05 / trials)


def test_the_bound_is_the_kth_smallest_score_and_infinite_where_n_is_too_small():
    scores = np.arange(1.0, 20.0)[::-1]          # 19 scores, 1 .. 19, in any order
    assert conformal_quantile(scores, 0.1) == 18.0  # k = ceil(20 * 0.9) = 18
    assert conformal_quantile(scores, 0.05) == 19.0  # k = 19 = n
    assert conformal_quantile(scores, 0.01) == math.inf  # k = 20 > n: no finite bound at 99%
    assert conformal_quantile([], 0.5) == math.inf


@pytest.mark.parametrize("delta", [0.0, 1.0, -0.1])
def test_a_confidence_outside_zero_one_is_refused(delta):
    with pytest.raises(ValueError, match="delta"):
        conformal_quantile([1.0, 2.0], delta)


def test_non_finite_scores_are_refused():
    with pytest.raises(ValueError, match="finite"):
        conformal_quantile([1.0, np.nan], 0.1)
