import math

import numpy as np
import pytest

from sv.gains import THRESHOLDS, CurveFit, accuracy_gain, curve, fit_curve, speedups, transfer_gain

EPOCHS = np.arange(1, 201)


def _noisy(a, b, c, sd=0.2, seed=0):
    return curve(EPOCHS, a, b, c) + np.random.default_rng(seed).normal(0, sd, EPOCHS.size)


@pytest.mark.parametrize("a, b, c", [(-40, 0.05, 95), (-20, 0.2, 98), (-60, 0.01, 90), (-300, 0.5, 85), (10, 0.1, 80)])
def test_fit_recovers_known_parameters(a, b, c):
    fit = fit_curve(EPOCHS, _noisy(a, b, c))
    assert fit.ok, fit.reason
    assert fit.a == pytest.approx(a, rel=0.05)
    assert fit.b == pytest.approx(b, rel=0.05)
    assert fit.c == pytest.approx(c, abs=0.3)


def test_epochs_to_threshold_is_analytic():
    fit = CurveFit(-40.0, 0.05, 95.0, True, last_epoch=200)
    assert fit.epochs_to(90.0) == pytest.approx(math.log(8) / 0.05)
    assert fit(fit.epochs_to(93.0)) == pytest.approx(93.0)
    assert fit.epochs_to(50.0) == 0.0  # starts (a + c = 55) above the threshold
    assert math.isnan(fit.epochs_to(95.0))  # the asymptote is never reached
    assert math.isnan(fit.epochs_to(99.0))
    falling = CurveFit(10.0, 0.1, 80.0, True, last_epoch=200)
    assert falling.epochs_to(85.0) == 0.0 and math.isnan(falling.epochs_to(95.0))


def test_known_speedups_and_unreached_thresholds():
    base = CurveFit(-40.0, 0.05, 95.0, True, last_epoch=200)
    trf = CurveFit(-40.0, 0.10, 97.0, True, last_epoch=200)
    rows = speedups(base, trf)
    assert [r.threshold for r in rows] == list(THRESHOLDS) == [float(t) for t in range(80, 101)]
    for r in rows:
        if r.threshold < 95:
            assert r.reached and r.reason is None
            expected = math.log(40 / (95 - r.threshold)) / 0.05 - math.log(40 / (97 - r.threshold)) / 0.10
            assert r.speedup == pytest.approx(expected)
            assert r.speedup > 0  # transfer is faster
        else:  # kept, flagged, explained
            assert not r.reached and math.isnan(r.speedup)
            assert "baseline curve never reaches" in r.reason
            if r.threshold >= 97:
                assert "transfer curve never reaches" in r.reason
            else:
                assert not math.isnan(r.transfer_epochs)
    assert accuracy_gain(base, trf) == pytest.approx(2.0)


def test_slower_transfer_gives_negative_speedup_and_extrapolation_flag():
    base = CurveFit(-40.0, 0.10, 95.0, True, last_epoch=50)
    trf = CurveFit(-40.0, 0.02, 95.0, True, last_epoch=50)
    row = {r.threshold: r for r in speedups(base, trf)}[90.0]
    assert row.speedup < 0
    assert row.extrapolated  # transfer needs ~104 epochs, beyond the 50 trained


def test_transfer_gain_from_curves_recovers_speedup_and_gain():
    gain = transfer_gain(EPOCHS, _noisy(-40, 0.05, 93, seed=1), EPOCHS, _noisy(-40, 0.1, 96, seed=2))
    assert gain.ok
    assert gain.accuracy_gain == pytest.approx(3.0, abs=0.3)
    row = {r.threshold: r for r in gain.speedups}[85.0]
    expected = math.log(40 / 8) / 0.05 - math.log(40 / 11) / 0.1
    assert row.speedup == pytest.approx(expected, rel=0.1)


def test_failures_are_reported_not_raised():
    good = _noisy(-40, 0.05, 95)
    assert not fit_curve(EPOCHS, good, maxfev=2).ok  # curve_fit gives up
    assert "converge" in fit_curve(EPOCHS, good, maxfev=2).reason
    assert not fit_curve([1, 2, 3], [50, 60, 65]).ok
    assert not fit_curve([1, 2, 3, 4], [50, np.nan, 65, 70]).ok
    assert not fit_curve([1, 2, 3, 4], [50, 60]).ok
    failed = fit_curve([1, 2, 3], [50, 60, 65])
    assert math.isnan(failed.c) and math.isnan(failed.epochs_to(80))
    rows = speedups(failed, fit_curve(EPOCHS, good))
    assert len(rows) == len(THRESHOLDS)
    assert all(not r.reached and "baseline fit failed" in r.reason for r in rows)
    assert math.isnan(accuracy_gain(failed, fit_curve(EPOCHS, good)))


def test_flat_curve_fits_its_level():
    fit = fit_curve(EPOCHS, np.full(EPOCHS.size, 91.0))
    assert fit.ok and fit.c == pytest.approx(91.0) and abs(fit.a) < 1e-6
    assert fit.epochs_to(90.0) == 0.0 and math.isnan(fit.epochs_to(92.0))
