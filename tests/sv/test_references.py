"""sv.references on labels with a known answer: each estimator recovers what it can represent."""

import numpy as np
import pytest

from sv.errors import ConfigError
from sv.references import REFERENCES, accuracy, features, fit


def _x(n, seed=0):
    return np.random.default_rng(seed).uniform(-2.0, 2.0, size=(n, 14))


def test_accuracy_formula():
    assert accuracy(np.array([1.0, 2.0]), np.array([1.0, 2.0])) == 100.0
    assert accuracy(np.array([1.5, 1.0]), np.array([1.0, 2.0])) == pytest.approx(50.0)


def test_features_shape_and_periodic_terms():
    x = _x(5)
    f = features(x)
    assert f.shape == (5, 49)
    assert np.allclose(f[:, 14:21], np.abs(x[:, 7:] - x[:, :7]))
    assert np.allclose(f[:, 21:28], np.sin(x[:, :7]))


def test_constant_is_the_relative_error_optimum():
    y = np.array([1.0, 2.0, 4.0, 8.0, 100.0])
    c = fit("constant", _x(5), y)(_x(1))[0]
    grid = np.linspace(0.5, 100, 20000)
    best = grid[np.argmax([accuracy(np.full(5, g), y) for g in grid])]
    assert accuracy(np.full(5, c), y) >= accuracy(np.full(5, best), y) - 1e-9
    assert fit("constant", _x(7), np.full(7, 3.0))(_x(4)).tolist() == [3.0] * 4  # a constant label, exactly


def test_metric_recovers_a_weighted_euclidean_label():
    x = _x(300)
    d = x[:, 7:] - x[:, :7]
    y = np.sqrt(1.0 + 2.0 * d[:, 0] ** 2 + 0.5 * d[:, 3] ** 2)
    q = _x(50, seed=1)
    dq = q[:, 7:] - q[:, :7]
    truth = np.sqrt(1.0 + 2.0 * dq[:, 0] ** 2 + 0.5 * dq[:, 3] ** 2)
    assert accuracy(fit("metric", x, y)(q), truth) > 99.99


def test_ridge_recovers_a_log_linear_label():
    x = _x(400)
    lin = lambda q: np.exp(1.0 + 0.3 * q[:, 0] - 0.2 * q[:, 10] + 0.1 * np.abs(q[:, 8] - q[:, 1]))  # noqa: E731
    q = _x(100, seed=2)
    assert accuracy(fit("ridge", x, lin(x))(q), lin(q)) > 99.5
    # and it is not a constant in disguise
    assert accuracy(fit("constant", x, lin(x))(q), lin(q)) < 90


def test_knn_returns_the_label_of_a_duplicated_point():
    x = _x(60)
    y = np.random.default_rng(3).uniform(1.0, 5.0, 60)
    pred = fit("knn", x, y)(x[[7, 21]])
    assert pred.tolist() == pytest.approx([y[7], y[21]])


def test_gbdt_learns_a_step():
    x = _x(500)
    step = lambda q: 1.0 + (q[:, 2] > 0.0)  # noqa: E731
    q = _x(200, seed=4)
    assert accuracy(fit("gbdt", x, step(x), seed=0)(q), step(q)) > 97.0


@pytest.mark.parametrize("name", sorted(REFERENCES))
def test_every_reference_predicts_positive_finite_values(name):
    x = _x(120)
    y = np.random.default_rng(5).uniform(10.0, 80.0, 120)
    p = fit(name, x, y, seed=1)(_x(30, seed=6))
    assert p.shape == (30,) and np.isfinite(p).all() and (p > 0).all()


def test_bad_input_is_a_one_line_error():
    with pytest.raises(ConfigError, match="unknown reference"):
        fit("svm", _x(3), np.ones(3))
    with pytest.raises(ConfigError, match="positive"):
        fit("ridge", _x(3), np.array([1.0, 0.0, 2.0]))
