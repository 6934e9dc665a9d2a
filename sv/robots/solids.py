"""Each moving link's occupied solid, as a signed-distance grid in the link frame.

The rule (it must not depend on a mesh being closed; most CAD meshes are not):

1. Work on a fine lattice of pitch ``q = pitch / SUB`` in the link frame.
2. Primitives (box, cylinder, sphere) need no lattice: their exact signed
   distance is evaluated at the link grid's voxel centres.
3. Meshes are voxelised by their surface: a fine voxel is *surface* when the
   subdivided surface passes through it. Gaps narrower than about two fine
   voxels are sealed by one morphological closing. Every fine voxel that is then
   not connected to the outside of the link's bounding box through empty
   voxels (6-connectivity) is *enclosed*; so is every fine voxel from which
   rays along at least VISIBLE_MIN of the 26 lattice directions hit the
   surface. So a closed shell counts its whole interior, a hollow tube open at
   its ends (the WAM upper arm) counts its bore, a cover shell with cracks or
   small openings counts the space it wraps, and a polygon soup counts what its
   pieces enclose together; space that is open to the outside in more than a
   few directions (a concavity, a wide cup) stays empty.
4. Signed distance on the fine lattice: 0 on surface voxels, minus the
   distance to the nearest surface voxel in enclosed ones, plus it outside.
   Surface voxel centres lie on the surface on average, so the zero level is
   unbiased; the link grid at ``pitch`` takes the fine value at its centres.
   Several elements of one link combine by the minimum (a union).

The sweep kernel samples this grid trilinearly and counts a point as inside
where the distance is <= 0: the boundary lands between voxel centres where the
surface is, instead of on a staircase that a rotating link would smear outward.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RobotError
from .urdf import Geometry, MovingLink, Robot

SUB = 4  # fine voxels per coarse voxel edge
VISIBLE_MIN = 20  # of 26 lattice directions; chosen on the CAD arms (tube bores fill, concavities don't)
ALGORITHM = "surface-close1-fill6-vis20-sdf-v1"  # bump when the rule changes: invalidates caches
MARGIN = 2  # empty link-grid voxels around the geometry's box (voxelize_link)
DIRECTIONS = [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]


@dataclass(frozen=True)
class LinkSolid:
    """Signed distance (m, negative inside) at voxel centres origin + (i + 1/2) * pitch, link frame."""

    name: str
    origin: np.ndarray  # (3,) link-frame coordinates of the grid's min corner
    pitch: float
    sdf: np.ndarray  # (nx, ny, nz) float32

    @property
    def inside(self) -> np.ndarray:
        return self.sdf <= 0

    @property
    def volume(self) -> float:
        """Volume in m^3 by counting inside voxel centres."""
        return float(self.inside.sum()) * self.pitch**3

    @property
    def empty(self) -> bool:
        return not bool(self.inside.any())

    def radius(self) -> float:
        """Largest distance of any inside voxel's corner from the link frame origin."""
        idx = np.argwhere(self.inside)
        if len(idx) == 0:
            return 0.0
        lo = self.origin + idx * self.pitch
        far = np.maximum(np.abs(lo), np.abs(lo + self.pitch))
        return float(np.sqrt((far**2).sum(axis=1)).max())


# ------------------------------------------------------------------ meshes
def _load_mesh(g: Geometry):
    import trimesh

    try:
        mesh = trimesh.load(g.mesh, force="mesh", process=False)
    except Exception as exc:  # trimesh/pycollada raise many types on bad files
        raise RobotError(f"mesh file {g.mesh}: unreadable ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise RobotError(f"mesh file {g.mesh}: contains no triangles")
    mesh = mesh.copy()
    mesh.apply_scale(np.asarray(g.scale))
    mesh.apply_transform(g.origin)
    if not np.isfinite(mesh.vertices).all():
        raise RobotError(f"mesh file {g.mesh}: non-finite vertex coordinates")
    return mesh


def _surface_points(mesh, spacing: float) -> np.ndarray:
    """Points on every triangle on a barycentric lattice no coarser than ``spacing`` along its edges."""
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # (T, 3, 3)
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    steps = np.maximum(1, np.ceil(edges / spacing)).astype(np.int64)
    out = []
    for n in np.unique(steps):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        w = np.stack([i[keep], j[keep], n - i[keep] - j[keep]], axis=1) / n  # (K, 3) barycentric
        group = tri[steps == n]
        for chunk in np.array_split(group, max(1, len(group) * len(w) // 2_000_000 + 1)):
            out.append(np.einsum("kc,tcd->tkd", w, chunk).reshape(-1, 3))
    return np.concatenate(out)


def _primitive_sdf(g: Geometry, points_link: np.ndarray) -> np.ndarray:
    """Exact signed distance of a URDF primitive (negative inside)."""
    inv = np.linalg.inv(g.origin)
    p = points_link @ inv[:3, :3].T + inv[:3, 3]
    if g.kind == "box":
        d = np.abs(p) - np.asarray(g.size) / 2
        return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(axis=-1), 0)
    if g.kind == "cylinder":  # URDF cylinders run along the element's z axis
        r, length = g.size
        d = np.stack([np.hypot(p[..., 0], p[..., 1]) - r, np.abs(p[..., 2]) - length / 2], axis=-1)
        return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(axis=-1), 0)
    if g.kind == "sphere":
        return np.linalg.norm(p, axis=-1) - g.size[0]
    raise ValueError(g.kind)


def _primitive_bounds(g: Geometry) -> np.ndarray:
    if g.kind == "box":
        half = np.asarray(g.size) / 2
    elif g.kind == "cylinder":
        half = np.array([g.size[0], g.size[0], g.size[1] / 2])
    else:
        half = np.full(3, g.size[0])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    world = corners @ g.origin[:3, :3].T + g.origin[:3, 3]
    return np.stack([world.min(axis=0), world.max(axis=0)])


def _shift(a: np.ndarray, d: tuple[int, int, int], step: int) -> np.ndarray:
    """out[x] = a[x + step * d]; reads outside the grid are False."""
    out = np.zeros_like(a)
    src, dst = [], []
    for axis, di in enumerate(d):
        k, n = di * step, a.shape[axis]
        if abs(k) >= n:
            return out
        src.append(slice(max(k, 0), n + min(k, 0)))
        dst.append(slice(max(-k, 0), n - max(k, 0)))
    out[tuple(dst)] = a[tuple(src)]
    return out


def _hit_directions(surface: np.ndarray) -> np.ndarray:
    """For each voxel, along how many of the 26 lattice directions a ray from it meets the surface."""
    count = np.zeros(surface.shape, np.uint8)
    longest = max(surface.shape)
    for d in DIRECTIONS:
        ray = _shift(surface, d, 1)  # ray[x] = surface[x + d]
        step = 1
        while step < longest:  # doubling: ray[x] = any(surface[x + k d] for k in 1..2*step)
            ray |= _shift(ray, d, step)
            step *= 2
        count += ray
    return count


def _mesh_sdf(meshes, origin: np.ndarray, shape: np.ndarray, pitch: float) -> np.ndarray:
    """Signed distance of the meshes' solid (rule in the module docstring) at the link grid's centres."""
    from scipy import ndimage

    q = pitch / SUB
    fine_shape = shape * SUB
    surface = np.zeros(fine_shape, bool)
    for mesh in meshes:
        pts = _surface_points(mesh, spacing=q / 2)
        idx = np.clip(np.floor((pts - origin) / q).astype(np.int64), 0, fine_shape - 1)
        surface[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    closed = ndimage.binary_closing(surface, structure=np.ones((3, 3, 3), bool), iterations=1)
    solid = ndimage.binary_fill_holes(closed) | (_hit_directions(closed) >= VISIBLE_MIN)
    dist = ndimage.distance_transform_edt(~surface).astype(np.float32) * np.float32(q)
    fine = np.where(solid & ~surface, -dist, dist)
    # A coarse centre sits midway between fine centres SUB*i + SUB/2 - 1 and SUB*i + SUB/2.
    lo, hi = SUB // 2 - 1, SUB // 2
    n = shape
    out = np.zeros(n, np.float32)
    for dx in (lo, hi):
        for dy in (lo, hi):
            for dz in (lo, hi):
                out += fine[dx::SUB, dy::SUB, dz::SUB][: n[0], : n[1], : n[2]]
    return out / 8


def voxelize_link(link: MovingLink, pitch: float, margin: int = MARGIN) -> LinkSolid:
    """Signed-distance grid of one link's geometry (see the module docstring for the rule), with ``margin``
    empty voxels around the geometry's box (a reader that needs distances up to D outside the surface needs
    margin > D / pitch + 1: the sweep's, ``sv.sweep.link_margin``)."""
    if not (pitch > 0 and np.isfinite(pitch)):
        raise RobotError(f"voxel pitch must be > 0, got {pitch}")
    meshes = [_load_mesh(g) for g in link.geometry if g.kind == "mesh"]
    prims = [g for g in link.geometry if g.kind != "mesh"]
    if not meshes and not prims:
        return LinkSolid(link.name, np.zeros(3), pitch, np.ones((1, 1, 1), np.float32))
    bounds = [m.bounds for m in meshes] + [_primitive_bounds(g) for g in prims]
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    # Empty voxels of margin on each side: the exterior surrounds the solid and
    # trilinear samples near the box edge see outside values.
    origin = np.floor(lo / pitch) * pitch - margin * pitch
    shape = np.ceil((hi - origin) / pitch).astype(int) + margin
    sdf = np.full(shape, np.inf, np.float32)
    if prims:
        axes = [origin[d] + (np.arange(shape[d]) + 0.5) * pitch for d in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        for g in prims:
            sdf = np.minimum(sdf, _primitive_sdf(g, centres).astype(np.float32))
    if meshes:
        sdf = np.minimum(sdf, _mesh_sdf(meshes, origin, shape, pitch))
    return LinkSolid(link.name, origin, float(pitch), sdf)


# ------------------------------------------------------------------ size, before voxelising
# Peak bytes of voxelize_link per voxel, measured on primitives and CAD meshes (scipy's EDT keeps
# float64 distances and int32 feature indices per fine voxel; primitives keep float64 centres).
PRIMITIVE_BYTES = 144  # per link-grid voxel (a box, the largest, measured 140)
MESH_BYTES = 48  # per fine-lattice voxel (SUB^3 per link-grid voxel)
POINT_BYTES = 72  # per surface sample point of the largest mesh


@dataclass(frozen=True)
class LinkShape:
    """What a link's geometry occupies, from its elements' bounds: known before voxelising."""

    name: str
    lo: np.ndarray  # (3,) link-frame bounding box
    hi: np.ndarray
    has_mesh: bool
    mesh_edges: tuple[np.ndarray, ...] = ()  # per mesh: longest edge of each triangle (sizes the surface sampling)

    @property
    def thickness(self) -> float:
        """Smallest extent of the bounding box: below the voxel pitch the link can fall between samples."""
        return float((self.hi - self.lo).min())

    def radius(self) -> float:
        """Farthest bounding-box corner from the link frame origin."""
        far = np.maximum(np.abs(self.lo), np.abs(self.hi))
        return float(np.sqrt((far**2).sum()))

    def grid_shape(self, pitch: float, margin: int = MARGIN) -> np.ndarray:
        """Link-grid shape voxelize_link makes at ``pitch`` (float: it may be astronomically large)."""
        origin = np.floor(self.lo / pitch) * pitch - margin * pitch
        return np.ceil((self.hi - origin) / pitch) + margin

    def voxelize_bytes(self, pitch: float, margin: int = MARGIN) -> float:
        """Peak memory of voxelize_link at ``pitch``."""
        n = float(np.prod(self.grid_shape(pitch, margin)))
        if not self.has_mesh:
            return n * PRIMITIVE_BYTES
        points = max((_surface_point_count(e, pitch / SUB / 2) for e in self.mesh_edges), default=0.0)
        return n * (PRIMITIVE_BYTES + SUB**3 * MESH_BYTES) + points * POINT_BYTES


def _surface_point_count(edges: np.ndarray, spacing: float) -> float:
    """How many points _surface_points samples on triangles with these longest edges."""
    k = np.maximum(1, np.ceil(edges / spacing))
    return float(((k + 1) * (k + 2) / 2).sum())


def link_shape(link: MovingLink) -> LinkShape | None:
    """Bounds of a link's geometry (meshes are loaded, not voxelised); None without geometry."""
    if not link.geometry:
        return None
    meshes = [_load_mesh(g) for g in link.geometry if g.kind == "mesh"]
    bounds = [m.bounds for m in meshes] + [_primitive_bounds(g) for g in link.geometry if g.kind != "mesh"]
    edges = []
    for m in meshes:
        tri = np.asarray(m.vertices)[np.asarray(m.faces)]
        edges.append(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1))
    return LinkShape(link.name, np.min([b[0] for b in bounds], axis=0), np.max([b[1] for b in bounds], axis=0),
                     bool(meshes), tuple(edges))


# ------------------------------------------------------------------ cache
def _geometry_key(link: MovingLink, pitch: float, margin: int = MARGIN) -> str:
    h = hashlib.sha256()
    key = {"alg": ALGORITHM, "sub": SUB, "pitch": repr(float(pitch))}
    if margin != MARGIN:  # the default's entries keep their names
        key["margin"] = margin
    h.update(json.dumps(key).encode())
    for g in link.geometry:
        h.update(g.kind.encode())
        h.update(np.asarray(g.origin, np.float64).tobytes())
        h.update(json.dumps([list(g.size), list(g.scale)]).encode())
        if g.mesh is not None:
            h.update(hashlib.sha256(Path(g.mesh).read_bytes()).digest())
    return h.hexdigest()[:32]


def link_solids(robot: Robot, pitch: float, cache: Path | None = None, progress=None,
                margin: int = MARGIN) -> list[LinkSolid]:
    """Solids of every moving link, cached on disk by geometry content, pitch and margin; ``progress(1)`` after each."""
    out = []
    for link in robot.links:
        out.append(_cached_solid(link, pitch, cache, margin))
        if progress is not None:
            progress(1)
    return out


def _cached_solid(link: MovingLink, pitch: float, cache: Path | None, margin: int = MARGIN) -> LinkSolid:
    path = None
    if cache is not None:
        path = Path(cache) / "solids" / f"{_geometry_key(link, pitch, margin)}.npz"
        if path.is_file():
            try:
                with np.load(path) as z:
                    return LinkSolid(link.name, z["origin"], float(z["pitch"]), z["sdf"])
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache entry is rebuilt below
    solid = voxelize_link(link, pitch, margin)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, origin=solid.origin, pitch=solid.pitch, sdf=solid.sdf)
        os.replace(tmp, path)
    return solid
