"""Swept volume (paper Eq. 1) on an occupancy grid, computed by the Warp kernels.

SV(c1, c2) = |union over t in [0, 1] of V(c((1-t) c1 + t c2))|, measured as the
number of voxels of size h whose centre lies inside some moving link at some
time step, times h^3, in litres. Time steps are adaptive per trajectory: no
point of any moving link moves more than ``step_fraction * h`` between two
consecutive steps (bound: joint deltas x reach beyond each joint).

Host code here only stages arrays and picks chunk sizes; kernels/ does the work.
Memory is bounded whatever the number of pairs: trajectories are processed in
chunks whose bit grids fit ``grid_bytes``, and time steps in blocks of
``max_steps``; see ``SweepConfig`` for the bound.
"""

from __future__ import annotations

import hashlib
import logging
import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .robots.solids import LinkSolid, link_solids
from .robots.urdf import Robot
from .trajectories import reach_bounds, step_counts, step_schedule

DEFAULT_H = 0.02  # metres; see reports/performance.md and the convergence test for the choice
DEFAULT_STEP_FRACTION = 0.5
POSE_BYTES = 7 * 8  # one transformd
ENGINE_VERSION = "1"  # bump when the numbers the engine produces change


def warp_runtime():
    """The warp module, initialised once (quiet, forward only); public for the engine benchmarks."""
    import warp as wp

    if not getattr(warp_runtime, "ready", False):
        wp.config.log_level = logging.WARNING  # no banner or per-module compile lines on stdout
        wp.config.enable_backward = False  # no adjoints needed: faster compiles
        wp.init()
        warp_runtime.ready = True
    return wp


def resolve_device(device: str | None) -> str:
    wp = warp_runtime()
    if device in (None, "", "auto"):
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    if device.startswith("cuda") and wp.get_cuda_device_count() == 0:
        raise ConfigError(f"--device {device}: no CUDA device is available here (use cpu)")
    if device != "cpu" and not device.startswith("cuda"):
        raise ConfigError(f"--device must be cpu, cuda or cuda:N, got {device!r}")
    return device if device != "cuda" else "cuda:0"


@dataclass(frozen=True)
class SweepConfig:
    h: float = DEFAULT_H
    step_fraction: float = DEFAULT_STEP_FRACTION
    device: str | None = None  # None: CUDA when present, else CPU
    grid_bytes: int | None = None  # bit grids per chunk; None: 256 MiB on CPU, 2 GiB on CUDA
    max_steps: int | None = None  # time steps per kernel launch; None: 2^18 on CPU, 2^21 on CUDA

    def __post_init__(self):
        if not (isinstance(self.h, (int, float)) and math.isfinite(self.h) and self.h > 0):
            raise ConfigError(f"voxel size h must be a positive number of metres, got {self.h!r}")
        if not (0 < self.step_fraction <= 1):
            raise ConfigError(f"step_fraction must be in (0, 1], got {self.step_fraction!r}")

    def budgets(self, device: str) -> tuple[int, int]:
        cuda = device.startswith("cuda")
        grid = self.grid_bytes or (2 << 30 if cuda else 256 << 20)
        steps = self.max_steps or (1 << 21 if cuda else 1 << 18)
        return grid, steps


@dataclass(frozen=True)
class Grid:
    origin: np.ndarray  # world (root-frame) min corner
    h: float
    dims: tuple[int, int, int]

    @property
    def words(self) -> int:
        return (self.dims[0] * self.dims[1] * self.dims[2] + 31) // 32

    @classmethod
    def around(cls, centre: np.ndarray, radius: float, h: float) -> "Grid":
        n = int(math.ceil(2 * radius / h)) + 3  # +1 voxel for the per-trajectory phase shift
        origin = np.asarray(centre, dtype=np.float64) - n * h / 2
        return cls(origin, h, (n, n, n))


class _StagedSolids:
    """Link grids as flat device arrays, in the order of the poses' link axis."""

    def __init__(self, solids: list[LinkSolid], device: str):
        wp = warp_runtime()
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


def _mark(staged: _StagedSolids, grid: Grid, poses, step_traj, phase, bits, counts, device: str) -> None:
    wp = warp_runtime()
    from sv_kernels.occupancy import mark_sweep

    wp.launch(
        mark_sweep,
        dim=(poses.shape[0], poses.shape[1]),
        inputs=[poses, step_traj, staged.sdf, staged.base, staged.dims, staged.origin, staged.pitch,
                wp.vec3(*grid.origin.astype(np.float32)), phase, float(grid.h), wp.vec3i(*grid.dims), grid.words, bits, counts],
        device=device,
    )


def sweep_poses(solids: list[LinkSolid], poses: list[np.ndarray], grid: Grid, device: str | None = None,
                phases: np.ndarray | None = None) -> np.ndarray:
    """Swept volume (litres) of rigid solids moved through given poses, one trajectory per list item.

    ``poses[b]`` is (steps, n_solids, 4, 4). Used for closed-form checks and by
    callers with their own motions; robots go through ``SweptVolumeEngine``.
    """
    wp = warp_runtime()
    device = resolve_device(device)
    staged = _StagedSolids(solids, device)
    traj = np.concatenate([np.full(len(p), b, np.int32) for b, p in enumerate(poses)])
    flat = np.concatenate([matrices_to_transforms(p) for p in poses])
    bits = wp.zeros(len(poses) * grid.words, dtype=wp.uint32, device=device)
    counts = wp.zeros(len(poses), dtype=wp.int32, device=device)
    phases = np.zeros((len(poses), 3), np.float32) if phases is None else np.asarray(phases, np.float32)
    _mark(staged, grid, wp.array(flat, dtype=wp.transformd, device=device), wp.array(traj, dtype=wp.int32, device=device),
          wp.array(phases, dtype=wp.vec3, device=device), bits, counts, device)
    return counts.numpy().astype(np.float64) * grid.h**3 * 1000.0


class SweptVolumeEngine:
    """SV of one robot for batches of configuration pairs."""

    def __init__(self, robot: Robot, config: SweepConfig = SweepConfig(), cache_dir=None):
        wp = warp_runtime()
        self.robot = robot
        self.config = config
        self.device = resolve_device(config.device)
        # Link grids at h/2: fine enough that the world grid, not the link grid, limits accuracy.
        solids = link_solids(robot, pitch=config.h / 2, cache=cache_dir)
        self.solids = [s for s in solids if not s.empty]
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
        self.chunk = max(1, grid_bytes // (4 * self.grid.words))

    @property
    def max_move(self) -> float:
        return self.config.step_fraction * self.config.h

    def intervals(self, pairs: np.ndarray) -> np.ndarray:
        dof = self.robot.dof
        return step_counts(pairs[:, :dof], pairs[:, dof:], self.reach, self.max_move)

    def link_poses(self, q: np.ndarray) -> np.ndarray:
        """(n, dof) -> (n, n_solids, 7) link transforms from the FK kernel (for checks)."""
        wp = warp_runtime()
        from sv_kernels.fk import fk_steps

        q = np.atleast_2d(np.asarray(q, np.float64))
        n, d = len(q), self.device
        qa = wp.array(q, dtype=wp.float64, device=d)
        poses = wp.zeros((n, self._link_joint.shape[0]), dtype=wp.transformd, device=d)
        wp.launch(fk_steps, dim=n, device=d,
                  inputs=[qa, qa, wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=d), wp.zeros(n, dtype=wp.float64, device=d),
                          self._joint_origin, self._joint_axis, self._link_joint, self._link_offset, poses])
        return poses.numpy()

    def volumes(self, pairs: np.ndarray, progress=None) -> np.ndarray:
        """SV in litres for each row (c1, c2) of ``pairs``; ``progress(n_done)`` after each chunk."""
        pairs = np.asarray(pairs, dtype=np.float64)
        out = np.empty(len(pairs))
        for start in range(0, len(pairs), self.chunk):
            block = pairs[start : start + self.chunk]
            out[start : start + len(block)] = self._chunk(block)
            if progress is not None:
                progress(len(block))
        return out

    def _chunk(self, pairs: np.ndarray) -> np.ndarray:
        wp = warp_runtime()
        from sv_kernels.fk import fk_steps

        d, dof = self.device, self.robot.dof
        traj, t = step_schedule(self.intervals(pairs))
        c1 = wp.array(pairs[:, :dof], dtype=wp.float64, device=d)
        c2 = wp.array(pairs[:, dof:], dtype=wp.float64, device=d)
        bits = wp.zeros(len(pairs) * self.grid.words, dtype=wp.uint32, device=d)
        counts = wp.zeros(len(pairs), dtype=wp.int32, device=d)
        phase = wp.array(grid_phases(pairs, self.grid.h), dtype=wp.vec3, device=d)
        n_links = self._link_joint.shape[0]
        for s0 in range(0, len(traj), self.max_steps):
            st = wp.array(traj[s0 : s0 + self.max_steps], dtype=wp.int32, device=d)
            tt = wp.array(t[s0 : s0 + self.max_steps], dtype=wp.float64, device=d)
            poses = wp.empty((st.shape[0], n_links), dtype=wp.transformd, device=d)
            wp.launch(fk_steps, dim=st.shape[0], device=d,
                      inputs=[c1, c2, st, tt, self._joint_origin, self._joint_axis, self._link_joint, self._link_offset, poses])
            _mark(self._staged, self.grid, poses, st, phase, bits, counts, d)
        return counts.numpy().astype(np.float64) * self.grid.h**3 * 1000.0

    def memory_bound(self) -> int:
        """Upper bound on the engine's working memory in bytes (device and, on CPU, host)."""
        grid, steps = self.chunk * 4 * self.grid.words, self.max_steps * (self._link_joint.shape[0] * POSE_BYTES + 12)
        return grid + steps + int(self._staged.sdf.shape[0]) * 4 + self.chunk * 2 * self.robot.dof * 8
