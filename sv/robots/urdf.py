"""Robot descriptions: load a URDF (yourdfpy), select the moving chain, collect its geometry.

Only the chain root -> tip moves, and only the links whose pose depends on a
chain joint sweep (every chain link after the first revolute joint, including
links hung on the chain by fixed joints, such as the tip). Links off the chain
(a second arm, a head, cameras on side branches) and links before the first
revolute joint are ignored: they do not move in the paper's experiments.
"""

from __future__ import annotations

import hashlib
import io
import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from ..errors import RobotError

GEOMETRY_CHOICES = ("visual", "collision")
MESH_SUFFIXES = (".stl", ".dae", ".obj", ".ply", ".off", ".glb", ".gltf")


@dataclass(frozen=True)
class Geometry:
    """One visual/collision element of a link, in the link frame."""

    kind: str  # "box" | "cylinder" | "sphere" | "mesh"
    origin: np.ndarray  # 4x4, element frame in link frame
    size: tuple[float, ...] = ()  # box: (x, y, z); cylinder: (radius, length); sphere: (radius,)
    mesh: Path | None = None
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    uri: str = ""  # a mesh's package:// URI as the URDF gives it (it names the mesh in Robot.sources)


@dataclass(frozen=True)
class ChainJoint:
    name: str
    origin: np.ndarray  # 4x4: parent revolute frame (or root) -> this joint frame at q = 0
    axis: np.ndarray  # unit 3-vector in the joint frame
    lower: float
    upper: float
    # <mimic>: q = multiplier * q[source] + offset, source an index into Robot.joints; not sampled
    mimic: tuple[int, float, float] | None = None


@dataclass(frozen=True)
class MovingLink:
    name: str
    joint: int  # index of the last revolute joint before this link
    offset: np.ndarray  # 4x4: that joint's frame -> link frame (fixed joints folded in)
    geometry: tuple[Geometry, ...]
    fixed: bool = False  # hung on the chain by a fixed joint (a frame such as a tool flange when it has no geometry)


@dataclass(frozen=True)
class Robot:
    """A serial chain of revolute joints with the geometry that moves with it."""

    name: str
    urdf: Path
    root: str
    tip: str
    joints: tuple[ChainJoint, ...]  # every revolute joint of the chain, in FK order (mimic joints included)
    links: tuple[MovingLink, ...]
    geometry_source: str  # "visual" | "collision"
    approximate: bool = False  # True for the built-in primitive approximations
    sources: dict = field(default_factory=dict)  # relative path -> sha256 of the URDF and every mesh used

    @property
    def free_joints(self) -> tuple[ChainJoint, ...]:
        """The joints a configuration gives (sampled); mimic joints follow them."""
        return tuple(j for j in self.joints if j.mimic is None)

    @property
    def dof(self) -> int:
        return len(self.free_joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.free_joints)

    @property
    def limits(self) -> np.ndarray:
        """(dof, 2) URDF joint limits in radians."""
        return np.array([(j.lower, j.upper) for j in self.free_joints], dtype=np.float64)

    @property
    def shapeless_links(self) -> tuple[str, ...]:
        """Moving bodies (children of a revolute joint) with no geometry: they add nothing to an SV."""
        return tuple(l.name for l in self.links if not l.geometry and not l.fixed)

    def expand(self, q: np.ndarray) -> np.ndarray:
        """(..., dof) configurations -> (..., len(joints)) values of every chain joint (mimic joints filled in).

        Affine, so a straight line in the free joints is a straight line in all of them.
        """
        q = np.asarray(q, dtype=np.float64)
        if len(self.free_joints) == len(self.joints):
            return q  # no mimic joints: the configuration itself (bit-for-bit)
        free = [i for i, j in enumerate(self.joints) if j.mimic is None]
        out = np.zeros(q.shape[:-1] + (len(self.joints),))
        out[..., free] = q
        for i, j in enumerate(self.joints):
            if j.mimic is not None:
                src, mult, off = j.mimic
                out[..., i] = mult * out[..., src] + off
        return out

    def describe(self) -> dict:
        """JSON-able provenance for dataset metadata and reports."""
        return {
            "name": self.name,
            "urdf": str(self.urdf),
            "chain": [self.root, self.tip],
            "joints": list(self.joint_names),
            **({"mimic_joints": {j.name: {"joint": self.joints[j.mimic[0]].name, "multiplier": j.mimic[1],
                                          "offset": j.mimic[2]} for j in self.joints if j.mimic is not None}}
               if self.dof != len(self.joints) else {}),
            "moving_links": [l.name for l in self.links],
            "geometry": self.geometry_source,
            "approximate": self.approximate,
            "sources": dict(self.sources),
        }


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _parse(path: Path):
    import yourdfpy

    if not path.is_file():
        raise RobotError(f"URDF file {path} does not exist")
    text = path.read_bytes()
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as exc:
        raise RobotError(f"{path}: not valid XML ({exc})") from None
    _check_unique_names(root, path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            urdf = yourdfpy.URDF.load(io.BytesIO(text), load_meshes=False, build_scene_graph=False)
    except Exception as exc:  # yourdfpy raises assorted types on malformed URDF
        raise RobotError(f"{path}: not a readable URDF ({exc.__class__.__name__}: {exc})") from None
    if urdf.robot is None or not urdf.robot.links:
        raise RobotError(f"{path}: URDF has no links")
    return urdf.robot


def _check_unique_names(root, path: Path) -> None:
    """A repeated link or joint name makes the tree ambiguous (it used to surface as "joint graph has a cycle")."""
    for tag in ("link", "joint"):
        seen = set()
        for el in root.findall(tag):
            name = el.get("name")
            if name in seen:
                raise RobotError(f"{path}: duplicate {tag} name {name!r}")
            seen.add(name)


def _chain(robot, path: Path, root: str, tip: str) -> list:
    links = {l.name for l in robot.links}
    for label, name in (("root", root), ("tip", tip)):
        if name not in links:
            raise RobotError(f"{path}: {label} link {name!r} not found (links: {', '.join(sorted(links))})")
    parent_joint = {j.child: j for j in robot.joints}
    chain, link = [], tip
    while link != root:
        joint = parent_joint.get(link)
        if joint is None:
            raise RobotError(f"{path}: no kinematic chain from {root!r} to {tip!r} (reached {link!r})")
        chain.append(joint)
        link = joint.parent
        if len(chain) > len(robot.joints):
            raise RobotError(f"{path}: joint graph has a cycle near {link!r}")
    return chain[::-1]


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    c, s = math.cos(angle), math.sin(angle)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def _find_package(path: Path, uri: str, package_path: tuple[Path, ...]) -> Path:
    """package://NAME/rest -> DIR/NAME/rest or DIR/rest (DIR named NAME), for the first DIR of the package path."""
    package, _, rest = uri[len("package://"):].partition("/")
    if not package or not rest:
        raise RobotError(f"{path}: mesh {uri!r} is not package://NAME/path")
    for folder in package_path:
        for base in (folder / package, folder if folder.name == package else None):
            if base is not None and base.is_dir():
                return (base / rest).absolute()  # a relative --package-path is the cwd's, not the URDF's folder
    searched = ", ".join(str(f) for f in package_path) or "no folders"
    raise RobotError(f"{path}: mesh {uri!r}: package {package!r} not found on the package path ({searched}); "
                     f"give --package-path DIR, a folder holding {package}/ or the {package} folder itself")


def _resolve_mesh(path: Path, filename: str, package_path: tuple[Path, ...] = ()) -> Path:
    name = filename
    if name.startswith("file://"):
        name = name[len("file://") :]
    mesh = _find_package(path, name, package_path) if name.startswith("package://") else Path(name)
    if not mesh.is_absolute():
        mesh = path.parent / mesh
    if mesh.suffix.lower() not in MESH_SUFFIXES:
        raise RobotError(f"{path}: mesh {filename!r} has unsupported format {mesh.suffix!r}")
    if not mesh.is_file():
        raise RobotError(f"{path}: mesh file {mesh} does not exist")
    return mesh


def _geometry(link, path: Path, source: str, package_path: tuple[Path, ...] = ()) -> tuple[Geometry, ...]:
    out = []
    elements = link.visuals if source == "visual" else link.collisions
    for el in elements:
        g = el.geometry
        origin = np.asarray(el.origin if el.origin is not None else np.eye(4), dtype=np.float64)
        if g is None:
            continue
        if g.box is not None:
            size = tuple(float(v) for v in g.box.size)
            out.append(Geometry("box", origin, size))
        elif g.cylinder is not None:
            out.append(Geometry("cylinder", origin, (float(g.cylinder.radius), float(g.cylinder.length))))
        elif g.sphere is not None:
            out.append(Geometry("sphere", origin, (float(g.sphere.radius),)))
        elif g.mesh is not None:
            scale = g.mesh.scale
            if scale is None:
                scale = (1.0, 1.0, 1.0)
            elif np.isscalar(scale):
                scale = (float(scale),) * 3
            uri = g.mesh.filename if g.mesh.filename.startswith("package://") else ""
            out.append(Geometry("mesh", origin, (), _resolve_mesh(path, g.mesh.filename, package_path),
                                tuple(float(s) for s in scale), uri))
    for g in out:
        # A negative mesh scale mirrors the mesh (URDFs use it for left/right parts); zero flattens it.
        dims = g.size if g.kind != "mesh" else tuple(abs(v) for v in g.scale)
        if not all(math.isfinite(v) and v > 0 for v in dims):
            raise RobotError(f"{path}: link {link.name!r} has a {g.kind} with zero, negative or NaN size "
                             f"{g.size if g.kind != 'mesh' else g.scale}")
    return tuple(out)


def _resolve_mimics(joints: list[ChainJoint], mimics: dict, path: Path, chain: str) -> list[ChainJoint]:
    """Each <mimic> joint as (free source joint index, multiplier, offset), following mimics of mimics."""
    if not mimics:
        return joints
    index = {j.name: i for i, j in enumerate(joints)}

    def follow(name: str, seen: tuple) -> tuple[int, float, float]:
        m = mimics[name]
        if m.joint not in index:
            raise RobotError(f"{path}: joint {name!r} mimics {m.joint!r}, which is not a revolute joint of the chain {chain}")
        mult = 1.0 if m.multiplier is None else float(m.multiplier)
        off = 0.0 if m.offset is None else float(m.offset)
        if not (math.isfinite(mult) and math.isfinite(off)):
            raise RobotError(f"{path}: joint {name!r} has a non-finite <mimic> multiplier or offset ({mult}, {off})")
        if m.joint not in mimics:
            return index[m.joint], mult, off
        if m.joint in seen:
            raise RobotError(f"{path}: <mimic> joints {' -> '.join(seen + (m.joint,))} form a loop")
        src, mult2, off2 = follow(m.joint, seen + (m.joint,))
        return src, mult * mult2, mult * off2 + off  # q = mult * (mult2 * q_src + off2) + off

    return [replace(j, mimic=follow(j.name, (j.name,))) if j.name in mimics else j for j in joints]


def _source_name(g: Geometry, path: Path) -> str:
    """A mesh's name in Robot.sources: its package:// URI (portable across machines), else relative to the URDF,
    else absolute."""
    if g.uri:
        return g.uri
    return str(g.mesh.relative_to(path.parent)) if g.mesh.is_relative_to(path.parent) else str(g.mesh)


def load_robot(
    path: str | Path,
    root: str,
    tip: str,
    *,
    name: str | None = None,
    geometry: str = "visual",
    approximate: bool = False,
    package_path=(),
) -> Robot:
    """Load the chain root -> tip of a URDF. Raises RobotError with a one-line reason.

    ``package_path``: folders for package:// mesh URIs (settings.package_path). A continuous joint, or a
    revolute joint with no <limit lower upper>, has limits (-inf, inf): its sampling range must come from
    Table I or a ranges file (datasets.generate.sampling_ranges).
    """
    path = Path(path)
    package_path = tuple(Path(p) for p in package_path)
    if geometry not in GEOMETRY_CHOICES:
        raise RobotError(f"geometry must be one of {', '.join(GEOMETRY_CHOICES)}, got {geometry!r}")
    robot = _parse(path)
    chain = _chain(robot, path, root, tip)
    link_by_name = {l.name: l for l in robot.links}

    joints: list[ChainJoint] = []
    links: list[MovingLink] = []
    mimics = {}  # joint name -> yourdfpy Mimic
    pending = np.eye(4)  # fixed transforms since the last revolute joint frame (or the root)
    sources = {path.name: _sha256(path)}
    for j in chain:
        origin = np.asarray(j.origin if j.origin is not None else np.eye(4), dtype=np.float64)
        if j.type in ("revolute", "continuous"):
            axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
            norm = np.linalg.norm(axis)
            if not math.isfinite(norm) or norm < 1e-9:
                raise RobotError(f"{path}: joint {j.name!r} has a zero or NaN axis {tuple(axis)}")
            if j.type == "continuous" or j.limit is None or (j.limit.lower is None and j.limit.upper is None):
                lower, upper = -math.inf, math.inf  # no limits: the sampling range says where it goes
            else:
                if j.limit.lower is None or j.limit.upper is None:
                    raise RobotError(f"{path}: revolute joint {j.name!r} has only one of <limit lower upper>")
                lower, upper = float(j.limit.lower), float(j.limit.upper)
                if not (math.isfinite(lower) and math.isfinite(upper)):
                    raise RobotError(f"{path}: joint {j.name!r} has non-finite limits ({lower}, {upper})")
                if lower > upper:
                    raise RobotError(f"{path}: joint {j.name!r} has inverted limits lower={lower} > upper={upper}")
            joints.append(ChainJoint(j.name, pending @ origin, axis / norm, lower, upper))
            if j.mimic is not None:
                mimics[j.name] = j.mimic
            pending = np.eye(4)
        elif j.type == "fixed":
            pending = pending @ origin
        else:
            raise RobotError(f"{path}: joint {j.name!r} in chain {root}->{tip} is {j.type}; only revolute and fixed joints are supported")
        if joints:  # the child moves once any revolute joint precedes it
            geoms = _geometry(link_by_name[j.child], path, geometry, package_path)
            for g in geoms:
                if g.mesh is not None:
                    sources[_source_name(g, path)] = _sha256(g.mesh)
            links.append(MovingLink(j.child, len(joints) - 1, pending.copy(), geoms, fixed=j.type == "fixed"))
    if not joints:
        raise RobotError(f"{path}: chain {root}->{tip} has no revolute joints")
    joints = _resolve_mimics(joints, mimics, path, f"{root}->{tip}")
    if not any(l.geometry for l in links):
        raise RobotError(f"{path}: no {geometry} geometry on the moving links of {root}->{tip}")
    return Robot(
        name=name or path.stem,
        urdf=path,
        root=root,
        tip=tip,
        joints=tuple(joints),
        links=tuple(links),
        geometry_source=geometry,
        approximate=approximate,
        sources=sources,
    )


def forward_kinematics(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Reference FK in numpy: (n, dof) radians -> (n, n_links, 4, 4) link poses in the root frame.

    The engine uses the Warp kernel in sv_kernels.fk; this one is for checks and host-side bounds.
    """
    q = robot.expand(np.atleast_2d(np.asarray(q, dtype=np.float64)))
    out = np.empty((len(q), len(robot.links), 4, 4))
    for n, cfg in enumerate(q):
        frames = []
        T = np.eye(4)
        for j, angle in zip(robot.joints, cfg):
            R = np.eye(4)
            R[:3, :3] = _axis_rotation(j.axis, float(angle))
            T = T @ j.origin @ R
            frames.append(T)
        for i, link in enumerate(robot.links):
            out[n, i] = frames[link.joint] @ link.offset
    return out


def require_dof(robot: Robot, dof: int = 7) -> None:
    """The paper's grid needs 7 revolute joints; say which joints were found otherwise."""
    if robot.dof != dof:
        raise RobotError(
            f"{robot.urdf}: chain {robot.root}->{robot.tip} has {robot.dof} revolute joints "
            f"({', '.join(robot.joint_names)}); the paper's grid needs {dof}"
        )
