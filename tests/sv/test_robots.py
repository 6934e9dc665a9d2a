"""Robot loading, chain selection, FK against yourdfpy, Table I ranges, link solids."""

import numpy as np
import pytest

from sv.errors import RobotError
from sv.robots.catalogue import CATALOGUE, PAPER_ROBOTS, check_ranges, resolve
from sv.robots.limits import TABLE_I
from sv.robots.solids import voxelize_link
from sv.robots.urdf import forward_kinematics, load_robot, require_dof
from sv.sweep import SweepConfig, SweptVolumeEngine
from sv.trajectories import sample_pairs
from tests.conftest import write_urdf


def _yourdfpy_positions(robot, q):
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(robot.urdf), load_meshes=False, build_scene_graph=True)
    out = []
    for cfg in q:
        urdf.update_cfg(dict(zip(robot.joint_names, cfg)))
        out.append([urdf.get_transform(l.name, robot.root)[:3, 3] for l in robot.links])
    return np.array(out)


def _check_fk(robot, n=6):
    q = sample_pairs(n, TABLE_I, seed=3)[:, :7]
    want = _yourdfpy_positions(robot, q)
    np.testing.assert_allclose(forward_kinematics(robot, q)[..., :3, 3], want, atol=1e-6)
    engine = SweptVolumeEngine(robot, SweepConfig(h=0.04, device="cpu"))
    keep = [i for i, l in enumerate(robot.links) if any(s.name == l.name for s in engine.solids)]
    got = engine.link_poses(q)[..., :3]
    assert np.abs(got - want[:, keep]).max() <= 1e-6


@pytest.mark.parametrize("name", PAPER_ROBOTS)
def test_builtin_robots_load_as_labelled_approximations(name):
    robot = resolve(name, robots_dir="builtin")
    assert robot.approximate and robot.dof == 7
    assert robot.describe()["approximate"] is True
    check_ranges(robot)


@pytest.mark.parametrize("name", PAPER_ROBOTS)
def test_builtin_fk_matches_yourdfpy(name):
    _check_fk(resolve(name, robots_dir="builtin"))


@pytest.mark.parametrize("name", PAPER_ROBOTS)
def test_cad_fk_matches_yourdfpy(name, cad_dir):
    robot = resolve(name, robots_dir=cad_dir)
    assert not robot.approximate
    assert robot.joint_names[0] in {"iiwa_joint_1", "left_s0", "right_j0", "wam/base_yaw_joint"}
    _check_fk(robot, n=3)


def test_cad_collision_geometry_is_selectable(cad_dir):
    robot = resolve("baxter", robots_dir=cad_dir, geometry="collision")
    kinds = {g.kind for l in robot.links for g in l.geometry}
    assert kinds == {"cylinder"}  # Baxter's collision model is cylinders (shared README)


def test_wam_hollow_upper_arm_counts_its_bore(cad_dir):
    robot = resolve("wam", robots_dir=cad_dir)
    link = next(l for l in robot.links if l.name == "wam/upper_arm_link")
    solid = voxelize_link(link, 0.01)
    # The mesh is a closed, 1 mm-walled tube (0.51 L of material, open-ended bore);
    # the link's space is its bore too: the tube's outer cross-section (~62 cm^2) x ~0.45 m.
    assert solid.volume * 1000 > 2.5


def test_wam_urdf_limits_are_tighter_than_table_i(cad_dir):
    # Table I J1 min is -114.6 deg but the WAM's shoulder pitch stops at -113.7 deg.
    with pytest.raises(RobotError, match="wam/shoulder_pitch_joint"):
        check_ranges(resolve("wam", robots_dir=cad_dir))


def test_user_urdf_spec_and_errors(tmp_path):
    path = write_urdf(tmp_path / "arm.urdf", [{"geometry": '<box size="0.1 0.1 0.3"/>'}] * 7)
    robot = resolve(f"myarm={path}:base:l7")
    assert robot.name == "myarm" and robot.dof == 7 and not robot.approximate
    with pytest.raises(RobotError, match="unknown robot 'r2d2'"):
        resolve("r2d2")
    with pytest.raises(RobotError, match="tip link 'nope' not found"):
        resolve(f"{path}:base:nope")


@pytest.mark.parametrize(
    "links, match",
    [
        ([{"geometry": '<box size="0.1 0.1 0.1"/>'}] * 6, "has 6 revolute joints"),
        ([{"geometry": '<box size="0.1 0.1 0.1"/>', "type": "prismatic"}] * 7, "is prismatic"),
        ([{"geometry": '<box size="0.1 0.1 0.1"/>', "lower": 1.0, "upper": -1.0}] * 7, "inverted limits"),
        ([{"geometry": '<box size="0.1 0.1 0.1"/>', "lower": "nan"}] * 7, "non-finite limits"),
        ([{"geometry": '<mesh filename="missing.stl"/>'}] * 7, "mesh file .*missing.stl does not exist"),
    ],
)
def test_malformed_chains_are_refused(tmp_path, links, match):
    path = write_urdf(tmp_path / "bad.urdf", links)
    with pytest.raises(RobotError, match=match):
        require_dof(load_robot(path, "base", f"l{len(links)}"))


def test_not_xml_is_refused(tmp_path):
    path = tmp_path / "junk.urdf"
    path.write_text("<robot><link name='a'>")
    with pytest.raises(RobotError, match="not valid XML"):
        load_robot(path, "a", "a")


def test_range_outside_limits_is_refused(tmp_path):
    path = write_urdf(tmp_path / "tight.urdf", [{"geometry": '<box size="0.1 0.1 0.1"/>', "lower": -1.0, "upper": 1.0}] * 7)
    with pytest.raises(RobotError, match="do not contain the sampling range J0"):
        check_ranges(load_robot(path, "base", "l7"))


def test_catalogue_names_match_the_paper():
    assert set(CATALOGUE) == set(PAPER_ROBOTS) == {"kuka", "baxter", "sawyer", "wam"}
