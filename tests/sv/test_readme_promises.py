"""README promises of the library (``sv``) that had no test of their own (the [tests] issue).

Each test quotes, in its docstring, the README sentence it guards. The CLI side of the same
promises is in tests/bench/test_readme_promises.py.
"""

from __future__ import annotations

import re
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sv import settings
from sv.robots.catalogue import BUILTIN_DIR, CATALOGUE, resolve
from sv.robots.limits import TABLE_I
from sv.trajectories import BLOCK, sample_pairs
from tests.conftest import write_urdf


# ---------------------------------------------------------------- sampling
@pytest.mark.parametrize("narrowed", [False, True], ids=["table-i", "narrowed"])
def test_pairs_are_drawn_uniformly_in_the_sampling_ranges(narrowed):
    """README, *Sampling ranges*: "Pairs are drawn uniformly in the paper's Table I common joint limits".

    The existing test (tests/sv/test_trajectories.py) checks only that pairs stay inside the ranges and
    are prefix-stable; this one checks the distribution: every one of the 14 columns, over several
    1,000-pair blocks, is uniform on its range (Kolmogorov-Smirnov), fills it, and c1 and c2 are
    independent draws."""
    ranges = TABLE_I.copy()
    if narrowed:  # a range narrowed to a robot's limits (as --ranges common does for the CAD WAM)
        ranges[3] = [0.2, 1.1]
    n = 8 * BLOCK
    pairs = sample_pairs(n, ranges, seed=11)
    lo, hi = np.tile(ranges[:, 0], 2), np.tile(ranges[:, 1], 2)
    for col in range(14):
        x = pairs[:, col]
        width = hi[col] - lo[col]
        p = stats.kstest(x, stats.uniform(loc=lo[col], scale=width).cdf).pvalue
        assert p > 1e-3, f"column {col}: not uniform on [{lo[col]:.3f}, {hi[col]:.3f}] (KS p = {p:.2g})"
        assert x.min() - lo[col] < 0.005 * width and hi[col] - x.max() < 0.005 * width, col
        # each tenth of the range holds about a tenth of the pairs (binomial sd ~ 0.3 % of n)
        counts = np.histogram(x, bins=10, range=(lo[col], hi[col]))[0]
        assert np.all(np.abs(counts / n - 0.1) < 0.015), (col, counts)
    r = np.corrcoef(pairs[:, :7].T, pairs[:, 7:].T)[:7, 7:]
    assert np.abs(r).max() < 0.05  # c2 is not drawn near c1: both ends are independent uniform draws


# ---------------------------------------------------------------- --geometry
def _two_geometry_arm(path: Path) -> Path:
    """A 7-joint arm whose collision boxes (0.1 x 0.1 x 0.2) are fatter than its visual ones (0.05 x 0.05 x 0.2)."""
    write_urdf(path, [{"geometry": '<box size="0.05 0.05 0.2"/>', "xyz": "0 0 0.1"}] * 7)
    text = re.sub(r'(<collision>.*?)<box size="0.05 0.05 0.2"/>', r'\1<box size="0.1 0.1 0.2"/>', path.read_text())
    path.write_text(text)
    return path


def test_geometry_option_picks_the_urdf_element_default_visual(tmp_path):
    """README, *Robots*: "`--geometry visual|collision` picks the URDF geometry (default visual)."

    (The existing test, tests/sv/test_robots.py::test_cad_collision_geometry_is_selectable, needs the CAD
    arms and skips without them; this one runs everywhere.)"""
    arm = _two_geometry_arm(tmp_path / "arm.urdf")
    spec = f"{arm}:base:l7"
    default = resolve(spec)
    visual = resolve(spec, geometry="visual")
    collision = resolve(spec, geometry="collision")
    sizes = lambda robot: {g.size for link in robot.links for g in link.geometry}
    assert sizes(default) == sizes(visual) == {(0.05, 0.05, 0.2)}
    assert sizes(collision) == {(0.1, 0.1, 0.2)}
    assert (default.geometry_source, collision.geometry_source) == ("visual", "collision")
    assert collision.describe()["geometry"] == "collision"  # what a dataset's robot_info records
    # The catalogue's names take it too (built-in arms: visual and collision are the same primitives).
    assert resolve("kuka", robots_dir="builtin", geometry="collision").geometry_source == "collision"


# ---------------------------------------------------------------- robots folder precedence
def _cad_like_folder(root: Path) -> Path:
    """A robots folder laid out as the CAD one (``kuka_iiwa14/kuka_iiwa14.urdf`` ...), holding copies of the
    built-in URDFs: what resolves from it is not flagged approximate, and its path tells which folder won."""
    for name, entry in CATALOGUE.items():
        (root / entry.folder).mkdir(parents=True)
        shutil.copy(BUILTIN_DIR / f"{name}.urdf", root / entry.folder / entry.urdf)
    return root


def test_robots_folder_precedence_flag_env_toml_then_builtin(tmp_path, monkeypatch):
    """README, *Robots*: "`kuka` (LBR iiwa 14 R820), `baxter` (left arm), `sawyer` and `wam` resolve to the CAD
    URDFs in a robots folder given by `--robots-dir`, `$SV_BENCH_ROBOTS_DIR` or `robots_dir` under `[sv-bench]`
    in `./sv-bench.toml`. With no folder (or `--robots-dir builtin`) they resolve to **built-in
    approximations**" (and sv/settings.py: explicit argument > environment > sv-bench.toml > default)."""
    flag, env, toml = (_cad_like_folder(tmp_path / n) for n in ("flag", "env", "toml"))
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    monkeypatch.delenv(settings.ENV_ROBOTS_DIR, raising=False)

    def used(explicit=None) -> str:
        robot = resolve("kuka", robots_dir=explicit)
        if robot.approximate:
            assert robot.urdf.parent == BUILTIN_DIR
            return "builtin"
        return robot.urdf.parent.parent.name  # <folder>/kuka_iiwa14/kuka_iiwa14.urdf

    assert settings.robots_dir() is None and used() == "builtin"  # nothing configured
    (cwd / "sv-bench.toml").write_text(f'[sv-bench]\nrobots_dir = "{toml}"\n')
    assert settings.robots_dir() == toml and used() == "toml"
    monkeypatch.setenv(settings.ENV_ROBOTS_DIR, str(env))
    assert used() == "env"  # the environment beats the file
    assert used(flag) == "flag" and used(str(flag)) == "flag"  # the flag beats both
    assert used("builtin") == "builtin"  # --robots-dir builtin beats a configured folder
    monkeypatch.setenv(settings.ENV_ROBOTS_DIR, "builtin")
    assert used() == "builtin"  # ... and so does $SV_BENCH_ROBOTS_DIR=builtin over the file
    monkeypatch.delenv(settings.ENV_ROBOTS_DIR)
    (cwd / "sv-bench.toml").write_text('[sv-bench]\nrobots_dir = "builtin"\n')
    assert used() == "builtin"


def test_package_path_and_default_store_settings(tmp_path, monkeypatch):
    """README, *URDF features*: "`--package-path DIR` (repeatable), `$SV_BENCH_PACKAGE_PATH` (`:`-separated) or
    `package_path = [...]` in sv-bench.toml"; README, *MLflow*: "The default store is `./mlflow.db` (set
    `--tracking-uri` or `$SV_BENCH_TRACKING_URI`)"."""
    a, b, c = (tmp_path / n for n in ("a", "b", "c"))
    for p in (a, b, c):
        p.mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(settings.ENV_PACKAGE_PATH, raising=False)
    monkeypatch.delenv(settings.ENV_TRACKING_URI, raising=False)
    assert settings.package_path() == ()
    assert settings.tracking_uri() == "sqlite:///mlflow.db"
    (tmp_path / "sv-bench.toml").write_text(f'[sv-bench]\npackage_path = ["{a}", "{b}"]\n'
                                            f'tracking_uri = "sqlite:///{tmp_path}/toml.db"\n')
    assert settings.package_path() == (a, b)
    assert settings.tracking_uri() == f"sqlite:///{tmp_path}/toml.db"
    monkeypatch.setenv(settings.ENV_PACKAGE_PATH, f"{c}:{a}")
    monkeypatch.setenv(settings.ENV_TRACKING_URI, f"sqlite:///{tmp_path}/env.db")
    assert settings.package_path() == (c, a)  # ':'-separated, in order, over the file
    assert settings.tracking_uri() == f"sqlite:///{tmp_path}/env.db"
    assert settings.package_path([str(b)]) == (b,)  # --package-path over both
    assert settings.tracking_uri("sqlite:///flag.db") == "sqlite:///flag.db"


# ---------------------------------------------------------------- Optuna heartbeat
@pytest.mark.timeout(180)
def test_a_killed_tuners_trial_is_failed_by_the_heartbeat_and_redone(tmp_path):
    """README, *Tuning*: "rerun the same command and it continues until `--trials` trials are complete or pruned
    (a killed tuner's trials are failed by Optuna's heartbeat and redone; ...)".

    A killed tuner leaves a RUNNING trial whose heartbeat has stopped, and its MLflow run RUNNING. The rerun
    fails that trial (state FAIL, not counted), closes its run FAILED, and runs a new trial in its place."""
    import optuna

    from sv.datasets.synthetic import make_synthetic
    from sv.tracking import Tracker
    from sv.tuning import GRACE_S, TUNE_EXPERIMENT_PREFIX, load_study, storage_for, tune

    make_synthetic(tmp_path / "ds", robots=("kuka",), n_train=60, n_eval=20)
    storage = f"sqlite:///{tmp_path}/tune.db"
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    kw = {"study_name": "s", "dataset": str(tmp_path / "ds"), "epochs": 2, "tracking_uri": uri, "threads": 1}
    tune("baseline", "kuka", 10, 1, storage, **kw)

    # The killed tuner: it had started trial 1 (heartbeat recorded, then stopped) and its MLflow run.
    study = optuna.load_study(study_name="s", storage=storage_for(storage))
    killed = study.ask()
    study._storage.record_heartbeat(killed._trial_id)
    tracker = Tracker(uri, TUNE_EXPERIMENT_PREFIX + "s")
    orphan = tracker.start_run({}, tags={"optuna_study": "s", "optuna_trial": str(killed.number)})
    with sqlite3.connect(tmp_path / "tune.db") as con:  # its last beat was longer ago than the grace period
        con.execute("update trial_heartbeats set heartbeat = datetime('now', ?)", (f"-{GRACE_S + 60} seconds",))
    assert load_study("s", storage).trials[killed.number].state == optuna.trial.TrialState.RUNNING

    again = tune("baseline", "kuka", 10, 2, storage, **kw)  # the same command, 2 trials
    states = [t.state for t in again.trials]
    assert states[killed.number] == optuna.trial.TrialState.FAIL  # failed by the heartbeat ...
    done = [t for t in again.trials if t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)]
    assert len(done) == 2 and len(again.trials) == 3  # ... not counted, and redone by a new trial
    assert again.trials[-1].number > killed.number and again.trials[-1].state != optuna.trial.TrialState.RUNNING
    rec = tracker.get_run(orphan.run_id)
    assert rec.status == "FAILED" and rec.tags["failure_reason"] == "stale: tuner killed"
