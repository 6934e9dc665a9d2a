"""Closed-form swept volumes through the Warp kernels (CPU here; CUDA where present).

Tolerances at the default h = 0.02 m (stated in the README):
- sphere r = 0.1 translated L = 0.3:            2 %
- sphere on an arc (Pappus) and static solids:  2 %
- box spun a full turn (a cylinder):            3 %
"""

import math

import numpy as np
import pytest

from sv.robots.solids import voxelize_link
from sv.robots.urdf import Geometry, MovingLink, load_robot
from sv.sweep import DEFAULT_H, Grid, SweepConfig, SweptVolumeEngine, sweep_poses
from tests.conftest import write_urdf


def _solid(kind, size, h=DEFAULT_H):
    link = MovingLink("body", 0, np.eye(4), (Geometry(kind, np.eye(4), size),))
    return voxelize_link(link, h / 2)


def _translate(points):
    out = np.tile(np.eye(4), (len(points), 1, 1))
    out[:, :3, 3] = points
    return out[:, None]  # one solid


# Generic direction and offset: motions along grid axes through voxel centres alias
# (the tube's cross-section is then the same lattice disc along its whole length).
DIRECTION = np.array([1.0, 0.37, 0.23]) / np.linalg.norm([1.0, 0.37, 0.23])
OFFSET = np.array([0.0031, 0.0071, 0.0013])


def _sphere_segment(h):
    r, L = 0.1, 0.3
    solid = _solid("sphere", (r,), h)
    steps = int(math.ceil(L / (0.5 * h)))
    path = OFFSET + np.linspace(0, L, steps + 1)[:, None] * DIRECTION
    grid = Grid.around(OFFSET + DIRECTION * L / 2, L / 2 + r + h, h)
    got = sweep_poses([solid], [_translate(path)], grid, device="cpu")[0]
    return got, (4 / 3 * math.pi * r**3 + math.pi * r**2 * L) * 1000


def test_sphere_translated_along_segment():
    got, want = _sphere_segment(DEFAULT_H)
    assert got == pytest.approx(want, rel=0.02)


def test_static_sphere_and_box_volumes():
    h = DEFAULT_H
    grid = Grid.around(np.zeros(3), 0.3, h)
    sphere = _solid("sphere", (0.12,))
    box = _solid("box", (0.3, 0.1, 0.2))
    got = sweep_poses([sphere], [_translate(OFFSET[None])], grid, device="cpu")[0]
    assert got == pytest.approx(4 / 3 * math.pi * 0.12**3 * 1000, rel=0.02)
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    pose[:3, 3] = OFFSET
    got = sweep_poses([box], [pose[None, None]], grid, device="cpu")[0]
    assert got == pytest.approx(0.3 * 0.1 * 0.2 * 1000, rel=0.02)


def test_convergence_as_h_halves():
    errors = []
    for h in (0.04, 0.02, 0.01):
        got, want = _sphere_segment(h)
        errors.append(abs(got - want) / want)
    assert errors[2] < errors[0]
    assert errors[2] < 0.01


def _one_joint_robot(tmp_path, geometry, geom_xyz="0 0 0"):
    path = write_urdf(tmp_path / "one.urdf", [{"geometry": geometry, "geom_xyz": geom_xyz}])
    return load_robot(path, "base", "l1")


def test_sphere_on_arc_through_fk(tmp_path):
    # A sphere at distance R from a revolute axis, turned by theta: tube of the arc plus two caps.
    r, R, theta = 0.08, 0.3, 2.0
    robot = _one_joint_robot(tmp_path, f'<sphere radius="{r}"/>', f"{R} 0 0")
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    got = engine.volumes(np.array([[-theta / 2, theta / 2]]))[0]
    want = (math.pi * r**2 * R * theta + 4 / 3 * math.pi * r**3) * 1000
    assert got == pytest.approx(want, rel=0.02)


def test_box_full_turn_is_a_cylinder(tmp_path):
    a, b, c = 0.3, 0.1, 0.1
    robot = _one_joint_robot(tmp_path, f'<box size="{a} {b} {c}"/>')
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    got = engine.volumes(np.array([[-math.pi, math.pi]]))[0]
    want = math.pi * (a * a + b * b) / 4 * c * 1000
    assert got == pytest.approx(want, rel=0.03)


def test_same_configuration_gives_static_volume(tmp_path):
    # One pose samples the solid on one lattice phase (a few % of noise for a 5-voxel
    # radius); the mean over poses is what the estimator promises.
    robot = _one_joint_robot(tmp_path, '<cylinder radius="0.08" length="0.4"/>', "0.2 0 0")
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    q = np.linspace(-3, 3, 12)
    got = engine.volumes(np.stack([q, q], axis=1))
    want = math.pi * 0.08**2 * 0.4 * 1000
    assert got.mean() == pytest.approx(want, rel=0.01)
    assert np.all(np.abs(got - want) / want < 0.05)


def test_cylinder_spun_about_its_own_axis_keeps_its_volume(tmp_path):
    robot = _one_joint_robot(tmp_path, '<cylinder radius="0.1" length="0.3"/>')
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    spun = engine.volumes(np.array([[0.0, 2.5]]))[0]
    assert spun == pytest.approx(math.pi * 0.1**2 * 0.3 * 1000, rel=0.02)


def test_adaptive_steps_bound_the_motion(tmp_path):
    robot = _one_joint_robot(tmp_path, '<sphere radius="0.05"/>', "0.5 0 0")
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    n = engine.intervals(np.array([[0.0, 1.0], [0.0, 2.0], [0.3, 0.3]]))
    # The sphere's far side is at most 0.55 m + a voxel from the axis; each step moves it <= h/2.
    assert n[1] >= 2 * n[0] - 1 and n[2] == 1
    assert engine.reach[0] * 1.0 / n[0] <= engine.max_move + 1e-12
    assert n[0] >= 0.55 / (0.5 * DEFAULT_H)


@pytest.mark.gpu
def test_cpu_and_cuda_agree(tmp_path):
    import warp as wp

    wp.init()
    if wp.get_cuda_device_count() == 0:
        pytest.skip("no CUDA device")
    robot = _one_joint_robot(tmp_path, '<box size="0.3 0.1 0.05"/>', "0.2 0 0")
    pairs = np.array([[-1.0, 1.2], [0.0, 3.0], [0.5, 0.5]])
    cpu = SweptVolumeEngine(robot, SweepConfig(device="cpu")).volumes(pairs)
    gpu = SweptVolumeEngine(robot, SweepConfig(device="cuda")).volumes(pairs)
    np.testing.assert_allclose(gpu, cpu, rtol=1e-3)


def test_chunking_and_step_blocks_do_not_change_results(tmp_path):
    # Memory is bounded by chunks of trajectories and blocks of steps; results must not depend on them.
    robot = _one_joint_robot(tmp_path, '<box size="0.3 0.1 0.05"/>', "0.2 0 0")
    pairs = np.array([[-1.0, 1.2], [0.0, 3.0], [0.5, 0.5], [2.0, -2.5], [0.1, 0.2]])
    big = SweptVolumeEngine(robot, SweepConfig(device="cpu"))
    small = SweptVolumeEngine(robot, SweepConfig(device="cpu", grid_bytes=1, max_steps=7))
    assert small.chunk == 1 and small.memory_bound() < big.memory_bound()
    np.testing.assert_array_equal(small.volumes(pairs), big.volumes(pairs))
