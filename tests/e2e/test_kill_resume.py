"""SIGKILL `sv-bench run` + `sv-bench report` at random moments, rerun each time, and check nothing is lost.

Marked ``faults`` (deselect locally with ``-m "not faults"``); CI runs it. At least 10 kills land in
data generation, training, MLflow logging and reporting; the final store must hold exactly one FINISHED
run per task, every finished dataset must verify, and the report's tables must equal those of an
uninterrupted run.
"""

import os
import random
import signal
import subprocess
import sys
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


@pytest.mark.faults
@pytest.mark.timeout(900)
def test_random_sigkills_lose_nothing(tmp_path, tiny_store):
    # The uninterrupted reference: the session's tiny grid run (tests/conftest.py, 2 workers), read only.
    _run_all([_report(tiny_store.uri, tmp_path / "reference-report")])
    cmds = _job(tmp_path, "killed")
    rng = random.Random(1234)
    kills, stage, where = 0, 0, Counter()
    while kills < 10 or stage < len(cmds):
        if stage == len(cmds):  # done before ten kills: go round again (reruns find no work but the report)
            stage = 0
        log = tmp_path / f"attempt{kills}-{stage}.log"
        with open(log, "w") as out:
            proc = subprocess.Popen(cmds[stage], stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, env=os.environ.copy())
        try:
            proc.wait(timeout=rng.uniform(0.5, 6.0) if kills < 10 else 600)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the invocation and its workers, at once
            proc.wait()
            kills += 1
            where[cmds[stage][3]] += 1
            continue
        assert proc.returncode == 0, f"sv-bench {cmds[stage][3]} exited {proc.returncode}:\n{log.read_text()[-3000:]}"
        stage += 1
    assert kills >= 10 and where["run"] >= 5, where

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
