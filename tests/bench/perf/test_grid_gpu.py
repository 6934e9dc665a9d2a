"""bench/perf/grid_gpu.py: a grid's run on a CPU end to end (what a GPU call runs), and --cut-baseline (a path
cut off by a time limit, recorded by what its store saw)."""

import json

import pandas as pd
import pytest

from sv_bench.perf import grid_gpu


def _times(tmp_path):
    t0 = 1_000_000
    rows = [("data/robots=a/id=1", "FINISHED", t0, t0 + 100),
            ("reference/est=constant/tgt=kuka/n=100", "FINISHED", t0 + 200, t0 + 300),
            ("baseline/tgt=kuka/n=100/ep=100", "FINISHED", t0 + 1_000, t0 + 40_000),
            ("mt/src=kuka+wam/sl=1/n=100/ep=100", "FINISHED", t0 + 1_000, t0 + 90_000),
            ("transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=100/ep=100", "RUNNING", t0 + 95_500, None),
            ("transfer/src=kuka+wam/sl=1/hl=1/tgt=sawyer/n=100/ep=100", "RUNNING", t0 + 95_000, None)]
    df = pd.DataFrame(rows, columns=["task_key", "status", "start_ms", "end_ms"])
    df["seconds"] = (df["end_ms"] - df["start_ms"]) / 1000
    path = tmp_path / "cut.csv"
    df.to_csv(path, index=False)
    return path


def test_a_cut_off_baseline_gives_lower_bounds_only(tmp_path, capsys):
    out = tmp_path / "grid_full_gpu.json"
    out.write_text(json.dumps({"gpu": "NVIDIA H100 80GB HBM3", "part": {"grid": "full", "epochs": 100},
                               "new": {"seconds": 40.0, "runs": 5, "finished": 5, "precision": "tf32",
                                       "flops_fraction": 0.05, "runs_per_second": 0.125,
                                       "train_flops": 2e12, "flops_per_second": 5e10, "executor": {"workers": 4, "max_batch": None,
                                                                            "cuda_graphs": True,
                                                                            "mix_batch_sizes": True}}}))
    assert grid_gpu.main(["--cut-baseline", str(_times(tmp_path)), "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    base = res["baseline"]
    # 2 of the 5 training runs finished; the span runs to the last start recorded (95.5 s after the first start)
    assert base["cut_off"] and base["finished"] == 2 and base["runs"] == 5
    assert base["unfinished_by_kind"] == {"transfer": 2}
    assert abs(base["seconds_at_least"] - 95.5) < 1e-9
    assert res["baseline_seconds_per_seed"] is None and res["speedup"] is None
    assert abs(res["speedup_at_least"] - 95.5 / 40.0) < 1e-9
    assert res["seconds_per_seed"] == 40.0 and res["precision"] == "tf32"
    assert (tmp_path / "grid_full_gpu_baseline_timeline.csv").is_file()
    assert "> 95.5 (cut off)" in capsys.readouterr().out


def test_a_cut_off_baseline_needs_the_new_paths_json(tmp_path, capsys):
    assert grid_gpu.main(["--cut-baseline", str(_times(tmp_path)), "--json", str(tmp_path / "none.json")]) == 2
    assert "--cut-baseline needs --json" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    out = tmp_path / "g.json"
    out.write_text(json.dumps({"new": {"seconds": 1.0, "runs": 1}}))
    assert grid_gpu.main(["--cut-baseline", str(bad), "--json", str(out)]) == 2
    assert "not a run-times CSV" in capsys.readouterr().err


@pytest.mark.slow
def test_one_path_on_the_tiny_grid_writes_the_json_and_each_tasks_accuracy(tmp_path, capsys):
    """The new path alone, as a GPU call runs it (there with --device cuda): the JSON's keys, and the accuracies
    CSV that carries each task's final accuracy off the machine (its store stays there)."""
    out = tmp_path / "perf"
    argv = ["--grid", "tiny", "--device", "cpu", "--epochs", "4", "--only", "new", "--workers", "1",
            "--cpu-workers", "0", "--quiet", "--out", str(out), "--work", str(tmp_path / "work")]
    assert grid_gpu.main(argv) == 0
    res = json.loads((out / "grid_tiny_cpu.json").read_text())
    assert res["part"]["name"] == "tiny-ep4" and res["gpu"] is None and res["precision"] == "fp32"
    assert res["new"]["finished"] == res["new"]["runs"] == 15 and res["seconds_per_seed"] > 0
    assert res["baseline_seconds_per_seed"] is None and res["accuracy_diff"] is None  # one path only
    acc = pd.read_csv(out / res["new"]["accuracies_csv"])
    assert len(acc) == 18  # 15 runs; the MT-Nets predict two robots each
    assert set(acc["kind"]) == {"baseline", "mt", "transfer"} and acc["final_acc"].between(-1e3, 100).all()
    assert not acc["task"].str.contains("/prec=").any()
    assert "| new | fp32 |" in capsys.readouterr().out


@pytest.mark.slow
def test_seeds_run_together_and_the_seconds_per_seed_share_the_wall_time(tmp_path):
    out = tmp_path / "two.json"
    argv = ["--grid", "tiny", "--device", "cpu", "--epochs", "4", "--only", "new", "--workers", "1", "--seeds", "2",
            "--cpu-workers", "0", "--quiet", "--json", str(out), "--work", str(tmp_path / "work")]
    assert grid_gpu.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["part"]["seeds"] == 2 and res["new"]["finished"] == res["new"]["runs"] == 30  # 15 runs a seed
    assert res["seconds_per_seed"] == pytest.approx(res["new"]["seconds"] / 2)


def test_seeds_below_one_are_refused(capsys):
    with pytest.raises(SystemExit):
        grid_gpu.main(["--seeds", "0", "--device", "cpu"])
    assert "--seeds must be at least 1, got 0" in capsys.readouterr().err
