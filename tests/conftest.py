import contextlib
import dataclasses
import fcntl
import os
import pickle
import re
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def shared_robots_dir() -> Path | None:
    value = os.environ.get("SV_BENCH_ROBOTS_DIR")
    return Path(value) if value and Path(value).is_dir() else None


def pytest_collection_modifyitems(config, items):
    """Under ``-n N --dist loadgroup`` (tox's default run) a file's tests share one worker, so module fixtures
    (e.g. tests/bench/test_predict.py's trained nets) are built once; tests that name a group of their own
    (``xdist_group``, e.g. the served tiny grid of the tracking-server and UI tests) share it across files.
    xdist reads the marks once collection has finished, after every such hook."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


@pytest.fixture
def cad_dir():
    path = shared_robots_dir()
    if path is None:
        pytest.skip("SV_BENCH_ROBOTS_DIR does not point at the CAD robots folder")
    return path


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # 2-core CI: torch's intra-op threads fight the test runner; one thread is faster here.
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True, scope="session")
def _migrated_mlflow_schema(tmp_path_factory):
    """A new MLflow SQLite store gets its tables as a copy of one migrated once per session.

    MLflow builds a new store by replaying its ~140 alembic migration scripts, 3 to 7 s on a 2-core
    box, and dozens of tests make a store of their own. Here the first new store of the session is
    migrated by MLflow itself into a template database; every later empty one receives that template
    page for page (sqlite3 backup): the same tables, indexes, seed rows and alembic revision, which
    MLflow's schema check (``_verify_schema``) still verifies on every open. Everything of sv-bench's
    own (sv.tracking's temporary name and link into place, the default experiment, the artifact
    folder) runs as before. Only this process is affected: CLI subprocesses (the race and e2e tests) that
    create a store migrate for real (the kill tests hand theirs a store made here), and a database that
    already has tables (a half-built one) goes to MLflow's own code.
    """
    import sqlite3
    import threading

    import mlflow.store.db.utils as db_utils

    real = db_utils._initialize_tables
    template = tmp_path_factory.mktemp("mlflow-schema") / "template.db"
    lock = threading.Lock()

    def initialize_tables(engine):
        path = engine.url.database if engine.url.get_backend_name() == "sqlite" else None
        if not path or path == ":memory:" or path.startswith("file:"):
            return real(engine)
        with engine.connect() as conn:
            empty = not conn.connection.dbapi_connection.execute("select count(*) from sqlite_master").fetchone()[0]
        if not empty:
            return real(engine)  # a half-built store: MLflow's create_all + upgrade decide what is missing
        with lock:
            if not template.exists():  # the session's first new store: MLflow migrates it, then it is kept
                real(engine)
                building = template.with_name("building.db")
                with engine.connect() as conn, contextlib.closing(sqlite3.connect(building)) as copy:
                    conn.connection.dbapi_connection.backup(copy)
                building.rename(template)
                return None
        with engine.connect() as conn, contextlib.closing(sqlite3.connect(f"file:{template}?mode=ro", uri=True)) as src:
            src.backup(conn.connection.dbapi_connection)
        return None

    db_utils._initialize_tables = initialize_tables
    yield
    db_utils._initialize_tables = real


@pytest.fixture(autouse=True, scope="session")
def _curve_fits_once():
    """Each distinct curve is fitted once per session; a later fit of the same curve reuses the result.

    ``sv.gains.fit_curve`` is a pure function of its arguments: a bounded least-squares fit started from
    a guess computed from the data, returning a frozen ``CurveFit``. Training is seeded, so every test
    that runs the tiny grid trains the same curves, and the stage-2 selection, ``build_report``,
    ``recompute`` and the committed-report checks fit them again: on a busy 2-core box the slow tests
    spent 163 s in these fits, 147 s of it on curves already fitted earlier in the session. Here, in this process, arguments equal bit for bit (shape,
    float64 bytes, ``maxfev``) get the ``CurveFit`` computed the first time; any other arguments are
    fitted for real. The CLI and worker subprocesses fit as before.
    """
    import numpy as np

    import sv.gains
    import sv.train
    import sv.train_batched

    real = sv.gains.fit_curve
    fits = {}

    def fit_curve(epochs, accuracy, maxfev: int = 10_000):
        e, y = np.asarray(epochs, dtype=float), np.asarray(accuracy, dtype=float)
        key = (e.shape, e.tobytes(), y.shape, y.tobytes(), maxfev)
        if key not in fits:
            fits[key] = real(epochs, accuracy, maxfev)
        return fits[key]

    users = [m for m in (sv.gains, sv.train, sv.train_batched) if getattr(m, "fit_curve", None) is real]
    for module in users:
        module.fit_curve = fit_curve
    yield
    for module in users:
        module.fit_curve = real


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    # Every test gets its own cache, data folder and tracking store.
    monkeypatch.setenv("SV_BENCH_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SV_BENCH_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SV_BENCH_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("MPLBACKEND", "Agg")


# ---------------------------------------------------------------- the tiny grid, run once per session
@dataclass(frozen=True)
class TinyStore:
    """The ``tiny`` grid, run to the end once: an MLflow store (``mlflow.db``, its artifacts in
    ``mlartifacts/`` next to it, see ``sv.tracking.Tracker``) and the data folder it generated."""

    root: Path  # the folder holding mlflow.db, mlartifacts/ and data/
    uri: str  # sqlite:///<root>/mlflow.db
    data_dir: Path  # the run's data_dir (<root>/data)
    dataset: Path  # the finished dataset folder (the data run's dataset_path tag)
    grid: object  # sv_bench.grids.get("tiny")
    result: object  # the GridRun of that one invocation (every task "finished")
    seconds: float  # wall time of the run_grid call

    @property
    def db(self) -> Path:
        return self.root / "mlflow.db"


def _store_fingerprint(store: TinyStore) -> tuple:
    """What a write into the store or its dataset would change: the runs, their tags/params/metrics, the files."""
    with contextlib.closing(sqlite3.connect(f"file:{store.db}?mode=ro", uri=True)) as con:
        runs = con.execute("select run_uuid, status, end_time, lifecycle_stage from runs order by run_uuid").fetchall()
        counts = tuple(con.execute(f"select count(*) from {t}").fetchone()[0]
                       for t in ("experiments", "tags", "params", "metrics", "latest_metrics"))
    files = tuple(sorted((str(p), p.stat().st_size, p.stat().st_mtime_ns)
                         for folder in (store.root / "mlartifacts", store.dataset) for p in folder.rglob("*")
                         if p.is_file()))
    return runs, counts, files


TINY_RUN = {"workers": 2, "progress": False}  # how tiny_store runs the grid (as the tests it replaced did)


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory, _one_torch_thread, _migrated_mlflow_schema) -> TinyStore:
    """The tiny grid, run once per test session (2 worker processes, its own cache and data folders).

    READ ONLY: a test that adds runs, reruns, kills, marks or edits anything must take
    ``tiny_store_copy`` (or ``copy_tiny_store``) instead; the session ends with an error if
    the shared store or its dataset changed.
    """
    from sv_bench.grids import get

    grid = get("tiny")
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # Under pytest-xdist the workers of one run share one store: the first to need it builds it (beside
        # the workers' own temp folders), the others wait on the lock and read what it left.
        shared = tmp_path_factory.getbasetemp().parent
        with open(shared / "tiny-store.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            built = shared / "tiny-store.pickle"
            if not built.exists():
                built.write_bytes(pickle.dumps(_build_tiny_store(shared / "tiny-store", grid)))
            store = pickle.loads(built.read_bytes())
    else:
        store = _build_tiny_store(tmp_path_factory.mktemp("tiny-store"), grid)
    before = _store_fingerprint(store)
    yield store
    assert _store_fingerprint(store) == before, "a test wrote into the shared tiny_store: give it tiny_store_copy"


def _build_tiny_store(root: Path, grid) -> TinyStore:
    from sv_bench.run import run_grid
    from sv.tracking import Tracker

    root.mkdir(parents=True, exist_ok=True)
    uri = f"sqlite:///{root}/mlflow.db"
    # _isolated is per test: for the length of this run the env points at the store's own folders.
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SV_BENCH_CACHE_DIR", str(root / "cache"))
        mp.setenv("SV_BENCH_DATA_DIR", str(root / "data"))
        mp.setenv("SV_BENCH_TRACKING_URI", uri)
        mp.setenv("MPLBACKEND", "Agg")
        t0 = time.perf_counter()
        res = run_grid(grid, **TINY_RUN, tracking_uri=uri, data_dir=root / "data")
        seconds = time.perf_counter() - t0
        data_run = Tracker(uri).find_run(grid.data_task(grid.data_id()).key)
    assert res.count("finished") == len(res.outcomes), {k: (o.status, o.reason) for k, o in res.outcomes.items()}
    return TinyStore(root, uri, root / "data", Path(data_run.tags["dataset_path"]), grid, res, seconds)


def copy_tiny_store(store: TinyStore, dest: Path) -> TinyStore:
    """A private copy of ``store`` in the new folder ``dest``: the database, its artifacts and the dataset.

    MLflow keeps absolute locations in the database (the experiment's artifact_location,
    every run's artifact_uri) and the data run's ``dataset_path`` tag names the dataset
    folder: all are rewritten to the copy, so nothing written through it reaches ``store``.
    """
    dest = Path(dest)
    dest.mkdir(parents=True)
    shutil.copytree(store.root / "mlartifacts", dest / "mlartifacts")
    shutil.copytree(store.data_dir, dest / "data")
    olds = {str(store.root), str(store.root.resolve())}
    olds = sorted({*(Path(p).as_uri() for p in olds), *olds}, key=len, reverse=True)
    new = dest.resolve()
    src = sqlite3.connect(f"file:{store.db}?mode=ro", uri=True)
    dst = sqlite3.connect(dest / "mlflow.db")
    try:
        src.backup(dst)
        columns = [(t, c[1]) for (t,) in dst.execute("select name from sqlite_master where type = 'table'")
                   for c in dst.execute(f'pragma table_info("{t}")')]
        with dst:
            for old in olds:
                to = new.as_uri() if old.startswith("file:") else str(new)
                for t, c in columns:
                    dst.execute(f'update "{t}" set "{c}" = replace("{c}", ?, ?) '
                                f'where typeof("{c}") = \'text\' and instr("{c}", ?) > 0', (old + "/", to + "/", old + "/"))
        left = [(t, c) for t, c in columns for old in olds
                if dst.execute(f'select count(*) from "{t}" where typeof("{c}") = \'text\' and instr("{c}", ?) > 0',
                               (old,)).fetchone()[0]]
        assert not left, f"copy_tiny_store: {left} still name {store.root}"
    finally:
        src.close()
        dst.close()
    return dataclasses.replace(store, root=dest, uri=f"sqlite:///{dest}/mlflow.db", data_dir=dest / "data",
                               dataset=new / "data" / store.dataset.resolve().relative_to(store.data_dir.resolve()))


@pytest.fixture
def tiny_store_copy(tiny_store, tmp_path) -> TinyStore:
    """This test's own copy of the session's tiny store: free to add runs, rerun, kill or mark."""
    return copy_tiny_store(tiny_store, tmp_path / "tiny-store")


def refused(capsys, argv, match: str | None = None, absent=(), *, alone: bool = False) -> str:
    """`sv-bench ARGV` refused as the README promises a user error is: exit status 2, no traceback, one
    ``sv-bench: error:`` line and it last (informational ``sv-bench:`` lines, e.g. "using the built-in
    APPROXIMATION", may precede it; ``alone``: none may), ``match`` (a regex) found in it, and no path of
    ``absent`` left behind. Returns the error line."""
    from sv_bench.cli import main

    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("sv-bench: error: ")]
    assert code == 2, (argv, code, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    assert all(line.startswith("sv-bench: ") for line in lines), lines
    assert not alone or len(lines) == 1, lines
    if match is not None:
        assert re.search(match, errors[0]), (match, errors[0])
    for path in absent:
        assert not Path(path).exists(), f"{path} was left behind"
    return errors[0]


def write_urdf(path: Path, links: list[dict]) -> Path:
    """A chain base -> l1 -> ... of revolute joints; links[i] = {xyz, rpy, axis, geometry, lower, upper}.

    geometry is URDF XML for one <geometry> element content, e.g. '<sphere radius="0.1"/>',
    plus an optional 'geom_xyz' origin of that element in the link frame.
    """
    parts = ['<?xml version="1.0"?>', '<robot name="test">', '<link name="base"/>']
    parent = "base"
    for i, spec in enumerate(links, start=1):
        name = f"l{i}"
        geom = spec.get("geometry")
        gxyz = spec.get("geom_xyz", "0 0 0")
        body = ""
        if geom:
            body = (f'<visual><origin xyz="{gxyz}" rpy="0 0 0"/><geometry>{geom}</geometry></visual>'
                    f'<collision><origin xyz="{gxyz}" rpy="0 0 0"/><geometry>{geom}</geometry></collision>')
        parts.append(f'<link name="{name}">{body}</link>')
        jtype = spec.get("type", "revolute")
        parts.append(
            f'<joint name="j{i}" type="{jtype}"><parent link="{parent}"/><child link="{name}"/>'
            f'<origin xyz="{spec.get("xyz", "0 0 0")}" rpy="{spec.get("rpy", "0 0 0")}"/>'
            f'<axis xyz="{spec.get("axis", "0 0 1")}"/>'
            f'<limit lower="{spec.get("lower", -3.2)}" upper="{spec.get("upper", 3.2)}" effort="1" velocity="1"/></joint>'
        )
        parent = name
    parts.append("</robot>")
    path.write_text("\n".join(parts))
    return path


def fake_study(storage: str, name: str, **changes) -> None:
    """A study as `sv-bench tune` records it (sv_config, one complete trial), with some fields changed."""
    import optuna

    study = optuna.create_study(study_name=name, storage=storage, direction="maximize")
    cfg = {"kind": "baseline", "robot": "kuka", "datasize": 10, "epochs": 8, "seed": 0, "dataset_hash": "",
           "source": "", "hl": None, "batch_choices": [1, 2, 4]}
    study.set_user_attr("sv_config", {**cfg, **changes})
    dist = {"lr": optuna.distributions.FloatDistribution(1e-3, 1, log=True),
            "batch_size": optuna.distributions.CategoricalDistribution([1, 2, 4]),
            "adagrad_init": optuna.distributions.FloatDistribution(1e-3, 1, log=True)}
    study.add_trial(optuna.trial.create_trial(params={"lr": 0.05, "batch_size": 2, "adagrad_init": 0.2},
                                              distributions=dist, value=50.0))
