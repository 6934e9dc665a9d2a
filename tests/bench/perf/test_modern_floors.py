"""bench/perf/modern_floors.py's statistics and --merge (the training itself is sv.train_batched's, tested there)."""

import importlib
import json

import numpy as np
import pytest


def _module():
    return importlib.import_module("sv_bench.perf.modern_floors")


def _doc(seeds, acc, *, epochs=100, size="1000"):
    runs = [{"robot": r, "seed": s, "status": "finished", "final_accuracy": acc(r, s), "best_epoch": 1, "epochs_run": 2}
            for s in seeds for r in ("a", "b")]
    return {"data": "d", "content_hash": "h", "device": "cpu", "precision": "fp32", "epochs": epochs, "seeds": seeds,
            "protocol": "modern", "robots": ["a", "b"], "sizes": {size: {"seconds": 10.0, "runs": runs, "floor": 91.0}}}


def test_summarise_averages_arms_per_seed_and_drops_a_seed_with_a_failed_arm():
    m = _module()
    runs = [{"robot": "a", "seed": 0, "status": "finished", "final_accuracy": 90.0},
            {"robot": "b", "seed": 0, "status": "finished", "final_accuracy": 92.0},
            {"robot": "a", "seed": 1, "status": "finished", "final_accuracy": 94.0},
            {"robot": "b", "seed": 1, "status": "failed", "final_accuracy": None},
            {"robot": "a", "seed": 2, "status": "finished", "final_accuracy": 93.0},
            {"robot": "b", "seed": 2, "status": "finished", "final_accuracy": 95.0}]
    s = m.summarise(runs, ["a", "b"], 91.0)
    assert s["per_seed_mean_of_arms"] == [91.0, 94.0]  # seed 1 is not averaged: one arm failed
    assert s["mean"] == 92.5
    lo, hi = s["ci95"]  # t-interval of two values: t(0.975, 1 dof) = 12.706
    assert hi - 92.5 == pytest.approx(12.706 * np.std([91.0, 94.0], ddof=1) / np.sqrt(2), rel=1e-3)
    assert 92.5 - lo == pytest.approx(hi - 92.5)
    assert s["per_robot_mean"] == {"a": pytest.approx(92.3333333), "b": 93.5}


def test_merge_pools_seeds_run_apart_and_recomputes_the_statistics(tmp_path):
    m = _module()
    files = []
    for seeds in ([0], [1, 2]):
        f = tmp_path / f"s{seeds[0]}.json"
        f.write_text(json.dumps(_doc(seeds, lambda r, s: 90.0 + s + (r == "b"))))
        files.append(str(f))
    out = m.merge(files)
    block = out["sizes"]["1000"]
    assert block["seeds"] == [0, 1, 2] and out["seeds"] == 3
    assert block["per_seed_mean_of_arms"] == [90.5, 91.5, 92.5] and block["mean"] == 91.5
    assert block["seconds"] == 20.0 and len(block["runs"]) == 6
    assert [x["seeds"] for x in out["merged_from"]] == [[0], [1, 2]]


def test_merge_refuses_a_run_twice_and_files_of_other_settings(tmp_path):
    m = _module()
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    a.write_text(json.dumps(_doc([0, 1], lambda r, s: 90.0)))
    b.write_text(json.dumps(_doc([1], lambda r, s: 90.0)))
    c.write_text(json.dumps(_doc([2], lambda r, s: 90.0, epochs=5)))
    with pytest.raises(SystemExit, match=r"n = 1000 has run \('a', 1\)"):
        m.merge([str(a), str(b)])
    with pytest.raises(SystemExit, match="field 'epochs' is 5"):
        m.merge([str(a), str(c)])


def test_merge_keeps_only_the_sizes_asked_for(tmp_path):
    m = _module()
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_doc([0], lambda r, s: 90.0, size="100")))
    b.write_text(json.dumps(_doc([1], lambda r, s: 92.0)))
    assert list(m.merge([str(a), str(b)])["sizes"]) == ["100", "1000"]
    assert list(m.merge([str(a), str(b)], ["1000"])["sizes"]) == ["1000"]
    with pytest.raises(SystemExit, match="none of the sizes"):
        m.merge([str(a)], ["1000"])


def test_committed_floor_files_match_their_runs_and_hold_their_floors():
    """reports/perf/modern_floors_cpu*.json: each size's statistics recomputed from its runs; the floors held."""
    from pathlib import Path

    m = _module()
    files = sorted((Path(__file__).resolve().parents[3] / "reports" / "perf").glob("modern_floors_cpu*.json"))
    assert files, "no committed floor files"
    for f in files:
        doc = json.loads(f.read_text())
        for n, block in doc["sizes"].items():
            again = m.summarise(block["runs"], doc["robots"], block["floor"])
            assert again["per_seed_mean_of_arms"] == pytest.approx(block["per_seed_mean_of_arms"]), (f.name, n)
            assert again["per_robot_mean"] == pytest.approx(block["per_robot_mean"]), (f.name, n)
            assert block["mean"] >= block["floor"], (f.name, n)
            if len(again["per_seed_mean_of_arms"]) > 1:
                assert again["ci95"] == pytest.approx(block["ci95"]), (f.name, n)
                assert again["ci95"][0] >= block["floor"], (f.name, n)  # the floor holds with the seeds' noise too
