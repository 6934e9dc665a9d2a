"""The built-in primitive URDFs (sv/robots/builtin): structure, limits, and (with the CAD folder) kinematics."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from sv.robots.builtin import CHAINS, urdf_path
from sv.robots.limits import TABLE_I

yourdfpy = pytest.importorskip("yourdfpy")

ROBOTS = sorted(CHAINS)

# The paper's 7 joints, in chain order, with the CAD descriptions' names.
JOINTS = {
    "kuka": [f"iiwa_joint_{i}" for i in range(1, 8)],
    "baxter": ["left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2"],
    "sawyer": [f"right_j{i}" for i in range(7)],
    "wam": [
        "wam/base_yaw_joint",
        "wam/shoulder_pitch_joint",
        "wam/shoulder_yaw_joint",
        "wam/elbow_pitch_joint",
        "wam/wrist_yaw_joint",
        "wam/wrist_pitch_joint",
        "wam/palm_yaw_joint",
    ],
}

# Source repository named in each file's header comment (as in the CAD folder's SOURCE.txt).
SOURCES = {
    "kuka": "IFL-CAMP/iiwa_stack",
    "baxter": "RethinkRobotics/baxter_common",
    "sawyer": "RethinkRobotics/sawyer_robot",
    "wam": "jhu-lcsr/barrett_model",
}

# The CAD URDFs inside SV_BENCH_ROBOTS_DIR (layout of /work/shared/robots).
CAD_URDFS = {
    "kuka": "kuka_iiwa14/kuka_iiwa14.urdf",
    "baxter": "baxter/baxter.urdf",
    "sawyer": "sawyer/sawyer.urdf",
    "wam": "wam/wam.urdf",
}

LIMIT_SLACK = 1e-3  # rad: the paper prints Table I in rounded degrees
PRIMITIVES = ("box", "cylinder", "sphere")


def _load(path: Path, scene: bool = False):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=scene)


def _chain(robot, root: str, tip: str) -> list:
    parent_joint = {j.child: j for j in robot.joints}
    chain, link = [], tip
    while link != root:
        assert link in parent_joint, f"no chain from {root} to {tip} (stuck at {link})"
        chain.append(parent_joint[link])
        link = parent_joint[link].parent
    return chain[::-1]


@pytest.fixture(scope="module", params=ROBOTS)
def builtin(request):
    name = request.param
    path = urdf_path(name)
    return name, path, _load(path).robot


def test_files_exist():
    for name in ROBOTS:
        assert urdf_path(name).is_file(), f"missing built-in URDF {urdf_path(name)}"


def test_chain_is_seven_revolute_joints(builtin):
    name, _, robot = builtin
    root, tip = CHAINS[name]
    chain = _chain(robot, root, tip)
    assert {j.type for j in chain} <= {"revolute", "fixed"}
    revolute = [j for j in chain if j.type == "revolute"]
    assert [j.name for j in revolute] == JOINTS[name]
    for j in revolute:
        assert j.limit is not None and j.limit.lower is not None and j.limit.upper is not None, j.name
        assert j.limit.lower < j.limit.upper, j.name
        assert np.isclose(np.linalg.norm(j.axis), 1.0), j.name
    # Only the chain is kept: every link and joint of the file is on it.
    assert {j.name for j in robot.joints} == {j.name for j in chain}
    assert {l.name for l in robot.links} == {root} | {j.child for j in chain}


def test_geometry_is_primitives_only(builtin):
    name, path, robot = builtin
    assert "<mesh" not in path.read_text()
    root, tip = CHAINS[name]
    for link in robot.links:
        for el in list(link.visuals) + list(link.collisions):
            g = el.geometry
            assert g.mesh is None, f"{link.name} has a mesh"
            kinds = [k for k in PRIMITIVES if getattr(g, k) is not None]
            assert len(kinds) == 1, f"{link.name}: geometry {g}"
            dims = {"box": lambda: g.box.size, "cylinder": lambda: (g.cylinder.radius, g.cylinder.length), "sphere": lambda: (g.sphere.radius,)}[kinds[0]]()
            assert all(np.isfinite(d) and d > 0 for d in dims), f"{link.name}: {kinds[0]} {dims}"
    # Every link moved by a chain joint carries geometry; visual and collision are the same.
    for j in _chain(robot, root, tip):
        link = robot.links[[l.name for l in robot.links].index(j.child)]
        if j.type == "revolute":
            assert link.visuals, f"{name}: moving link {link.name} has no geometry"
        assert len(link.visuals) == len(link.collisions), link.name
        for v, c in zip(link.visuals, link.collisions):
            assert np.allclose(v.origin, c.origin) and repr(v.geometry) == repr(c.geometry), link.name


def test_approximation_comment(builtin):
    name, path, _ = builtin
    text = path.read_text()
    assert text.lstrip().startswith("<!--"), "the file must start with the approximation comment"
    comment = text[: text.index("-->")]
    assert "APPROXIMATION" in comment and "sv-bench" in comment
    assert "NOT the manufacturer's CAD" in comment
    assert re.search(r"PRIMITIVES ONLY", comment)
    assert "APPROXIMATE" in comment
    assert SOURCES[name] in comment


def test_limits_contain_table_i(builtin):
    name, _, robot = builtin
    root, tip = CHAINS[name]
    revolute = [j for j in _chain(robot, root, tip) if j.type == "revolute"]
    lo = np.array([j.limit.lower for j in revolute])
    hi = np.array([j.limit.upper for j in revolute])
    assert np.all(lo <= TABLE_I[:, 0] + LIMIT_SLACK), (name, np.rad2deg(lo))
    assert np.all(hi >= TABLE_I[:, 1] - LIMIT_SLACK), (name, np.rad2deg(hi))


CAD_DIR = os.environ.get("SV_BENCH_ROBOTS_DIR")


@pytest.mark.shared_robots
@pytest.mark.skipif(not CAD_DIR, reason="SV_BENCH_ROBOTS_DIR (the CAD robots folder) is not set")
@pytest.mark.parametrize("name", ROBOTS)
def test_kinematics_match_cad(name):
    cad_path = Path(CAD_DIR) / CAD_URDFS[name]
    if not cad_path.is_file():
        pytest.skip(f"{cad_path} not found")
    root, tip = CHAINS[name]
    cad, ours = _load(cad_path, scene=True), _load(urdf_path(name), scene=True)
    rng = np.random.default_rng(0)
    q = rng.uniform(TABLE_I[:, 0], TABLE_I[:, 1], size=(64, 7))
    q = np.vstack([np.zeros(7), TABLE_I[:, 0], TABLE_I[:, 1], q])
    for cfg in q:
        named = dict(zip(JOINTS[name], cfg))
        cad.update_cfg(named)
        ours.update_cfg(named)
        T_cad = cad.get_transform(tip, root)
        T_ours = ours.get_transform(tip, root)
        assert np.allclose(T_ours[:3, 3], T_cad[:3, 3], atol=1e-6, rtol=0), (name, cfg)
        assert np.allclose(T_ours[:3, :3], T_cad[:3, :3], atol=1e-6, rtol=0), (name, cfg)
