"""Faults while a grid runs (issue #8): a diverging task, and two invocations racing for one grid.

* One MT-Net of the real ``tiny`` grid is forced to diverge (its ``Task.train_config`` gets lr = 1e6,
  in this process): its run ends FAILED ("diverged at epoch ..."), the tasks that need it are blocked,
  every other task finishes, and the report counts the failure and averages only what finished.
* Two ``sv-bench run --grid tiny`` processes started at once on one store: one runs the grid, the
  other exits 2 with one line naming it; every task has exactly one run, FINISHED. The race window
  itself is forced in-process (both invocations held until both have passed the up-front check), so
  that test fails if the atomic claim (``sv.executor._claim``) is removed.
"""

import dataclasses
import os
import re
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import numpy as np
import pandas as pd
import pytest

import sv_bench.run as executor_mod
from sv.errors import ConfigError
from sv_bench.run import _claim, run_grid
from sv_bench.listing import task_table
from sv_bench.grids import get
from sv_bench.reports.grid import build_report
from sv_bench.tables import RAW_FILE, compute_all, read_raw
from sv_bench.outcomes import Outcome
from sv_bench.tasks import Task
from sv_bench.state import owner_tags
from sv.tracking import TrackedRun, Tracker
from tests.bench.test_run import _counts, _dead_pid

GRID = "tiny"


def _tiny_tasks(grid):
    data_id = grid.data_id(None)
    return grid.stage1(1, data_id), grid.stage2({2: (1, 1)}, 1, data_id)


def _invocations(tr):
    return tr.find_runs({"sv_role": "invocation", "sv_grid": GRID}, status=None)


# ------------------------------------------------------------------ a diverging task in a real grid
@pytest.mark.slow
@pytest.mark.faults
@pytest.mark.timeout(600)
def test_diverging_mt_net_fails_alone_blocks_its_transfers_and_is_never_averaged(tmp_path, monkeypatch):
    grid = get(GRID)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    stage1, stage2 = _tiny_tasks(grid)
    bad = next(t for t in stage1 if t.kind == "mt")
    real = Task.train_config

    def forced(self, device="auto"):
        cfg = real(self, device)
        return dataclasses.replace(cfg, lr=1e6) if self.key == bad.key else cfg

    monkeypatch.setattr(Task, "train_config", forced)  # workers=1: tasks run in this process
    res = run_grid(grid, workers=1, tracking_uri=uri, data_dir=tmp_path / "data", progress=False)

    # The grid went on: the MT-Net failed, what needs it is blocked, everything else finished.
    keys = [t.key for t in (*stage1, *stage2)]
    assert list(res.outcomes) == keys and res.selection == {2: (1, 1)}
    dependants = {t.key for t in (*stage1, *stage2) if bad.key in t.needs}
    assert len(dependants) == 2  # its full-data transfer (stage 1) and its reduced-data one (stage 2)
    status = {k: o.status for k, o in res.outcomes.items()}
    assert status[bad.key] == "failed" and res.outcomes[bad.key].reason.startswith("diverged at epoch")
    for k in dependants:
        assert status[k] == "blocked" and f"{bad.key} is failed" in res.outcomes[k].reason
    assert all(status[k] == "finished" for k in keys if k != bad.key and k not in dependants), status

    # MLflow: one FAILED run with the reason (and the lr it really used); no run for the blocked tasks.
    tr = Tracker(uri)
    run = tr.get_run(res.outcomes[bad.key].run_id)
    assert run.status == "FAILED" and run.tags["failure_reason"].startswith("diverged at epoch")
    assert run.tags["task_key"] == bad.key and float(run.params["lr"]) == 1e6
    counts, runs = _counts(tr)
    assert counts == {"FINISHED": len(keys) - 3, "FAILED": 1}
    assert not {r.tags["task_key"] for r in runs} & dependants
    parent = tr.get_run(res.parent_run_id)
    assert parent.status == "FINISHED" and parent.metrics["n_failed"] == 1 and parent.metrics["n_blocked"] == 2

    # The report: the MT-Net is listed as failed, its transfers as missing; they count in n_failed only.
    folder = build_report(grid, tracking_uri=uri, out=tmp_path / "report")
    raw = read_raw(folder / RAW_FILE)
    row = raw[raw["task_key"] == bad.key].iloc[0]
    assert row["status"] == "failed" and row["failure_reason"].startswith("diverged at epoch")
    assert set(raw.loc[raw["task_key"].isin(dependants), "status"]) == {"missing"}
    assert Counter(raw["status"]) == {"finished": len(keys) - 3, "failed": 1, "missing": 2}
    readme = (folder / "README.md").read_text()
    assert f"{len(keys)} tasks: 1 failed, {len(keys) - 3} finished, 2 missing." in readme
    failed_section = readme.split("## Failed and missing runs", 1)[1]
    assert all(f"`{k}`" in failed_section for k in (bad.key, *dependants))

    tables = compute_all(raw, grid.spec(1))
    t4 = tables["table4"]
    written = pd.read_csv(folder / "table4.csv", dtype=str, keep_default_na=False)
    for size in (grid.full_size, *grid.small_sizes):
        cell = t4[(t4["model"] == "transfer") & (t4["datasize"] == size)].iloc[0]
        done = raw[(raw["kind"] == "transfer") & (raw["datasize"] == str(size)) & (raw["status"] == "finished")]
        assert len(done) == 2 and (cell["n_runs"], cell["n_failed"]) == (2, 1)
        assert cell["value"] == pytest.approx(np.mean(done["final_accuracy"].astype(float)), abs=1e-9)
        w = written[(written["model"] == "transfer") & (written["datasize"] == str(size))].iloc[0]
        assert (w["n_runs"], w["n_failed"]) == ("2", "1")
    t2 = tables["table2"]
    cells = t2[(t2["sl"] == 1) & (t2["hl"] == 1) & (t2["n_src"] == 2)]
    assert set(cells["n_occurrences"]) == {2} and set(cells["n_failed"]) == {1}
    occ = tables["occurrences"]
    lost = occ[occ["task_key"].isin(dependants)]
    assert set(lost["status"]) == {"failed"} and set(lost["reason"]) == {"transfer missing"}
    # Table II's cells are over the two usable occurrences only (the lost one is not a "not positive").
    ok = occ[(occ["status"] == "ok") & (occ["datasize"] == str(grid.full_size))]
    assert len(ok) == 2
    value = dict(zip(cells["measure"], cells["value"]))
    assert value["accuracy"] == pytest.approx(100 * ok["accuracy_pos"].astype(float).mean())
    assert value["speedup"] == pytest.approx(100 * ok["n_speedup_pos"].astype(float).sum()
                                             / ok["n_thresholds"].astype(float).sum())


# ------------------------------------------------------------------ two invocations of one grid
def test_claim_rules(tmp_path):
    """``_claim`` on hand-made invocation runs: earlier live claim wins, dead ones do not count, a later
    claim that withdraws is waited for, one that stays (it went ahead before ours was stored) wins."""
    tr = Tracker(f"sqlite:///{tmp_path}/mlflow.db", "claims")
    tags = {"sv_role": "invocation", "sv_grid": GRID, **owner_tags()}

    def claim_run(start_time=None, **extra):
        run = tr.client.create_run(tr.experiment_id, start_time=start_time, tags={**tags, **extra})
        return TrackedRun(tr.client, run.info.run_id)

    first, second = claim_run(), claim_run()
    with pytest.raises(ConfigError, match=rf"grid {GRID} is already being run by .* \(parent run {first.run_id}\)"):
        _claim(tr, second, GRID, wait_s=5)
    rec = tr.get_run(second.run_id)
    assert rec.status == "KILLED"
    assert rec.tags["failure_reason"] == f"another invocation claimed grid {GRID} first: run {first.run_id}"
    claim_run(sv_pid=str(_dead_pid()))  # a claim whose process is gone is no competitor
    _claim(tr, first, GRID, wait_s=5)  # returns: first is the only live claim

    later = claim_run(start_time=int(time.time() * 1000) + 60_000)  # ordered after `first`
    threading.Timer(0.5, later.end, args=("killed", "withdrew")).start()
    t0 = time.monotonic()
    _claim(tr, first, GRID, wait_s=20, poll_s=0.05)  # waits for it to withdraw, then goes on
    assert 0.4 < time.monotonic() - t0 < 10

    stays = claim_run(start_time=int(time.time() * 1000) + 60_000)  # later in order, but it went ahead
    with pytest.raises(ConfigError, match=rf"\(parent run {stays.run_id}\)"):
        _claim(tr, first, GRID, wait_s=0.3, poll_s=0.05)
    assert tr.get_run(first.run_id).status == "KILLED" and tr.get_run(stays.run_id).status == "RUNNING"

    gone = claim_run(start_time=0)
    gone.end("failed", "stale: invocation killed")  # e.g. by another invocation's --reclaim
    with pytest.raises(ConfigError, match=rf"\(parent run {stays.run_id}\)"):
        _claim(tr, gone, GRID)


@pytest.mark.timeout(300)
def test_forced_race_one_invocation_claims_the_grid(tmp_path, monkeypatch):
    """Two run_grid calls in threads, each held after the up-front "already running" check until the
    other has passed it too: without the claim both would run the grid."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    Tracker(uri)  # the store exists before the threads open it
    barrier = threading.Barrier(2, timeout=60)
    real = executor_mod.stale_invocations

    def held(*args, **kwargs):  # called right after the up-front check, before the parent run exists
        barrier.wait()
        return real(*args, **kwargs)

    monkeypatch.setattr(executor_mod, "stale_invocations", held)
    monkeypatch.setattr(executor_mod, "CLAIM_WAIT_S", 3.0)  # the winner holds the grid until the loser has left
    left = threading.Event()  # one invocation has left run_grid
    ran = []

    class Holding:  # stays live until the other invocation has given up, then "finishes"
        def run(self, tasks, fn, done=None, on_done=None):
            ran.append(threading.current_thread().name)
            left.wait(240)  # an event, not a window: the bound only ends a run that two invocations both won
            return {t.key: Outcome(t.key, "finished") for t in tasks}

    results = {}

    def invocation(name):
        try:
            results[name] = run_grid(get(GRID), tracking_uri=uri, data_dir=tmp_path / "data", progress=False,
                                     executor=Holding())
        except Exception as exc:  # noqa: BLE001 - checked below
            results[name] = exc
        finally:
            left.set()

    threads = [threading.Thread(target=invocation, args=(n,), name=n) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(280)
    assert set(results) == {"a", "b"}
    won = [n for n, r in results.items() if not isinstance(r, Exception)]
    assert len(won) == 1, results
    winner, loser = won[0], ({"a", "b"} - set(won)).pop()
    assert set(ran) == {winner}, f"the grid ran in {sorted(set(ran))}"
    err = results[loser]
    parent = results[winner].parent_run_id
    assert isinstance(err, ConfigError) and "\n" not in str(err)
    assert re.fullmatch(rf"grid {GRID} is already being run by {re.escape(socket.gethostname())} pid {os.getpid()} "
                        rf"\(parent run {parent}\); wait for it, or pass --reclaim if that process is gone", str(err))
    inv = {r.run_id: r for r in _invocations(Tracker(uri))}
    assert sorted(r.status for r in inv.values()) == ["FINISHED", "KILLED"] and inv[parent].status == "FINISHED"
    killed = next(r for r in inv.values() if r.status == "KILLED")
    assert killed.tags["failure_reason"] == f"another invocation claimed grid {GRID} first: run {parent}"


@pytest.mark.slow
@pytest.mark.faults
@pytest.mark.timeout(600)
def test_two_sv_bench_runs_started_at_once(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cmd = [sys.executable, "-m", "sv_bench.cli", "run", "--grid", GRID, "--workers", "2", "--quiet",
           "--tracking-uri", uri, "--data-dir", str(tmp_path / "data")]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=os.environ.copy()) for _ in range(2)]
    outs = [p.communicate(timeout=500) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], [(p.returncode, o[1][-2000:]) for p, o in zip(procs, outs)]
    w = next(i for i, p in enumerate(procs) if p.returncode == 0)
    (w_out, _), (_, l_err) = outs[w], outs[1 - w]
    parent = re.search(r"\(parent run ([0-9a-f]{32})\)", w_out).group(1)
    lines = l_err.strip().splitlines()
    assert "Traceback" not in l_err and lines, l_err
    errors = [line for line in lines if line.startswith("sv-bench: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    assert re.fullmatch(rf"sv-bench: error: grid {GRID} is already being run by {re.escape(socket.gethostname())} "
                        rf"pid {procs[w].pid} \(parent run {parent}\); wait for it, or pass --reclaim if that "
                        rf"process is gone", errors[0]), errors[0]

    # The store opens, holds one FINISHED invocation (the loser's, if it got as far as creating one,
    # ended KILLED) and exactly one run per task, FINISHED.
    grid = get(GRID)
    stage1, stage2 = _tiny_tasks(grid)
    tr = Tracker(uri)
    inv = _invocations(tr)
    assert [r.run_id for r in inv if r.status == "FINISHED"] == [parent]
    assert all(r.status == "KILLED" and r.tags["failure_reason"].endswith(f"first: run {parent}")
               for r in inv if r.run_id != parent)
    counts, runs = _counts(tr)
    assert counts == {"FINISHED": len(stage1) + len(stage2)}
    assert Counter(r.tags["task_key"] for r in runs) == {t.key: 1 for t in (*stage1, *stage2)}
    assert {r.parent_run_id for r in runs} == {parent}
    rows, selection, _ = task_table(grid, tracking_uri=uri)
    assert selection == {2: (1, 1)} and {r.status for r in rows} == {"done"} and len(rows) == len(runs)
