"""Arms resolved by name from a robot-description package (sv.robots.catalogue.PACKAGE_ROBOTS).

The resolution tests need example-robot-data (the `robots` extra, ~130 MB) and skip without it. It is a
data-only wheel with no Python module, so pytest.importorskip cannot see it: its distribution metadata
is looked up instead, as catalogue.package_share does. The "not installed" error is tested with the
lookup monkeypatched, so it runs everywhere.
"""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import trimesh

from sv.datasets.generate import sampling_ranges
from sv.errors import RobotError
from sv.robots import catalogue
from sv.robots.catalogue import ERD, PACKAGE_ROBOTS, check_ranges, resolve, spec_name
from sv.robots.limits import TABLE_I
from sv.robots.urdf import load_robot


def _installed() -> bool:
    try:
        metadata.distribution(ERD)
    except metadata.PackageNotFoundError:
        return False
    return True


needs_erd = pytest.mark.skipif(not _installed(), reason=f"{ERD} not installed (pip install 'sv-bench[robots]')")


# ---------------------------------------------------------------- without the package (always run)
def _not_installed(monkeypatch):
    def missing(name):
        raise metadata.PackageNotFoundError(name)

    monkeypatch.setattr(catalogue.metadata, "distribution", missing)


@pytest.mark.parametrize("name", sorted(PACKAGE_ROBOTS))
def test_a_package_arm_without_its_package_is_one_line_naming_what_to_install(name, monkeypatch):
    _not_installed(monkeypatch)
    with pytest.raises(RobotError) as exc:
        resolve(name)
    text = str(exc.value)
    assert "\n" not in text and f"robot {name!r}" in text and f"pip install {ERD}" in text, text
    assert "sv-bench[robots]" in text


def test_the_cli_refuses_a_package_arm_without_its_package_in_one_line(monkeypatch, tmp_path, capsys):
    from sv_bench.cli import main

    _not_installed(monkeypatch)
    monkeypatch.chdir(tmp_path)
    code = main(["data", "--robots", "kuka,xarm7", "--train", "4", "--eval", "2", "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("sv-bench: error: ") and f"pip install {ERD}" in err[0], err
    assert not (tmp_path / "d").exists()


def test_another_layout_of_the_package_is_one_line(monkeypatch, tmp_path):
    class Dist:  # an installed release that lays its files out otherwise
        version = "0.0.1"

        def locate_file(self, rel):
            return tmp_path / rel

    monkeypatch.setattr(catalogue.metadata, "distribution", lambda name: Dist())
    with pytest.raises(RobotError, match=r"example-robot-data 0\.0\.1 has no .*xarm7\.urdf under"):
        resolve("xarm7")


def test_package_arm_names_are_names_not_specs():
    assert spec_name("xarm7") == "xarm7" and spec_name("panda") == "panda"
    assert not set(PACKAGE_ROBOTS) & set(catalogue.CATALOGUE)  # a bare name means one arm
    with pytest.raises(RobotError, match="use one of kuka, baxter, sawyer, wam, xarm7, panda or"):
        resolve("xarm8")


def test_a_relative_package_path_is_the_cwds_not_the_urdfs(tmp_path, monkeypatch):
    # --package-path pkgs from the cwd, the URDF in another folder: the mesh is pkgs/mine/box.stl
    (tmp_path / "pkgs" / "mine").mkdir(parents=True)
    trimesh.creation.box((0.1, 0.1, 0.1)).export(tmp_path / "pkgs" / "mine" / "box.stl")
    (tmp_path / "arm").mkdir()
    urdf = tmp_path / "arm" / "arm.urdf"
    urdf.write_text("""<robot name="arm"><link name="base"/><link name="l1"><visual><geometry>
      <mesh filename="package://mine/box.stl"/></geometry></visual></link>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
      <limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>""")
    monkeypatch.chdir(tmp_path)
    robot = load_robot("arm/arm.urdf", "base", "l1", package_path=["pkgs"])
    mesh = robot.links[0].geometry[0].mesh
    assert mesh == (tmp_path / "pkgs" / "mine" / "box.stl") and mesh.is_absolute()
    assert "package://mine/box.stl" in robot.sources


# ---------------------------------------------------------------- with the package
@needs_erd
def test_xarm7_resolves_to_its_seven_joints_and_real_meshes():
    robot = resolve("xarm7")
    assert robot.dof == 7 and robot.joint_names == tuple(f"joint{i}" for i in range(1, 8))
    assert not robot.approximate and robot.urdf.is_absolute()
    meshes = [g for link in robot.links for g in link.geometry]
    assert len(meshes) == 7 and all(g.kind == "mesh" and g.mesh.is_file() for g in meshes)
    # The dataset key holds sources: URIs, not this machine's site-packages path.
    assert set(robot.sources) == {"xarm7.urdf", *(g.uri for g in meshes)}
    assert all(k.startswith("package://example-robot-data/") for k in robot.sources if k != "xarm7.urdf")
    check_ranges(robot, TABLE_I)  # its limits contain Table I: --ranges common and strict both take it


@needs_erd
def test_xarm7_beside_the_paper_arms_leaves_the_common_range_as_it_was():
    paper = [resolve(n, robots_dir="builtin") for n in catalogue.PAPER_ROBOTS]
    four, _ = sampling_ranges(paper, "common")
    five, _ = sampling_ranges([*paper, resolve("xarm7")], "common")
    np.testing.assert_array_equal(four, five)


@needs_erd
def test_panda_chain_ends_at_the_hand_and_leaves_the_mimic_fingers_out():
    robot = resolve("panda")
    assert robot.dof == len(robot.joints) == 7  # the prismatic fingers (one a <mimic>) are off the chain
    assert robot.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    links = {link.name: link for link in robot.links}
    assert links["panda_hand"].geometry and links["panda_hand"].fixed
    assert not any("finger" in name for name in links)
    # Its J4 [-176, -4] deg is outside Table I's [-2.9, 120]: --ranges common refuses it in one line naming J3
    # (0-based) and the options; --ranges urdf takes it.
    with pytest.raises(RobotError, match=r"J3: Table I's range \[-2\.865, 120\] deg and panda's limits do not overlap"):
        sampling_ranges([robot], "common")
    ranges, _ = sampling_ranges([robot], "urdf")
    np.testing.assert_allclose(np.rad2deg(ranges[3]), [-176.0, -4.0], atol=0.01)


@needs_erd
def test_the_package_arms_own_meshes_come_before_the_package_path(tmp_path):
    # a package path holding another example-robot-data/ (without meshes) does not shadow the installed one
    (tmp_path / ERD).mkdir()
    robot = resolve("xarm7", package_path=[tmp_path])
    assert all(Path(g.mesh).is_file() and tmp_path not in Path(g.mesh).parents
               for link in robot.links for g in link.geometry)
