"""Workers log to one MLflow tracking server (``--tracking-uri http://127.0.0.1:PORT``).

A plain ``mlflow server`` subprocess (sqlite backend, proxied artifacts in a folder),
the tiny grid with 2 concurrent worker processes against it, then every run, metric
and artifact is checked through the server. ``served_tiny_grid`` is shared with
tests/e2e/test_mlflow_ui.py (one server and one grid run per session).
"""

from __future__ import annotations

import atexit
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

from sv_bench.run import run_grid
from sv_bench.grids import get
from sv.runs import CURVES_ARTIFACT
from sv.tracking import MODEL_ARTIFACT, Tracker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    root: Path

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)  # its own process group: the server and its workers
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


def start_server(root: Path, timeout: float = 90.0) -> Server:
    root.mkdir(parents=True, exist_ok=True)
    port = free_port()
    mlflow = Path(sys.executable).with_name("mlflow")
    cmd = [str(mlflow) if mlflow.exists() else "mlflow", "server",
           "--backend-store-uri", f"sqlite:///{root}/server.db", "--artifacts-destination", str(root / "artifacts"),
           "--host", "127.0.0.1", "--port", str(port), "--workers", "2"]
    log = open(root / "server.log", "wb")
    # MLflow 3's server also starts a job runner (about ten huey consumer processes, for GenAI jobs that
    # nothing here submits): they cost a 2-core box ~30 CPU-seconds to start and keep polling until the
    # session ends. Runs, metrics, artifacts and the UI do not use them.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=root, env=env)
    url = f"http://127.0.0.1:{port}"
    server = Server(proc, url, root)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"mlflow server exited {proc.returncode}: {(root / 'server.log').read_text()[-2000:]}")
        try:
            with urllib.request.urlopen(url + "/health", timeout=2) as r:
                if r.status == 200:
                    return server
        except OSError:
            time.sleep(0.5)
    server.stop()
    raise RuntimeError(f"mlflow server did not answer /health in {timeout} s: {(root / 'server.log').read_text()[-2000:]}")


@dataclass
class ServedGrid:
    server: Server
    grid: object
    result: object
    seconds: float


_SHARED: dict[str, ServedGrid] = {}


def served_tiny_grid(root: Path) -> ServedGrid:
    """The tiny grid, run once per session with 2 worker processes against one tracking server."""
    if "tiny" not in _SHARED:
        server = start_server(root / "server")
        atexit.register(server.stop)
        grid = get("tiny")
        t0 = time.perf_counter()
        res = run_grid(grid, workers=2, tracking_uri=server.url, data_dir=root / "data", progress=False)
        _SHARED["tiny"] = ServedGrid(server, grid, res, time.perf_counter() - t0)
    return _SHARED["tiny"]


@pytest.fixture(scope="session")
def served(tmp_path_factory):
    shared = served_tiny_grid(tmp_path_factory.mktemp("served"))
    yield shared


@pytest.mark.xdist_group("served-tiny-grid")  # one server and grid run for both files
@pytest.mark.timeout(300)
def test_tiny_grid_logs_everything_to_one_tracking_server(served):
    grid, res, url = served.grid, served.result, served.server.url
    n_tasks = len(grid.stage1(1, "x")) + len(grid.stage2({2: (1, 1)}, 1, "x"))
    assert res.count("finished") == n_tasks, {k: (o.status, o.reason) for k, o in res.outcomes.items()
                                              if o.status != "finished"}
    tracker = Tracker(url)
    assert tracker.uri == url
    parent = tracker.get_run(res.parent_run_id)
    assert parent.status == "FINISHED" and parent.params["workers"] == "2"
    children = tracker.children(res.parent_run_id)
    assert sorted(r.tags["task_key"] for r in children) == sorted(res.outcomes)
    assert {r.run_id for r in children} == {o.run_id for o in res.outcomes.values()}
    client = tracker.client
    for run in children:
        assert run.status == "FINISHED", run.tags.get("failure_reason")
        kind = run.params["kind"]
        if kind == "data":
            assert run.tags["dataset_path"]
            continue
        robots = run.params["robots"].split(",") if kind == "mt" else [run.params["target"]]
        epochs = int(run.params["epochs"])
        for key in ["train_loss", *(f"eval_acc_{r}" for r in robots), *(f"eval_loss_{r}" for r in robots)]:
            steps, values = tracker.metric_history(run.run_id, key)
            assert steps == list(range(1, epochs + 1)), (run.tags["task_key"], key)
        names = {a.path for a in client.list_artifacts(run.run_id)}
        assert {MODEL_ARTIFACT, CURVES_ARTIFACT} <= names, (run.tags["task_key"], names)
    # Artifacts went through the server's proxy into --artifacts-destination, not a local mlruns folder.
    stored = {p.name for p in (served.server.root / "artifacts").rglob("*") if p.is_file()}
    assert {MODEL_ARTIFACT, CURVES_ARTIFACT} <= stored
    one = next(r for r in children if r.params["kind"] == "transfer")
    state = tracker.load_state_dict(one.run_id)
    assert state and all(v.dtype.is_floating_point for v in state.values())
    # A rerun against the same server finds every task done.
    again = run_grid(grid, workers=2, tracking_uri=url, data_dir=served.server.root.parent / "data", progress=False)
    assert again.count("done") == n_tasks
