"""Verdicts on claims from paired differences, with their test named (not a comparison of means).

A claim such as "the baseline beats the best reference at n = 100" is judged on the
paired differences d_i = ours_i - theirs_i over the units that pair (seeds, and
targets where both sides have one per target):

* the mean difference and its 95 % confidence interval (Student's t on the d_i);
* the two-sided paired t-test of mean(d) = 0 (``scipy.stats.ttest_1samp`` on d, the
  same as ``ttest_rel`` on the pairs);
* the verdict: ``holds`` if mean(d) > 0 and p < alpha, ``fails`` if mean(d) < 0 and
  p < alpha, else ``not significant`` (also when fewer than 2 pairs, or all d equal
  to zero).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05
TEST_NAME = "two-sided paired t-test"
HOLDS, FAILS, NOT_SIGNIFICANT = "holds", "fails", "not significant"


@dataclass(frozen=True)
class Verdict:
    verdict: str
    mean: float
    ci_low: float
    ci_high: float
    p_value: float
    n: int
    test: str = TEST_NAME

    def row(self) -> dict:
        return {"verdict": self.verdict, "mean_diff": self.mean, "ci_low": self.ci_low, "ci_high": self.ci_high,
                "p_value": self.p_value, "n_pairs": self.n, "test": self.test}


def paired_verdict(diffs: Sequence[float], alpha: float = ALPHA) -> Verdict:
    """The verdict on "ours > theirs" from the paired differences ours - theirs (NaNs dropped)."""
    from scipy.stats import t as student_t
    from scipy.stats import ttest_1samp

    d = np.asarray([x for x in diffs if x is not None and math.isfinite(x)], dtype=np.float64)
    n = len(d)
    if n == 0:
        return Verdict(NOT_SIGNIFICANT, math.nan, math.nan, math.nan, math.nan, 0)
    mean = float(d.mean())
    if n < 2 or np.all(d == d[0]):
        # No spread: a t-test is undefined. Identical non-zero differences are as clear as it gets only with
        # several pairs; one pair says nothing.
        if n >= 2 and mean != 0.0:
            return Verdict(HOLDS if mean > 0 else FAILS, mean, mean, mean, 0.0, n)
        return Verdict(NOT_SIGNIFICANT, mean, mean, mean, math.nan, n)
    half = float(student_t.ppf(0.975, n - 1) * d.std(ddof=1) / math.sqrt(n))
    p = float(ttest_1samp(d, 0.0).pvalue)
    verdict = NOT_SIGNIFICANT if p >= alpha else (HOLDS if mean > 0 else FAILS)
    return Verdict(verdict, mean, mean - half, mean + half, p, n)
