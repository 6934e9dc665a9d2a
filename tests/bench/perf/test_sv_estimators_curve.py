"""bench/perf/sv_estimators.py's CAD part: the accuracy-per-speed curve over the arms and the reference cache."""

import importlib
import json

import numpy as np
import pytest


def _module():
    return importlib.import_module("sv_bench.perf.sv_estimators")


def _row(robot, est, h, err, rate):
    return {"robot": robot, "estimator": est, "h": h, "mean_rel_diff": err, "sv_per_s": rate, "mean_sv_l": 1.0,
            "max_rel_diff": err, "mean_signed": -err}


def test_curve_averages_errors_and_adds_up_the_arms_seconds():
    m = _module()
    rows = [{"robot": "a", "estimator": "fraction, link grids h/2 (reference)", "h": 0.005, "mean_rel_diff": 0.0},
            _row("a", "count", 0.02, 0.01, 2.0), _row("b", "count", 0.02, 0.03, 6.0),
            _row("a", "count", 0.04, 0.05, 10.0), _row("b", "count", 0.04, 0.07, 30.0),
            _row("a", "fraction", 0.02, 0.004, 1.0), _row("b", "fraction", 0.02, 0.012, 3.0)]
    got = {(r["estimator"], r["h"]): r for r in m.curve(rows)}
    assert set(got) == {("count", 0.02), ("count", 0.04), ("fraction", 0.02)}  # the untimed reference is not a point
    c = got[("count", 0.02)]
    assert c["arms"] == 2 and c["mean_abs_err"] == pytest.approx(0.02) and c["max_arm_err"] == pytest.approx(0.03)
    # one pair set per arm: 2 arms / (1/2 + 1/6 s per SV) = 3 SV/s, not the arithmetic mean 4
    assert c["sv_per_s"] == pytest.approx(3.0)
    assert got[("fraction", 0.02)]["sv_per_s"] == pytest.approx(1.5)


def test_reference_is_computed_once_per_arm_pairs_and_revision(tmp_path, monkeypatch):
    m = _module()
    built = []

    class FakeEngine:
        def __init__(self, robot, config, cache_dir=None):
            built.append(config)

        def volumes(self, pairs):
            return np.arange(1.0, len(pairs) + 1.0)

    monkeypatch.setattr(m, "SweptVolumeEngine", FakeEngine)
    cache = tmp_path / "ref.json"
    pairs = np.zeros((3, 14))
    first = m._reference("kuka", None, pairs, 0.005, "cpu", None, cache)
    again = m._reference("kuka", None, pairs, 0.005, "cpu", None, cache)
    np.testing.assert_array_equal(first, again)
    assert len(built) == 1 and built[0].h == 0.005 and built[0].estimator == "fraction" and built[0].link_division == 2
    m._reference("wam", None, pairs, 0.005, "cpu", None, cache)  # another arm: computed, added beside
    monkeypatch.setitem(m.ESTIMATOR_REVISIONS, "fraction", 99)  # the estimator changed: the old numbers are not it
    m._reference("kuka", None, pairs, 0.005, "cpu", None, cache)
    assert len(built) == 3 and len(json.loads(cache.read_text())) == 3


def test_curve_plot_is_written(tmp_path):
    m = _module()
    rows = [_row(a, e, h, err, rate) for a in ("a", "b") for e, k in (("count", 1.0), ("fraction", 0.5))
            for h, err, rate in ((0.04, 0.05 * k, 8.0), (0.02, 0.01 * k, 2.0))]
    path = tmp_path / "curve.png"
    m.plot_curve(rows, m.curve(rows), path, "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_limits_extrapolate_each_estimator_by_its_order():
    m = _module()
    rows = [{"robot": "a", "estimator": "fraction, link grids h/2 (reference)", "h": 0.005, "mean_sv_l": 100.0},
            _row("a", "count", 0.04, 0.0, 1.0) | {"mean_sv_l": 90.0}, _row("a", "count", 0.02, 0.0, 1.0) | {"mean_sv_l": 95.0},
            _row("a", "count", 0.01, 0.0, 1.0) | {"mean_sv_l": 98.0},
            _row("a", "fraction", 0.02, 0.0, 1.0) | {"mean_sv_l": 96.0}, _row("a", "fraction", 0.01, 0.0, 1.0) | {"mean_sv_l": 99.0},
            _row("b", "count", 0.03, 0.0, 1.0) | {"mean_sv_l": 50.0}, _row("b", "count", 0.02, 0.0, 1.0) | {"mean_sv_l": 51.0}]
    got = {(r["robot"], r["estimator"]): r for r in m.limits(rows)}
    assert set(got) == {("a", "count"), ("a", "fraction")}  # b's two h are not 2x apart: no limit
    assert got[("a", "count")]["limit_l"] == pytest.approx(101.0) and got[("a", "count")]["from_h"] == [0.01, 0.02]
    assert got[("a", "count")]["vs_reference"] == pytest.approx(0.01)
    assert got[("a", "fraction")]["limit_l"] == pytest.approx(100.0)  # (4 * 99 - 96) / 3


def test_fraction_divisions_are_their_own_curves_and_runs(monkeypatch):
    """--fraction-divisions 4,3: the default division keeps the plain name, another one is a labelled variant, each
    engine built with its own link division, each a line of the curve and its own h = 0 limit."""
    m = _module()
    assert m.variants(None) == [("count", "count", None), ("fraction", "fraction", None)]
    assert m.variants([4, 3]) == [("count", "count", None), ("fraction", "fraction", None),
                                  ("fraction h/3", "fraction", 3)]
    built = []

    class FakeEngine:
        def __init__(self, robot, config, cache_dir=None):
            built.append((config.estimator, config.link_division, config.h))
            self.scale = 1.0 + (config.link_division or 0) * 0.01 + config.h

        def volumes(self, pairs):
            return np.full(len(pairs), self.scale)

    monkeypatch.setattr(m, "SweptVolumeEngine", FakeEngine)
    monkeypatch.setattr(m, "resolve", lambda name, robots_dir=None: name)
    rows = m.cad([0.04, 0.02], None, "cpu", 2, ["kuka"], None, divisions=[4, 3])
    assert set(built) == {("count", None, 0.02), ("count", None, 0.04), ("fraction", 3, 0.02),
                          ("fraction", 3, 0.04), ("fraction", None, 0.02), ("fraction", None, 0.04)}
    assert {r["estimator"] for r in m.curve(rows)} == {"count", "fraction", "fraction h/3"}
    lims = {r["estimator"]: r for r in m.limits(rows)}
    assert lims["fraction h/3"]["order"] == 2 and lims["count"]["order"] == 1
    got = next(r for r in rows if r["estimator"] == "fraction h/3" and r["h"] == 0.02)
    assert got["mean_sv_l"] == pytest.approx(1.05)  # its own engine's numbers (division 3), against h = 0.02's own


def test_warm_seconds_leaves_the_first_call_out_and_takes_the_median():
    m = _module()
    calls = []

    def fn():
        calls.append(1)
        if len(calls) == 1:
            import time

            time.sleep(0.2)  # a first call that compiles

    assert m._warm_seconds(fn, repeats=3) < 0.1
    assert len(calls) == 4


def test_peer_rows_time_the_peer_and_both_estimators_on_the_same_shape(monkeypatch):
    pytest.importorskip("warp.geometry")
    m = _module()
    full = m.shapes
    monkeypatch.setattr(m, "shapes", lambda h: {k: v for k, v in full(h).items() if k.startswith("static bar")})
    rows = m.peer([0.04], "cpu")
    assert [r["estimator"] for r in rows] == ["peer field, centres <= 0", "peer field, fraction", "peer mesh (marching cubes)"]
    for key in ("peer_warm_seconds", "ours_count_seconds", "ours_fraction_seconds", "ours_fraction_build_seconds"):
        assert len({r[key] for r in rows}) == 1 and rows[0][key] > 0  # one field, one sweep each, shared by the rows
    assert abs(rows[1]["rel"]) < 0.25  # the static bar's fraction reading of the peer field (+16 % at h = 0.04)
