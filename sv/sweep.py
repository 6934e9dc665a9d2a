"""Swept volume (paper Eq. 1) on an occupancy grid, computed by the Warp kernels.

SV(c1, c2) = |union over t in [0, 1] of V(c((1-t) c1 + t c2))|, measured (the default
estimator, "count") as the number of voxels of size h whose centre lies inside some
moving link at some time step, times h^3, in litres. The "fraction" estimator keeps per
voxel the minimum over time steps of the links' signed distance and sums the voxel's
smoothed-Heaviside fraction clamp(1/2 - d/h, 0, 1): O(h^2) per unit of surface where
counting is O(h), on a fixed grid phase, so the SV is a continuous function of the pair.
Time steps are adaptive per trajectory: no point of any moving link moves more than
``step_fraction * h`` between two consecutive steps (bound: joint deltas x reach beyond each joint).

Host code here only stages arrays and picks chunk sizes; kernels/ does the work.
Memory is bounded whatever the number of pairs: trajectories are processed in chunks whose
grids fit ``grid_bytes`` (one bit a voxel for "count", a float32 distance for "fraction": 32x),
and time steps in blocks of ``max_steps``; see ``SweepConfig`` for the bound. What a robot needs at a given
h (link solids, one trajectory's grid) is estimated from its geometry before
anything is allocated (``footprint``), and refused above the memory limit.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import math
import os
import re
import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np

from . import settings
from .errors import ConfigError
from .robots.solids import MARGIN, LinkShape, LinkSolid, link_shape, link_solids
from .robots.urdf import Robot
from .trajectories import reach_bounds, step_counts, step_schedule

DEFAULT_H = 0.02  # metres; see reports/performance.md and the convergence test for the choice
DEFAULT_STEP_FRACTION = 0.5
POSE_BYTES = 7 * 8  # one transformd
STEP_BYTES = 64  # host bytes per time step of a chunk's schedule (step_schedule's arrays and temporaries)
# Voxel visits per kernel launch (~1 s on a 2-core CPU): bounds a launch's time so progress can be
# reported at tiny h, where one pair is many minutes of work; results do not depend on it.
LAUNCH_WORK = {"cpu": 2e8, "cuda": 1e11}
DEVICE_MEMORY_FRACTION = 0.9  # of a CUDA device's memory that one run may plan to use
ENGINE_VERSION = "1"  # bump when the numbers the engine produces change
ESTIMATORS = ("count", "fraction")
DEFAULT_ESTIMATOR = "count"  # datasets record the estimator only when it is not this one (their keys stay)
# Grid phase of every "fraction" trajectory, in voxels: fixed so the SV is continuous in the pair (a
# hash of the pair's bytes is not); generic so the lattice does not line up with the base joint's axis.
FIXED_PHASE = (0.381966, 0.618034, 0.236068)
DIST_BYTES = 4  # min-distance per voxel of a "fraction" grid (a float32 as an int32 key: distance_keys)
# Link grid pitch h / LINK_DIVISIONS[estimator]. The fraction ramp reads the link distance within h/2 of the
# surface, where a trilinear sample of an h/2 grid rounds edges and thin parts off (the static CAD Kuka at
# h = 0.02: -1.7 % against h = 0.005 with h/2, -0.9 % with h/4, -0.8 % with h/8); counting centres is
# limited by the world grid, and its datasets (data/paper) keep h/2. The sampling cost does not change.
LINK_DIVISIONS = {"count": 2, "fraction": 4}
# Bumped when one estimator's numbers change (part of a dataset's key for that estimator only, so the
# default estimator's datasets keep their keys): fraction 2 = link grids at h/4; 3 = their margin reaches
# past h/2 (``link_margin``; with 2 pitches the ramp was cut off 3h/8 outside faces on the link grid's box);
# 4 = voxels swept through with their six neighbours count whole (kernels/fraction.py: thin parts' sweeps);
# 5 = the boundary of a thin part's sweep takes the depth its outside neighbours see (distances kept to h out).
ESTIMATOR_REVISIONS = {"count": 1, "fraction": 5}
CUDA_DRIVER_NOTICE = b"Could not find or load the NVIDIA CUDA driver"


def warp_runtime(device: str | None = None):
    """The warp module, initialised once (quiet, forward only); public for the engine benchmarks.

    With ``device="cpu"`` Warp's native notice that no CUDA driver was found is dropped: the
    user asked for the CPU. (Warp has no setting to skip the driver probe.)
    """
    import warp as wp

    if not getattr(warp_runtime, "ready", False):
        wp.config.log_level = logging.WARNING  # no banner or per-module compile lines on stdout
        wp.config.enable_backward = False  # no adjoints needed: faster compiles
        with _dropping_native_lines(CUDA_DRIVER_NOTICE) if device == "cpu" else contextlib.nullcontext():
            wp.init()
        warp_runtime.ready = True
    return wp


@contextlib.contextmanager
def _dropping_native_lines(needle: bytes):
    """Pass on what native code writes to stdout/stderr meanwhile, less the lines holding ``needle``."""
    sys.stdout.flush()
    sys.stderr.flush()
    redirected = []  # (fd, saved copy, capture file)
    try:
        for fd in (1, 2):
            saved = os.dup(fd)
            capture = tempfile.TemporaryFile()
            os.dup2(capture.fileno(), fd)
            redirected.append((fd, saved, capture))
    except OSError:
        pass  # a closed stdout/stderr: whatever was redirected is restored below
    try:
        yield
    finally:
        with contextlib.suppress(Exception):
            ctypes.CDLL(None).fflush(None)  # C stdio buffers reach the capture files
        for fd, saved, capture in redirected:
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            kept = b"".join(line for line in capture.read().splitlines(keepends=True) if needle not in line)
            capture.close()
            if kept:
                os.write(fd, kept)


def resolve_device(device: str | None) -> str:
    if device not in (None, "", "auto", "cpu") and not re.fullmatch(r"cuda(:\d+)?", str(device)):
        raise ConfigError(f"--device must be cpu, cuda or cuda:N, got {device!r}")
    wp = warp_runtime(device)
    if device == "cpu":
        return device
    count = wp.get_cuda_device_count()
    if device in (None, "", "auto"):
        return "cuda:0" if count > 0 else "cpu"
    if count == 0:
        raise ConfigError(f"--device {device}: no CUDA device is available here (use cpu)")
    device = device if device != "cuda" else "cuda:0"
    if int(device.split(":")[1]) >= count:
        raise ConfigError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return device


@dataclass(frozen=True)
class SweepConfig:
    h: float = DEFAULT_H
    step_fraction: float = DEFAULT_STEP_FRACTION
    device: str | None = None  # None: CUDA when present, else CPU
    grid_bytes: int | None = None  # trajectory grids per chunk; None: 256 MiB on CPU, 2 GiB on CUDA
    max_steps: int | None = None  # time steps per kernel launch; None: 2^18 on CPU, 2^21 on CUDA
    estimator: str = DEFAULT_ESTIMATOR  # "count" (voxel centres) or "fraction" (sub-voxel, see the module doc)
    # Link grids at h / link_division; None: LINK_DIVISIONS[estimator], what datasets use (a benchmark's
    # reference at a tiny h, where h/4 grids would not fit in memory, may take 2).
    link_division: int | None = None

    def __post_init__(self):
        if not (_is_number(self.h) and math.isfinite(self.h) and self.h > 0):
            raise ConfigError(f"voxel size h must be a positive number of metres, got {self.h!r}")
        if not (_is_number(self.step_fraction) and 0 < self.step_fraction <= 1):
            raise ConfigError(f"step_fraction must be in (0, 1], got {self.step_fraction!r}")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        for name in ("grid_bytes", "max_steps", "link_division"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")

    def budgets(self, device: str) -> tuple[int, int]:
        cuda = device.startswith("cuda")
        grid = self.grid_bytes or (2 << 30 if cuda else 256 << 20)
        steps = self.max_steps or (1 << 21 if cuda else 1 << 18)
        return grid, steps


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


# ------------------------------------------------------------------ memory, before allocation
Need = tuple[str, float]  # (what, bytes)


@dataclass
class Footprint:
    """Memory a run needs, from geometry alone: what is held throughout plus the largest of the phases
    that come one at a time (voxelising a link, sweeping a chunk, writing a dataset). On CPU the
    engine's device memory is host memory."""

    held: list[Need] = field(default_factory=list)
    phases: list[list[Need]] = field(default_factory=list)
    device_held: list[Need] = field(default_factory=list)
    device_phases: list[list[Need]] = field(default_factory=list)

    def __add__(self, other: "Footprint") -> "Footprint":
        return Footprint(self.held + other.held, self.phases + other.phases,
                         self.device_held + other.device_held, self.device_phases + other.device_phases)

    @staticmethod
    def _peak(held, phases) -> float:
        return sum(b for _, b in held) + max((sum(b for _, b in p) for p in phases), default=0.0)

    def host(self) -> float:
        return self._peak(self.held, self.phases)

    def device(self) -> float:
        return self._peak(self.device_held, self.device_phases)

    def largest(self, device: bool = False) -> str:
        held, phases = (self.device_held, self.device_phases) if device else (self.held, self.phases)
        what, size = max([*held, *(n for p in phases for n in p)], key=lambda n: n[1])
        return f"{what}: {format_bytes(size)}"


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB"):
        if n < 1024 or unit == "ZiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.3g} ZiB"


def robot_shapes(robot: Robot) -> dict[str, LinkShape]:
    """Bounds of every moving link that has geometry (meshes are read, not voxelised)."""
    return {l.name: s for l in robot.links if (s := link_shape(l)) is not None}


def geometric_reach(robot: Robot, shapes: dict[str, LinkShape], h: float) -> np.ndarray:
    """reach_bounds from the geometry's bounds, not bounding the solids' (known only once voxelised)."""
    # A solid's radius counts whole inside voxels (pitch h/2): at most a voxel diagonal beyond the geometry.
    return reach_bounds(robot, {n: s.radius() + h / 2 * math.sqrt(3) for n, s in shapes.items()})


def grid_size(robot: Robot, shapes: dict[str, LinkShape], h: float) -> float:
    """Edge in voxels of the occupancy grid Grid.around makes, from the geometry's bounds (inf if absurd)."""
    edge = 2 * (float(geometric_reach(robot, shapes, h)[0]) + h) / h
    return float(math.ceil(edge) + 3) if math.isfinite(edge) else math.inf


def footprint(robot: Robot, config: SweepConfig, device: str, shapes: dict[str, LinkShape],
              pairs_per_call: int, max_travel: float | None = None) -> Footprint:
    """Memory of SweptVolumeEngine(robot, config) and of volumes() on ``pairs_per_call`` pairs, before either runs.

    ``max_travel``: the longest joint-space motion (sum_j |dq_j| R_j, metres) of the pairs, which sizes the
    time-step schedule; None leaves it out.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # absurd sizes become inf, and are refused
        return _footprint(robot, config, device, shapes, pairs_per_call, max_travel)


def link_division(config) -> int:
    """Link-grid voxels per world voxel edge for ``config`` (a SweepConfig): LINK_DIVISIONS[estimator] unless it says
    otherwise."""
    return config.link_division or LINK_DIVISIONS[config.estimator]


def link_pitch(config) -> float:
    """The link grids' pitch for ``config``: h / link_division(config)."""
    return config.h / link_division(config)


def link_margin(config) -> int:
    """Empty link-grid voxels around each link's geometry for ``config``: the fraction estimator reads distances
    up to h outside the surface (the ramp h/2, the depth fit its neighbours' h), and the sweep samples a link grid
    only inside its voxel-centre box (half a pitch in from its faces, where every trilinear sample has its eight
    neighbours), so that box must reach more than h = division pitches out: division + 1 pitches (count: only
    the inside matters, the default 2)."""
    if config.estimator == "count":
        return MARGIN
    return max(MARGIN, link_division(config) + 1)


def _footprint(robot, config, device, shapes, pairs_per_call, max_travel) -> Footprint:
    pitch, margin, fp = link_pitch(config), link_margin(config), Footprint()
    if shapes:
        biggest = max(shapes.values(), key=lambda s: s.voxelize_bytes(pitch, margin))
        dims = "x".join(f"{v:.0f}" for v in biggest.grid_shape(pitch, margin))
        fp.phases.append([(f"voxelising {robot.name} link {biggest.name} ({dims} voxels at pitch {pitch:g} m)",
                           biggest.voxelize_bytes(pitch, margin))])
        solids = sum(float(np.prod(s.grid_shape(pitch, margin))) * 4 for s in shapes.values())
        fp.held.append((f"{robot.name} link solids", 2 * solids))  # the solids and their flat copy
        fp.device_held.append((f"{robot.name} staged link solids", solids))
    n = grid_size(robot, shapes, config.h)
    grid_bytes, max_steps = config.budgets(device)
    if config.estimator == "fraction":  # float32 min distances and float64 slab sums
        one, kind = n * n * n * DIST_BYTES + 8 * n + 8, "min-distance grid"
    else:  # bit-packed bytes of one trajectory's grid (products: a huge n gives inf, not OverflowError)
        one, kind = n * n * n / 8 + 4, "occupancy grid"
    pairs = min(max(1, int(grid_bytes // one)), pairs_per_call)
    grids = f"{pairs} {robot.name} trajectories" if pairs > 1 else f"one {robot.name} trajectory"
    sweep = [(f"{kind} of {grids} ({n:.0f}^3 voxels at h = {config.h:g} m)", pairs * one),
             (f"{robot.name} time-step poses", max_steps * (len(robot.links) * POSE_BYTES + 12.0))]
    host_sweep = []
    if max_travel is not None:
        steps = pairs * (max_travel / (config.step_fraction * config.h) + 2)
        host_sweep.append((f"{robot.name} time-step schedule ({steps:.3g} steps)", steps * STEP_BYTES))
    if device.startswith("cuda"):
        fp.device_phases.append(sweep)
        fp.phases.append(host_sweep)
    else:
        fp.held += fp.device_held
        fp.device_held = []
        fp.phases.append(sweep + host_sweep)
    return fp


def check_footprint(fp: Footprint, what: str, device: str) -> None:
    """Refuse, in one line with the figure and the limit, a run that would not fit in memory."""
    limit, source = settings.memory_limit()
    if fp.host() > limit:
        raise ConfigError(f"{what} needs about {format_bytes(fp.host())} of memory, above the limit of "
                          f"{format_bytes(limit)} ({source}); the largest part is {fp.largest()}; "
                          "use a larger --h or fewer pairs")
    if device.startswith("cuda") and fp.device() > 0:
        total = warp_runtime(device).get_device(device).total_memory
        if fp.device() > DEVICE_MEMORY_FRACTION * total:
            raise ConfigError(f"{what} needs about {format_bytes(fp.device())} of {device} memory, above the "
                              f"{format_bytes(DEVICE_MEMORY_FRACTION * total)} it may use ({DEVICE_MEMORY_FRACTION:.0%} "
                              f"of the device); the largest part is {fp.largest(device=True)}; use a larger --h or --device cpu")


@dataclass(frozen=True)
class Grid:
    origin: np.ndarray  # world (root-frame) min corner
    h: float
    dims: tuple[int, int, int]

    @property
    def words(self) -> int:
        return (self.dims[0] * self.dims[1] * self.dims[2] + 31) // 32

    @property
    def cells(self) -> int:
        return self.dims[0] * self.dims[1] * self.dims[2]

    def trajectory_bytes(self, estimator: str) -> int:
        """Device bytes of one trajectory's grid: bits for "count", float32 distances + slab sums for "fraction"."""
        return self.cells * DIST_BYTES + 8 * self.dims[0] if estimator == "fraction" else 4 * self.words

    @classmethod
    def around(cls, centre: np.ndarray, radius: float, h: float) -> "Grid":
        n = int(math.ceil(2 * radius / h)) + 3  # +1 voxel for the per-trajectory phase shift
        origin = np.asarray(centre, dtype=np.float64) - n * h / 2
        return cls(origin, h, (n, n, n))


class _StagedSolids:
    """Link grids as flat device arrays, in the order of the poses' link axis."""

    def __init__(self, solids: list[LinkSolid], device: str):
        wp = warp_runtime(device)
        if not solids:
            raise ConfigError("no link solid has a voxel inside it: the voxel size is too coarse for these shapes")
        sizes = [s.sdf.size for s in solids]
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
        self.sdf = wp.array(np.concatenate([s.sdf.ravel() for s in solids]).astype(np.float32), dtype=wp.float32, device=device)
        self.base = wp.array(base, dtype=wp.int32, device=device)
        self.dims = wp.array(np.array([s.sdf.shape for s in solids], np.int32), dtype=wp.vec3i, device=device)
        self.origin = wp.array(np.array([s.origin for s in solids], np.float32), dtype=wp.vec3, device=device)
        self.pitch = wp.array(np.array([s.pitch for s in solids], np.float32), dtype=wp.float32, device=device)
        self.count = len(solids)


def matrices_to_transforms(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 7) as Warp transforms (p, quaternion x y z w)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 4, 4)
    quat = Rotation.from_matrix(flat[:, :3, :3]).as_quat()  # x, y, z, w like Warp
    return np.concatenate([flat[:, :3, 3], quat], axis=1).reshape(T.shape[:-2] + (7,))


def grid_phases(pairs: np.ndarray, h: float) -> np.ndarray:
    """Deterministic sub-voxel grid shift for each pair, from a hash of its values (chunking-independent)."""
    out = np.empty((len(pairs), 3), np.float32)
    for i, row in enumerate(np.ascontiguousarray(pairs, dtype=np.float64)):
        digest = hashlib.blake2b(row.tobytes(), digest_size=6).digest()
        out[i] = np.frombuffer(digest, dtype=np.uint16) / 65536.0
    return out * np.float32(h)


def fixed_phases(n: int, h: float) -> np.ndarray:
    """The "fraction" estimator's grid shift, the same for every pair (continuity in the pair)."""
    return np.tile(np.asarray(FIXED_PHASE, np.float32) * np.float32(h), (n, 1))


def distance_keys(d: np.ndarray) -> np.ndarray:
    """float32 distances -> the int32 keys the fraction kernels store (kernels/fraction.py ``distance_key``):
    the same order as the floats, so an int atomic minimum keeps the float minimum."""
    k = np.ascontiguousarray(d, dtype=np.float32).view(np.int32).copy()
    k[k < 0] ^= 0x7FFFFFFF
    return k


def key_distances(k: np.ndarray) -> np.ndarray:
    """The inverse of ``distance_keys``: the exact float32 distances."""
    k = np.array(k, dtype=np.int32)
    k[k < 0] ^= 0x7FFFFFFF
    return k.view(np.float32)


def _distance_grids(n_traj: int, grid: Grid, device: str):
    """The fraction's per-voxel minimum distance of ``n_traj`` trajectories, as keys, all at h (beyond the band)."""
    wp = warp_runtime(device)
    return wp.full(n_traj * grid.cells, int(distance_keys(np.array([grid.h]))[0]), dtype=wp.int32, device=device)


def _min_distance(staged: _StagedSolids, grid: Grid, poses, step_traj, phase, dist, device: str) -> None:
    wp = warp_runtime(device)
    from sv_kernels.fraction import min_distance_sweep

    wp.launch(
        min_distance_sweep,
        dim=(poses.shape[0], poses.shape[1]),
        inputs=[poses, step_traj, staged.sdf, staged.base, staged.dims, staged.origin, staged.pitch,
                wp.vec3(*grid.origin.astype(np.float32)), phase, float(grid.h), wp.vec3i(*grid.dims), grid.cells, dist],
        device=device,
    )


def _fraction_litres(grid: Grid, dist, n_traj: int, device: str) -> np.ndarray:
    wp = warp_runtime(device)
    from sv_kernels.fraction import fraction_volume

    partial = wp.zeros((n_traj, grid.dims[0]), dtype=wp.float64, device=device)
    wp.launch(fraction_volume, dim=(n_traj, grid.dims[0]), device=device,
              inputs=[dist, float(grid.h), wp.vec3i(*grid.dims), grid.cells, partial])
    return partial.numpy().sum(axis=1) * grid.h**3 * 1000.0


def _mark(staged: _StagedSolids, grid: Grid, poses, step_traj, phase, bits, counts, device: str) -> None:
    wp = warp_runtime(device)
    from sv_kernels.occupancy import mark_sweep

    wp.launch(
        mark_sweep,
        dim=(poses.shape[0], poses.shape[1]),
        inputs=[poses, step_traj, staged.sdf, staged.base, staged.dims, staged.origin, staged.pitch,
                wp.vec3(*grid.origin.astype(np.float32)), phase, float(grid.h), wp.vec3i(*grid.dims), grid.words, bits, counts],
        device=device,
    )


def sweep_poses(solids: list[LinkSolid], poses: list[np.ndarray], grid: Grid, device: str | None = None,
                phases: np.ndarray | None = None, estimator: str = DEFAULT_ESTIMATOR) -> np.ndarray:
    """Swept volume (litres) of rigid solids moved through given poses, one trajectory per list item.

    ``poses[b]`` is (steps, n_solids, 4, 4); ``phases`` (B, 3) shifts each trajectory's grid (metres,
    default none). Used for closed-form checks and by callers with their own motions; robots go
    through ``SweptVolumeEngine``.
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    device = resolve_device(device)
    wp = warp_runtime(device)
    staged = _StagedSolids(solids, device)
    traj = np.concatenate([np.full(len(p), b, np.int32) for b, p in enumerate(poses)])
    flat = np.concatenate([matrices_to_transforms(p) for p in poses])
    if estimator == "fraction":
        phases = np.zeros((len(poses), 3), np.float32) if phases is None else np.asarray(phases, np.float32)
        dist = _distance_grids(len(poses), grid, device)
        _min_distance(staged, grid, wp.array(flat, dtype=wp.transformd, device=device),
                      wp.array(traj, dtype=wp.int32, device=device), wp.array(phases, dtype=wp.vec3, device=device),
                      dist, device)
        return _fraction_litres(grid, dist, len(poses), device)
    bits = wp.zeros(len(poses) * grid.words, dtype=wp.uint32, device=device)
    counts = wp.zeros(len(poses), dtype=wp.int32, device=device)
    phases = np.zeros((len(poses), 3), np.float32) if phases is None else np.asarray(phases, np.float32)
    _mark(staged, grid, wp.array(flat, dtype=wp.transformd, device=device), wp.array(traj, dtype=wp.int32, device=device),
          wp.array(phases, dtype=wp.vec3, device=device), bits, counts, device)
    return counts.numpy().astype(np.float64) * grid.h**3 * 1000.0


class SweptVolumeEngine:
    """SV of one robot for batches of configuration pairs.

    ``shapes`` (robot_shapes(robot)), when the caller has them, spares reading the meshes twice;
    ``solid_progress(1)`` is called after each link is voxelised (or read from the cache).
    """

    def __init__(self, robot: Robot, config: SweepConfig = SweepConfig(), cache_dir=None, *,
                 shapes: dict[str, LinkShape] | None = None, solid_progress=None):
        self.robot = robot
        self.config = config
        self.device = resolve_device(config.device)
        wp = warp_runtime(self.device)
        shapes = robot_shapes(robot) if shapes is None else shapes
        check_footprint(footprint(robot, config, self.device, shapes, pairs_per_call=sys.maxsize),
                        f"robot {robot.name} at h = {config.h:g} m", self.device)
        # Link grids at h/2 (count: the world grid, not the link grid, limits it) or h/4 (fraction).
        solids = link_solids(robot, pitch=link_pitch(config), cache=cache_dir, progress=solid_progress,
                             margin=link_margin(config))
        # Links with geometry but no voxel centre inside at this h: they vanish from every SV.
        self.vanished = tuple(l.name for l, s in zip(robot.links, solids) if l.geometry and s.empty)
        self.solids = [s for s in solids if not s.empty]
        if not self.solids:
            raise ConfigError(f"voxel size h = {config.h:g} m is too coarse for robot {robot.name}: none of its moving links "
                              f"contains a voxel centre at this size ({_thickest(shapes)}); use a smaller --h")
        keep = [i for i, s in enumerate(solids) if not s.empty]
        links = [robot.links[i] for i in keep]
        self.reach = reach_bounds(robot, {s.name: s.radius() for s in self.solids})
        centre = robot.joints[0].origin[:3, 3]
        self.grid = Grid.around(centre, float(self.reach[0]) + config.h, config.h)
        d = self.device
        self._staged = _StagedSolids(self.solids, d)
        self._joint_origin = wp.array(matrices_to_transforms(np.array([j.origin for j in robot.joints])), dtype=wp.transformd, device=d)
        self._joint_axis = wp.array(np.array([j.axis for j in robot.joints]), dtype=wp.vec3d, device=d)
        self._link_joint = wp.array(np.array([l.joint for l in links], np.int32), dtype=wp.int32, device=d)
        self._link_offset = wp.array(matrices_to_transforms(np.array([l.offset for l in links])), dtype=wp.transformd, device=d)
        grid_bytes, self.max_steps = config.budgets(d)
        self.chunk = max(1, grid_bytes // self.grid.trajectory_bytes(config.estimator))
        if config.estimator == "fraction":  # the kernels index a chunk's voxels with int32
            self.chunk = min(self.chunk, max(1, (2**31 - 1) // self.grid.cells))
        # Voxels a step may visit (each link's world box): launches of about LAUNCH_WORK visits.
        visits = sum((float(np.linalg.norm(np.array(s.sdf.shape) * s.pitch)) / config.h + 2) ** 3 for s in self.solids)
        work = LAUNCH_WORK["cuda" if d.startswith("cuda") else "cpu"]
        self.launch_steps = min(self.max_steps, max(1, int(work // visits)))

    @property
    def max_move(self) -> float:
        return self.config.step_fraction * self.config.h

    def intervals(self, pairs: np.ndarray) -> np.ndarray:
        dof, expand = self.robot.dof, self.robot.expand
        return step_counts(expand(pairs[:, :dof]), expand(pairs[:, dof:]), self.reach, self.max_move)

    def link_poses(self, q: np.ndarray) -> np.ndarray:
        """(n, dof) -> (n, n_solids, 7) link transforms from the FK kernel (for checks)."""
        wp = warp_runtime(self.device)
        from sv_kernels.fk import fk_steps

        q = self.robot.expand(np.atleast_2d(np.asarray(q, np.float64)))
        n, d = len(q), self.device
        qa = wp.array(q, dtype=wp.float64, device=d)
        poses = wp.zeros((n, self._link_joint.shape[0]), dtype=wp.transformd, device=d)
        wp.launch(fk_steps, dim=n, device=d,
                  inputs=[qa, qa, wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=d), wp.zeros(n, dtype=wp.float64, device=d),
                          self._joint_origin, self._joint_axis, self._link_joint, self._link_offset, poses])
        return poses.numpy()

    def volumes(self, pairs: np.ndarray, progress=None, step_progress=None) -> np.ndarray:
        """SV in litres for each row (c1, c2) of ``pairs``; ``progress(n_done)`` after each chunk.

        ``step_progress(done, total)``: time steps of the current chunk, after each kernel launch of a
        chunk that takes several (one pair at tiny h can take minutes).
        """
        pairs = np.asarray(pairs, dtype=np.float64)
        out = np.empty(len(pairs))
        for start in range(0, len(pairs), self.chunk):
            block = pairs[start : start + self.chunk]
            out[start : start + len(block)] = self._chunk(block, step_progress)
            if progress is not None:
                progress(len(block))
        return out

    def _chunk(self, pairs: np.ndarray, step_progress=None) -> np.ndarray:
        wp = warp_runtime(self.device)
        from sv_kernels.fk import fk_steps

        d, dof, expand = self.device, self.robot.dof, self.robot.expand
        traj, t = step_schedule(self.intervals(pairs))
        c1 = wp.array(expand(pairs[:, :dof]), dtype=wp.float64, device=d)
        c2 = wp.array(expand(pairs[:, dof:]), dtype=wp.float64, device=d)
        fraction = self.config.estimator == "fraction"
        if fraction:
            dist = _distance_grids(len(pairs), self.grid, d)
            phase = wp.array(fixed_phases(len(pairs), self.grid.h), dtype=wp.vec3, device=d)
        else:
            bits = wp.zeros(len(pairs) * self.grid.words, dtype=wp.uint32, device=d)
            counts = wp.zeros(len(pairs), dtype=wp.int32, device=d)
            phase = wp.array(grid_phases(pairs, self.grid.h), dtype=wp.vec3, device=d)
        n_links = self._link_joint.shape[0]
        block = self.launch_steps
        for s0 in range(0, len(traj), block):
            st = wp.array(traj[s0 : s0 + block], dtype=wp.int32, device=d)
            tt = wp.array(t[s0 : s0 + block], dtype=wp.float64, device=d)
            poses = wp.empty((st.shape[0], n_links), dtype=wp.transformd, device=d)
            wp.launch(fk_steps, dim=st.shape[0], device=d,
                      inputs=[c1, c2, st, tt, self._joint_origin, self._joint_axis, self._link_joint, self._link_offset, poses])
            if fraction:
                _min_distance(self._staged, self.grid, poses, st, phase, dist, d)
            else:
                _mark(self._staged, self.grid, poses, st, phase, bits, counts, d)
            if step_progress is not None and len(traj) > block:
                wp.synchronize_device(d)  # report work done, not work queued
                step_progress(min(s0 + block, len(traj)), len(traj))
        if fraction:
            return _fraction_litres(self.grid, dist, len(pairs), d)
        return counts.numpy().astype(np.float64) * self.grid.h**3 * 1000.0

    def memory_bound(self) -> int:
        """Upper bound on the engine's working memory in bytes (device and, on CPU, host)."""
        grid = self.chunk * self.grid.trajectory_bytes(self.config.estimator)
        steps = self.max_steps * (self._link_joint.shape[0] * POSE_BYTES + 12)
        return grid + steps + self.link_grid_bytes + self.chunk * 2 * self.robot.dof * 8

    @property
    def link_grid_bytes(self) -> int:
        """Bytes of the staged link signed-distance grids (float32), every moving link's."""
        return int(self._staged.sdf.shape[0]) * 4


def _thickest(shapes: dict[str, LinkShape]) -> str:
    if not shapes:
        return "none has geometry"
    s = max(shapes.values(), key=lambda s: s.thickness)
    return f"the thickest, {s.name}, is {s.thickness:.3g} m thick"
