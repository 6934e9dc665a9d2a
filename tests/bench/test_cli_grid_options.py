"""`sv-bench run` options for big machines: --data (a shipped dataset), --time-limit, --executor batched."""

import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from sv.datasets.generate import generate
from sv.errors import DatasetError
from sv_bench.executors.base import make_executor
from sv_bench.run import run_grid
from sv_bench.grids import get
from sv.tracking import Tracker

ROOT = Path(__file__).resolve().parents[2]


def _finished_keys(uri):
    runs = Tracker(uri).find_runs({}, status=None)
    return Counter(r.tags["task_key"] for r in runs if r.status == "FINISHED" and "task_key" in r.tags)


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "sv_bench.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})


def test_pinned_dataset_gives_the_same_task_keys(tmp_path):
    grid = get("tiny")
    made = generate(grid.data, robots_dir=grid.robots_dir, data_dir=tmp_path / "gen", progress=False)
    copy = tmp_path / "shipped"
    shutil.copytree(made, copy)
    assert grid.data_id(None, copy) == grid.data_id(None)


def test_pinned_dataset_must_match_the_grid(tmp_path):
    tiny = get("tiny")
    made = generate(tiny.data, robots_dir=tiny.robots_dir, data_dir=tmp_path / "gen", progress=False)
    with pytest.raises(DatasetError, match=r"robots is \['kuka', 'sawyer', 'wam'\], the grid needs \['kuka', 'baxter'"):
        get("smoke").data_id(None, made)
    with pytest.raises(DatasetError, match="no such folder"):
        tiny.data_id(None, tmp_path / "nope")
    meta = json.loads((made / "meta.json").read_text())
    meta["config"]["h"] = 0.01  # edited metadata: the content hash catches it first
    (made / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="content hash mismatch"):
        tiny.data_id(None, made)


def test_run_with_data_needs_no_generation(tmp_path):
    grid = get("tiny")
    made = generate(grid.data, robots_dir=grid.robots_dir, data_dir=tmp_path / "gen", progress=False)
    uri = f"sqlite:///{tmp_path}/m.db"
    res = run_grid(grid, workers=1, tracking_uri=uri, data_dir=tmp_path / "empty", data=made, progress=False)
    assert res.count("failed", "blocked") == 0
    assert not (tmp_path / "empty").exists()  # nothing generated
    data_run = Tracker(uri).find_runs({"task_key": grid.data_task(grid.data_id()).key})[0]
    assert data_run.tags["dataset_path"] == str(made.resolve())


def test_time_limit_stops_then_resumes_to_the_same_runs(tmp_path):
    grid = get("tiny")
    uri = f"sqlite:///{tmp_path}/m.db"
    data_dir = tmp_path / "data"
    # A limit already past: nothing starts, stage 2 is not attempted, the parent run says why.
    with make_executor("batched", time_limit=1e-6) as ex:
        first = run_grid(grid, tracking_uri=uri, data_dir=data_dir, progress=False, executor=ex)
    assert first.count("stopped") == len(first.outcomes) == len(grid.stage1(1, grid.data_id()))
    assert not _finished_keys(uri)
    parent = Tracker(uri).get_run(first.parent_run_id)
    assert parent.status == "KILLED" and "--time-limit" in parent.tags["failure_reason"]
    # The rerun does everything, once.
    with make_executor("batched") as ex:
        second = run_grid(grid, tracking_uri=uri, data_dir=data_dir, progress=False, executor=ex)
    assert second.count("failed", "blocked", "stopped") == 0
    keys = _finished_keys(uri)
    assert set(keys.values()) == {1} and len(keys) == len(second.outcomes)


def test_time_limit_cli_exit_status_and_bad_values(tmp_path):
    out = _cli("run", "--grid", "tiny", "--time-limit", "0.000001", "--quiet",
               "--tracking-uri", f"sqlite:///{tmp_path}/m.db", cwd=tmp_path)
    assert out.returncode == 3, out.stderr
    assert "--time-limit reached" in out.stderr and "Traceback" not in out.stderr
    for args, msg in ((["--time-limit", "0"], "--time-limit must be > 0"),
                      (["--max-batch", "4"], "--max-batch is for --executor batched"),
                      (["--executor", "ray", "--time-limit", "5"], "--time-limit is for --executor local or batched")):
        bad = _cli("run", "--grid", "tiny", *args, "--tracking-uri", f"sqlite:///{tmp_path}/b.db", cwd=tmp_path)
        assert bad.returncode == 2 and msg in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert not (tmp_path / "b.db").exists()


def test_counts_below_one_are_refused_before_anything_is_written(tmp_path, capsys):
    # --workers 0 used to mean "the default" and --seeds -1 gave an empty report.
    from sv_bench.cli import main

    uri = f"sqlite:///{tmp_path}/c.db"
    for cmd, flag, value in ((["run"], "--workers", "0"), (["run"], "--threads", "0"), (["run"], "--seeds", "0"),
                             (["report"], "--seeds", "-1"), (["tasks"], "--seeds", "0")):  # tasks may make a store
        rc = main([*cmd, "--grid", "tiny", flag, value, "--tracking-uri", uri])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and err == [f"sv-bench: error: {flag} must be >= 1, got {value}"], (cmd, flag, err)
        assert cmd == ["tasks"] or not (tmp_path / "c.db").exists()


def test_buffered_metrics_all_arrive_in_epoch_order(tmp_path):
    tr = Tracker(f"sqlite:///{tmp_path}/m.db")
    run = tr.start_run({"kind": "baseline"})
    run.flush_seconds = 0.0  # flush on every call for the first half...
    for epoch in range(1, 6):
        run.log_metrics(epoch, {"eval_acc_kuka": float(epoch)})
    run.flush_seconds = 1e9  # ...then only at the end
    for epoch in range(6, 1206):  # > 1000 buffered values: several batches
        run.log_metrics(epoch, {"eval_acc_kuka": float(epoch)})
    assert len(tr.metric_history(run.run_id, "eval_acc_kuka")[0]) == 5
    run.end("finished")
    steps, values = tr.metric_history(run.run_id, "eval_acc_kuka")
    assert steps == list(range(1, 1206)) and values == [float(s) for s in steps]


def test_progress_weighs_a_pinned_dataset_as_one_unit():
    from sv_bench.run import _Progress

    tasks = get("full").stage1(1, "0123456789")
    data = tasks[0]
    assert data.kind == "data"
    generated, pinned = _Progress([], False, "x"), _Progress([], False, "x", pinned_data=True)
    assert pinned._cost(data) == 1 < generated._cost(data)
    assert pinned._cost(tasks[1]) == generated._cost(tasks[1])  # training tasks are weighed alike
