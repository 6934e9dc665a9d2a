"""Link solids of open meshes (sv/robots/solids.py), against closed forms; the chain's links (sv/robots/urdf.py).

README: "Link solids do not need closed meshes". The CAD test (tests/sv/test_robots.py, the WAM's bore) needs
the CAD folder; these build open meshes here.

Tolerance. The solid's zero level lies within one fine voxel (q = pitch / SUB) of the true surface (surface
voxels are the fine voxels the surface passes through), so the counted volume lies within A * q of the closed
form, A the solid's surface area; sampling the level at link-grid centres adds an error that averages out on
curved surfaces and is nil on the lattice-aligned box faces (they fall between centres). Near an opening the
20-of-26 rule leaves empty what sees out through the opening (a cup stays a cup): from a point deeper than
the opening's width w, every ray that leaves through the opening crosses a wall first, so the volume is checked
in two parts: the bulk, deeper than w, within A_bulk * q of its closed form; all of it between the closed form
less the slab within w of the opening and the closed form, each widened by A * q.
"""

import math

import numpy as np
import pytest
import trimesh

from sv.robots.solids import SUB, _hit_directions, voxelize_link
from sv.robots.urdf import Geometry, MovingLink, load_robot
from sv.sweep import SweepConfig, SweptVolumeEngine

PITCH = 0.005


def _solid(tmp_path, mesh, name):
    path = tmp_path / f"{name}.stl"
    mesh.export(path)
    assert not trimesh.load(path).is_watertight  # the point: an open mesh
    return voxelize_link(MovingLink(name, 0, np.eye(4), (Geometry("mesh", np.eye(4), mesh=path),)), PITCH)


def _centres(solid):
    axes = [solid.origin[d] + (np.arange(solid.sdf.shape[d]) + 0.5) * solid.pitch for d in range(3)]
    return np.meshgrid(*axes, indexing="ij")


def _without(mesh, drop):
    # Edges <= 2 cm: the surface sampling grows with the square of a triangle's longest edge (keeps it fast).
    vertices, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces[~drop], max_edge=0.02)
    return trimesh.Trimesh(vertices, faces, process=False)


def _check(solid, volume, area, loss, bulk_mask, bulk_volume, bulk_area):
    q = PITCH / SUB
    got_bulk = float((solid.inside & bulk_mask).sum()) * PITCH**3
    assert abs(got_bulk - bulk_volume) <= bulk_area * q, (got_bulk, bulk_volume, bulk_area * q)
    assert volume - loss - area * q <= solid.volume <= volume + area * q, (solid.volume, volume, loss, area * q)


def test_open_ended_tube_counts_its_bore(tmp_path):
    r, length = 0.04, 0.24
    tube = trimesh.creation.cylinder(radius=r, height=length, sections=96)
    solid = _solid(tmp_path, _without(tube, np.abs(tube.face_normals[:, 2]) > 0.5), "tube")  # both caps gone
    z = _centres(solid)[2]
    w = 2 * r  # the openings' width
    bulk = np.abs(z) < length / 2 - w
    _check(solid, math.pi * r * r * length, 2 * math.pi * r * (length + r), 2 * math.pi * r * r * w,
           bulk, math.pi * r * r * (length - 2 * w), 2 * math.pi * r * (length - 2 * w))


def test_box_with_a_missing_face(tmp_path):
    a, b, c = 0.06, 0.08, 0.2
    box = trimesh.creation.box((a, b, c))
    solid = _solid(tmp_path, _without(box, box.face_normals[:, 2] > 0.5), "box")  # no top face
    z = _centres(solid)[2]
    w = max(a, b)
    bulk = z < c / 2 - w
    _check(solid, a * b * c, 2 * (a * b + a * c + b * c), a * b * w,
           bulk, a * b * (c - w), a * b + 2 * (a + b) * (c - w))


def test_hollow_shell_with_a_hole(tmp_path):
    r, half_angle = 0.06, 0.35
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=r)
    solid = _solid(tmp_path, _without(sphere, sphere.triangles_center[:, 2] > r * math.cos(half_angle)), "shell")
    z = _centres(solid)[2]
    w = 2 * r * math.sin(half_angle)  # the hole's diameter
    top = r * math.cos(half_angle) - w  # below this, deeper than w from the hole
    cap = math.pi * (r - top) ** 2 * (2 * r + top) / 3  # the sphere's volume above z = top
    bulk = z < top
    _check(solid, 4 / 3 * math.pi * r**3, 4 * math.pi * r * r, cap,
           bulk, 4 / 3 * math.pi * r**3 - cap, 2 * math.pi * r * (r + top) + math.pi * (r * r - top * top))


# ------------------------------------------------------------------ the 20-of-26 rule
def test_hit_directions_counts_each_direction_that_meets_the_surface():
    from sv.robots.solids import DIRECTIONS

    rng = np.random.default_rng(0)
    surface = np.zeros((15, 15, 15), bool)
    chosen = rng.choice(len(DIRECTIONS), size=13, replace=False)
    for i, k in enumerate(chosen):  # one surface voxel along each chosen direction, at distances 1..7
        surface[tuple(np.array((7, 7, 7)) + (1 + i % 7) * np.array(DIRECTIONS[k]))] = True
    assert _hit_directions(surface)[7, 7, 7] == 13


def _slabs(tmp_path, walls, name):
    """Square plates of side 0.3 m, 0.1 m apart: "x-", "x+", "z-", "z+" name which of the four are there."""
    half, s = 0.05, 0.3
    parts = []
    for wall in walls:
        axis, sign = "xyz".index(wall[0]), 1 if wall[1] == "+" else -1
        size = [s, s, s]
        size[axis] = 1e-3
        centre = np.zeros(3)
        centre[axis] = sign * half
        parts.append(trimesh.creation.box(size, trimesh.transformations.translation_matrix(centre)))
    mesh = trimesh.util.concatenate(parts)  # touching, not joined: no closed volume between the plates
    path = tmp_path / f"{name}.stl"
    mesh.export(path)
    solid = voxelize_link(MovingLink(name, 0, np.eye(4), (Geometry("mesh", np.eye(4), mesh=path),)), 0.02)
    x, y, z = _centres(solid)
    middle = (np.abs(x) < 0.025) & (np.abs(y) < 0.025) & (np.abs(z) < 0.025)  # far from every edge
    return solid.inside[middle]


@pytest.mark.parametrize("walls, hits, filled", [
    (("z-", "z+"), 18, False),  # between two plates: the 9 + 9 directions with a z component
    (("x-", "z-"), 15, False),  # a corner
    (("x-", "x+", "z-"), 21, True),  # a channel: 18 + the 3 straight down
    (("x-", "x+", "z-", "z+"), 24, True),  # a square tube: all but its 2 axial directions
])
def test_twenty_of_twenty_six_directions(tmp_path, walls, hits, filled):
    # hits: directions from the middle that meet a plate; the README's rule fills at 20 or more (so these four
    # pin the threshold to 19..21; the count itself is tested above).
    assert (hits >= 20) == filled
    inside = _slabs(tmp_path, walls, "-".join(walls).replace("+", "p").replace("-", "m"))
    assert inside.size and (inside.all() if filled else not inside.any()), inside.mean()


# ------------------------------------------------------------------ which links sweep
def _arm_urdf(path):
    """base -j1(revolute)-> l1 -fixed-> tool (a sphere 0.3 m out): the chain. l1 -side(revolute)-> side (a bigger
    sphere) and base -fixed-> stand (a box): off the chain base -> tool."""
    sphere = '<visual><origin xyz="{}" rpy="0 0 0"/><geometry><sphere radius="{}"/></geometry></visual>'
    path.write_text(f"""<?xml version="1.0"?>
<robot name="t">
  <link name="base"/>
  <link name="stand"><visual><geometry><box size="0.5 0.5 0.5"/></geometry></visual></link>
  <link name="l1"/>
  <link name="tool">{sphere.format("0 0 0", 0.06)}</link>
  <link name="side">{sphere.format("0 0.3 0", 0.1)}</link>
  <joint name="stand_j" type="fixed"><parent link="base"/><child link="stand"/></joint>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="tool_j" type="fixed"><parent link="l1"/><child link="tool"/><origin xyz="0.3 0 0"/></joint>
  <joint name="side_j" type="revolute"><parent link="l1"/><child link="side"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
</robot>""")
    return path


def test_off_chain_links_are_ignored_and_a_fixed_tip_sweeps(tmp_path):
    robot = load_robot(_arm_urdf(tmp_path / "arm.urdf"), "base", "tool")
    assert [(link.name, link.fixed) for link in robot.links] == [("l1", False), ("tool", True)]
    r, radius, theta = 0.06, 0.3, 2.0
    got = SweptVolumeEngine(robot, SweepConfig(device="cpu")).volumes(np.array([[-theta / 2, theta / 2]]))[0]
    # The tool alone, on its arc (tube + two caps, tests/sv/test_sweep.py's closed form); the side sphere
    # (its own arc, 4.2 L) or the stand (125 L) would add to it.
    assert got == pytest.approx((math.pi * r * r * radius * theta + 4 / 3 * math.pi * r**3) * 1000, rel=0.03)
