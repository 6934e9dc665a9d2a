"""Reference estimators of SV(c1, c2): what a learned net has to beat to mean anything.

Each reference is fitted on the same first ``n`` training pairs a baseline sees and
scored with the same accuracy, ``100 * (1 - mean |pred - SV| / SV)`` (``accuracy``;
``sv.train.evaluate`` computes the same on tensors). All are plain functions
``fit_<name>(x, y, seed) -> predict``, with ``x`` the (n, 14) radian inputs (c1, c2)
and ``y`` the (n,) SV in litres; ``predict(x) -> (m,)`` litres.

* ``constant``: the constant that maximises the accuracy on the training labels,
  i.e. minimises sum |y - c| / y: the median of y weighted by 1 / y.
* ``metric``: the weighted Euclidean joint-space distance the paper's ref. [9]
  compares its nets with, SV ~ sqrt(w0 + sum_j w_j (c2_j - c1_j)^2), with w >= 0
  fitted by non-negative least squares on SV^2 (w0 is the volume of a motion of
  length zero).
* ``ridge``: ridge regression of log SV on ``features(x)`` = (c1, c2, |c2 - c1|,
  sin and cos of c1 and c2), standardised on the training rows, with the penalty
  chosen by leave-one-out (generalised) cross-validation on the training rows
  alone. log SV: the accuracy is a relative error, and exp keeps predictions > 0.
* ``knn``: k-nearest neighbours on the standardised ``features(x)``, distance
  weighted, k from (1, 2, 5, 10, 20, 50) by 5-fold cross-validation of the accuracy
  on the training rows (k <= 4/5 n; above 2,500 rows one held-out fold of 1,000).
* ``gbdt``: scikit-learn's histogram gradient-boosted trees on ``features(x)``,
  squared-error loss on log SV, 200 iterations, leaves of at least min(20, n / 10)
  rows, ``random_state=seed``.

No reference ever sees the eval split: every choice above is made on training rows.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import nnls

from .errors import ConfigError

Predictor = Callable[[np.ndarray], np.ndarray]
KNN_KS = (1, 2, 5, 10, 20, 50)
RIDGE_ALPHAS = tuple(10.0 ** k for k in range(-4, 5))


def accuracy(pred: np.ndarray, truth: np.ndarray) -> float:
    """Percent: 100 * (1 - mean relative error), as every table of sv-bench reports it."""
    return float(100.0 * (1.0 - np.mean(np.abs(pred - truth) / truth)))


def features(x: np.ndarray) -> np.ndarray:
    """(n, 14) -> (n, 49): c1, c2, |c2 - c1|, sin c1, cos c1, sin c2, cos c2 (joint angles are periodic)."""
    x = np.asarray(x, dtype=np.float64)
    d = x.shape[1] // 2
    c1, c2 = x[:, :d], x[:, d:]
    return np.hstack([c1, c2, np.abs(c2 - c1), np.sin(c1), np.cos(c1), np.sin(c2), np.cos(c2)])


def _check(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] % 2 or len(x) != len(y) or len(y) < 1:
        raise ConfigError(f"references need x of shape (n, 2 dof) and y of shape (n,), got {x.shape} and {y.shape}")
    if not (np.isfinite(y).all() and (y > 0).all()):
        raise ConfigError("references need finite, positive SV labels")
    return x, y


class _Scaler:
    """Standardise columns on the training rows (constant columns are left at scale 1)."""

    def __init__(self, f: np.ndarray):
        self.mean = f.mean(axis=0)
        std = f.std(axis=0)
        self.std = np.where(std > 1e-12, std, 1.0)

    def __call__(self, f: np.ndarray) -> np.ndarray:
        return (f - self.mean) / self.std


def best_constant(y: np.ndarray) -> float:
    """The constant c that minimises sum |y - c| / y (y > 0): the median of y weighted by 1 / y."""
    y = np.sort(np.asarray(y, dtype=np.float64))
    w = 1.0 / y
    return float(y[np.searchsorted(np.cumsum(w), 0.5 * w.sum())])


def fit_constant(x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    _, y = _check(x, y)
    c = best_constant(y)
    return lambda q: np.full(len(q), c)


def fit_metric(x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    x, y = _check(x, y)
    d = x.shape[1] // 2

    def design(q):
        q = np.asarray(q, dtype=np.float64)
        return np.hstack([np.ones((len(q), 1)), (q[:, d:] - q[:, :d]) ** 2])

    w, _ = nnls(design(x), y**2)
    return lambda q: np.sqrt(np.maximum(design(q) @ w, 0.0))


def fit_ridge(x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    x, y = _check(x, y)
    scale = _Scaler(features(x))
    f = scale(features(x))
    t = np.log(y)
    mu = t.mean()
    # Closed form through the SVD; the alpha minimising the leave-one-out (GCV) error of log SV.
    u, s, vt = np.linalg.svd(f, full_matrices=False)
    ut = u.T @ (t - mu)
    best = None
    for alpha in RIDGE_ALPHAS:
        shrink = s**2 / (s**2 + alpha)
        fitted = u @ (shrink * ut)
        h = np.sum(u**2 * shrink, axis=1) + 1.0 / len(t)  # hat-matrix diagonal, intercept included
        loo = np.mean(((t - mu - fitted) / np.maximum(1.0 - h, 1e-9)) ** 2)
        if best is None or loo < best[0]:
            best = (loo, alpha)
    alpha = best[1]
    coef = vt.T @ (s / (s**2 + alpha) * ut)
    return lambda q: np.exp(mu + scale(features(q)) @ coef)


def fit_knn(x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    from sklearn.neighbors import KNeighborsRegressor

    x, y = _check(x, y)
    scale = _Scaler(features(x))
    f = scale(features(x))

    def model(k, rows):
        return KNeighborsRegressor(n_neighbors=min(k, int(rows.sum())), weights="distance",
                                   algorithm="brute").fit(f[rows], y[rows])

    ks = [k for k in KNN_KS if k <= max(1, (4 * len(y)) // 5)]
    k = ks[0]
    if len(ks) > 1 and len(y) >= 5:
        # 5 folds up to 2,500 rows; above, one held-out fold of 1,000 rows keeps 100k rows fast.
        folds = np.arange(len(y)) % 5 if len(y) <= 2500 else np.where(np.arange(len(y)) < 1000, 0, 1)
        parts = range(5) if len(y) <= 2500 else range(1)  # rows are in random order already (seeded sampling)
        scores = [np.mean([accuracy(model(kk, folds != i).predict(f[folds == i]), y[folds == i]) for i in parts])
                  for kk in ks]
        k = ks[int(np.argmax(scores))]
    fitted = model(k, np.ones(len(y), dtype=bool))
    return lambda q: fitted.predict(scale(features(q)))


def fit_gbdt(x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    from sklearn.ensemble import HistGradientBoostingRegressor

    x, y = _check(x, y)
    leaf = max(1, min(20, len(y) // 10))
    model = HistGradientBoostingRegressor(loss="squared_error", max_iter=200, min_samples_leaf=leaf,
                                          early_stopping=False, random_state=seed)
    model.fit(features(x), np.log(y))
    return lambda q: np.exp(model.predict(features(q)))


REFERENCES: dict[str, Callable[[np.ndarray, np.ndarray, int], Predictor]] = {
    "constant": fit_constant, "metric": fit_metric, "ridge": fit_ridge, "knn": fit_knn, "gbdt": fit_gbdt,
}


def fit(name: str, x: np.ndarray, y: np.ndarray, seed: int = 0) -> Predictor:
    """The fitted reference ``name`` (one of ``REFERENCES``)."""
    if name not in REFERENCES:
        raise ConfigError(f"unknown reference {name!r}; known: {', '.join(REFERENCES)}")
    return REFERENCES[name](x, y, seed)
