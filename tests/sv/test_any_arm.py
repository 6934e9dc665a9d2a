"""Any 7-DOF arm (the "[robots] Any 7-DOF arm" issue): sampling ranges a user chooses, and the URDF features
users' files have (package:// meshes, mesh scale, joints with no limits). Each case works or is one line."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from sv.datasets import load
from sv.datasets.generate import DataConfig, pinned
from sv.robots.urdf import load_robot
from tests.conftest import refused
from tests.sv.test_data_hardening import _argv, _chain

ROOT = Path(__file__).resolve().parents[2]
DEG = math.radians
J4 = {"4": {"lower": DEG(-176), "upper": DEG(-4)}}  # a common arm's J4: outside Table I's [-2.865, 120] deg


def _ok(capsys, argv) -> Path:
    from sv_bench.cli import main

    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    assert code == 0, out.err
    return Path(out.out.strip())


def _ranges(tmp_path, text: str, name="ranges.toml") -> Path:
    (tmp_path / name).write_text(text)
    return tmp_path / name


# ------------------------------------------------------------------ the arm of the issue
def test_arm_outside_table_i_fails_in_one_line_naming_joint_robot_and_options(tmp_path, capsys):
    arm = _chain(tmp_path, **J4)
    refused(capsys, _argv(tmp_path, robots=f"myarm={arm}:base:l7"),
             r"^sv-bench: error: J3: Table I's range \[-2\.865, 120\] deg and myarm's limits do not overlap "
             r"\(myarm: j4 has limits \[-176\.000, -4\.000\] deg\); use --ranges urdf .* or --ranges FILE\.toml",
             [tmp_path / "d"])


def test_arm_works_with_its_own_urdf_limits(tmp_path, capsys):
    arm = _chain(tmp_path, **J4)
    ds = load(_ok(capsys, _argv(tmp_path, "--ranges", "urdf", robots=f"myarm={arm}:base:l7")))
    assert ds.meta["config"]["ranges"] == "urdf" and "joint_ranges_deg" not in ds.meta["config"]
    ranges = np.array(ds.meta["sampling_ranges_rad"])
    np.testing.assert_allclose(ranges, load_robot(arm, "base", "l7").limits)
    c = ds.inputs("train").astype(np.float64)
    assert (c[:, 3] >= DEG(-176) - 1e-6).all() and (c[:, 3] <= DEG(-4) + 1e-6).all()
    assert (ds.labels("train", "myarm") > 0).all()


def test_arm_works_beside_kuka_with_a_ranges_file(tmp_path, capsys):
    arm = _chain(tmp_path, **J4)
    robots = f"myarm={arm}:base:l7,kuka"
    a = _ok(capsys, _argv(tmp_path, "--ranges", _ranges(tmp_path, "J3 = [-110, -10]\n"), robots=robots))
    ds = load(a)
    assert ds.meta["config"]["ranges"] == "file" and ds.meta["config"]["joint_ranges_deg"] == [[3, -110.0, -10.0]]
    ranges = np.rad2deg(ds.meta["sampling_ranges_rad"])
    np.testing.assert_allclose(ranges[3], [-110, -10])
    np.testing.assert_allclose(ranges[0], [-170, 170])  # the others: the robots' limits intersected (kuka's J0)
    c = np.rad2deg(ds.inputs("train").astype(np.float64))
    assert ((c[:, [3, 10]] >= -110.001) & (c[:, [3, 10]] <= -9.999)).all()
    # The ranges are part of the identity: another file, another dataset (and content hash).
    b = _ok(capsys, _argv(tmp_path, "--ranges", _ranges(tmp_path, "J3 = [-100, -10]\n", "b.toml"), robots=robots))
    assert b != a and load(b).content_hash != ds.content_hash


def test_ranges_file_outside_a_robots_limits_is_refused(tmp_path, capsys):
    arm = _chain(tmp_path, **J4)
    refused(capsys, _argv(tmp_path, "--ranges", _ranges(tmp_path, "J3 = [-170, -10]\n"), robots=f"myarm={arm}:base:l7,kuka"),
             r"ranges file: J3 \[-170, -10\] deg is not inside kuka: iiwa_joint_4 has limits \[-120\.000, 120\.000\] deg",
             [tmp_path / "d"])


@pytest.mark.parametrize("text,match", [
    ("J3 = [-1", r"not valid TOML"),
    ("J7 = [0, 1]\n", r"unknown key 'J7'; give joints as J0\.\.J6"),
    ("J3 = [1]\n", r"J3 must be \[min, max\] in degrees \(two finite numbers\), got \[1\]"),
    ("J3 = [0, 'a']\n", r"J3 must be \[min, max\]"),
    ("J3 = [10, -10]\n", r"J3 has min 10 > max -10 deg"),
    ("", r"gives no ranges"),
])
def test_bad_ranges_file_is_one_line_naming_file_and_key(tmp_path, capsys, text, match):
    path = _ranges(tmp_path, text)
    refused(capsys, _argv(tmp_path, "--ranges", path), rf"ranges file {re.escape(str(path))}: {match}", [tmp_path / "d"])


def test_missing_ranges_file(tmp_path, capsys):
    refused(capsys, _argv(tmp_path, "--ranges", tmp_path / "none.toml"), r"ranges file .*none\.toml: no such file",
             [tmp_path / "d"])


def test_robots_whose_own_limits_exclude_each_other(tmp_path, capsys):
    a = _chain(tmp_path, "a.urdf", **{"2": {"lower": 0.5, "upper": 1.0}})
    b = _chain(tmp_path, "b.urdf", **{"2": {"lower": -1.0, "upper": -0.5}})
    refused(capsys, _argv(tmp_path, "--ranges", "urdf", robots=f"{a}:base:l7,{b}:base:l7"),
             r"J1: the robots' joint limits do not overlap \(a: j2 .*; b: j2 .*\); .*leave one of them out of --robots",
             [tmp_path / "d"])


def test_default_config_records_as_data_paper_did():
    # The default config's record (and so the key of the paper-size dataset) is what data/paper holds.
    meta = json.loads((ROOT / "data/paper/meta.json").read_text())
    assert DataConfig().record() == {k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["config"].items()}
    folder, _ = pinned(DataConfig(), ROOT / "data/paper")
    assert folder == (ROOT / "data/paper").resolve()


# ------------------------------------------------------------------ joints with no limits
def _unlimited(tmp_path, how: str) -> Path:
    arm = _chain(tmp_path, **({"7": {"type": "continuous"}} if how == "continuous" else {}))
    if how == "no-limit":
        text = arm.read_text()
        j7 = text.index('<joint name="j7"')
        start = text.index("<limit", j7)
        arm.write_text(text[:start] + text[text.index("/>", start) + 2:])
    return arm


@pytest.mark.parametrize("how", ["continuous", "no-limit"])
def test_joint_without_limits_needs_a_range_from_the_user(tmp_path, capsys, how):
    arm = _unlimited(tmp_path, how)
    assert np.isinf(load_robot(arm, "base", "l7").limits[6]).all()
    refused(capsys, _argv(tmp_path, "--ranges", "urdf", robots=f"{arm}:base:l7"),
             r"J6: arm's joint j7 has no limits \(continuous, or no <limit lower upper>\), so --ranges urdf has no "
             r"range for it; give one in a ranges file \(J6 = \[min, max\], degrees\)", [tmp_path / "d"])
    ds = load(_ok(capsys, _argv(tmp_path, "--ranges", _ranges(tmp_path, "J6 = [-180, 180]\n"), robots=f"{arm}:base:l7")))
    np.testing.assert_allclose(np.rad2deg(ds.meta["sampling_ranges_rad"][6]), [-180, 180])
    # The default (Table I narrowed) needs nothing: an unlimited joint leaves Table I as it is.
    ds = load(_ok(capsys, _argv(tmp_path, robots=f"{arm}:base:l7")))
    np.testing.assert_allclose(np.rad2deg(ds.meta["sampling_ranges_rad"][6]), [-171.9, 171.9])


def test_joint_with_only_one_limit_is_refused(tmp_path, capsys):
    arm = _chain(tmp_path)
    arm.write_text(arm.read_text().replace('<limit lower="-3.2" upper="3.2"', '<limit lower="-3.2"', 1))
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"), r"revolute joint 'j1' has only one of <limit lower upper>",
             [tmp_path / "d"])


# ------------------------------------------------------------------ meshes: package://, scale
def _mesh_arm(tmp_path, filename: str, scale: str = "1 1 1") -> Path:
    import trimesh

    mesh = tmp_path / "pkgs" / "mypkg" / "meshes" / "box.stl"
    mesh.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box((0.05, 0.05, 0.2)).export(mesh)
    # A package:// URDF lives away from its meshes (as installed ROS packages are); a relative one beside them.
    folder = tmp_path / "urdf" if filename.startswith("package://") else mesh.parent.parent
    folder.mkdir(exist_ok=True)
    return _chain(folder, **{"3": {"geometry": f'<mesh filename="{filename}" scale="{scale}"/>'}})


def test_package_uri_without_a_package_path_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SV_BENCH_PACKAGE_PATH", raising=False)
    arm = _mesh_arm(tmp_path, "package://mypkg/meshes/box.stl")
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"),
             r"mesh 'package://mypkg/meshes/box\.stl': package 'mypkg' not found on the package path \(no folders\); "
             r"give --package-path DIR", [tmp_path / "d"])


@pytest.mark.parametrize("where", ["parent", "package", "env"])
def test_package_uri_resolves_on_the_package_path(tmp_path, capsys, monkeypatch, where):
    monkeypatch.delenv("SV_BENCH_PACKAGE_PATH", raising=False)
    arm = _mesh_arm(tmp_path, "package://mypkg/meshes/box.stl")
    folder = tmp_path / "pkgs" if where != "package" else tmp_path / "pkgs" / "mypkg"
    extra = ["--package-path", tmp_path / "elsewhere", "--package-path", folder]
    (tmp_path / "elsewhere").mkdir()
    if where == "env":
        monkeypatch.setenv("SV_BENCH_PACKAGE_PATH", f"{tmp_path / 'elsewhere'}:{folder}")
        extra = []
    ds = load(_ok(capsys, _argv(tmp_path, *extra, robots=f"{arm}:base:l7")))
    sources = ds.meta["robot_info"]["arm"]["sources"]
    assert set(sources) == {"arm.urdf", "package://mypkg/meshes/box.stl"}  # portable: no machine's path in it
    assert (ds.labels("train", "arm") > 0).all()


def test_mesh_scale_is_applied_and_a_mirroring_one_too(tmp_path):
    from sv.robots.solids import voxelize_link

    vols = {}
    for scale in ("1 1 1", "2 1 1", "-1 1 1"):
        arm = _mesh_arm(tmp_path / scale.replace(" ", "_"), "meshes/box.stl", scale)
        link = load_robot(arm, "base", "l7").links[2]
        assert link.geometry[0].scale == tuple(float(v) for v in scale.split())
        vols[scale] = voxelize_link(link, 0.005).volume
    assert vols["2 1 1"] == pytest.approx(2 * vols["1 1 1"], rel=0.05)
    assert vols["-1 1 1"] == pytest.approx(vols["1 1 1"], rel=0.02)  # mirrored, not inside out


def test_zero_mesh_scale_is_refused(tmp_path, capsys):
    arm = _mesh_arm(tmp_path, "meshes/box.stl", "0 1 1")
    refused(capsys, _argv(tmp_path, robots=f"{arm}:base:l7"),
             r"link 'l3' has a mesh with zero, negative or NaN size \(0\.0, 1\.0, 1\.0\)", [tmp_path / "d"])
