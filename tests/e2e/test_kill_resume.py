"""SIGKILL `sv-bench run` + `sv-bench report` in each of their phases, rerun each time, and check nothing is lost.

Marked ``faults`` (deselect locally with ``-m "not faults"``); CI runs it. Kills are triggered by what the
store and the folders show (not by wall-clock times, which mostly landed in the 2.7 s of imports), and each
records the phase it landed in: data generation (the data run is RUNNING), training (a training run is RUNNING
before its last epoch is logged), MLflow logging (a training run's last epoch is logged, it is still RUNNING:
fits, model, figure) and reporting (the report has written its first file). Every phase must be hit, and at
least 10 kills made; the final store must hold exactly one FINISHED run per task, every finished dataset must
verify, and the report's tables must equal those of an uninterrupted run.
"""

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from sv.datasets import verify
from sv_bench.grids import get
from sv.tracking import Tracker

TABLES = ("table2.csv", "table3.csv", "table4.csv")


def _report(uri: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "sv_bench.cli", "report", "--grid", "tiny", "--tracking-uri", uri, "--out", str(out)]


def _job(tmp: Path, name: str) -> list[list[str]]:
    uri = f"sqlite:///{tmp}/{name}.db"
    return [
        [sys.executable, "-m", "sv_bench.cli", "run", "--grid", "tiny", "--tracking-uri", uri, "--workers", "2",
         "--quiet", "--data-dir", str(tmp / f"{name}-data")],
        _report(uri, tmp / f"{name}-report"),
    ]


def _run_all(cmds, timeout=300):
    for cmd in cmds:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]


PHASES = ("data", "training", "logging", "reporting")
# Kills wanted per phase (>= 10 in all). A training kill lands within 0.3 s of the rerun's first training run
# showing up, the same moment every time: two of them (each ~20 s of start-up on 2 cores) cover what four did.
QUOTA = {"data": 3, "training": 2, "logging": 3, "reporting": 2}


def _runs(db: Path) -> dict[str, tuple[str, str, int, bool]]:
    """run id -> (status, task_key, last logged epoch of train_loss (-1 if none), whether its curve fits are
    logged: the first thing sv.runs.log_result writes after training); {} until the schema exists."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as con:
            rows = con.execute(
                "select r.run_uuid, r.status, t.value, (select max(m.step) from metrics m where m.run_uuid = "
                "r.run_uuid and m.key = 'train_loss'), exists(select 1 from metrics f where f.run_uuid = r.run_uuid "
                "and f.key like 'fit_%') or exists(select 1 from tags g where g.run_uuid = r.run_uuid and g.key like "
                "'fit_failed%') from runs r join tags t on t.run_uuid = r.run_uuid and t.key = 'task_key'").fetchall()
    except sqlite3.Error:  # not created yet, or mid-migration: nothing to see
        return {}
    return {run: (status, key, -1 if step is None else step, bool(fits)) for run, status, key, step, fits in rows}


def _phase(db: Path, report: Path, before: set[str], since_ns: int, epochs: int) -> str:
    """What this attempt is doing now, from the runs it created (not those left by earlier attempts) and the
    report folder."""
    if report.is_dir() and any(p.stat().st_mtime_ns >= since_ns for p in report.iterdir()):
        return "reporting"
    live = [(key, step, fits) for run, (status, key, step, fits) in _runs(db).items()
            if run not in before and status == "RUNNING" and "/" in key]
    if any(key.startswith("data/") for key, _, _ in live):
        return "data"
    # metrics are buffered (sv.tracking), so the last epoch often lands with the end status: the fits, written
    # right after training, mark the logging phase as well
    if any(step >= epochs or fits for _, step, fits in live):
        return "logging"
    if live:
        return "training"
    return "between"  # imports, store set-up, between tasks


@pytest.mark.faults
@pytest.mark.timeout(900)
def test_sigkills_in_every_phase_lose_nothing(tmp_path, tiny_store):
    # The uninterrupted reference: the session's tiny grid run (tests/conftest.py, 2 workers), read only.
    _run_all([_report(tiny_store.uri, tmp_path / "reference-report")])
    cmds = _job(tmp_path, "killed")
    db, report, epochs = tmp_path / "killed.db", tmp_path / "killed-report", get("tiny").epochs
    rng = random.Random(1234)
    where, attempts = Counter(), 0
    for stage, phases in enumerate((PHASES[:3], PHASES[3:])):  # run: data, training, logging; report
        gone = set()  # phases this stage has moved past: they do not come back on a rerun
        while True:
            wanted = next((p for p in phases if p not in gone and where[p] < QUOTA[p]), None)
            before, since = set(_runs(db)), time.time_ns()
            log = tmp_path / f"attempt{attempts}.log"
            attempts += 1
            with open(log, "w") as out:
                proc = subprocess.Popen(cmds[stage], stdout=out, stderr=subprocess.STDOUT,
                                        start_new_session=True, env=os.environ.copy())
            while proc.poll() is None and wanted is not None:
                now = _phase(db, report, before, since, epochs)
                if now in phases and phases.index(now) > phases.index(wanted):
                    gone.update(phases[:phases.index(now)])  # e.g. the data is made: no more data phase
                    wanted = next((p for p in phases if p not in gone and where[p] < QUOTA[p]), None)
                if now == wanted:
                    # somewhere inside the phase, not only at its start (logging lasts well under a second)
                    time.sleep(rng.uniform(0.0, 0.05 if now == "logging" else 0.3))
                    landed = _phase(db, report, before, since, epochs)  # recorded as seen just before the kill
                    os.killpg(proc.pid, signal.SIGKILL)  # the invocation and its workers, at once
                    proc.wait()
                    where[landed] += 1
                    break
                time.sleep(0.02)
            else:
                proc.wait(timeout=600)
                assert proc.returncode == 0, f"{cmds[stage][3]} exited {proc.returncode}:\n{log.read_text()[-3000:]}"
                break  # this stage ran to the end
    assert all(where[p] >= 1 for p in PHASES) and sum(where.values()) >= 10, where

    grid = get("tiny")
    tr = Tracker(f"sqlite:///{tmp_path}/killed.db")
    runs = [r for r in tr.find_runs({}, status=None) if "task_key" in r.tags]
    finished = Counter(r.tags["task_key"] for r in runs if r.status == "FINISHED")
    ref = Tracker(tiny_store.uri)
    ref_keys = {r.tags["task_key"] for r in ref.find_runs({}, status="FINISHED") if "task_key" in r.tags}
    assert set(finished) == ref_keys and all(n == 1 for n in finished.values()), finished
    assert not [r for r in runs if r.status == "RUNNING"]
    assert {t.key for t in grid.stage1(1, grid.data_id(None))} <= ref_keys
    for folder in (tmp_path / "killed-data").iterdir():
        if (folder / "meta.json").exists():
            verify(folder)  # every completed dataset is intact
    for name in TABLES:
        assert (tmp_path / "killed-report" / name).read_text() == (tmp_path / "reference-report" / name).read_text()
