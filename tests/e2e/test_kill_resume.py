"""SIGKILL `sv-bench run` + `sv-bench report` in each of their phases, rerun each time, and check nothing is lost.

Marked ``faults`` (deselect locally with ``-m "not faults"``); CI runs it. Each kill is aimed at one state of one
phase and fired by what the store and the folders show (never by wall-clock times: a random delay mostly landed
in the same few hundred ms of a phase, so several kills of a phase covered what one did). The states, in the
order they come:

* data generation (the data run is RUNNING): before any part is on disk (link voxelisation), and twice with parts
  kept (``.parts/``) but no ``meta.json``, the second time by a rerun that has the parts of the first;
* training (a training run is RUNNING, no curve fit logged yet);
* MLflow logging (a training run has logged its curve fits and is still RUNNING): before ``model.pt`` is saved,
  and with ``model.pt`` saved (the MLflow Model and the figure not yet);
* reporting: ``raw_runs.csv`` written but no table yet, and the tables written but not ``README.md``.

A kill records every state it landed in (each live run of the killed attempt, or the report folder), as seen just
before the kill; every state above must be hit, so every named phase is. With two workers a kill aimed at one run's
logging mostly lands in the other's training too: training is aimed at last, only if no kill has landed in it yet.
Each attempt lives until a state it aims at shows up or it exits: a state never seen fails the test. The data task
is killed three times, once more than ``--max-attempts`` (2) allows failures, so the fourth attempt runs it only
because stale runs are not attempts. The final store must hold exactly one FINISHED run per task, every finished
dataset must verify, and the report's tables must equal those of an uninterrupted run (the session's
``tiny_store``).
"""

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from sv.datasets import verify
from sv.tracking import Tracker
from sv_bench.grids import get
from sv_bench.outcomes import STALE_REASON
from sv_bench.reports.grid import build_report
from sv_bench.run import DEFAULT_MAX_ATTEMPTS

TABLES = ("table2.csv", "table3.csv", "table4.csv")
PHASES = ("data", "training", "logging", "reporting")
# The states to hit (see the module docstring), per stage: `run`, then `report`; one kill each (a state listed twice:
# two kills). Each is aimed at by an attempt of its own, except those in AIMED_LAST: a logging kill of a rerun mostly
# lands in the other worker's training run too, so a training kill of its own is made only if none did.
TARGETS = (
    (("data", "no part yet"), ("data", "parts kept"), ("data", "parts kept"), ("logging", "fits logged"),
     ("logging", "model.pt saved"), ("training", "training")),
    (("reporting", "raw_runs.csv written"), ("reporting", "tables written")),
)
AIMED_LAST = {("training", "training")}
POLL_S = 0.01  # the shortest aimed state (fits logged, model.pt not yet) lasts some 20-50 ms per training run


def _report(uri: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "sv_bench.cli", "report", "--grid", "tiny", "--tracking-uri", uri, "--out", str(out)]


def _job(tmp: Path, name: str) -> list[list[str]]:
    uri = f"sqlite:///{tmp}/{name}.db"
    return [
        [sys.executable, "-m", "sv_bench.cli", "run", "--grid", "tiny", "--tracking-uri", uri, "--workers", "2",
         "--quiet", "--data-dir", str(tmp / f"{name}-data")],
        _report(uri, tmp / f"{name}-report"),
    ]


def _runs(db: Path) -> dict[str, tuple[str, str, int, bool, str]]:
    """run id -> (status, task_key, last logged epoch of train_loss (-1 if none), whether its curve fits are
    logged: the first thing sv.runs.log_result writes after training, artifact_uri); {} until the schema exists."""
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as con:
            rows = con.execute(
                "select r.run_uuid, r.status, t.value, (select max(m.step) from metrics m where m.run_uuid = "
                "r.run_uuid and m.key = 'train_loss'), exists(select 1 from metrics f where f.run_uuid = r.run_uuid "
                "and f.key like 'fit_%') or exists(select 1 from tags g where g.run_uuid = r.run_uuid and g.key like "
                "'fit_failed%'), r.artifact_uri from runs r join tags t on t.run_uuid = r.run_uuid and "
                "t.key = 'task_key'").fetchall()
    except sqlite3.Error:  # not created yet, or mid-migration: nothing to see
        return {}
    return {run: (status, key, -1 if step is None else step, bool(fits), art)
            for run, status, key, step, fits, art in rows}


def _run_states(db: Path, data_dir: Path, before: set[str], epochs: int) -> frozenset[tuple[str, str]]:
    """The (phase, state) of each live run this attempt created (not those left by earlier attempts).

    The store is read first, then the folders: a file that a run writes after a row (model.pt after the fits,
    and before the run ends) is never seen without that row."""
    live = [(key, step, fits, art) for run, (status, key, step, fits, art) in _runs(db).items()
            if run not in before and status == "RUNNING" and "/" in key]
    seen = set()
    for key, step, fits, art in live:
        if key.startswith("data/"):
            if any(data_dir.glob("sv-*/meta.json")):
                seen.add(("data", "dataset written"))  # meta.json is last: only the run's end is left
            elif any(data_dir.glob("sv-*/.parts/*/*/*.npy")):
                seen.add(("data", "parts kept"))
            else:
                seen.add(("data", "no part yet"))
        # metrics are buffered (sv.tracking), so the last epoch often lands with the end status: the fits,
        # written right after training, mark the logging phase as well
        elif step >= epochs or fits:
            saved = (Path(unquote(urlparse(art).path)) / "model.pt").exists()
            seen.add(("logging", "model.pt saved" if saved else "fits logged"))
        else:
            seen.add(("training", "training"))
    return frozenset(seen) or frozenset({("between", "imports, store set-up, between tasks")})


def _report_states(report: Path, since_ns: int) -> frozenset[tuple[str, str]]:
    """What this attempt (files written since ``since_ns``) has written to the report folder."""
    fresh = {p.name for p in report.iterdir() if p.stat().st_mtime_ns >= since_ns} if report.is_dir() else set()
    if "README.md" in fresh:
        return frozenset({("reporting", "README.md written")})  # the last file: only the exit is left
    if fresh & set(TABLES):
        return frozenset({("reporting", "tables written")})
    if fresh:
        return frozenset({("reporting", "raw_runs.csv written")})
    return frozenset({("between", "imports, reading the store")})


@pytest.mark.faults
@pytest.mark.timeout(900)
def test_sigkills_in_every_phase_lose_nothing(tmp_path, tiny_store):
    # The uninterrupted reference: the session's tiny grid run (tests/conftest.py, 2 workers), read only, and
    # reported here by the function `sv-bench report` calls (what is killed below is the command itself).
    build_report(get("tiny"), tracking_uri=tiny_store.uri, out=tmp_path / "reference-report")
    cmds = _job(tmp_path, "killed")
    db, report, data_dir, epochs = tmp_path / "killed.db", tmp_path / "killed-report", tmp_path / "killed-data", \
        get("tiny").epochs
    # An empty store made here (the session's migrated schema, tests/conftest.py): the first attempt's kill is
    # aimed at data generation, not at MLflow's 3-7 s of migrations, which no aimed state is in.
    Tracker(f"sqlite:///{db}")
    kills, attempts, missed = [], 0, []  # kills: (attempt, stage, the states it landed in)
    for stage, targets in enumerate(TARGETS):
        pending = list(targets)
        while True:
            before, since = set(_runs(db)), time.time_ns()
            log = tmp_path / f"attempt{attempts}.log"
            attempts += 1
            with open(log, "w") as out:
                proc = subprocess.Popen(cmds[stage], stdout=out, stderr=subprocess.STDOUT,
                                        start_new_session=True, env=os.environ.copy())
            while proc.poll() is None and pending:
                seen = _run_states(db, data_dir, before, epochs) if stage == 0 else _report_states(report, since)
                if seen & set([t for t in pending if t not in AIMED_LAST] or pending):
                    os.killpg(proc.pid, signal.SIGKILL)  # the invocation and its workers, at once
                    proc.wait()
                    kills.append((attempts, stage, sorted(seen)))  # recorded as seen just before the kill
                    for state in seen & set(pending):
                        pending.remove(state)  # one kill hits a state once
                    break
                time.sleep(POLL_S)
            else:
                proc.wait(timeout=600)
                assert proc.returncode == 0, f"{cmds[stage][3]} exited {proc.returncode}:\n{log.read_text()[-3000:]}"
                missed += pending  # this stage ran to the end: these states were never seen
                break
    where = Counter(phase for _, _, seen in kills for phase in {p for p, _ in seen})
    told = "\n".join(f"attempt {a} ({cmds[stage][3]}) killed in {seen}" for a, stage, seen in kills)
    assert not missed, f"never seen, so never killed in: {missed}\n{told}"
    assert all(where[p] >= 1 for p in PHASES), f"kills per phase: {dict(where)}\n{told}"

    grid = get("tiny")
    tr = Tracker(f"sqlite:///{tmp_path}/killed.db")
    runs = [r for r in tr.find_runs({}, status=None) if "task_key" in r.tags]
    finished = Counter(r.tags["task_key"] for r in runs if r.status == "FINISHED")
    ref = Tracker(tiny_store.uri)
    ref_keys = {r.tags["task_key"] for r in ref.find_runs({}, status="FINISHED") if "task_key" in r.tags}
    assert set(finished) == ref_keys and all(n == 1 for n in finished.values()), finished
    assert not [r for r in runs if r.status == "RUNNING"]
    stale = Counter(r.tags["task_key"] for r in runs
                    if r.status == "FAILED" and r.tags.get("failure_reason") == STALE_REASON)
    assert stale[grid.data_task(grid.data_id()).key] >= DEFAULT_MAX_ATTEMPTS + 1, stale  # and yet it ran
    assert {t.key for t in grid.stage1(1, grid.data_id(None))} <= ref_keys
    for folder in data_dir.iterdir():
        if (folder / "meta.json").exists():
            verify(folder)  # every completed dataset is intact
    for name in TABLES:
        assert (report / name).read_text() == (tmp_path / "reference-report" / name).read_text()
