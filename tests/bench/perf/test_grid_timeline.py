"""bench/perf/grid_timeline.py (sv_bench.perf.grid_timeline): the per-group table behind the H100 grid timing in reports/performance.md."""

import importlib
import re
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[3]
CSV = ROOT / "reports" / "perf" / "grid_full_h100_partial_run_times.csv"


def _module():
    return importlib.import_module("sv_bench.perf.grid_timeline")


def test_groups_cover_every_run_once(tmp_path):
    tl = _module()
    rows = pd.DataFrame({"task_key": ["mt/src=kuka+wam/sl=1/n=10/ep=2/seed=0/data=x",
                                      "mt/src=baxter+wam/sl=1/n=10/ep=2/seed=0/data=x",
                                      "mt/src=kuka+wam/sl=2/n=10/ep=2/seed=0/data=x",
                                      "transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=10/ep=2/seed=0/data=x"],
                         "status": ["FINISHED", "FINISHED", "FINISHED", "RUNNING"],
                         "start_ms": [0, 200, 0, 5000], "end_ms": [4000, 4100, 3000, None],
                         "seconds": [4.0, 3.9, 3.0, None]})
    t = tl.timeline(rows)
    # same start and shape -> one group (robots masked); other SL -> its own group; unfinished counted
    assert list(zip(t["start"], t["runs"], t["unfinished"])) == [(0, 2, 0), (0, 1, 0), (5, 1, 1)]
    assert t["end"].iloc[0] == 4.1 and pd.isna(t["end"].iloc[2])


def test_committed_h100_timeline_accounts_for_every_run(capsys):
    tl = _module()
    df = pd.read_csv(CSV)
    t = tl.timeline(df)
    assert t["runs"].sum() == len(df) and t["unfinished"].sum() == (df["status"] != "FINISHED").sum()
    assert tl.main([str(CSV)]) == 0 and "| `mt/src=*/sl=1/n=100000/ep=100` |" in capsys.readouterr().out


def test_bad_input_is_one_line(tmp_path, capsys):
    tl = _module()
    bad = tmp_path / "x.csv"
    bad.write_text("a,b\n1,2\n")
    assert tl.main([str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing task_key" in err[0]


def test_until_keeps_the_first_invocation(capsys):
    tl = _module()
    csv = ROOT / "reports" / "perf" / "grid_full_h200_run_times.csv"
    df = pd.read_csv(csv)
    first = df[df["start_ms"] - df["start_ms"].min() <= 400_000]
    assert 0 < len(first) < len(df)
    assert tl.main([str(csv), "--until", "400"]) == 0
    out = capsys.readouterr().out
    # the counts line covers exactly the runs of the first 400 s
    n = sum(int(x) for x in re.findall(r"FINISHED (\d+)", out.splitlines()[-1]))
    assert n == len(first)


def test_run_times_reads_every_task_run_of_a_store_for_the_timeline(tmp_path, capsys):
    """``python -m sv_bench.perf.run_times``: the GPU scripts' run times (a run still RUNNING has no end)."""
    from sv.tracking import Tracker
    from sv_bench.perf.run_times import main

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    tracker = Tracker(uri)
    tracker.start_run({"kind": "baseline"}, tags={"task_key": "baseline/tgt=kuka/n=10/ep=2/seed=0/data=x"}).end()
    tracker.start_run({"kind": "baseline"}, tags={"task_key": "baseline/tgt=wam/n=10/ep=2/seed=0/data=x"})  # left open
    tracker.start_run({"kind": "analysis"})  # no task key: not a task run
    out = tmp_path / "times.csv"
    assert main([uri, str(out)]) == 0
    df = pd.read_csv(out)
    assert list(df.columns) == ["task_key", "status", "start_ms", "end_ms", "seconds"]
    assert sorted(df["status"]) == ["FINISHED", "RUNNING"] and df["start_ms"].is_monotonic_increasing
    assert df.loc[df["status"] == "RUNNING", "seconds"].isna().all() and (df["seconds"].dropna() >= 0).all()
    assert _module().timeline(df)["runs"].sum() == 2
    assert main([f"sqlite:///{tmp_path}/none.db", str(tmp_path / "x.csv")]) == 2  # no store: one line, no file
    assert "no MLflow store" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()
