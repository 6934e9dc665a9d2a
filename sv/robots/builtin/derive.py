"""Derive the built-in primitive URDFs from the CAD robot descriptions.

    python -m sv.robots.builtin.derive --from /work/shared/robots --out sv/robots/builtin

For each of the paper's arms this reads the CAD URDF (the folder layout of
/work/shared/robots: ``<folder>/<robot>.urdf`` + ``meshes/`` + ``SOURCE.txt``)
and writes ``<out>/<robot>.urdf`` and ``<out>/README.md``:

Kinematics are copied, not fitted. Only the chain root -> tip (CHAINS) is kept:
the root link, every chain joint (revolute and fixed) and its child link, with
the joint's origin xyz/rpy, axis and limit attributes parsed from the CAD XML
and written back with ``repr(float)`` (exact round trip). One exception, by
policy (WIDEN_TO_TABLE_I): where a CAD limit does not contain the paper's
Table I common range (within LIMIT_SLACK), the built-in limit is widened to
Table I (outward-rounded to 1e-6 rad), so that every configuration the paper
samples is a valid configuration of every built-in arm. Each widened joint
carries an XML comment giving the CAD value.

Geometry is fitted. For each link on the chain, the link's VISUAL meshes (with
their origins and scales, in the link frame) are merged and their convex hull H
is taken (the meshes are not watertight; the hull is). H is then approximated by
1..MAX_PRIMS primitives: H is cut into slabs across one link-frame axis
(x, y or z; cut positions from a fixed grid of fractions), and each slab (the
exact capped slice of H) gets the one primitive out of {box, cylinder along x,
along y, along z} that best overlaps it, sized so that its volume equals the
slab's volume and centred on the slab's bounding box. Among all axes, cut sets
and primitive counts, the decomposition with the highest IoU with H wins, a
further primitive having to gain EXTRA_PRIM_GAIN of IoU. IoU is estimated on a
fixed regular point grid, so the result is deterministic. Links without visual
geometry (e.g. the tip frames) get none. The root link (it does not move) gets a
single primitive.

So each link's primitive volume equals its hull volume up to rounding and the
overlap of neighbouring primitives; README.md lists, per link, that volume, the
hull volume, their IoU, both bounding boxes and the CAD collision volume.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..limits import TABLE_I, TABLE_I_DEG
from . import CHAINS

SPECS = {
    "kuka": {"urdf": "kuka_iiwa14/kuka_iiwa14.urdf", "paper": "KUKA LBR iiwa 14 R820"},
    "baxter": {"urdf": "baxter/baxter.urdf", "paper": "Rethink Baxter, left arm"},
    "sawyer": {"urdf": "sawyer/sawyer.urdf", "paper": "Rethink Sawyer"},
    "wam": {"urdf": "wam/wam.urdf", "paper": "Barrett WAM 7-DOF"},
}

WIDEN_TO_TABLE_I = True
LIMIT_SLACK = 1e-3  # rad: Table I is printed in rounded degrees
MAX_PRIMS = 3
ROOT_MAX_PRIMS = 1
EXTRA_PRIM_GAIN = 0.02
CUTS_2 = tuple(round(0.15 + 0.05 * i, 2) for i in range(15))  # 0.15 .. 0.85
CUTS_3 = tuple((a, b) for a in (0.2, 0.3, 0.4, 0.5, 0.6) for b in (0.4, 0.5, 0.6, 0.7, 0.8) if b - a >= 0.2 - 1e-9)
GRID_POINTS = 120_000  # points of the IoU grid (over the hull's box, grown by GRID_MARGIN per side)
GRID_MARGIN = 0.2
DECIMALS = 5  # geometry is written (and evaluated) rounded to 10 micrometres
AXES = "xyz"
HALF_PI = repr(math.pi / 2)


# ----------------------------------------------------------------------------- URDF reading


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    if text is None:
        return default
    return tuple(float(v) for v in text.split())


def rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def origin_matrix(el) -> np.ndarray:
    T = np.eye(4)
    if el is not None:
        T[:3, :3] = rpy_matrix(_floats(el.get("rpy"), (0.0, 0.0, 0.0)))
        T[:3, 3] = _floats(el.get("xyz"), (0.0, 0.0, 0.0))
    return T


@dataclass
class CadRobot:
    path: Path
    links: dict  # name -> <link> element
    chain: list  # <joint> elements, root -> tip
    source: str  # first line of SOURCE.txt


def read_cad(folder: Path, robot: str) -> CadRobot:
    from lxml import etree

    path = folder / SPECS[robot]["urdf"]
    tree = etree.parse(str(path))
    root_el = tree.getroot()
    links = {l.get("name"): l for l in root_el.findall("link")}
    parent_joint = {j.find("child").get("link"): j for j in root_el.findall("joint")}
    root, tip = CHAINS[robot]
    chain, link = [], tip
    while link != root:
        j = parent_joint[link]
        chain.append(j)
        link = j.find("parent").get("link")
    source_txt = path.parent / "SOURCE.txt"
    source = source_txt.read_text().splitlines()[0].strip() if source_txt.is_file() else "(no SOURCE.txt)"
    return CadRobot(path, links, chain[::-1], source)


def _load_mesh(path: Path):
    import trimesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return trimesh.load(str(path), force="mesh")


def geometry_mesh(link_el, base: Path, tag: str):
    """Merged ``tag`` (visual/collision) geometry of a link, in the link frame; None if it has none."""
    import trimesh

    parts = []
    for el in link_el.findall(tag):
        geom = el.find("geometry")
        if geom is None:
            continue
        T = origin_matrix(el.find("origin"))
        if geom.find("mesh") is not None:
            m = geom.find("mesh")
            mesh = _load_mesh(base / m.get("filename")).copy()
            scale = _floats(m.get("scale"), (1.0, 1.0, 1.0))
            S = np.diag([*scale, 1.0])
            mesh.apply_transform(T @ S)
        elif geom.find("box") is not None:
            mesh = trimesh.creation.box(extents=_floats(geom.find("box").get("size"), ()), transform=T)
        elif geom.find("cylinder") is not None:
            c = geom.find("cylinder")
            mesh = trimesh.creation.cylinder(radius=float(c.get("radius")), height=float(c.get("length")), transform=T, sections=64)
        elif geom.find("sphere") is not None:
            mesh = trimesh.creation.icosphere(subdivisions=4, radius=float(geom.find("sphere").get("radius")))
            mesh.apply_transform(T)
        else:
            continue
        parts.append(mesh)
    if not parts:
        return None
    return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]


def collision_volume(link_el, base: Path) -> tuple[float, str] | None:
    """CAD collision volume of a link (for reference): analytic for primitives, convex hull for meshes."""
    total, kinds = 0.0, set()
    for el in link_el.findall("collision"):
        geom = el.find("geometry")
        if geom is None:
            continue
        if geom.find("box") is not None:
            total += float(np.prod(_floats(geom.find("box").get("size"), ())))
            kinds.add("box")
        elif geom.find("cylinder") is not None:
            c = geom.find("cylinder")
            total += math.pi * float(c.get("radius")) ** 2 * float(c.get("length"))
            kinds.add("cylinder")
        elif geom.find("sphere") is not None:
            total += 4.0 / 3.0 * math.pi * float(geom.find("sphere").get("radius")) ** 3
            kinds.add("sphere")
        elif geom.find("mesh") is not None:
            m = geom.find("mesh")
            mesh = _load_mesh(base / m.get("filename"))
            scale = _floats(m.get("scale"), (1.0, 1.0, 1.0))
            total += mesh.convex_hull.volume * abs(float(np.prod(scale)))
            kinds.add("mesh hull")
    if not kinds:
        return None
    return total, "+".join(sorted(kinds))


# ----------------------------------------------------------------------------- primitives


@dataclass(frozen=True)
class Prim:
    kind: str  # "box" | "cylinder"
    center: tuple[float, float, float]  # link frame
    size: tuple[float, ...]  # box: (x, y, z); cylinder: (radius, length)
    axis: int = 2  # cylinder axis in the link frame (0 x, 1 y, 2 z)

    @staticmethod
    def make(kind: str, center, size, axis: int = 2) -> "Prim":
        r = lambda v: round(float(v), DECIMALS) + 0.0  # noqa: E731  (+0.0 turns -0.0 into 0.0)
        return Prim(kind, tuple(r(c) for c in center), tuple(r(s) for s in size), axis)

    @property
    def volume(self) -> float:
        if self.kind == "box":
            return float(np.prod(self.size))
        return math.pi * self.size[0] ** 2 * self.size[1]

    @property
    def half_extents(self) -> np.ndarray:
        if self.kind == "box":
            return np.asarray(self.size) / 2.0
        h = np.full(3, self.size[0])
        h[self.axis] = self.size[1] / 2.0
        return h

    def contains(self, pts: np.ndarray) -> np.ndarray:
        d = pts - np.asarray(self.center)
        if self.kind == "box":
            return (np.abs(d) <= np.asarray(self.size) / 2.0).all(axis=1)
        radial = np.delete(d, self.axis, axis=1)
        return (np.abs(d[:, self.axis]) <= self.size[1] / 2.0) & ((radial**2).sum(axis=1) <= self.size[0] ** 2)

    def label(self) -> str:
        if self.kind == "box":
            return "box"
        return f"cyl-{AXES[self.axis]}"


class Grid:
    """Regular points over the hull's (grown) bounding box, with the hull's inside mask."""

    def __init__(self, hull):
        lo, hi = hull.bounds
        ext = hi - lo
        lo, hi = lo - GRID_MARGIN * ext, hi + GRID_MARGIN * ext
        self.h = float(np.prod(hi - lo) / GRID_POINTS) ** (1.0 / 3.0)
        axes = [np.arange(a + self.h / 2, b, self.h) for a, b in zip(lo, hi)]
        self.pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.inside = inside_convex(hull, self.pts)
        self.cell = self.h**3


def inside_convex(hull, pts: np.ndarray) -> np.ndarray:
    """Points inside (or on) a convex mesh, via a Delaunay tetrahedralisation of its vertices."""
    from scipy.spatial import Delaunay

    return Delaunay(np.asarray(hull.vertices)).find_simplex(pts) >= 0


def _slab(hull, axis: int, a: float, b: float):
    """Exact capped slice of the convex hull between planes x_axis = a and x_axis = b."""
    from trimesh.intersections import slice_mesh_plane

    n = np.zeros(3)
    n[axis] = 1.0
    piece = hull
    lo, hi = hull.bounds[0][axis], hull.bounds[1][axis]
    if a > lo + 1e-12:
        piece = slice_mesh_plane(piece, n, n * a, cap=True)
    if b < hi - 1e-12:
        piece = slice_mesh_plane(piece, -n, n * b, cap=True)
    return piece


def _fit_piece(piece, grid: Grid, slab_mask: np.ndarray) -> Prim:
    """Best of {box, cylinder x/y/z}, volume-matched to the piece and centred on its bounding box."""
    V = float(piece.volume)
    lo, hi = piece.bounds
    ext = np.maximum(hi - lo, 1e-6)
    center = (lo + hi) / 2.0
    cands = []
    # Box, keeping the piece's proportions.
    s = (V / float(np.prod(ext))) ** (1.0 / 3.0)
    cands.append(Prim.make("box", center, ext * s))
    for ax in range(3):
        length = ext[ax]
        radius = math.sqrt(V / (math.pi * length))
        cands.append(Prim.make("cylinder", center, (radius, length), ax))
    target = grid.inside & slab_mask
    best, best_iou = None, -1.0
    for p in cands:
        m = p.contains(grid.pts)
        iou = (m & target).sum() / max((m | target).sum(), 1)
        if iou > best_iou + 1e-12:
            best, best_iou = p, iou
    return best


def fit_link(hull, max_prims: int) -> tuple[list[Prim], float, Grid]:
    """Decompose the convex hull into <= max_prims primitives; returns (prims, IoU with the hull, grid)."""
    grid = Grid(hull)
    lo, hi = hull.bounds
    cache: dict = {}

    def piece_prim(axis, fa, fb):
        key = (axis, fa, fb)
        if key not in cache:
            a = lo[axis] + fa * (hi[axis] - lo[axis])
            b = lo[axis] + fb * (hi[axis] - lo[axis])
            piece = _slab(hull, axis, a, b)
            mask = (grid.pts[:, axis] >= a) & (grid.pts[:, axis] <= b)
            prim = _fit_piece(piece, grid, mask) if piece.volume > 0 else None
            cache[key] = (prim, prim.contains(grid.pts) if prim is not None else None)
        return cache[key]

    cut_sets = [()]
    if max_prims >= 2:
        cut_sets += [(c,) for c in CUTS_2]
    if max_prims >= 3:
        cut_sets += list(CUTS_3)
    best, best_score, best_iou = None, -math.inf, 0.0
    for axis in range(3):
        for cuts in cut_sets:
            fr = (0.0, *cuts, 1.0)
            fitted = [piece_prim(axis, fr[i], fr[i + 1]) for i in range(len(fr) - 1)]
            fitted = [(p, m) for p, m in fitted if p is not None]
            prims = [p for p, _ in fitted]
            union = np.zeros(len(grid.pts), dtype=bool)
            for _, m in fitted:
                union |= m
            iou = (union & grid.inside).sum() / max((union | grid.inside).sum(), 1)
            score = iou - EXTRA_PRIM_GAIN * (len(prims) - 1)
            if score > best_score + 1e-12:
                best, best_score, best_iou = prims, score, float(iou)
    return best, best_iou, grid


def union_volume(prims: list[Prim], grid: Grid) -> float:
    m = np.zeros(len(grid.pts), dtype=bool)
    for p in prims:
        m |= p.contains(grid.pts)
    return float(m.sum()) * grid.cell


# ----------------------------------------------------------------------------- limits


def builtin_limits(index: int, lower: float, upper: float) -> tuple[float, float, list[str]]:
    """The built-in joint limits: the CAD ones, widened to Table I where they do not contain it."""
    notes = []
    lo_t, hi_t = TABLE_I[index]
    if WIDEN_TO_TABLE_I and lower > lo_t + LIMIT_SLACK:
        new = math.floor(lo_t * 1e6) / 1e6
        notes.append(f"lower widened from CAD {lower!r} ({math.degrees(lower):.3f} deg) to Table I {TABLE_I_DEG[index, 0]:g} deg")
        lower = new
    if WIDEN_TO_TABLE_I and upper < hi_t - LIMIT_SLACK:
        new = math.ceil(hi_t * 1e6) / 1e6
        notes.append(f"upper widened from CAD {upper!r} ({math.degrees(upper):.3f} deg) to Table I {TABLE_I_DEG[index, 1]:g} deg")
        upper = new
    return lower, upper, notes


# ----------------------------------------------------------------------------- URDF writing


def _fmt(values) -> str:
    return " ".join(repr(float(v) + 0.0) for v in values)


def _prim_xml(p: Prim, tag: str, indent: str) -> list[str]:
    rpy = "0 0 0"
    if p.kind == "cylinder" and p.axis == 0:
        rpy = f"0 {HALF_PI} 0"
    elif p.kind == "cylinder" and p.axis == 1:
        rpy = f"{HALF_PI} 0 0"
    if p.kind == "box":
        shape = f'<box size="{_fmt(p.size)}"/>'
    else:
        shape = f'<cylinder radius="{p.size[0]!r}" length="{p.size[1]!r}"/>'
    return [
        f"{indent}<{tag}>",
        f'{indent}  <origin xyz="{_fmt(p.center)}" rpy="{rpy}"/>',
        f"{indent}  <geometry>{shape}</geometry>",
        f"{indent}</{tag}>",
    ]


def _link_xml(name: str, prims: list[Prim]) -> list[str]:
    if not prims:
        return [f'  <link name="{name}"/>']
    out = [f'  <link name="{name}">']
    for tag in ("visual", "collision"):  # the same primitives in both
        for p in prims:
            out += _prim_xml(p, tag, "    ")
    out.append("  </link>")
    return out


def _comment(robot: str, cad: CadRobot, widened: list[str]) -> list[str]:
    root, tip = CHAINS[robot]
    lines = [
        f"sv-bench built-in robot: {SPECS[robot]['paper']} (chain {root} to {tip}).",
        "",
        "This is an APPROXIMATION made by sv-bench, NOT the manufacturer's CAD model.",
        "Kinematics (joint origins, axes, limits, link and joint names) are the arm's",
        "published kinematics, copied from its public ROS description:",
        f"  {cad.source}",
        "Geometry is PRIMITIVES ONLY (boxes and cylinders, identical in visual and",
        "collision), a few per link, sized from the convex hull of that description's",
        "visual meshes in the link frame (equal volume, best overlap). Volumes computed",
        "from this file (swept volumes included) are APPROXIMATE.",
        "Generated by python -m sv.robots.builtin.derive from the CAD folder; do not",
        "edit by hand. Per-link volumes: sv/robots/builtin/README.md.",
    ]
    if widened:
        lines += ["", "Joint limits differing from the CAD description (widened to contain the", "paper's Table I common range):"]
        lines += [f"  {w}" for w in widened]
    for line in lines:
        if "--" in line:
            raise ValueError(f"'--' cannot appear in an XML comment: {line!r}")
    return ["<!--"] + [f"  {l}".rstrip() for l in lines] + ["-->"]


@dataclass
class LinkReport:
    name: str
    moving: bool
    prims: list
    prim_volume: float  # analytic sum
    union_volume: float  # grid estimate of the union
    hull_volume: float
    iou: float
    prim_extent: tuple
    hull_extent: tuple
    collision: tuple | None


def derive_robot(folder: Path, robot: str) -> tuple[str, list[LinkReport], list[str]]:
    cad = read_cad(folder, robot)
    base = cad.path.parent
    root, tip = CHAINS[robot]
    reports: list[LinkReport] = []

    def link(name: str, moving: bool) -> list[str]:
        el = cad.links[name]
        mesh = geometry_mesh(el, base, "visual")
        prims: list[Prim] = []
        if mesh is not None and len(mesh.vertices) >= 4:
            hull = mesh.convex_hull
            prims, iou, grid = fit_link(hull, MAX_PRIMS if moving else ROOT_MAX_PRIMS)
            plo = np.min([np.asarray(p.center) - p.half_extents for p in prims], axis=0)
            phi = np.max([np.asarray(p.center) + p.half_extents for p in prims], axis=0)
            reports.append(
                LinkReport(
                    name, moving, prims, sum(p.volume for p in prims), union_volume(prims, grid), float(hull.volume), iou,
                    tuple(phi - plo), tuple(hull.extents), collision_volume(el, base),
                )
            )
        else:
            reports.append(LinkReport(name, moving, [], 0.0, 0.0, 0.0, float("nan"), (), (), collision_volume(el, base)))
        return _link_xml(name, prims)

    body = link(root, False)
    widened: list[str] = []
    revolute = 0
    moving = False
    for j in cad.chain:
        name, jtype = j.get("name"), j.get("type")
        o = j.find("origin")
        xyz = _floats(o.get("xyz") if o is not None else None, (0.0, 0.0, 0.0))
        rpy = _floats(o.get("rpy") if o is not None else None, (0.0, 0.0, 0.0))
        parent, child = j.find("parent").get("link"), j.find("child").get("link")
        if jtype == "revolute":
            ax = j.find("axis")
            axis = _floats(ax.get("xyz") if ax is not None else None, (1.0, 0.0, 0.0))
            lim = j.find("limit")
            lower, upper, notes = builtin_limits(revolute, float(lim.get("lower")), float(lim.get("upper")))
            widened += [f"{name}: {n}" for n in notes]
            body += [f'  <joint name="{name}" type="revolute">']
            body += [f"    <!-- {n} -->" for n in notes]
            body += [
                f'    <parent link="{parent}"/>',
                f'    <child link="{child}"/>',
                f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>',
                f'    <axis xyz="{_fmt(axis)}"/>',
                f'    <limit lower="{lower!r}" upper="{upper!r}" effort="{float(lim.get("effort", "0"))!r}" velocity="{float(lim.get("velocity", "0"))!r}"/>',
                "  </joint>",
            ]
            revolute += 1
            moving = True
        elif jtype == "fixed":
            body += [
                f'  <joint name="{name}" type="fixed">',
                f'    <parent link="{parent}"/>',
                f'    <child link="{child}"/>',
                f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>',
                "  </joint>",
            ]
        else:
            raise ValueError(f"{cad.path}: chain joint {name!r} is {jtype}; expected revolute or fixed")
        body += link(child, moving)
    if revolute != 7:
        raise ValueError(f"{cad.path}: chain {root}->{tip} has {revolute} revolute joints, expected 7")
    text = "\n".join(_comment(robot, cad, widened) + [f'<robot name="{robot}">'] + body + ["</robot>", ""])
    return text, reports, widened


# ----------------------------------------------------------------------------- README


def _L(v: float) -> str:
    return f"{v * 1e3:.2f}"


def readme(results: dict) -> str:
    out = [
        "# Built-in robots (primitive approximations)",
        "",
        "Generated by `python -m sv.robots.builtin.derive --from <CAD robots folder> --out sv/robots/builtin`;",
        "do not edit by hand (this file and the four URDFs are rewritten together).",
        "",
        "`kuka.urdf`, `baxter.urdf`, `sawyer.urdf`, `wam.urdf` are APPROXIMATIONS of the paper's arms made by",
        "sv-bench: the kinematics (joint origins, axes, limits, link and joint names) are copied from the arms'",
        "public ROS descriptions (repository and commit in each file's header comment); the geometry is",
        "boxes and cylinders only, fitted per link to the convex hull of the CAD visual meshes (volume-matched",
        "slabs, best IoU; see `derive.py`). Swept volumes computed from them are approximate.",
        "",
        "Columns: primitives of the link; their volume (analytic sum, litres); the union volume (grid estimate,",
        "differs from the sum where primitives overlap); the CAD visual meshes' convex-hull volume; the",
        "ratio primitives/hull; IoU of the primitives with the hull (grid estimate); bounding-box extents",
        "x/y/z in the link frame (mm), primitives vs hull; the CAD collision geometry's volume (primitives:",
        "analytic; meshes: convex hull) for reference. The root link does not move and is ignored by the sweep.",
        "",
        "Links without CAD visual geometry (the tip frames; Baxter's `left_hand` and Sawyer's `right_hand` only",
        "have small collision cylinders) get no primitives. Links hung off the chain in the CAD descriptions",
        "(Sawyer's head on `right_l0`, Baxter's gripper/camera frames and its `*_visual` collision-only links,",
        "Sawyer's `*_2` collision links) are not part of the built-ins.",
        "",
    ]
    for robot, (reports, widened, source) in results.items():
        root, tip = CHAINS[robot]
        out += [f"## {robot}: {SPECS[robot]['paper']}", "", f"Chain `{root}` -> `{tip}`. Source: {source}", ""]
        out += [
            "| link | primitives | prim. L | union L | CAD hull L | ratio | IoU | bbox prim. (mm) | bbox CAD hull (mm) | CAD collision L |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        tp = th = 0.0
        for r in reports:
            col = f"{_L(r.collision[0])} ({r.collision[1]})" if r.collision else "-"
            name = r.name + ("" if r.moving else " (root)")
            if not r.prims:
                out.append(f"| {name} | none (no CAD visual) | - | - | - | - | - | - | - | {col} |")
                continue
            kinds = " + ".join(p.label() for p in r.prims)
            ext_p = "x".join(f"{e * 1e3:.0f}" for e in r.prim_extent)
            ext_h = "x".join(f"{e * 1e3:.0f}" for e in r.hull_extent)
            out.append(
                f"| {name} | {kinds} | {_L(r.prim_volume)} | {_L(r.union_volume)} | {_L(r.hull_volume)} | "
                f"{r.prim_volume / r.hull_volume:.2f} | {r.iou:.2f} | {ext_p} | {ext_h} | {col} |"
            )
            if r.moving:
                tp += r.prim_volume
                th += r.hull_volume
        out += [f"| **moving links** | | **{_L(tp)}** | | **{_L(th)}** | **{tp / th:.2f}** | | | | |", ""]
        if widened:
            out += ["Joint limits widened to contain Table I (the CAD limits are narrower):", ""]
            out += [f"- {w}" for w in widened]
            out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sv.robots.builtin.derive", description=__doc__.split("\n\n")[0])
    ap.add_argument("--from", dest="src", required=True, type=Path, help="CAD robots folder (e.g. /work/shared/robots)")
    ap.add_argument("--out", required=True, type=Path, help="output folder (sv/robots/builtin)")
    ap.add_argument("--robots", nargs="*", default=list(SPECS), choices=list(SPECS))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for robot in args.robots:
        text, reports, widened = derive_robot(args.src, robot)
        (args.out / f"{robot}.urdf").write_text(text)
        results[robot] = (reports, widened, read_cad(args.src, robot).source)
        print(f"{robot}: wrote {args.out / (robot + '.urdf')}", file=sys.stderr)
    table = readme(results)
    if set(args.robots) == set(SPECS):
        (args.out / "README.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
