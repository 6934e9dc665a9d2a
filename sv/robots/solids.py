"""Each moving link's occupied solid, as an inside-fraction grid in the link frame.

The rule (it must not depend on a mesh being closed; most CAD meshes are not):

1. Work on a fine lattice of pitch ``q = pitch / SUB`` in the link frame.
2. Primitives (box, cylinder, sphere) are classified exactly: a fine voxel is
   inside when its centre is inside the primitive.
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
4. Fine values: enclosed = 1, surface = 1/2 (a surface voxel is on average
   half inside), outside = 0. The link's grid at ``pitch`` holds the mean of
   each SUB^3 block: the fraction of that voxel inside the solid.

The sweep kernel samples this grid trilinearly and counts a point as inside
where the fraction is >= 1/2, which puts the boundary where the surface is
rather than half a voxel outside it.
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
ALGORITHM = "surface-close1-fill6-vis20-half-v1"  # bump when the rule changes: invalidates caches
DIRECTIONS = [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]


@dataclass(frozen=True)
class LinkSolid:
    """Inside fraction on a regular grid in the link frame; voxel (i, j, k) spans origin + [i, i+1) * pitch."""

    name: str
    origin: np.ndarray  # (3,) link-frame coordinates of the grid's min corner
    pitch: float
    frac: np.ndarray  # (nx, ny, nz) float32 in [0, 1]

    @property
    def volume(self) -> float:
        """Volume in m^3 (sum of inside fractions)."""
        return float(self.frac.sum(dtype=np.float64)) * self.pitch**3

    @property
    def empty(self) -> bool:
        return not bool((self.frac > 0).any())

    def corners(self) -> np.ndarray:
        """(8, 3) corners of the grid box in the link frame."""
        hi = self.origin + np.array(self.frac.shape) * self.pitch
        return np.array([[x, y, z] for x in (self.origin[0], hi[0]) for y in (self.origin[1], hi[1]) for z in (self.origin[2], hi[2])])

    def radius(self) -> float:
        """Largest distance of any occupied voxel corner from the link frame origin."""
        idx = np.argwhere(self.frac > 0)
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


def _primitive_inside(g: Geometry, points_link: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(g.origin)
    p = points_link @ inv[:3, :3].T + inv[:3, 3]
    if g.kind == "box":
        return (np.abs(p) <= np.asarray(g.size) / 2).all(axis=-1)
    if g.kind == "cylinder":  # URDF cylinders run along the element's z axis
        r, length = g.size
        return (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r) & (np.abs(p[..., 2]) <= length / 2)
    if g.kind == "sphere":
        return (p**2).sum(axis=-1) <= g.size[0] ** 2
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


def voxelize_link(link: MovingLink, pitch: float) -> LinkSolid:
    """Inside-fraction grid of one link's geometry (see the module docstring for the rule)."""
    from scipy import ndimage

    if not (pitch > 0 and np.isfinite(pitch)):
        raise RobotError(f"voxel pitch must be > 0, got {pitch}")
    meshes = [(_load_mesh(g)) for g in link.geometry if g.kind == "mesh"]
    prims = [g for g in link.geometry if g.kind != "mesh"]
    if not meshes and not prims:
        return LinkSolid(link.name, np.zeros(3), pitch, np.zeros((1, 1, 1), np.float32))
    bounds = [m.bounds for m in meshes] + [_primitive_bounds(g) for g in prims]
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    # One empty coarse voxel of margin on each side so the exterior surrounds the solid.
    origin = np.floor(lo / pitch) * pitch - pitch
    shape = (np.ceil((hi - origin) / pitch).astype(int) + 1) * SUB
    q = pitch / SUB
    fine = np.zeros(shape, np.float32)

    if prims:
        axes = [origin[d] + (np.arange(shape[d]) + 0.5) * q for d in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        for g in prims:
            fine[_primitive_inside(g, centres)] = 1.0
    if meshes:
        surface = np.zeros(shape, bool)
        for mesh in meshes:
            pts = _surface_points(mesh, spacing=q / 2)
            idx = np.floor((pts - origin) / q).astype(np.int64)
            idx = np.clip(idx, 0, np.array(shape) - 1)
            surface[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        closed = ndimage.binary_closing(surface, structure=np.ones((3, 3, 3), bool), iterations=1)
        solid = ndimage.binary_fill_holes(closed) | (_hit_directions(closed) >= VISIBLE_MIN)
        enclosed = solid & ~surface
        fine = np.maximum(fine, np.where(enclosed, 1.0, np.where(surface, 0.5, 0.0)).astype(np.float32))

    n = shape // SUB
    frac = fine.reshape(n[0], SUB, n[1], SUB, n[2], SUB).mean(axis=(1, 3, 5), dtype=np.float64).astype(np.float32)
    return LinkSolid(link.name, origin, float(pitch), frac)


# ------------------------------------------------------------------ cache
def _geometry_key(link: MovingLink, pitch: float) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"alg": ALGORITHM, "sub": SUB, "pitch": repr(float(pitch))}).encode())
    for g in link.geometry:
        h.update(g.kind.encode())
        h.update(np.asarray(g.origin, np.float64).tobytes())
        h.update(json.dumps([list(g.size), list(g.scale)]).encode())
        if g.mesh is not None:
            h.update(hashlib.sha256(Path(g.mesh).read_bytes()).digest())
    return h.hexdigest()[:32]


def link_solids(robot: Robot, pitch: float, cache: Path | None = None) -> list[LinkSolid]:
    """Solids of every moving link, cached on disk by geometry content and pitch."""
    out = []
    for link in robot.links:
        path = None
        if cache is not None:
            path = Path(cache) / "solids" / f"{_geometry_key(link, pitch)}.npz"
            if path.is_file():
                try:
                    with np.load(path) as z:
                        out.append(LinkSolid(link.name, z["origin"], float(z["pitch"]), z["frac"]))
                    continue
                except (OSError, ValueError, KeyError):
                    pass  # a damaged cache entry is rebuilt below
        solid = voxelize_link(link, pitch)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez_compressed(tmp, origin=solid.origin, pitch=solid.pitch, frac=solid.frac)
            os.replace(tmp, path)
        out.append(solid)
    return out
