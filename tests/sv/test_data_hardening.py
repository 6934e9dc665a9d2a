"""Bad input to `sv-bench data`, as a tester would try it (the hardening issue), one test per case.

Refusals: exit 2, one ``sv-bench: error: ...`` line (informational ``sv-bench: ...`` lines may precede
it), no traceback, no dataset folder. Legal input that degrades the data: exit 0, each problem printed
once as ``sv-bench: warning: ...`` and kept in meta.json's ``notes``.
"""

import json
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from sv_bench.cli import main
from sv.datasets import load
from sv.errors import ConfigError, DatasetError
from sv.robots.urdf import forward_kinematics, load_robot
from tests.conftest import refused, write_urdf

BOX = '<box size="0.05 0.05 0.2"/>'
AXES = ["0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0", "0 0 1", "0 1 0"]


def _argv(tmp_path, *extra, robots="kuka", h=0.05):
    # The built-in arms, whatever $SV_BENCH_ROBOTS_DIR says: the figures below are theirs.
    return ["data", "--robots", robots, "--train", 3, "--eval", 2, "--h", h, "--data-dir", tmp_path / "d",
            "--robots-dir", "builtin", "--device", "cpu", "--quiet", *extra]


def _warned(capsys, argv, match):
    """Exit 0; the warning matching ``match`` printed exactly once and kept in meta.json's notes."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert code == 0, lines
    hits = [l for l in lines if l.startswith("sv-bench: warning: ") and re.search(match, l)]
    assert len(hits) == 1, lines
    folder = Path(out.out.strip())
    notes = json.loads((folder / "meta.json").read_text())["notes"]
    assert hits[0][len("sv-bench: warning: "):] in notes, notes
    return folder, hits[0]


def _chain(tmp_path, name="arm.urdf", n=7, **changes):
    """A 7-joint test arm; ``changes`` maps a link index (1-based) to fields of its spec."""
    specs = [{"geometry": BOX, "xyz": "0 0 0.1", "axis": AXES[i]} for i in range(n)]
    for i, fields in changes.items():
        specs[int(i) - 1].update(fields)
    return write_urdf(tmp_path / name, specs)


# ------------------------------------------------------------------ sizes: counts, seed, memory
def test_absurd_pair_count_is_refused_before_any_allocation(tmp_path, capsys):
    argv = _argv(tmp_path)
    argv[argv.index("--train") + 1] = "99999999999999999999"
    refused(capsys, argv, r"--train must be a positive integer of at most 100,000,000 pairs, got 99999999999999999999",
             [tmp_path / "d"])


def test_pairs_beyond_the_memory_limit_are_refused_with_the_figures(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SV_BENCH_MAX_MEMORY_GB", "0.5")
    argv = _argv(tmp_path)
    argv[argv.index("--train") + 1] = "20000000"
    refused(capsys, argv, r"needs about [\d.]+ GiB of memory, above the limit of 512\.0 MiB \(\$SV_BENCH_MAX_MEMORY_GB\)"
                           r"; the largest part is the dataset tables \(20,000,002 rows", [tmp_path / "d"])


def test_bad_memory_limit_setting(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SV_BENCH_MAX_MEMORY_GB", "lots")
    refused(capsys, _argv(tmp_path), r"\$SV_BENCH_MAX_MEMORY_GB .* must be a positive number of GB, got 'lots'",
             [tmp_path / "d"])


@pytest.mark.parametrize("seed", ["-1", str(2**64)])
def test_seed_out_of_range(tmp_path, capsys, seed):
    refused(capsys, _argv(tmp_path, "--seed", seed), rf"--seed must be an integer from 0 to 2\*\*63 - 1, got {seed}",
             [tmp_path / "d"])


def test_tiny_h_is_refused_with_the_memory_it_would_need(tmp_path, capsys):
    msg = refused(capsys, _argv(tmp_path, h="1e-5"), r"needs about [\d.]+ PiB of memory, above the limit of", [tmp_path / "d"])
    assert "kuka link" in msg and "use a larger --h" in msg


def test_huge_mesh_scale_is_refused_naming_the_link(tmp_path, capsys):
    import trimesh

    trimesh.creation.box((0.1, 0.1, 0.1)).export(tmp_path / "box.stl")
    arm = _chain(tmp_path, **{"3": {"geometry": '<mesh filename="box.stl" scale="1000 1000 1000"/>'}})
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"),
             r"needs about [\d.]+ TiB of memory, .*voxelising arm link l3 \(\d+x\d+x\d+ voxels", [tmp_path / "d"])


@pytest.mark.parametrize("kind", ["box", "mesh"])
def test_voxelising_memory_is_known_before_it_is_allocated(tmp_path, kind):
    # The estimate the refusals use bounds what voxelize_link then allocates, within a factor 1.5.
    import tracemalloc

    import trimesh

    from sv.robots.solids import link_shape, voxelize_link
    from sv.robots.urdf import Geometry, MovingLink

    if kind == "mesh":
        trimesh.creation.cylinder(radius=0.05, height=0.2).export(tmp_path / "c.stl")
        geom = Geometry("mesh", np.eye(4), (), tmp_path / "c.stl")
    else:
        geom = Geometry("box", np.eye(4), (0.1, 0.05, 0.2))
    link = MovingLink("body", 0, np.eye(4), (geom,))
    estimate = link_shape(link).voxelize_bytes(0.004)
    tracemalloc.start()
    voxelize_link(link, 0.004)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak <= estimate <= 1.5 * peak, (peak, estimate)


# ------------------------------------------------------------------ coarse h
@pytest.mark.parametrize("h", ["0.3", "0.5", "1", "10"])
def test_h_too_coarse_for_any_voxel_is_refused(tmp_path, capsys, h):
    refused(capsys, _argv(tmp_path, h=h), rf"voxel size h = {h} m is too coarse for robot kuka: none of its moving "
                                           r"links contains a voxel centre", [tmp_path / "d"])


def test_links_lost_at_coarse_h_are_warned_and_noted(tmp_path, capsys):
    folder, _ = _warned(capsys, _argv(tmp_path, h=0.2), r"kuka: at h = 0.2 m no voxel centre falls inside links "
                                                        r"iiwa_link_6 \(0.132 m thick\), iiwa_link_7")
    notes = json.loads((folder / "meta.json").read_text())["notes"]
    assert any("iiwa_link_6 (0.132 m thick)" in n and "left out of every swept volume" in n for n in notes)


def test_link_thinner_than_half_h_is_warned():
    # A link thinner than h / 2 that still holds a voxel centre (the rule; where a centre lands depends on the pose
    # of the link in its grid, so the rule is checked on the function itself).
    from types import SimpleNamespace as NS

    from sv.datasets.generate import link_warnings

    shapes = {"arm": {"l6": NS(name="l6", thickness=0.04), "l7": NS(name="l7", thickness=0.02)}}
    out = link_warnings({"arm": NS(vanished=())}, shapes, 0.05)
    assert out == ["arm: link l7 (0.02 m thick) is thinner than half the voxel size h = 0.05 m: may vanish at some "
                   "poses or be mis-measured; use a smaller --h, or --estimator fraction --step-fraction 0.4 "
                   "--link-division 8"]
    assert link_warnings({"arm": NS(vanished=())}, shapes, 0.03) == []


def test_default_datasets_say_nothing(tmp_path, capsys):
    # No warning where nothing is wrong: meta.json has no notes, as before this check existed.
    assert main([str(a) for a in _argv(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.err
    assert "notes" not in json.loads((Path(out.out.strip()) / "meta.json").read_text())


# ------------------------------------------------------------------ robots
def test_two_robots_with_one_name_are_refused(tmp_path, capsys):
    arm = _chain(tmp_path)
    refused(capsys, _argv(tmp_path, robots=f"kuka={arm}:base:l7,kuka"),
             r"--robots: 'kuka=.*arm\.urdf:base:l7' and 'kuka' are both named 'kuka' \(one sv_kuka column\)", [tmp_path / "d"])
    other = tmp_path / "other"
    other.mkdir()
    twin = _chain(other)
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7,{twin}:base:l7"), r"are both named 'arm'", [tmp_path / "d"])


def _mimic_arm(tmp_path, source="j4", multiplier="-0.5", offset="0.2"):
    arm = _chain(tmp_path, "mimic.urdf", n=8)
    joint = '<joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>'
    arm.write_text(arm.read_text().replace(
        joint, f'{joint}<mimic joint="{source}" multiplier="{multiplier}" offset="{offset}"/>'))
    return arm


def test_mimic_joint_follows_its_joint(tmp_path):
    import yourdfpy

    robot = load_robot(_mimic_arm(tmp_path), "base", "l8")
    assert robot.dof == 7 and "j5" not in robot.joint_names and len(robot.joints) == 8
    q = np.random.default_rng(0).uniform(-1, 1, size=(5, 7))
    urdf = yourdfpy.URDF.load(str(robot.urdf), load_meshes=False, build_scene_graph=True)
    want = []
    for cfg in q:
        urdf.update_cfg(dict(zip(robot.joint_names, cfg)))  # yourdfpy applies the mimic itself
        want.append([urdf.get_transform(l.name, "base")[:3, 3] for l in robot.links])
    np.testing.assert_allclose(forward_kinematics(robot, q)[..., :3, 3], np.array(want), atol=1e-9)
    from sv.sweep import SweepConfig, SweptVolumeEngine

    engine = SweptVolumeEngine(robot, SweepConfig(h=0.05, device="cpu"))
    np.testing.assert_allclose(engine.link_poses(q)[..., :3], np.array(want), atol=1e-6)
    assert robot.describe()["mimic_joints"] == {"j5": {"joint": "j4", "multiplier": -0.5, "offset": 0.2}}


def test_mimic_joint_is_not_sampled_in_a_dataset(tmp_path, capsys):
    arm = _mimic_arm(tmp_path)
    assert main([str(a) for a in _argv(tmp_path, robots=f"{arm}:base:l8")]) == 0
    ds = load(capsys.readouterr().out.strip())
    assert ds.meta["robot_info"]["mimic"]["joints"] == ["j1", "j2", "j3", "j4", "j6", "j7", "j8"]
    assert (ds.labels("train", "mimic") > 0).all()


def test_mimic_of_a_joint_off_the_chain_is_refused(tmp_path, capsys):
    arm = _mimic_arm(tmp_path, source="gripper_finger")
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l8"),
             r"joint 'j5' mimics 'gripper_finger', which is not a revolute joint of the chain base->l8", [tmp_path / "d"])


def test_moving_link_without_geometry_is_warned(tmp_path, capsys):
    arm = _chain(tmp_path, **{"3": {"geometry": None}})
    _warned(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"),
            r"arm: moving link l3 has no visual geometry and adds nothing to its swept volumes")


def test_zero_width_joint_range_is_warned(tmp_path, capsys):
    arm = _chain(tmp_path, **{"4": {"lower": 0, "upper": 0}})
    folder, _ = _warned(capsys, _argv(tmp_path, robots=f"{arm}:base:l7,kuka"),
                        r"J3 is fixed at 0.000 deg for every robot of the dataset \(arm: j4 has limits \[0.000, 0.000\] deg\)")
    ds = load(folder)
    assert (ds.inputs("train")[:, [3, 10]] == 0).all()


def test_joint_ranges_that_do_not_overlap_are_refused(tmp_path, capsys):
    a = _chain(tmp_path, "a.urdf", **{"1": {"lower": 0.5, "upper": 1.0}})
    b = _chain(tmp_path, "b.urdf", **{"1": {"lower": -1.0, "upper": -0.5}})
    refused(capsys, _argv(tmp_path, robots=f"{a}:base:l7,{b}:base:l7"),
             r"J0: the robots' joint limits do not overlap \(a: j1 .*; b: j1 .*\)", [tmp_path / "d"])


def test_duplicate_link_name(tmp_path, capsys):
    arm = _chain(tmp_path)
    arm.write_text(arm.read_text().replace('<link name="l5">', '<link name="l3">', 1))
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"), r"arm\.urdf: duplicate link name 'l3'", [tmp_path / "d"])


# ------------------------------------------------------------------ paths and devices
def test_out_is_a_file(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    refused(capsys, _argv(tmp_path, "--out", blocker), r"--out .*file: cannot create folder .*: a file is in the way")
    assert blocker.read_text() == "x"
    refused(capsys, _argv(tmp_path, "--out", blocker / "ds"), r"--out .*ds: cannot create folder .*file is a file")


def test_data_dir_and_cache_not_writable(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    argv = _argv(tmp_path)
    argv[argv.index("--data-dir") + 1] = blocker / "data"
    refused(capsys, argv, r"dataset folder .*: cannot create folder .*file is a file")
    monkeypatch.setenv("SV_BENCH_CACHE_DIR", str(blocker / "cache"))
    refused(capsys, _argv(tmp_path), r"cache folder .*: cannot create folder .*file is a file", [tmp_path / "d"])


def test_dataset_naming_a_file(tmp_path, capsys):
    from sv.datasets.generate import DataConfig, pinned

    file = tmp_path / "train.parquet"
    file.write_bytes(b"PAR1")
    refused(capsys, ["train", "baseline", "--robot", "kuka", "--dataset", file, "--epochs", 1, "--device", "cpu"],
             r"dataset .*train\.parquet is a file, not a dataset folder")
    with pytest.raises(DatasetError, match="is a file, not a dataset folder"):
        pinned(DataConfig(), file)


@pytest.mark.parametrize("device", ["cuda:x", "gpu0"])
def test_malformed_device(tmp_path, capsys, device):
    refused(capsys, _argv(tmp_path, "--device", device), rf"--device must be cpu, cuda or cuda:N, got '{device}'",
             [tmp_path / "d"])


def test_no_cuda_driver_notice_with_device_cpu(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sv_bench.cli", *map(str, _argv(tmp_path, h=0.3))],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "CUDA driver" not in proc.stdout + proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("sv-bench: error: voxel size h = 0.3 m is too coarse")


def test_config_types_and_ranges():
    from sv.datasets.generate import DataConfig

    for kw, match in ((dict(n_train=True), "--train must be a positive integer"),
                      (dict(n_eval=2.5), "--eval must be a positive integer"),
                      (dict(seed="0"), "--seed must be an integer"),
                      (dict(h=True), "voxel size h must be a positive number"),
                      (dict(step_fraction="half"), "step_fraction must be in"),
                      (dict(geometry="mesh"), "--geometry must be one of visual, collision"),
                      (dict(robots=("kuka", "")), "--robots: each robot must be")):
        with pytest.raises(ConfigError, match=match):
            DataConfig(**kw)
    assert DataConfig(n_train=np.int64(5)).n_train == 5 and type(DataConfig(n_train=np.int64(5)).n_train) is int


# ------------------------------------------------------------------ one --out, two runs; progress
def test_two_runs_on_one_out_leave_only_the_dataset(tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "sv_bench.cli", *map(str, _argv(tmp_path, "--out", out, robots="kuka,wam"))]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    assert sorted(p.name for p in out.iterdir()) == ["eval.parquet", "meta.json", "train.parquet"]
    load(out)


def test_parts_of_another_configuration_are_not_reused(tmp_path, monkeypatch):
    import sv.datasets.generate as gen

    out = tmp_path / "ds"
    real = gen.SweptVolumeEngine.volumes
    calls = []

    def crash_after_first(self, pairs, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, pairs, **kw)

    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", crash_after_first)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(gen.DataConfig(robots=("kuka",), n_train=3, n_eval=2, h=0.05), out=out, device="cpu", progress=False,
                     robots_dir="builtin")
    assert len(list((out / ".parts").rglob("*.npy"))) == 1
    calls.clear()
    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", lambda self, pairs, **kw: calls.append(1) or real(self, pairs, **kw))
    gen.generate(gen.DataConfig(robots=("kuka",), n_train=3, n_eval=2, h=0.06), out=out, device="cpu", progress=False,
                     robots_dir="builtin")
    assert len(calls) == 2  # both parts computed at h = 0.06, none taken from the h = 0.05 run
    assert sorted(p.name for p in out.iterdir()) == ["eval.parquet", "meta.json", "train.parquet"]


def test_second_writer_waits_for_the_first(tmp_path, capsys):
    import sv.datasets.generate as gen

    out = tmp_path / "ds"
    out.mkdir()
    cfg = gen.DataConfig(robots=("kuka",), n_train=3, n_eval=2, h=0.05)
    holding, release = threading.Event(), threading.Event()

    def first():
        with gen._exclusive(out):
            holding.set()
            release.wait(60)

    t = threading.Thread(target=first)
    t.start()
    holding.wait(60)
    threading.Timer(2.0, release.set).start()
    assert gen.generate(cfg, out=out, device="cpu", progress=False,
                     robots_dir="builtin") == out
    t.join()
    assert "another sv-bench data is writing it; waiting" in capsys.readouterr().err


def test_long_chunks_report_time_steps(tmp_path, capsys, monkeypatch):
    import sv.sweep as sweep
    from sv.datasets.generate import DataConfig, generate
    from sv.robots.catalogue import resolve
    from sv.robots.limits import TABLE_I
    from sv.trajectories import sample_pairs

    robot = resolve("kuka", robots_dir="builtin")
    pairs = sample_pairs(2, TABLE_I, 0)
    whole = sweep.SweptVolumeEngine(robot, sweep.SweepConfig(h=0.05, device="cpu")).volumes(pairs)
    monkeypatch.setitem(sweep.LAUNCH_WORK, "cpu", 1e5)  # a few dozen steps a launch
    engine = sweep.SweptVolumeEngine(robot, sweep.SweepConfig(h=0.05, device="cpu"))
    seen = []
    np.testing.assert_array_equal(engine.volumes(pairs, step_progress=lambda d, t: seen.append((d, t))), whole)
    assert len(seen) > 3 and seen[-1][0] == seen[-1][1] and [d for d, _ in seen] == sorted(d for d, _ in seen)
    generate(DataConfig(robots=("kuka",), n_train=1, n_eval=1, h=0.05), data_dir=tmp_path / "d", device="cpu",
             robots_dir="builtin")
    assert re.search(r"kuka/train, time steps \d+%", capsys.readouterr().err)
