"""Split conformal prediction of the learned model's one-step error.

Given calibration scores s_1 .. s_n (here the norms of f' 's one-step residuals on held-out
transitions, which the model was not fitted on) and a new score s exchangeable with them,

    P(s <= s_(k)) >= 1 - delta,   k = ceil((n + 1)(1 - delta)),

with s_(k) the k-th smallest score, and P(s <= s_(k)) < 1 - delta + 1 / (n + 1) when the scores
have no ties (Vovk et al. 2005; Lei et al. 2018). Where k > n no finite bound has that confidence.

What it assumes, and what it does not give:

* exchangeability: the robot's transitions where the bound is used are drawn as the held-out ones
  were. A policy that drives the robot where the data never went breaks it; the transfer
  (:mod:`contractlearn.verify.transfer`) adds a Lipschitz term for the distance to the data for that reason;
* the guarantee is marginal, for one transition drawn at random, not for every state at once: a
  trajectory of T steps is covered, by the union bound, with confidence at least 1 - T delta.
"""

from __future__ import annotations

import math

import numpy as np


def conformal_quantile(scores, delta: float) -> float:
    """The split-conformal bound s_(k), k = ceil((n + 1)(1 - delta)), on a new exchangeable score with
    confidence 1 - delta; ``inf`` where n is too small for that confidence."""
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    s = np.sort(np.asarray(scores, np.float64).ravel())
    if s.size and not np.all(np.isfinite(s)):
        raise ValueError("the calibration scores must be finite")
    k = math.ceil((s.size + 1) * (1.0 - delta))
    return float(s[k - 1]) if 1 <= k <= s.size else math.inf
