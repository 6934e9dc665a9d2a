"""The executor: dependency order, blocking, worker processes, resume rules, and a real kill -9."""

import os
import signal
import subprocess
import sys
import time
from collections import Counter

import pytest

from sv.datasets.generate import DataConfig
from sv_bench.executors.local import LocalExecutor
from sv_bench.run import run_grid
from sv_bench.grids import get
from sv_bench.outcomes import STALE_REASON, Outcome
from sv_bench.tasks import data_task, mt_task, transfer_task
from sv_bench.state import mark_failed, owner_tags, scan
from sv.tracking import Tracker

DATA = data_task(DataConfig(robots=("kuka", "baxter", "sawyer", "wam"), n_train=100, n_eval=10), "x")
GOOD = mt_task(("kuka", "wam"), 1, 100, epochs=5, seed=0, data=DATA)
BAD = mt_task(("fail", "kuka"), 1, 100, epochs=5, seed=0, data=DATA)
TASKS = [transfer_task(GOOD, 1, "baxter", 100, data=DATA), transfer_task(BAD, 1, "wam", 100, data=DATA),
         GOOD, BAD, DATA, transfer_task(GOOD, 1, "sawyer", 100, data=DATA)]  # deliberately out of order
CALLS = []


def fake(task, deps):
    """Module level, so spawn workers can import it."""
    assert all(d.ok for d in deps.values())
    CALLS.append(task.key)
    if "fail" in task.sources:
        return Outcome(task.key, "failed", reason="diverged")
    return Outcome(task.key, "finished", run_id=f"run-{os.getpid()}")


@pytest.mark.parametrize("workers", [1, 2])
def test_dependency_order_and_blocking(workers):
    CALLS.clear()
    seen = []
    out = LocalExecutor(workers=workers).run(TASKS, fake, on_done=lambda t, o: seen.append(t.key))
    assert set(out) == {t.key for t in TASKS}
    status = {k: o.status for k, o in out.items()}
    assert status[BAD.key] == "failed" and status[TASKS[1].key] == "blocked"
    assert BAD.key in out[TASKS[1].key].reason
    assert Counter(status.values()) == {"finished": 4, "failed": 1, "blocked": 1}
    for t in TASKS:  # every task completes after what it needs
        assert all(seen.index(k) < seen.index(t.key) for k in t.needs)
    if workers == 1:
        assert CALLS == [k for k in seen if status[k] != "blocked"]  # in-process: ran here
    else:
        assert not CALLS and {o.run_id for o in out.values() if o.run_id} - {f"run-{os.getpid()}"}


def test_done_outcomes_are_not_rerun():
    CALLS.clear()
    done = {DATA.key: Outcome(DATA.key, "done", "r0"), GOOD.key: Outcome(GOOD.key, "done", "r1")}
    todo = [t for t in TASKS if t.key not in done and "fail" not in t.key]
    out = LocalExecutor().run(todo, fake, done=done)
    assert set(CALLS) == {t.key for t in todo} and set(out) == {t.key for t in todo}


def _tracker(tmp_path):
    return Tracker(f"sqlite:///{tmp_path}/mlflow.db", "states")


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_attempts_and_stale_rules(tmp_path):
    tr = _tracker(tmp_path)
    key = "baseline/tgt=kuka/n=10/ep=5/seed=0/data=x"
    st = lambda **kw: scan(tr, [key], **kw)[key]  # noqa: E731
    assert st().status(2) == "pending"
    tr.start_run({}, tags={"task_key": key}).end("failed", "diverged at epoch 3")
    assert st().status(2) == "retry" and st().reason == "diverged at epoch 3"
    tr.start_run({}, tags={"task_key": key}).end("failed", "diverged at epoch 3")
    assert st().status(2) == "failed" and st().status(3) == "retry"
    tr.start_run({}, tags={"task_key": key}).end("killed", "interrupted")  # Ctrl-C: not an attempt
    assert len(st().failed) == 2

    # A RUNNING run of a live invocation is left alone; of a dead one, it is stale.
    key2 = "baseline/tgt=wam/n=10/ep=5/seed=0/data=x"
    alive = tr.start_run({}, tags={"sv_role": "invocation", "sv_grid": "g", **owner_tags()})
    dead = tr.start_run({}, tags={"sv_role": "invocation", "sv_grid": "g", **owner_tags(), "sv_pid": str(_dead_pid())})
    r_alive = tr.start_run({}, tags={"task_key": key2}, parent_run_id=alive.run_id)
    r_dead = tr.start_run({}, tags={"task_key": key2}, parent_run_id=dead.run_id)
    s = scan(tr, [key2])[key2]
    assert [r.run_id for r in s.running] == [r_alive.run_id] and [r.run_id for r in s.stale] == [r_dead.run_id]
    assert s.status(2) == "running"
    assert {r.run_id for r in scan(tr, [key2], reclaim=True)[key2].stale} == {r_alive.run_id, r_dead.run_id}
    mark_failed(tr, r_dead.run_id)
    rec = tr.get_run(r_dead.run_id)
    assert rec.status == "FAILED" and rec.tags["failure_reason"] == STALE_REASON
    assert len(scan(tr, [key2])[key2].failed) == 0  # stale-marked runs are not attempts
    # The invocation ended but left its child open (its worker died): stale too.
    alive.end()
    assert scan(tr, [key2])[key2].status(2) == "stale"


def _counts(tr, leave_out: set[str] = frozenset()):
    """Task runs' statuses and the task runs themselves, except those whose ids are in ``leave_out``."""
    runs = [r for r in tr.find_runs({}, status=None) if "task_key" in r.tags and r.run_id not in leave_out]
    return Counter(r.status for r in runs), runs


@pytest.mark.faults
@pytest.mark.timeout(600)
def test_kill_dash_nine_mid_grid_then_rerun(tiny_store_copy, tmp_path):
    """SIGKILL the invocation (not its workers) mid-grid: the workers die with it, the rerun marks
    the orphaned RUNNING runs FAILED (stale) and ends with exactly one FINISHED run per task.

    Mid-grid is made from a copy of the session's tiny grid run: the runs of its last tasks (the n=10
    baselines, the stage-1 transfers and all of stage 2) are deleted (MLflow's soft delete, which every
    search here leaves out), so the dataset and the first tasks are done and nine tasks are left, in both
    stages. The killed invocation must itself finish two of them before the kill."""
    store = tiny_store_copy
    grid = get("tiny")
    data_id = grid.data_id(None)
    stage1 = grid.stage1(1, data_id)
    stage2 = grid.stage2({2: (1, 1)}, 1, data_id)
    left = {t.key for t in stage1 if t.kind == "transfer" or (t.kind == "baseline" and t.datasize == 10)}
    left |= {t.key for t in stage2}
    tr = Tracker(store.uri)
    for r in tr.find_runs({}, status=None):
        if r.tags.get("task_key") in left:
            tr.client.delete_run(r.run_id)
    assert len(left) == 9 and not left & {r.tags.get("task_key") for r in tr.find_runs({}, status=None)}
    before = {r.run_id for r in tr.find_runs({}, status=None)}  # the copy's runs, the invocation's included

    cmd = [sys.executable, "-m", "sv_bench.cli", "run", "--grid", "tiny", "--workers", "2", "--quiet",
           "--tracking-uri", store.uri, "--data-dir", str(store.data_dir)]
    log = open(tmp_path / "run1.log", "w")
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=os.environ.copy())
    mid_grid = lambda counts, runs: counts["FINISHED"] >= 2 and any(r.status == "RUNNING" for r in runs)  # noqa: E731
    while proc.poll() is None and time.time() - t0 < 400:  # the event, or the grid ended (asserted below)
        time.sleep(0.05)
        if not mid_grid(*_counts(tr, before)):
            continue
        # A run seen RUNNING may finish before the kill lands (tiny tasks take a fraction of a second), so
        # freeze the invocation and its workers and look again: the kill then meets the state it was aimed at.
        os.killpg(proc.pid, signal.SIGSTOP)
        try:
            seen = mid_grid(*_counts(tr, before))
        except Exception:  # a frozen writer may hold SQLite's lock: thaw and try again
            seen = False
        if seen:
            break
        os.killpg(proc.pid, signal.SIGCONT)
    assert proc.poll() is None, f"the grid ended before it could be killed:\n{(tmp_path / 'run1.log').read_text()}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    try:  # the workers go on as if never frozen, until their parent's death reaches them
        os.killpg(proc.pid, signal.SIGCONT)
    except ProcessLookupError:  # it already has
        pass
    _, runs = _counts(tr, before)
    orphaned = {r.run_id for r in runs if r.status == "RUNNING"}
    assert orphaned
    done_by_killed = {r.tags["task_key"] for r in runs if r.status == "FINISHED"}
    assert len(done_by_killed) >= 2 and done_by_killed <= left
    deadline = time.time() + 60
    while True:  # the spawn workers (same process group) die with their parent
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.time() < deadline, "worker processes outlived the killed invocation"
        time.sleep(0.2)

    res = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy(), timeout=150)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "stale" in res.stdout
    n_done = len(stage1) + len(stage2) - len(left) + len(done_by_killed)  # what the killed one finished is kept
    assert f"{len(left) - len(done_by_killed)} finished, {n_done} done" in res.stdout, res.stdout
    counts, runs = _counts(tr)
    finished = Counter(r.tags["task_key"] for r in runs if r.status == "FINISHED")
    assert finished == {t.key: 1 for t in (*stage1, *stage2)}
    for r in runs:
        if r.run_id in orphaned:
            assert r.status == "FAILED" and r.tags["failure_reason"] == STALE_REASON
    parents = [p for p in tr.find_runs({"sv_role": "invocation"}, status=None) if p.run_id not in before]
    assert sorted(p.status for p in parents) == ["FAILED", "FINISHED"]
    assert next(p for p in parents if p.status == "FAILED").tags["failure_reason"] == STALE_REASON
    # Once more: nothing to do, nothing new.
    again = run_grid(grid, workers=2, tracking_uri=store.uri, data_dir=store.data_dir, progress=False)
    assert again.count("done") == len(stage1) + len(stage2) and not again.stale_marked
    assert _counts(tr)[0] == counts
