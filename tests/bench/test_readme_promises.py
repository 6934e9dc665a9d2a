"""README promises of the CLI and harness (``sv_bench``) that had no test of their own (the [tests] issue).

Each test quotes, in its docstring, the README sentence it guards. CLI tests call ``sv_bench.cli.main``
in-process, as the other CLI tests do (tests/bench/test_cli_*.py). To stay fast on a 2-core box they
share, per module, one migrated (empty) MLflow database that each test copies (migrating a new SQLite
store takes ~8 s here) and one generated dataset of the ``tiny`` grid (a data task on it is a cache hit).
The library side of the same promises is in tests/sv/test_readme_promises.py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sv_bench.cli import main
from sv_bench.grids import get
from sv_bench.outcomes import STALE_REASON

from sv import __version__
from sv.robots.limits import TABLE_I
from sv.tracking import Tracker
from tests.sv.test_readme_promises import _cad_like_folder, _two_geometry_arm

ROOT = Path(__file__).resolve().parents[2]
COMPARISON = ROOT / "reports" / "tuned_vs_untuned" / "grid"
APPROX = "sv-bench: {}: using the built-in APPROXIMATION (primitive shapes); set --robots-dir for CAD"


# ---------------------------------------------------------------- shared, read-only inputs
@pytest.fixture(scope="module")
def blank_db(tmp_path_factory) -> Path:
    """An MLflow SQLite database with its schema migrated and no sv-bench experiment: copied per test."""
    from mlflow import MlflowClient

    db = tmp_path_factory.mktemp("blank-store") / "mlflow.db"
    MlflowClient(tracking_uri=f"sqlite:///{db}").search_experiments(max_results=1)
    return db


def _store(tmp_path: Path, blank_db: Path) -> str:
    """A new, empty store of this test (its experiment and mlartifacts/ are made beside it on first use)."""
    folder = tmp_path / "store"
    folder.mkdir(parents=True)
    shutil.copy(blank_db, folder / "mlflow.db")
    return f"sqlite:///{folder}/mlflow.db"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """The tiny grid's data folder with its dataset made: a data task with ``--data-dir`` here finds it."""
    from sv.datasets.generate import generate

    root = tmp_path_factory.mktemp("tiny-data")
    grid = get("tiny")
    generate(grid.data, robots_dir=grid.robots_dir, data_dir=root / "data", cache_dir=root / "cache",
             device="cpu", progress=False)
    return root / "data"


def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _tiny_data_key() -> str:
    grid = get("tiny")
    return grid.data_task(grid.data_id()).key


def _task_runs(uri: str, key: str) -> list:
    return [r for r in Tracker(uri).find_runs({}, status=None) if r.tags.get("task_key") == key]


def _tiny_run(uri: str, data_dir: Path, *extra) -> list[str]:
    """`sv-bench run` of the tiny grid's dataset task only (in this process, on the prepared data)."""
    return ["run", "--grid", "tiny", "--kinds", "data", "--workers", "1", "--device", "cpu", "--quiet",
            "--tracking-uri", uri, "--data-dir", data_dir, *extra]


# ---------------------------------------------------------------- robots: approximations, folder, geometry
def _data(tmp_path, name: str, *extra) -> list[str]:
    return ["data", "--robots", "kuka", "--train", "2", "--eval", "1", "--h", "0.05", "--device", "cpu",
            "--quiet", "--data-dir", tmp_path / name, *extra]


@pytest.mark.timeout(180)
def test_data_cli_warns_about_built_in_approximations_and_follows_the_robots_folder(tmp_path, monkeypatch, capsys):
    """README, *Robots*: "With no folder (or `--robots-dir builtin`) they resolve to **built-in approximations**
    ... Datasets made from them say so (`approximate_robots` in the metadata) and the CLI warns." and "`kuka`
    ... resolve to the CAD URDFs in a robots folder given by `--robots-dir`, `$SV_BENCH_ROBOTS_DIR` or
    `robots_dir` under `[sv-bench]` in `./sv-bench.toml`"."""
    folder = _cad_like_folder(tmp_path / "robots")
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.delenv("SV_BENCH_ROBOTS_DIR", raising=False)

    def made(name: str, *extra) -> tuple[dict, str]:
        code, out, err = _cli(capsys, *_data(tmp_path, name, *extra))
        assert code == 0, err
        return json.loads((Path(out.strip()) / "meta.json").read_text()), err

    meta, err = made("none")  # no folder anywhere: the built-in arm, said in the metadata and on stderr
    assert meta["approximate_robots"] == ["kuka"] and meta["robot_info"]["kuka"]["approximate"] is True
    assert APPROX.format("kuka") in err.splitlines()
    monkeypatch.setenv("SV_BENCH_ROBOTS_DIR", str(folder))
    meta, err = made("env")  # a robots folder from the environment: no approximation, no warning
    assert meta["approximate_robots"] == [] and meta["robot_info"]["kuka"]["approximate"] is False
    assert Path(meta["robot_info"]["kuka"]["urdf"]).is_relative_to(folder)
    assert "APPROXIMATION" not in err
    meta, err = made("builtin", "--robots-dir", "builtin")  # the flag over the environment
    assert meta["approximate_robots"] == ["kuka"] and APPROX.format("kuka") in err.splitlines()
    monkeypatch.delenv("SV_BENCH_ROBOTS_DIR")
    (cwd / "sv-bench.toml").write_text(f'[sv-bench]\nrobots_dir = "{folder}"\n')
    meta, err = made("toml")  # ./sv-bench.toml
    assert meta["approximate_robots"] == [] and "APPROXIMATION" not in err

    # `sv-bench sv` warns the same way.
    pairs = tmp_path / "pairs.csv"
    pd.DataFrame(TABLE_I.mean(axis=1)[None].repeat(2, 0).reshape(1, 14),
                 columns=[f"c{e}_{j}" for e in (1, 2) for j in range(7)]).to_csv(pairs, index=False)
    code, _, err = _cli(capsys, "sv", "--robot", "kuka", "--pairs", pairs, "--h", "0.1", "--device", "cpu",
                        "--robots-dir", "builtin", "--quiet", "--out", tmp_path / "sv.csv")
    assert code == 0 and APPROX.format("kuka") in err.splitlines(), err
    code, _, err = _cli(capsys, "sv", "--robot", "kuka", "--pairs", pairs, "--h", "0.1", "--device", "cpu",
                        "--quiet", "--out", tmp_path / "sv2.csv")  # the robots folder of sv-bench.toml
    assert code == 0 and "APPROXIMATION" not in err, err


@pytest.mark.timeout(180)
def test_data_cli_geometry_collision_is_recorded_and_swept(tmp_path, capsys):
    """README, *Robots*: "`--geometry visual|collision` picks the URDF geometry (default visual)." and,
    *Datasets*: "metadata holds the robots' source files and their sha256, geometry choice, h, ..."."""
    arm = _two_geometry_arm(tmp_path / "arm.urdf")  # collision boxes twice as wide as the visual ones
    spec = f"arm={arm}:base:l7"
    folders = {}
    for name, extra in (("default", ()), ("visual", ("--geometry", "visual")), ("collision", ("--geometry", "collision"))):
        code, out, err = _cli(capsys, "data", "--robots", spec, "--train", "3", "--eval", "2", "--h", "0.05",
                              "--device", "cpu", "--quiet", "--data-dir", tmp_path / "d", *extra)
        assert code == 0, err
        folders[name] = Path(out.strip())
    assert folders["default"] == folders["visual"]  # the default is visual: the same dataset, found again
    assert folders["collision"] != folders["visual"]
    meta = {k: json.loads((f / "meta.json").read_text()) for k, f in folders.items()}
    assert meta["visual"]["config"]["geometry"] == "visual" and meta["collision"]["config"]["geometry"] == "collision"
    assert meta["collision"]["robot_info"]["arm"]["geometry"] == "collision"
    visual, collision = (pd.read_parquet(folders[k] / "train.parquet") for k in ("visual", "collision"))
    assert np.array_equal(visual.iloc[:, :14].to_numpy(), collision.iloc[:, :14].to_numpy())  # same pairs
    assert (collision["sv_arm"] > 1.5 * visual["sv_arm"]).all()  # ... swept with the fatter collision boxes


# ---------------------------------------------------------------- --max-attempts and --reclaim through the CLI
@pytest.mark.timeout(180)
def test_max_attempts_through_the_cli(tmp_path, capsys, blank_db, tiny_data):
    """README, *Running*: "A failed (e.g. diverged) run is kept and counted; a task is attempted at most
    `--max-attempts` times over all invocations (default 2: a rerun retries a failure once)." and, *What happens
    when things go wrong*: "a rerun retries it once (`--max-attempts`)"."""
    uri = _store(tmp_path, blank_db)
    key = _tiny_data_key()
    Tracker(uri).start_run({}, tags={"task_key": key}).end("failed", "boom: disk full")  # one failed attempt

    for attempts, status in (("1", "failed"), ("2", "retry")):  # `tasks` takes it as `run` does
        code, out, _ = _cli(capsys, "tasks", "--grid", "tiny", "--tracking-uri", uri, "--max-attempts", attempts)
        line = next(line for line in out.splitlines() if line.endswith((key, f"{key}  (boom: disk full)")))
        assert code == 0 and line.split()[0] == status, line
    code, out, _ = _cli(capsys, "tasks", "--grid", "tiny", "--tracking-uri", uri)  # default 2
    assert f"retry    {key}  (boom: disk full)" in out.splitlines()

    code, out, err = _cli(capsys, *_tiny_run(uri, tiny_data, "--max-attempts", "1"))
    assert code == 1, err
    assert f"sv-bench: failed: {key}: 1 failed attempt(s), not retried: boom: disk full" in err.splitlines()
    assert [r.status for r in _task_runs(uri, key)] == ["FAILED"]  # not retried: no new run

    code, out, err = _cli(capsys, *_tiny_run(uri, tiny_data))  # default --max-attempts 2: retried once
    assert code == 0 and "1 finished" in out, err
    assert sorted(r.status for r in _task_runs(uri, key)) == ["FAILED", "FINISHED"]  # the failure is kept


@pytest.mark.timeout(180)
def test_reclaim_takes_over_a_grid_from_an_invocation_on_another_host(tmp_path, capsys, blank_db, tiny_data):
    """README, *Running*: "Two invocations of one grid on one store are refused (`--reclaim` takes over from a
    dead one on another host)." and, *What happens when things go wrong*: "the other ... exits 2 with one line
    naming the winner ... `--reclaim` overrides all of this, for a dead invocation only."

    An invocation on another host cannot be checked for life, so it is trusted to be alive until
    ``--reclaim`` says it is dead: then it and its task runs are marked FAILED (stale) and the tasks rerun."""
    uri = _store(tmp_path, blank_db)
    key = _tiny_data_key()
    tracker = Tracker(uri)
    other = tracker.start_run({}, tags={"sv_role": "invocation", "sv_grid": "tiny", "sv_host": "another-host.invalid",
                                        "sv_pid": "4242"}, run_name="grid-tiny")
    orphan = tracker.start_run({}, tags={"task_key": key}, parent_run_id=other.run_id)
    n_runs = len(tracker.find_runs({}, status=None))

    code, out, err = _cli(capsys, *_tiny_run(uri, tiny_data))
    assert code == 2 and err.strip().splitlines()[-1] == (
        f"sv-bench: error: grid tiny is already being run by another-host.invalid pid 4242 (parent run "
        f"{other.run_id}); wait for it, or pass --reclaim if that process is gone"), err
    assert len(tracker.find_runs({}, status=None)) == n_runs  # refused before anything was written
    assert "running  " + key in _cli(capsys, "tasks", "--grid", "tiny", "--tracking-uri", uri)[1]

    code, out, err = _cli(capsys, *_tiny_run(uri, tiny_data, "--reclaim"))
    assert code == 0, err
    assert "marked 2 stale run(s) of a killed invocation FAILED" in out
    for run_id in (other.run_id, orphan.run_id):
        rec = tracker.get_run(run_id)
        assert rec.status == "FAILED" and rec.tags["failure_reason"] == STALE_REASON
    assert sorted(r.status for r in _task_runs(uri, key)) == ["FAILED", "FINISHED"]  # rerun, once
    code, out, err = _cli(capsys, *_tiny_run(uri, tiny_data))  # the grid is free again: nothing to do
    assert code == 0 and "1 done" in out, err


# ---------------------------------------------------------------- Ray --address
class _Ref:
    """An object ref: hashable, holding its task's result."""

    def __init__(self, value):
        self.value = value


class FakeRay(types.ModuleType):
    """Enough of the ``ray`` module for RayExecutor: records ``init``/``shutdown`` and each task's options, and runs
    the tasks here, at once."""

    def __init__(self):
        super().__init__("ray")
        self.inits, self.options, self.shutdowns, self._on = [], [], 0, False

    def is_initialized(self):
        return self._on

    def init(self, **kwargs):
        self.inits.append(kwargs)
        self._on = True

    def shutdown(self):
        self.shutdowns += 1
        self._on = False

    def remote(self, **_):
        fake = self

        class Remote:
            def __init__(self, fn):
                self.fn = fn

            def options(self, **opts):
                fake.options.append(opts)
                return types.SimpleNamespace(remote=lambda *args: _Ref(self.fn(*args)))

        return Remote

    def wait(self, refs, num_returns=1):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        return ref.value

    def cancel(self, ref, force=False):
        pass


@pytest.mark.timeout(180)
def test_ray_executor_joins_a_cluster_with_address_else_starts_and_stops_a_local_one(
        tmp_path, capsys, monkeypatch, blank_db, tiny_data):
    """README, *Ray*: "`sv-bench run --executor ray [--address ADDR]` ... each task declares `num_cpus = --threads`
    and `num_gpus = 1` on cuda. Without `--address` it starts a local instance (`ray.init(num_cpus=--workers or
    all cores)`, no dashboard) and stops it at the end; with one (`auto`, `host:6379`, `ray://host:10001`) it
    joins that cluster."

    (tests/bench/executors/test_ray.py runs a real local instance, not through the CLI and not --address.)"""
    from sv_bench.executors.base import make_executor
    from sv_bench.outcomes import Outcome
    from sv_bench.tasks import Task

    key = _tiny_data_key()
    cases = [("ray://head.invalid:10001", []), ("auto", []), (None, ["--workers", "3"]), (None, [])]
    for i, (address, extra) in enumerate(cases):
        fake = FakeRay()
        monkeypatch.setitem(sys.modules, "ray", fake)
        uri = _store(tmp_path / str(i), blank_db)
        argv = [a for a in _tiny_run(uri, tiny_data) if a not in ("--workers", "1")]
        argv += ["--executor", "ray", *(["--address", address] if address else []), *extra]
        code, out, err = _cli(capsys, *argv)
        assert code == 0 and "1 finished" in out, err
        assert [r.status for r in _task_runs(uri, key)] == ["FINISHED"]
        (init,) = fake.inits
        if address:  # joins the cluster: no local resources, no local instance
            assert init["address"] == address and "num_cpus" not in init
        else:
            assert "address" not in init and init["include_dashboard"] is False
            assert init["num_cpus"] == (3 if extra else os.cpu_count())
        assert fake.options == [{"name": fake.options[0]["name"], "num_cpus": 1, "num_gpus": 0.0}]  # --threads 1
        assert fake.shutdowns == 1 and not fake.is_initialized()  # stopped (or left) at the end

    # On cuda every task asks for one GPU, and for --threads CPUs.
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    task = Task("baseline", target="kuka", datasize=1, epochs=1)
    ex = make_executor("ray", device="cuda", threads=3, address="auto")
    out = ex.run([task], lambda t, deps: Outcome(t.key, "finished"))
    ex.close()
    assert out[task.key].status == "finished"
    assert fake.options[0]["num_cpus"] == 3 and fake.options[0]["num_gpus"] == 1.0


# ---------------------------------------------------------------- grids, compare-tuned, analyze --fixed
def test_grids_lists_the_named_grids(capsys):
    """README, *Grids*: "`sv-bench grids` # full (the paper), smoke (CPU, minutes), tiny (tests)"."""
    code, out, _ = _cli(capsys, "grids")
    assert code == 0
    lines = out.splitlines()
    first = {line.split()[0]: line for line in lines if line and not line.startswith(" ")}
    assert {"full", "smoke", "tiny"} <= set(first)
    assert "the paper" in first["full"] and "CPU" in first["smoke"] and "unit-test" in first["tiny"]
    detail = {name: lines[lines.index(line) + 1] for name, line in first.items()}
    # "MT-Nets for every 2- and 3-robot source set of the four arms x SL 1..3 (30); ... baselines of every robot
    # at 100, 1k, 100k"
    assert "30 MT-Nets, 12 baselines" in detail["full"] and "100 epochs" in detail["full"]


def test_smoke_grid_size_matches_its_committed_report():
    """README, *Grids*: "`smoke`: ... the whole grid (113 tasks), data and report included, runs in about 3 minutes
    on 2 CPU cores."

    NOT what the code does: the smoke grid has references, so it is 173 tasks (113 without the 60 reference
    tasks); reports/smoke/README.md says "173 tasks: 173 finished". This test pins the real figure to the
    committed report (the README sentence needs fixing, see the [tests] issue)."""
    from collections import Counter

    grid = get("smoke")
    readme = (ROOT / "reports" / "smoke" / "README.md").read_text()
    selection = {2: (2, 2), 3: (2, 2)}  # any selection: stage 2 has one transfer per (set, target, size)
    tasks = [*grid.stage1(1, "x"), *grid.stage2(selection, 1, "x")]
    kinds = Counter(t.kind for t in tasks)
    assert f"{len(tasks)} tasks: {len(tasks)} finished" in readme
    assert len(tasks) == 173 and kinds["reference"] == 60 and len(tasks) - kinds["reference"] == 113


def test_compare_tuned_cli_writes_the_committed_comparison(tmp_path, monkeypatch, capsys):
    """README, *Tuned baselines in a grid*: "`sv-bench compare-tuned UNTUNED TUNED`
    (`sv_bench.reports.tuned.compare_grid`) puts the two reports' Table III and IV rows side by side and says
    whether the transfer gain survives; `reports/tuned_vs_untuned/grid/` is that for the smoke grid at n = 100"
    (and its default `--out` is that folder: `sv-bench compare-tuned reports/smoke reports/smoke-tuned --out
    reports/tuned_vs_untuned/grid`)."""
    from tests.e2e.test_report_regression import assert_recomputed

    monkeypatch.chdir(tmp_path)
    code, out, err = _cli(capsys, "compare-tuned", COMPARISON / "untuned", COMPARISON / "tuned")
    assert code == 0, err
    folder = Path("reports/tuned_vs_untuned/grid")
    assert out.strip() == str(folder / "README.md") and (tmp_path / folder / "README.md").is_file()
    for name in ("table3.csv", "table4.csv", "occurrences.csv", "baselines.csv"):
        assert_recomputed(name, (COMPARISON / name).read_text(), (tmp_path / folder / name).read_text(), "cli")
    t4 = pd.read_csv(tmp_path / folder / "table4.csv", dtype=str, keep_default_na=False)
    assert {"untuned", "tuned"} <= set(t4.columns) and set(t4["datasize"]) >= {"100"}
    assert "surviv" in (tmp_path / folder / "README.md").read_text()


@pytest.mark.timeout(180)
def test_analyze_fixed_zero_clips_and_midpoint_centres_the_other_joints(tmp_path, capsys, blank_db):
    """README, *Network analysis*: "`sv-bench analyze ... [--fixed zero|midpoint]`" and "each joint is swept over
    its sampling range in 200 increments, the other joints at 0 (clipped into the range)"; `--fixed midpoint`
    (cli help): "where the other joints stay during a sweep: 0 clipped into the range (default) or the midpoint".

    (tests/bench/reports/test_analysis.py checks ``fixed_configuration`` itself and that a --true-sv file of the
    other rule is refused; here the option goes through the CLI to the pairs the engine sweeps.)"""
    grid = get("tiny")
    uri = _store(tmp_path, blank_db)
    ranges = TABLE_I.copy()
    ranges[2] = [0.2, 1.0]  # a sampling range without 0: "zero" clips it to 0.2
    meta_dir = tmp_path / "ds"
    meta_dir.mkdir()
    (meta_dir / "meta.json").write_text(json.dumps({  # "format": else read_meta refuses it and the grid's ranges
        "format": 1, "config": {"h": 0.05, "step_fraction": 0.5, "robots": list(grid.robots)},  # are used instead
        "sampling_ranges_rad": ranges.tolist(), "approximate_robots": list(grid.robots), "content_hash": "abc"}))
    Tracker(uri).start_run({"kind": "data"}, tags={"task_key": _tiny_data_key(), "dataset_path": str(meta_dir),
                                                   "dataset_hash": "abc"}).end()
    expected = {"zero": np.clip(0.0, ranges[:, 0], ranges[:, 1]), "midpoint": ranges.mean(axis=1)}
    assert expected["zero"][2] == 0.2 and not np.allclose(expected["zero"], expected["midpoint"])
    for rule, base in expected.items():
        npz = tmp_path / f"{rule}.npz"
        rule_args = [] if rule == "zero" else ["--fixed", rule]  # zero is the default
        code, _, err = _cli(capsys, "analyze", "--grid", "tiny", "--tracking-uri", uri, "--increments", "2",
                            "--engine-only", "--true-sv", npz, *rule_args)
        assert code == 0, err
        with np.load(npz) as f:
            pairs = f["pairs"]
        assert pairs.shape == (7 * 2, 14)
        for j in range(7):
            rows = pairs[2 * j: 2 * j + 2]
            others = [k for k in range(7) if k != j]
            assert np.allclose(rows[:, others], base[others]) and np.allclose(rows[:, [7 + k for k in others]],
                                                                              base[others]), (rule, j)
            assert np.allclose([rows[0, j], rows[-1, 7 + j]], ranges[j])  # joint j sweeps its whole range


# ---------------------------------------------------------------- python -m sv_bench
def test_python_dash_m_sv_bench_is_the_cli():
    """README, *CLI*: "`sv-bench` (also `python -m sv_bench`)" and "`sv-bench --version` prints the version"."""
    proc = subprocess.run([sys.executable, "-m", "sv_bench", "--version"], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == f"sv-bench {__version__}", proc.stderr


def test_help_version_and_argument_errors_need_no_torch():
    """`sv-bench --version`, `--help` and a refused argument answer without importing torch, pandas or mlflow
    (they took 5 s of imports on 2 cores when the parser read sv.train.PRECISIONS)."""
    code = ("import sys\nfrom sv_bench.cli import main\n"
            "codes = [main(['--version']), main(['run', '--help']), main(['run', '--grid', 'tiny', '--workers', '0'])]\n"
            "print(codes, sorted(m for m in ('torch', 'pandas', 'mlflow', 'warp') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip().splitlines()[-1] == "[0, 0, 2] []", proc.stdout + proc.stderr
