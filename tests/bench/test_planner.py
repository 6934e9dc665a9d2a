"""The planner benchmark (bench/planner.py, `sv-bench planner`): its ranking metrics on cases with a known answer,
the roadmap's independence from the dataset, exact SVs equal to the engine's and kept for a resume, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from sv_bench import planner
from sv_bench.cli import main

from sv.datasets import load
from sv.datasets.generate import DataConfig, generate
from sv.errors import ConfigError
from sv.predict import exact_sv
from sv.tracking import Tracker
from sv.trajectories import sample_pairs


def cli(argv) -> int:
    return main([str(a) for a in argv])


# ------------------------------------------------------------------ metrics with known answers
def test_recall_at_k_known_cases():
    truth = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]])
    assert planner.recall_at_k(truth, truth, 2)[0] == 1.0
    assert planner.recall_at_k(-truth, truth, 2)[0] == 0.0  # reversed order: the 2 first are the 2 last
    assert planner.recall_at_k(np.array([[1.0, 9.0, 2.0, 8.0, 7.0]]), truth, 2)[0] == 0.5  # {0, 2} vs {0, 1}
    assert planner.recall_at_k(-truth, truth, 5)[0] == 1.0  # every candidate


def test_spearman_rows_known_cases():
    truth = np.array([[1.0, 2.0, 3.0, 4.0], [4.0, 3.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0]])
    scores = np.array([[10.0, 20.0, 30.0, 40.0], [10.0, 20.0, 30.0, 40.0], [5.0, 5.0, 5.0, 5.0]])
    rho = planner.spearman_rows(scores, truth)
    assert rho[0] == pytest.approx(1.0) and rho[1] == pytest.approx(-1.0)
    assert np.isnan(rho[2])  # a constant ranker has no order


def test_motion_pairs_layout():
    q, c = np.arange(6.0).reshape(2, 3), 10 + np.arange(9.0).reshape(3, 3)
    x = planner.motion_pairs(q, c)
    assert x.shape == (6, 6)
    np.testing.assert_array_equal(x[1 * 3 + 2], np.r_[q[1], c[2]])  # row i * C + j: query i -> candidate j


def test_roadmap_is_no_dataset_pair_and_is_seeded():
    ranges = np.array([[-1.0, 1.0]] * 7)
    cfg = planner.PlannerConfig(queries=4, candidates=6, ks=(1,))
    q, c = planner.roadmap(ranges, cfg)
    q2, c2 = planner.roadmap(ranges, cfg)
    np.testing.assert_array_equal(q, q2)
    np.testing.assert_array_equal(c, c2)
    assert q.shape == (4, 7) and c.shape == (6, 7) and (np.abs(q) <= 1).all() and (np.abs(c) <= 1).all()
    seen = np.vstack([sample_pairs(20, ranges, 0, split).reshape(-1, 7) for split in ("train", "eval")])
    assert not np.isin(np.vstack([q, c]), seen).any()  # another stream than the train and eval pairs


def test_claim_verdicts_pair_over_queries():
    rows = pd.DataFrame({"ranker": ["net"] * 5 + ["euclidean"] * 5, "query": list(range(5)) * 2,
                         "rho": [0.9, 0.8, 0.85, 0.95, 0.9] + [0.1, 0.2, 0.15, 0.05, 0.1]})
    (c,) = planner.claims(rows, "kuka")
    assert c["verdict"] == "holds" and c["n_pairs"] == 5 and c["ci_low"] > 0
    rows.loc[rows["ranker"] == "euclidean", "rho"] = [0.95, 0.75, 0.9, 0.9, 0.9]  # inside the noise
    (c,) = planner.claims(rows, "kuka")
    assert c["verdict"] == "not significant"


@pytest.mark.parametrize("kwargs, match", [({"queries": 1}, "--queries must be >= 2"),
                                           ({"candidates": 5, "ks": (1, 6)}, "--ks must be in 1..5"),
                                           ({"candidates": 0}, "--candidates must be a positive integer"),
                                           ({"seed": -1}, "--seed must be a non-negative")])
def test_config_refuses_bad_values(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        planner.PlannerConfig(**kwargs)


# ------------------------------------------------------------------ end to end on a small engine-made dataset
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("planner")
    folder = generate(DataConfig(robots=("kuka", "wam"), n_train=40, n_eval=10, h=0.1), robots_dir="builtin",
                      data_dir=root / "data", device="cpu", progress=False, cache_dir=root / "cache")
    store = f"sqlite:///{root}/mlflow.db"
    for robot in ("kuka", "wam"):
        assert cli(["train", "baseline", "--robot", robot, "--epochs", "2", "--dataset", folder, "--device", "cpu",
                    "--quiet", "--tracking-uri", store]) == 0
    return {"root": root, "ds": folder, "store": store}


def test_planner_end_to_end_and_resume(trained, tmp_path, monkeypatch, capsys):
    out = tmp_path / "planner"
    argv = ["planner", "--data", trained["ds"], "--tracking-uri", trained["store"], "--robots-dir", "builtin",
            "--queries", "3", "--candidates", "6", "--ks", "1,3", "--out", out, "--quiet"]
    assert cli(argv) == 0
    assert capsys.readouterr().out.strip() == str(out / "README.md")
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["ranker"]) == {"net", "metric", "euclidean", "exact"}
    assert set(summary["robot"]) == {"kuka", "wam"}
    assert summary["recall@3"].between(0, 1).all() and (summary["queries_per_s"] > 0).all()
    per_query = pd.read_csv(out / "per_query.csv")
    assert len(per_query) == 2 * 3 * 3  # robots x rankers x queries
    claims = pd.read_csv(out / "claims.csv")
    assert set(claims["verdict"]) <= {"holds", "fails", "not significant"} and len(claims) == 2 * 2
    meta = json.loads((out / "meta.json").read_text())
    assert set(meta["chosen"]) == {"kuka", "wam"}  # the baselines were found in the store
    assert (out / "recall.png").stat().st_size > 1000
    # the kept exact SVs are the engine's, for the roadmap's motions, at the dataset's h
    ds = load(trained["ds"])
    ranges = np.array(ds.meta["sampling_ranges_rad"])
    q, c = planner.roadmap(ranges, planner.PlannerConfig(queries=3, candidates=6, ks=(1, 3)))
    pairs = planner.motion_pairs(q, c)
    with np.load(out / planner.EXACT_FILE) as z:
        kept = z["sv_kuka"]
    np.testing.assert_array_equal(kept, exact_sv("kuka", pairs, h=0.1, device="cpu", robots_dir="builtin"))
    # a rerun computes no SV (they are kept), and writes the same rankings
    from sv.sweep import SweptVolumeEngine

    def refuse(*a, **k):
        raise AssertionError("the engine ran although every exact SV was kept")

    monkeypatch.setattr(SweptVolumeEngine, "volumes", refuse)
    assert cli(argv) == 0
    pd.testing.assert_frame_equal(pd.read_csv(out / "per_query.csv"), per_query)


def test_planner_refuses_other_robots_and_unknown_models(trained, tmp_path, capsys):
    # the dataset was made from the built-in arms: the CAD-free default resolves the same, a wrong --model does not
    run_id = Tracker(trained["store"]).find_runs({"sv_kind": "baseline"})[0].run_id
    code = cli(["planner", "--data", trained["ds"], "--model", f"sawyer=runs:/{run_id}/model", "--tracking-uri",
                trained["store"], "--robots-dir", "builtin", "--out", tmp_path / "o", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--model sawyer: not a robot of" in err[0]
    code = cli(["planner", "--data", trained["ds"], "--model", "kuka", "--out", tmp_path / "o", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--model must be ROBOT=URI" in err[0]
    assert not (tmp_path / "o").exists()  # nothing written


def test_planner_refuses_a_dataset_of_other_robots(trained, tmp_path, capsys, cad_dir):
    code = cli(["planner", "--data", trained["ds"], "--tracking-uri", trained["store"], "--robots-dir", cad_dir,
                "--out", tmp_path / "o", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "made from other robots" in err[0], err
