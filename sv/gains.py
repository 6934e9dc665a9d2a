"""Transfer gain (paper Sec. V-A): fit accuracy curves, compare baseline and transfer.

* Curve model: ``accuracy(epoch) = a * exp(-b * epoch) + c`` (a < 0 for a rising
  curve, b > 0 the rate, c the asymptote in percent), fitted with
  scipy.optimize.curve_fit. A fit that does not converge is returned as a
  ``CurveFit`` with ``ok=False`` and a reason, never raised.
* Epochs to a threshold T: the first epoch e >= 0 where the fitted curve reaches T
  (0 if it starts above T; unreached if T >= c on a rising curve). Points past the
  last trained epoch are extrapolated (flagged).
* Speedup at T: baseline epochs minus transfer epochs (positive = transfer faster),
  for T = 80, 81, ..., 100 %. A threshold either curve never reaches keeps its row
  with ``reached=False``, ``speedup=nan`` and a reason.
* Accuracy gain: transfer c minus baseline c (percentage points).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import OptimizeWarning, curve_fit

THRESHOLDS = tuple(float(t) for t in range(80, 101))
MAX_ACCURACY = 100.0  # accuracy = 100 * (1 - mean relative error) cannot exceed 100


def curve(epoch, a, b, c):
    return a * np.exp(-b * np.asarray(epoch, dtype=float)) + c


@dataclass(frozen=True)
class CurveFit:
    a: float
    b: float
    c: float
    ok: bool
    reason: str | None = None
    last_epoch: float = math.nan  # the data's range, to flag extrapolation

    @classmethod
    def failed(cls, reason: str, last_epoch: float = math.nan) -> CurveFit:
        return cls(math.nan, math.nan, math.nan, False, reason, last_epoch)

    def __call__(self, epoch):
        return curve(epoch, self.a, self.b, self.c)

    def epochs_to(self, threshold: float) -> float:
        """First epoch >= 0 at which the fitted curve reaches ``threshold``; nan if never."""
        if not self.ok:
            return math.nan
        start = self.a + self.c
        if start >= threshold:
            return 0.0
        if self.a >= 0 or self.b <= 0 or threshold >= self.c:  # flat/falling, or asymptote below T
            return math.nan
        return -math.log((threshold - self.c) / self.a) / self.b


def fit_curve(epochs: Sequence[float], accuracy: Sequence[float], maxfev: int = 10_000) -> CurveFit:
    """Least-squares fit of ``a * exp(-b * epoch) + c``; failure is returned, not raised."""
    e = np.asarray(epochs, dtype=float)
    y = np.asarray(accuracy, dtype=float)
    last = float(e.max()) if e.size else math.nan
    if e.shape != y.shape or e.ndim != 1:
        return CurveFit.failed(f"epochs and accuracy differ in shape ({e.shape} vs {y.shape})", last)
    if e.size < 4:
        return CurveFit.failed(f"need at least 4 points to fit 3 parameters, got {e.size}", last)
    if not (np.isfinite(e).all() and np.isfinite(y).all()):
        return CurveFit.failed("non-finite epochs or accuracy values", last)
    # Initial guess: asymptote from the tail, amplitude from the first point, rate
    # from the epoch that has covered ~63 % (1 - 1/e) of the change.
    tail = max(1, e.size // 10)
    c0 = min(float(np.mean(y[-tail:])), MAX_ACCURACY)
    span = e.max() - e.min()
    change = y[0] - c0
    if abs(change) < 1e-9 or span <= 0:
        b0 = 1.0 / max(span, 1.0)
    else:
        covered = np.abs(y - y[0]) >= 0.63 * abs(change)
        t63 = e[np.argmax(covered)] - e[0] if covered.any() else span
        b0 = 1.0 / max(t63, span / e.size, 1e-3)
    a0 = change * math.exp(min(b0 * e[0], 50.0))
    # b above ~20 per epoch step is a step function: the rate is no longer identifiable.
    steps = np.diff(np.unique(e))
    b_max = 20.0 / float(steps.min()) if steps.size else 20.0
    bounds = ([-np.inf, 0.0, -np.inf], [np.inf, b_max, MAX_ACCURACY])
    p0 = [a0, min(b0, 0.5 * b_max), c0]
    try:
        with warnings.catch_warnings():
            # A flat curve has no covariance estimate; the fit itself is still fine.
            warnings.simplefilter("ignore", OptimizeWarning)
            (a, b, c), _ = curve_fit(curve, e, y, p0=p0, bounds=bounds, maxfev=maxfev)
    except (RuntimeError, ValueError) as exc:  # RuntimeError: maxfev reached without convergence
        return CurveFit.failed(f"curve_fit did not converge: {exc}", last)
    if not np.isfinite([a, b, c]).all():
        return CurveFit.failed(f"non-finite parameters a={a}, b={b}, c={c}", last)
    return CurveFit(float(a), float(b), float(c), True, None, last)


@dataclass(frozen=True)
class Speedup:
    threshold: float
    baseline_epochs: float
    transfer_epochs: float
    speedup: float  # baseline_epochs - transfer_epochs; nan unless reached
    reached: bool
    extrapolated: bool  # an epoch count lies beyond the trained epochs
    reason: str | None = None


def speedups(baseline: CurveFit, transfer: CurveFit, thresholds: Sequence[float] = THRESHOLDS) -> list[Speedup]:
    rows = []
    for t in thresholds:
        eb, et = baseline.epochs_to(t), transfer.epochs_to(t)
        missing = [name for name, fit, ep in (("baseline", baseline, eb), ("transfer", transfer, et))
                   if math.isnan(ep)]
        if missing:
            why = "; ".join(
                f"{name} fit failed ({fit.reason})" if not fit.ok else f"{name} curve never reaches {t:g} %"
                for name, fit in (("baseline", baseline), ("transfer", transfer)) if name in missing)
            rows.append(Speedup(t, eb, et, math.nan, False, False, why))
            continue
        extra = eb > baseline.last_epoch or et > transfer.last_epoch
        rows.append(Speedup(t, eb, et, eb - et, True, bool(extra)))
    return rows


def accuracy_gain(baseline: CurveFit, transfer: CurveFit) -> float:
    """Transfer asymptote minus baseline asymptote (nan if either fit failed)."""
    if not (baseline.ok and transfer.ok):
        return math.nan
    return transfer.c - baseline.c


@dataclass(frozen=True)
class TransferGain:
    baseline: CurveFit
    transfer: CurveFit
    speedups: list[Speedup]
    accuracy_gain: float

    @property
    def ok(self) -> bool:
        return self.baseline.ok and self.transfer.ok


def transfer_gain(baseline_epochs, baseline_acc, transfer_epochs, transfer_acc,
                  thresholds: Sequence[float] = THRESHOLDS) -> TransferGain:
    """Fit both accuracy curves and compute speedup per threshold and accuracy gain."""
    fb, ft = fit_curve(baseline_epochs, baseline_acc), fit_curve(transfer_epochs, transfer_acc)
    return TransferGain(fb, ft, speedups(fb, ft, thresholds), accuracy_gain(fb, ft))
