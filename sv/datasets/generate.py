"""Generate SV datasets with the engine: chunked, resumable, cached.

Work is split into parts of ``PART`` pairs per robot and split; each finished
part is saved atomically under ``<folder>/.parts/`` and skipped on a rerun, so
a killed run loses at most the parts in flight. When every part exists the
Parquet files and meta.json are written (meta.json last) and the parts are
removed. The folder name is a hash of everything that determines the numbers,
so the same configuration finds its finished dataset and does no work.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__, settings
from ..errors import ConfigError, DatasetError
from ..robots.catalogue import PAPER_ROBOTS, check_ranges, resolve
from ..robots.limits import TABLE_I
from ..robots.solids import ALGORITHM as SOLID_ALGORITHM
from ..robots.urdf import Robot, require_dof
from ..sweep import (
    DEFAULT_H,
    DEFAULT_STEP_FRACTION,
    ENGINE_VERSION,
    SweepConfig,
    SweptVolumeEngine,
    resolve_device,
)
from ..trajectories import sample_pairs
from .store import META_FILE, read_meta, verify, write_dataset

PART = 1000  # pairs per resumable part
RANGE_POLICIES = ("common", "strict")


@dataclass(frozen=True)
class DataConfig:
    robots: tuple[str, ...] = PAPER_ROBOTS
    n_train: int = 100_000
    n_eval: int = 10_000
    h: float = DEFAULT_H
    step_fraction: float = DEFAULT_STEP_FRACTION
    seed: int = 0
    geometry: str = "visual"
    # "common": Table I, narrowed where a selected robot's URDF limits are tighter (reported);
    # "strict": Table I exactly, and an error if it leaves any selected robot's limits.
    ranges: str = "common"

    def __post_init__(self):
        if not self.robots:
            raise ConfigError("--robots: give at least one robot")
        if len(set(self.robots)) != len(self.robots):
            raise ConfigError(f"--robots: duplicate robot in {','.join(self.robots)}")
        for name, value in (("--train", self.n_train), ("--eval", self.n_eval)):
            if not isinstance(value, int) or value <= 0:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if self.ranges not in RANGE_POLICIES:
            raise ConfigError(f"--ranges must be one of {', '.join(RANGE_POLICIES)}, got {self.ranges!r}")
        SweepConfig(h=self.h, step_fraction=self.step_fraction)  # validates h and the step rule

    @classmethod
    def from_cli(cls, args) -> "DataConfig":
        return cls(
            robots=tuple(args.robots), n_train=args.train, n_eval=args.eval,
            h=DEFAULT_H if args.h is None else args.h, seed=args.seed, geometry=args.geometry,
            ranges=getattr(args, "ranges", "common"),
        )


def sampling_ranges(robots: list[Robot], policy: str) -> tuple[np.ndarray, list[str]]:
    """Table I, checked against (strict) or narrowed to (common) every robot's joint limits."""
    ranges = TABLE_I.copy()
    notes = []
    for robot in robots:
        require_dof(robot, len(TABLE_I))
        if policy == "strict":
            check_ranges(robot, ranges)
            continue
        lim = robot.limits
        for j in range(len(ranges)):
            for side, pick in ((0, max), (1, min)):
                new = pick(ranges[j, side], lim[j, side])
                if new != ranges[j, side]:
                    notes.append(f"J{j} {'min' if side == 0 else 'max'} {np.rad2deg(ranges[j, side]):.3f} -> "
                                 f"{np.rad2deg(new):.3f} deg ({robot.name}: {robot.joints[j].name})")
                    ranges[j, side] = new
    return ranges, notes


@dataclass
class Plan:
    config: DataConfig
    robots: list[Robot]
    ranges: np.ndarray
    range_notes: list[str]
    key: str
    info: dict = field(default_factory=dict)


def plan(cfg: DataConfig, robots_dir=None) -> Plan:
    robots = [resolve(name, robots_dir=robots_dir, geometry=cfg.geometry) for name in cfg.robots]
    ranges, notes = sampling_ranges(robots, cfg.ranges)
    identity = {
        "config": asdict(cfg),
        "robots": {r.name: {"sources": r.sources, "approximate": r.approximate, "geometry": r.geometry_source,
                            "chain": [r.root, r.tip]} for r in robots},
        "ranges_rad": [[repr(float(v)) for v in row] for row in ranges],
        "engine": {"version": ENGINE_VERSION, "solids": SOLID_ALGORITHM},
    }
    key = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()
    info = {
        "key": key,
        "synthetic": False,
        "config": asdict(cfg),
        "units": {"inputs": "rad", "sv": "litre"},
        "sampling_ranges_rad": ranges.tolist(),
        "sampling_range_notes": notes,
        "step_rule": f"no point of a moving link moves more than {cfg.step_fraction} * h between time steps "
                     f"(bound: sum_j |dq_j| * R_j, R_j = reach beyond joint j)",
        "voxel_rule": "voxel counted when its centre is inside a moving link at some time step; "
                      f"link solids: {SOLID_ALGORITHM}",
        "engine_version": ENGINE_VERSION,
        "code_version": __version__,
        "robot_info": {r.name: r.describe() for r in robots},
        "approximate_robots": [r.name for r in robots if r.approximate],
    }
    return Plan(cfg, robots, ranges, notes, key, info)


COMMITTED_DIR = Path("data")  # datasets shipped with the repository (e.g. data/paper), relative to the cwd


def pinned(cfg: DataConfig, folder) -> tuple[Path, dict]:
    """A finished dataset given by path (``--data``), checked to be ``cfg``'s: (folder, verified metadata).

    Lets a grid train on a shipped dataset (e.g. data/paper) where the robots it was made
    from, or the engine, are not installed. Its recorded key stands in for the plan's, so
    task keys equal those of a run that generated (or found) the same dataset.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"--data {folder}: no such folder")
    meta = verify(folder)
    if meta.get("synthetic"):
        raise DatasetError(f"--data {folder}: a synthetic dataset (sv.datasets.synthetic), not swept volumes")
    recorded = meta.get("config") or {}
    for name, want in asdict(cfg).items():
        have = recorded.get(name)
        have, want = (list(v) if isinstance(v, (list, tuple)) else v for v in (have, want))
        if have != want:
            raise DatasetError(f"--data {folder}: {name} is {have!r}, the grid needs {want!r}")
    return folder.resolve(), meta


def find_committed(key: str) -> Path | None:
    """A finished dataset under ./data/ made from exactly this configuration, if any (verified)."""
    for meta in sorted(COMMITTED_DIR.glob(f"*/{META_FILE}")):
        try:
            if read_meta(meta.parent).get("key") == key:
                verify(meta.parent)
                return meta.parent
        except DatasetError:
            continue  # a damaged copy is not used; generation proceeds
    return None


def _part_path(folder: Path, robot: str, split: str, start: int) -> Path:
    return folder / ".parts" / robot / f"{split}-{start:09d}.npy"


def _save_part(path: Path, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, values)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load_part(path: Path, n: int) -> np.ndarray | None:
    try:
        values = np.load(path)
    except (OSError, ValueError):
        return None  # a damaged part is recomputed
    return values if values.shape == (n,) and np.isfinite(values).all() else None


def generate(cfg: DataConfig, *, robots_dir=None, data_dir=None, out=None, device=None, progress=True,
             cache_dir=None) -> Path:
    """Make (or find) the dataset for ``cfg`` and return its folder."""
    try:
        return _generate(cfg, robots_dir, data_dir, out, device, progress, cache_dir)
    except OSError as exc:  # disk full, permissions...: finished parts stay, nothing looks complete
        where = exc.filename or (out or settings.data_dir(data_dir))
        raise DatasetError(f"{where}: cannot write the dataset ({exc.strerror or exc}); "
                           "free space or fix permissions, then rerun to resume") from None


def _generate(cfg, robots_dir, data_dir, out, device, progress, cache_dir) -> Path:
    p = plan(cfg, robots_dir)
    device = resolve_device(device)  # a bad --device fails before any work or output
    if not out and (found := find_committed(p.key)) is not None:
        return found
    folder = Path(out) if out else settings.data_dir(data_dir) / f"sv-{p.key[:16]}"
    if (folder / META_FILE).is_file():
        meta = read_meta(folder)
        if meta.get("key") != p.key:
            raise DatasetError(f"{folder}: holds a different dataset (key {str(meta.get('key'))[:16]}); choose another --out")
        verify(folder)
        return folder  # cached: same config, nothing to do
    for note in p.range_notes:
        print(f"sv-bench: sampling range narrowed to the robots' limits: {note}", file=sys.stderr)
    for r in p.robots:
        if r.approximate:
            print(f"sv-bench: {r.name}: using the built-in APPROXIMATION (primitive shapes); set --robots-dir for CAD",
                  file=sys.stderr)

    sizes = {"train": cfg.n_train, "eval": cfg.n_eval}
    jobs = [(r, split, start, min(PART, sizes[split] - start))
            for r in p.robots for split in ("train", "eval") for start in range(0, sizes[split], PART)]
    todo = [j for j in jobs if _load_part(_part_path(folder, j[0].name, j[1], j[2]), j[3]) is None]
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(j[3] for j in jobs)
        bar = tqdm(total=total, initial=total - sum(j[3] for j in todo), unit="SV", desc="swept volumes",
                   dynamic_ncols=True, file=sys.stderr)
    t0 = time.perf_counter()
    sweep_cfg = SweepConfig(h=cfg.h, step_fraction=cfg.step_fraction, device=device)
    cache = settings.cache_dir(cache_dir)
    engines: dict[str, SweptVolumeEngine] = {}
    for robot, split, start, n in todo:
        engine = engines.get(robot.name) or engines.setdefault(robot.name, SweptVolumeEngine(robot, sweep_cfg, cache))
        pairs = sample_pairs(n, p.ranges, cfg.seed, split, start)
        if bar is not None:
            bar.set_postfix_str(f"{robot.name}/{split}")
        values = engine.volumes(pairs, progress=bar.update if bar is not None else None)
        _save_part(_part_path(folder, robot.name, split, start), values)
    if bar is not None:
        bar.close()

    splits = {}
    for split, n_total in sizes.items():
        pairs = sample_pairs(n_total, p.ranges, cfg.seed, split, 0)
        labels = {}
        for robot in p.robots:
            parts = [_load_part(_part_path(folder, robot.name, split, s), min(PART, n_total - s)) for s in range(0, n_total, PART)]
            if any(v is None for v in parts):
                raise DatasetError(f"{folder}/.parts: a part changed while assembling; rerun the same command")
            labels[robot.name] = np.concatenate(parts)
        splits[split] = (pairs, labels)
    provenance = {"device": next(iter(engines.values())).device if engines else "cached-parts",
                  "generation_seconds": round(time.perf_counter() - t0, 3)}
    write_dataset(folder, splits, dict(p.info), provenance)
    shutil.rmtree(folder / ".parts", ignore_errors=True)
    return folder
