"""Claim verdicts on synthetic seeds whose answer is known."""

import numpy as np
import pytest

from sv_bench.significance import FAILS, HOLDS, NOT_SIGNIFICANT, paired_verdict


def test_a_clear_difference_holds_and_its_ci_excludes_zero():
    rng = np.random.default_rng(0)
    v = paired_verdict(5.0 + rng.normal(0, 1.0, 12))
    assert v.verdict == HOLDS and v.p_value < 1e-6
    assert 0 < v.ci_low < 5.0 < v.ci_high


def test_a_clear_loss_fails():
    rng = np.random.default_rng(1)
    assert paired_verdict(-3.0 + rng.normal(0, 0.5, 10)).verdict == FAILS


def test_no_difference_is_not_significant():
    rng = np.random.default_rng(2)
    v = paired_verdict(rng.normal(0, 1.0, 15))
    assert v.verdict == NOT_SIGNIFICANT and v.ci_low < 0 < v.ci_high


def test_a_difference_inside_the_noise_is_not_significant():
    rng = np.random.default_rng(0)
    diffs = 0.3 + rng.normal(0, 5.0, 5)  # a positive mean, but five noisy seeds cannot show it
    v = paired_verdict(diffs)
    assert v.mean > 0 and v.verdict == NOT_SIGNIFICANT


def test_ci_matches_the_t_interval():
    d = np.array([1.0, 2.0, 3.0, 4.0])
    v = paired_verdict(d)
    assert v.mean == 2.5
    assert v.ci_high - v.mean == pytest.approx(3.182446 * np.std(d, ddof=1) / 2, rel=1e-5)


def test_degenerate_inputs():
    assert paired_verdict([]).verdict == NOT_SIGNIFICANT
    assert paired_verdict([4.0]).verdict == NOT_SIGNIFICANT  # one pair says nothing
    assert paired_verdict([2.0, 2.0, 2.0]).verdict == HOLDS
    assert paired_verdict([0.0, 0.0]).verdict == NOT_SIGNIFICANT
    assert paired_verdict([1.0, float("nan"), 2.0, 3.0]).n == 3
