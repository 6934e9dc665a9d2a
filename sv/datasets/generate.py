"""Generate SV datasets with the engine: chunked, resumable, cached.

Work is split into parts of ``PART`` pairs per robot and split; each finished
part is saved atomically under ``<folder>/.parts/<key>/`` and skipped on a rerun
of the same configuration, so a killed run loses at most the parts in flight.
When every part exists the Parquet files and meta.json are written (meta.json
last) and the parts are removed. The folder name is a hash of everything that
determines the numbers, so the same configuration finds its finished dataset
and does no work. One process writes a folder at a time (a lock on it).

Everything that can be refused is checked before any work and before the
folder is made: option types and ranges, robot names, joint ranges, folder
writability, and the memory the run will need (from the geometry's bounds, see
sweep.footprint). What is legal but degrades the data (links too thin for h,
moving links without geometry, a joint fixed by [0, 0] limits) is printed once
as ``sv-bench: warning: ...`` and recorded in meta.json's ``notes``.
"""

from __future__ import annotations

import contextlib
import fcntl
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
from ..errors import ConfigError, DatasetError, RobotError
from ..robots.catalogue import PAPER_ROBOTS, TABLE_I_SLACK, check_ranges, resolve, spec_name
from ..robots.limits import TABLE_I, TABLE_I_DEG, read_ranges_file
from ..robots.solids import ALGORITHM as SOLID_ALGORITHM
from ..robots.urdf import GEOMETRY_CHOICES, Robot, require_dof
from ..sweep import (
    DEFAULT_ESTIMATOR,
    DEFAULT_H,
    DEFAULT_STEP_FRACTION,
    ENGINE_VERSION,
    ESTIMATOR_REVISIONS,
    Footprint,
    SweepConfig,
    SweptVolumeEngine,
    check_footprint,
    footprint,
    geometric_reach,
    resolve_device,
    robot_shapes,
)
from ..trajectories import sample_pairs
from .store import INPUT_COLS, META_FILE, load, read_meta, verify, write_dataset

PART = 1000  # pairs per resumable part
RANGE_POLICIES = ("common", "strict", "urdf", "file")
RANGE_HINT = ("use --ranges urdf (the robots' own URDF limits) or --ranges FILE.toml (your ranges in degrees, "
              "README 'Sampling ranges')")
MAX_PAIRS = 100_000_000  # per split: 1,000x the paper's; a split is an (n, 14) float64 array in memory
MAX_SEED = 2**63 - 1
# A link whose bounding box is thinner than this x h is reported: too few voxel centres across it to
# resolve it (measured: the CAD Kuka's 0.055 m flange counts 59 % too much at h = 0.1 m and vanishes at
# 0.2 m; the CAD WAM's 0.017 m palm only 14 % at the default h = 0.02, which is not worth a warning).
THIN_LINK = 0.5
TABLE_COPIES = 5  # a split's table while written: arrays, DataFrame, Arrow table, Parquet buffer, its bytes


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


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
    # "strict": Table I exactly, and an error if it leaves any selected robot's limits;
    # "urdf": the robots' own URDF limits (their intersection: one input space for every robot);
    # "file": as "urdf", with the joints of ``joint_ranges_deg`` (a ranges file) set by the user.
    ranges: str = "common"
    joint_ranges_deg: tuple = ()  # ((joint, min_deg, max_deg), ...), sorted by joint; only with ranges="file"
    estimator: str = DEFAULT_ESTIMATOR  # SV estimator of the engine (sv.sweep.ESTIMATORS)
    # Link grids at h / link_division; None: the estimator's own (sv.sweep.LINK_DIVISIONS). Finer grids for
    # parts thinner than h/4, which the estimator's grid rounds off (with a step fraction below their thickness).
    link_division: int | None = None

    def __post_init__(self):
        _check_robot_list(self.robots)
        for name, attr in (("--train", "n_train"), ("--eval", "n_eval")):
            value = getattr(self, attr)
            if not _is_int(value) or not 1 <= value <= MAX_PAIRS:
                raise ConfigError(f"{name} must be a positive integer of at most {MAX_PAIRS:,} pairs, got {value!r}")
            object.__setattr__(self, attr, int(value))  # numpy integers would not survive json
        if not _is_int(self.seed) or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"--seed must be an integer from 0 to 2**63 - 1, got {self.seed!r}")
        object.__setattr__(self, "seed", int(self.seed))
        if self.geometry not in GEOMETRY_CHOICES:
            raise ConfigError(f"--geometry must be one of {', '.join(GEOMETRY_CHOICES)}, got {self.geometry!r}")
        if self.ranges not in RANGE_POLICIES:
            raise ConfigError(f"--ranges must be one of {', '.join(RANGE_POLICIES)}, got {self.ranges!r}")
        object.__setattr__(self, "joint_ranges_deg", _joint_ranges(self.joint_ranges_deg))
        if (self.ranges == "file") != bool(self.joint_ranges_deg):
            raise ConfigError("joint_ranges_deg (a ranges file's ranges) goes with ranges='file', and only with it")
        self.sweep_config()  # validates h, steps, estimator, link grids
        for attr in ("h", "step_fraction"):
            if isinstance(getattr(self, attr), np.generic):
                object.__setattr__(self, attr, float(getattr(self, attr)))  # json, and the key, take Python floats

    def record(self) -> dict:
        """The config as metadata and the dataset key hold it. A field added since data/paper was made is left
        out at its default, so datasets made before it keep their key (and find_committed finds them)."""
        out = asdict(self)
        if not self.joint_ranges_deg:
            del out["joint_ranges_deg"]
        if self.estimator == DEFAULT_ESTIMATOR:
            del out["estimator"]
        if self.link_division is None:
            del out["link_division"]
        return out

    def sweep_config(self, device: str | None = None) -> SweepConfig:
        """The engine's config for this dataset's labels (one mapping: generation, exact SVs, checks)."""
        return SweepConfig(h=self.h, step_fraction=self.step_fraction, device=device, estimator=self.estimator,
                           link_division=self.link_division)

    @classmethod
    def from_record(cls, record: dict) -> "DataConfig":
        """The config a dataset's meta.json records (``record()``'s inverse: JSON lists back to tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in record.items()})

    @classmethod
    def from_cli(cls, args) -> "DataConfig":
        ranges, joints = ranges_option(getattr(args, "ranges", "common"))
        return cls(
            robots=tuple(args.robots), n_train=args.train, n_eval=args.eval,
            h=DEFAULT_H if args.h is None else args.h, seed=args.seed, geometry=args.geometry,
            step_fraction=DEFAULT_STEP_FRACTION if getattr(args, "step_fraction", None) is None else args.step_fraction,
            link_division=getattr(args, "link_division", None),
            ranges=ranges, joint_ranges_deg=joints, estimator=getattr(args, "estimator", DEFAULT_ESTIMATOR),
        )


def ranges_option(value: str) -> tuple[str, tuple]:
    """``--ranges VALUE``: a policy (common, strict, urdf), or a TOML file of ranges in degrees (policy "file")."""
    if value in RANGE_POLICIES and value != "file":
        return value, ()
    return "file", read_ranges_file(value)


def _joint_ranges(value) -> tuple:
    """((joint, min_deg, max_deg), ...) as plain sorted tuples (hashable, json-able), or a ConfigError."""
    try:
        out = tuple(sorted((int(j), float(lo), float(hi)) for j, lo, hi in value))
    except (TypeError, ValueError):
        raise ConfigError(f"joint_ranges_deg must be ((joint, min_deg, max_deg), ...), got {value!r}") from None
    for j, lo, hi in out:
        if not (0 <= j < len(TABLE_I) and np.isfinite([lo, hi]).all() and lo <= hi):
            raise ConfigError(f"joint_ranges_deg: J{j} [{lo}, {hi}] deg is not a finite range of a joint J0..J6")
    if len({j for j, _, _ in out}) != len(out):
        raise ConfigError(f"joint_ranges_deg: a joint is given twice in {out}")
    return out


def _check_robot_list(robots) -> None:
    """Robot specs are non-empty strings, and no two give the same name (one sv_<name> column each)."""
    if not isinstance(robots, (tuple, list)) or not robots:
        raise ConfigError("--robots: give at least one robot")
    for spec in robots:
        if not isinstance(spec, str) or not spec.strip():
            raise ConfigError(f"--robots: each robot must be a catalogue name or a URDF spec, got {spec!r}")
    if len(set(robots)) != len(robots):
        raise ConfigError(f"--robots: duplicate robot in {','.join(robots)}")
    seen = {}
    for spec in robots:
        name = spec_name(spec) or spec
        if name in seen:
            raise ConfigError(f"--robots: {seen[name]!r} and {spec!r} are both named {name!r} (one sv_{name} column); "
                              "name one of them with name=path.urdf:root:tip")
        seen[name] = spec


def sampling_ranges(robots: list[Robot], policy: str, joint_ranges_deg: tuple = ()) -> tuple[np.ndarray, list[str]]:
    """One (7, 2) range in radians shared by every robot (one input space), and the narrowings made.

    common: Table I narrowed to every robot's limits; strict: Table I, checked against them; urdf: the
    intersection of the robots' limits; file: as urdf, with the joints a ranges file gives set by it.
    """
    for robot in robots:
        require_dof(robot, len(TABLE_I))
    if policy == "strict":
        for robot in robots:
            check_ranges(robot, TABLE_I)
        return TABLE_I.copy(), []
    if policy == "common":
        return _narrowed(robots)
    return _robot_limits(robots, policy, dict((j, (lo, hi)) for j, lo, hi in joint_ranges_deg)), []


def _limits_text(robot: Robot, j: int) -> str:
    lo, hi = np.rad2deg(robot.limits[j])
    return f"{robot.name}: {robot.joint_names[j]} has limits [{lo:.3f}, {hi:.3f}] deg"


def _narrowed(robots: list[Robot]) -> tuple[np.ndarray, list[str]]:
    """Table I narrowed to every robot's limits; an empty joint names what excludes what, and the options."""
    ranges = TABLE_I.copy()
    bound_by = np.full(ranges.shape, -1)  # -1: Table I; else the index of the robot that set the bound
    notes = []
    for i, robot in enumerate(robots):
        lim = robot.limits
        for j in range(len(ranges)):
            for side, pick in ((0, max), (1, min)):
                new = pick(ranges[j, side], lim[j, side])
                if new != ranges[j, side]:
                    notes.append(f"J{j} {'min' if side == 0 else 'max'} {np.rad2deg(ranges[j, side]):.3f} -> "
                                 f"{np.rad2deg(new):.3f} deg ({robot.name}: {robot.joint_names[j]})")
                    ranges[j, side] = new
                    bound_by[j, side] = i
    for j in np.flatnonzero(ranges[:, 0] > ranges[:, 1]):
        lo_by, hi_by = bound_by[j]
        if -1 in (lo_by, hi_by):  # Table I against one robot: the robot may still be usable with other ranges
            robot = robots[max(lo_by, hi_by)]
            raise RobotError(f"J{j}: Table I's range [{TABLE_I_DEG[j, 0]:g}, {TABLE_I_DEG[j, 1]:g}] deg and "
                             f"{robot.name}'s limits do not overlap ({_limits_text(robot, j)}); {RANGE_HINT}")
        _no_overlap(robots[lo_by], robots[hi_by], j)
    return ranges, notes


def _no_overlap(a: Robot, b: Robot, j: int):
    raise RobotError(f"J{j}: the robots' joint limits do not overlap ({_limits_text(a, j)}; {_limits_text(b, j)}); "
                     "no configuration suits them all; leave one of them out of --robots")


def _robot_limits(robots: list[Robot], policy: str, given: dict) -> np.ndarray:
    """The intersection of the robots' limits, joints of ``given`` (degrees, a ranges file) replaced by those."""
    ranges = np.empty((len(TABLE_I), 2))
    for j in range(len(ranges)):
        if j in given:
            ranges[j] = _given_range(robots, j, given[j])
            continue
        lows, highs = [r.limits[j, 0] for r in robots], [r.limits[j, 1] for r in robots]
        a, b = int(np.argmax(lows)), int(np.argmin(highs))
        if not np.isfinite([lows[a], highs[b]]).all():
            free = next(r for r in robots if not np.isfinite(r.limits[j]).all())
            raise RobotError(f"J{j}: {free.name}'s joint {free.joint_names[j]} has no limits (continuous, or no "
                             f"<limit lower upper>), so --ranges {'urdf' if policy == 'urdf' else 'FILE'} has no range "
                             f"for it; give one in a ranges file (J{j} = [min, max], degrees) with --ranges FILE.toml")
        if lows[a] > highs[b]:
            _no_overlap(robots[a], robots[b], j)
        ranges[j] = lows[a], highs[b]
    return ranges


def _given_range(robots: list[Robot], j: int, deg: tuple[float, float]) -> np.ndarray:
    """A ranges file's J<j>, which must lie in every robot's limits (within the Table I rounding slack, clipped)."""
    rng = np.deg2rad(np.asarray(deg, dtype=np.float64))
    for r in robots:
        llo, lhi = r.limits[j]
        if rng[0] < llo - TABLE_I_SLACK or rng[1] > lhi + TABLE_I_SLACK:
            raise RobotError(f"ranges file: J{j} [{deg[0]:g}, {deg[1]:g}] deg is not inside {_limits_text(r, j)}; "
                             "every sampled configuration must be valid for every robot")
        rng = np.array([max(rng[0], llo), min(rng[1], lhi)])
    return rng


def range_warnings(robots: list[Robot], ranges: np.ndarray) -> list[str]:
    """A joint whose common range is a point fixes it for every robot (sampling_ranges refuses an empty one)."""
    out = []
    for j, (lo, hi) in enumerate(ranges):
        if lo < hi:
            continue
        who = "; ".join(_limits_text(r, j) for r in robots if r.limits[j, 0] == lo or r.limits[j, 1] == hi)
        out.append(f"J{j} is fixed at {np.rad2deg(lo):.3f} deg for every robot of the dataset "
                   f"({who or 'its sampling range is a point'})")
    return out


def shapeless_warnings(robots: list[Robot]) -> list[str]:
    """Bodies a revolute joint moves that have no geometry (frames hung by fixed joints are not bodies)."""
    out = []
    for r in robots:
        links = r.shapeless_links
        if links:
            one = len(links) == 1
            out.append(f"{r.name}: moving link{'' if one else 's'} {', '.join(links)} {'has' if one else 'have'} "
                       f"no {r.geometry_source} geometry and add{'s' if one else ''} nothing to its swept volumes")
    return out


IDENTITY_FIELDS = ("sources", "approximate", "geometry", "chain")  # robot_identity's keys, also in robot_info


def robot_identity(robot: Robot) -> dict:
    """What of a robot its labels depend on (the dataset key's part; meta.json's robot_info holds it too)."""
    return {"sources": robot.sources, "approximate": robot.approximate, "geometry": robot.geometry_source,
            "chain": [robot.root, robot.tip]}


def dataset_key(record: dict, robots: dict, ranges) -> str:
    """The hash of everything that determines a dataset's numbers, with today's engine: config record,
    robot identities (``robot_identity``), sampling ranges (radians) and the engine's version and solids."""
    identity = {
        "config": record,
        "robots": robots,
        "ranges_rad": [[repr(float(v)) for v in row] for row in ranges],
        "engine": {"version": ENGINE_VERSION, "solids": SOLID_ALGORITHM,
                   # only for another estimator than the default: count datasets keep their keys
                   **({} if record.get("estimator", DEFAULT_ESTIMATOR) == DEFAULT_ESTIMATOR else
                      {"estimator_revision": ESTIMATOR_REVISIONS[record["estimator"]]})},
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


@dataclass
class Plan:
    config: DataConfig
    robots: list[Robot]
    ranges: np.ndarray
    range_notes: list[str]
    key: str
    info: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # printed when generating, and kept in meta.json's notes


def plan(cfg: DataConfig, robots_dir=None, package_path=None) -> Plan:
    robots = [resolve(name, robots_dir=robots_dir, geometry=cfg.geometry, package_path=package_path)
              for name in cfg.robots]
    names = [r.name for r in robots]
    if len(set(names)) != len(names):  # spec_name and resolve agree; this is the last word
        dup = next(n for n in names if names.count(n) > 1)
        raise ConfigError(f"--robots: two robots are named {dup!r} (one sv_{dup} column); name one with name=path.urdf:root:tip")
    ranges, notes = sampling_ranges(robots, cfg.ranges, cfg.joint_ranges_deg)
    warnings = range_warnings(robots, ranges) + shapeless_warnings(robots)
    key = dataset_key(cfg.record(), {r.name: robot_identity(r) for r in robots}, ranges)
    info = {
        "key": key,
        "synthetic": False,
        "config": cfg.record(),
        "units": {"inputs": "rad", "sv": "litre"},
        "sampling_ranges_rad": ranges.tolist(),
        "sampling_range_notes": notes,
        "step_rule": f"no point of a moving link moves more than {cfg.step_fraction} * h between time steps "
                     f"(bound: sum_j |dq_j| * R_j, R_j = reach beyond joint j)",
        "voxel_rule": (VOXEL_RULES[cfg.estimator] + f"; link solids: {SOLID_ALGORITHM}"
                       + ("" if cfg.link_division is None else f"; link grids at h/{cfg.link_division}")),
        "engine_version": ENGINE_VERSION,
        "code_version": __version__,
        "robot_info": {r.name: r.describe() for r in robots},
        "approximate_robots": [r.name for r in robots if r.approximate],
    }
    return Plan(cfg, robots, ranges, notes, key, info, warnings)


VOXEL_RULES = {
    "count": "voxel counted when its centre is inside a moving link at some time step",
    "fraction": "each voxel counts clamp(1/2 - d/h, 0, 1), d the minimum over time steps of the moving links' "
                "signed distance at its centre (link grids at h/4); fixed grid phase",
}
COMMITTED_DIR = Path("data")  # datasets shipped with the repository (e.g. data/paper), relative to the cwd


# What labels depend on besides the robot and the pairs (the pairs are compared value by value), with the
# value a record leaves out (DataConfig.record drops defaults).
LABEL_FIELDS = {"h": None, "step_fraction": None, "geometry": None, "estimator": DEFAULT_ESTIMATOR,
                "link_division": None}


@dataclass(frozen=True)
class Reuse:
    """Labels a finished dataset already holds for a plan: {(robot, split): its first rows' SVs}."""

    source: Path
    content_hash: str
    labels: dict

    @property
    def robots(self) -> list[str]:
        return sorted({robot for robot, _ in self.labels})


def plan_reuse(p: Plan, sources) -> list[Reuse]:
    """What finished datasets (``--reuse DIR``) can give this plan, checked before any work.

    A robot's labels are reused when the source made them from the same robot (URDF and mesh hashes, chain,
    geometry), with today's engine (the source's key recomputes), the same label settings (h, steps, geometry,
    estimator) and the same pairs (compared value by value: seed and sampling ranges). Adding an arm to
    data/paper then computes only the new arm's column, with the same numbers as a full generation. A source
    that cannot serve is a one-line DatasetError naming why.
    """
    cfg, out, taken = p.config, [], set()
    wanted = {r.name: robot_identity(r) for r in p.robots}
    for src in sources:
        folder = Path(src)
        where = f"--reuse {folder}"
        meta = _finished_sv_dataset(folder, where, read=read_meta)  # load() below verifies every byte, once
        record = meta.get("config") or {}
        held = {name: {k: info.get(k) for k in IDENTITY_FIELDS} for name, info in (meta.get("robot_info") or {}).items()}
        try:
            same_engine = dataset_key(record, held, meta["sampling_ranges_rad"]) == meta.get("key")
        except (KeyError, TypeError, ValueError):
            same_engine = False
        if not same_engine:
            raise DatasetError(f"{where}: made by another engine version or estimator revision (its key does not "
                               "recompute with this sv-bench's engine), so its labels cannot be reused")
        for name, default in LABEL_FIELDS.items():
            have, want = record.get(name, default), getattr(cfg, name)
            if have != want:
                raise DatasetError(f"{where}: {name} is {have!r} there, {want!r} here; its labels cannot be reused")
        shared = [name for name in wanted if name in held and name not in taken]
        if not shared:
            raise DatasetError(f"{where}: holds none of the robots still to compute "
                               f"({', '.join(n for n in wanted if n not in taken)}; it has {', '.join(held)})")
        for name in shared:
            if held[name] != wanted[name]:
                what = next(k for k in IDENTITY_FIELDS if held[name][k] != wanted[name][k])
                raise DatasetError(f"{where}: robot {name!r} there differs in its {what} (another URDF, mesh, chain "
                                   "or geometry); leave it out of --robots or regenerate it")
        ds = load(folder)
        labels = {}
        for split, frame, n in (("train", ds.train, cfg.n_train), ("eval", ds.eval, cfg.n_eval)):
            m = min(n, len(frame))
            stored = frame[list(INPUT_COLS)].to_numpy(dtype=np.float64)[:m]
            if not np.array_equal(stored, sample_pairs(m, p.ranges, cfg.seed, split)):
                raise DatasetError(f"{where}: its {split} pairs differ from this dataset's (another seed or sampling "
                                   "range: a robot here narrows the common range?); its labels cannot be reused")
            labels.update({(name, split): ds.labels(split, name, m) for name in shared})
        out.append(Reuse(folder, meta["content_hash"], labels))
        taken.update(shared)
    return out


def _seed_parts(p: Plan, folder: Path, reuse: list[Reuse]) -> None:
    """Write the reused labels as finished parts (those not already there): the sweep then skips them."""
    sizes = {"train": p.config.n_train, "eval": p.config.n_eval}
    for r in reuse:
        for (robot, split), values in r.labels.items():
            for start in range(0, sizes[split], PART):
                n = min(PART, sizes[split] - start)
                path = _part_path(folder, p.key, robot, split, start)
                if start + n <= len(values) and _load_part(path, n) is None:
                    _save_part(path, values[start:start + n])


def _finished_sv_dataset(folder: Path, where: str, read=verify) -> dict:
    """The metadata (``read``: verified, by default) of a finished swept-volume dataset given by path, or a
    one-line DatasetError."""
    if folder.is_file():
        raise DatasetError(f"{where}: is a file, not a dataset folder")
    if not folder.is_dir():
        raise DatasetError(f"{where}: no such folder")
    meta = read(folder)
    if meta.get("synthetic"):
        raise DatasetError(f"{where}: a synthetic dataset (sv.datasets.synthetic), not swept volumes")
    return meta


def pinned(cfg: DataConfig, folder) -> tuple[Path, dict]:
    """A finished dataset given by path (``--data``), checked to be ``cfg``'s: (folder, verified metadata).

    Lets a grid train on a shipped dataset (e.g. data/paper) where the robots it was made
    from, or the engine, are not installed. Its recorded key stands in for the plan's, so
    task keys equal those of a run that generated (or found) the same dataset.
    """
    folder = Path(folder)
    meta = _finished_sv_dataset(folder, f"--data {folder}")
    recorded = meta.get("config") or {}
    for name, want in cfg.record().items():
        have = recorded.get(name)
        have, want = (json.loads(json.dumps(v)) for v in (have, want))  # tuples as the JSON lists recorded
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


def _part_path(folder: Path, key: str, robot: str, split: str, start: int) -> Path:
    # Under the configuration's key: parts of another configuration on the same --out are never reused.
    return folder / ".parts" / key[:16] / robot / f"{split}-{start:09d}.npy"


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
             cache_dir=None, package_path=None, reuse=()) -> Path:
    """Make (or find) the dataset for ``cfg`` and return its folder.

    ``package_path``: folders that resolve URDFs' package:// mesh URIs (default: settings.package_path()).
    ``reuse``: finished dataset folders whose labels of the same robots, pairs and engine are taken as they are
    (``plan_reuse``); only the other robots' swept volumes are computed. The result is the same dataset.
    """
    try:
        return _generate(cfg, robots_dir, data_dir, out, device, progress, cache_dir, package_path, reuse)
    except OSError as exc:  # disk full, permissions...: finished parts stay, nothing looks complete
        where = exc.filename or (out or settings.data_dir(data_dir))
        raise DatasetError(f"{where}: cannot write the dataset ({exc.strerror or exc}); "
                           "free space or fix permissions, then rerun to resume") from None


def _finished(folder: Path, key: str) -> Path | None:
    """``folder`` if it holds this configuration's finished dataset (verified); an error if another's."""
    if not (folder / META_FILE).is_file():
        return None
    meta = read_meta(folder)
    if meta.get("key") != key:
        raise DatasetError(f"{folder}: holds a different dataset (key {str(meta.get('key'))[:16]}); choose another --out")
    verify(folder)
    return folder


def _generate(cfg, robots_dir, data_dir, out, device, progress, cache_dir, package_path, reuse) -> Path:
    p = plan(cfg, robots_dir, package_path)
    device = resolve_device(device)  # a bad --device fails before any work or output
    if not out and (found := find_committed(p.key)) is not None:
        return found
    folder = Path(out) if out else settings.data_dir(data_dir) / f"sv-{p.key[:16]}"
    if (done := _finished(folder, p.key)) is not None:
        return done  # cached: same config, nothing to do
    reused = plan_reuse(p, reuse)
    cache = settings.cache_dir(cache_dir)
    settings.check_output_folder(folder, "--out" if out else "dataset folder")
    settings.check_output_folder(cache, "cache folder")
    sweep_cfg = cfg.sweep_config(device)
    shapes = {r.name: robot_shapes(r) for r in p.robots}
    check_footprint(dataset_footprint(p, sweep_cfg, device, shapes), _describe(cfg), device)
    t0 = time.perf_counter()
    engines = _engines(p, sweep_cfg, cache, shapes, progress)  # refuses an h at which a robot vanishes
    notes = p.warnings + link_warnings(engines, shapes, cfg.h)
    _announce(p, notes)
    for r in reused:
        print(f"sv-bench: reusing the labels of {', '.join(r.robots)} from {r.source} (content hash "
              f"{r.content_hash[:16]}): the same robots, pairs and engine", file=sys.stderr)
    folder.mkdir(parents=True, exist_ok=True)
    with _exclusive(folder):
        if (done := _finished(folder, p.key)) is not None:
            return done  # another run finished it while this one waited
        _seed_parts(p, folder, reused)
        _sweep_parts(p, folder, engines, progress)
        provenance = {"reused": {r.content_hash: r.robots for r in reused}} if reused else {}
        return _assemble(p, folder, engines, notes, time.perf_counter() - t0, provenance)


def _describe(cfg: DataConfig) -> str:
    return (f"the dataset ({', '.join(cfg.robots)}; h = {cfg.h:g} m; {cfg.n_train:,} train + "
            f"{cfg.n_eval:,} eval pairs)")


def dataset_footprint(p: Plan, sweep_cfg: SweepConfig, device: str, shapes: dict) -> Footprint:
    """Every robot's engine (all are built before the sweep) plus the tables written at the end."""
    cfg = p.config
    total = Footprint()
    per_call = min(PART, max(cfg.n_train, cfg.n_eval))
    for r in p.robots:
        reach = geometric_reach(r, shapes[r.name], cfg.h)
        travel = float(np.abs(r.expand(p.ranges[:, 1]) - r.expand(p.ranges[:, 0])) @ reach)
        total = total + footprint(r, sweep_cfg, device, shapes[r.name], per_call, max_travel=travel)
    cols = len(INPUT_COLS) + len(p.robots)
    rows = cfg.n_train + cfg.n_eval
    tables = 8.0 * cols * (rows + TABLE_COPIES * max(cfg.n_train, cfg.n_eval))
    total.phases.append([(f"the dataset tables ({rows:,} rows x {cols} columns)", tables)])
    return total


def link_warnings(engines: dict, shapes: dict, h: float) -> list[str]:
    """Links h cannot resolve: no voxel centre inside (left out of every SV), or thinner than half a voxel
    (too few samples across: lost at some poses, or mis-measured)."""
    out = []
    for name, engine in engines.items():
        lost = list(engine.vanished)
        thin = [s.name for s in shapes[name].values() if s.thickness < THIN_LINK * h and s.name not in lost]
        if lost:
            out.append(f"{name}: at h = {h:g} m no voxel centre falls inside {_links(lost, shapes[name])}: "
                       "left out of every swept volume; use a smaller --h")
        if thin:
            # Steps longer than a part is thick, and link grids as coarse as it, lose it (README: thin parts).
            step = min(shapes[name][n].thickness for n in thin) / h
            out.append(f"{name}: {_links(thin, shapes[name])} {'is' if len(thin) == 1 else 'are'} thinner than "
                       f"half the voxel size h = {h:g} m: may vanish at some poses or be mis-measured; use a smaller "
                       f"--h, or --estimator fraction --step-fraction {step:.2g} --link-division 8")
    return out


def _links(names: list[str], shapes: dict) -> str:
    sizes = ", ".join(f"{n} ({shapes[n].thickness:.3g} m thick)" for n in names)
    return f"link{'s' if len(names) > 1 else ''} {sizes}"


def _engines(p: Plan, sweep_cfg: SweepConfig, cache: Path, shapes: dict, progress: bool) -> dict:
    """Every robot's engine (link solids voxelised or read from the cache), before any part is written."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(r.links) for r in p.robots), unit="link", desc="link solids", leave=False,
                   dynamic_ncols=True, file=sys.stderr)
    try:
        return {r.name: SweptVolumeEngine(r, sweep_cfg, cache, shapes=shapes[r.name],
                                          solid_progress=bar.update if bar is not None else None)
                for r in p.robots}
    finally:
        if bar is not None:
            bar.close()


def _announce(p: Plan, notes: list[str]) -> None:
    for note in p.range_notes:
        print(f"sv-bench: sampling range narrowed to the robots' limits: {note}", file=sys.stderr)
    for r in p.robots:
        if r.approximate:
            print(f"sv-bench: {r.name}: using the built-in APPROXIMATION (primitive shapes); set --robots-dir for CAD",
                  file=sys.stderr)
    for note in notes:
        print(f"sv-bench: warning: {note}", file=sys.stderr)


@contextlib.contextmanager
def _exclusive(folder: Path):
    """One writer per dataset folder: a second run on the same --out waits, then finds the dataset made."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"sv-bench: {folder}: another sv-bench data is writing it; waiting for it", file=sys.stderr)
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass  # a filesystem without flock: unguarded, as before
        yield
    finally:
        os.close(fd)  # releases the lock


def _jobs(p: Plan) -> list[tuple]:
    sizes = {"train": p.config.n_train, "eval": p.config.n_eval}
    return [(r, split, start, min(PART, sizes[split] - start))
            for r in p.robots for split in ("train", "eval") for start in range(0, sizes[split], PART)]


def _sweep_parts(p: Plan, folder: Path, engines: dict, progress: bool) -> None:
    cfg = p.config
    jobs = _jobs(p)
    todo = [j for j in jobs if _load_part(_part_path(folder, p.key, j[0].name, j[1], j[2]), j[3]) is None]
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(j[3] for j in jobs)
        bar = tqdm(total=total, initial=total - sum(j[3] for j in todo), unit="SV", desc="swept volumes",
                   dynamic_ncols=True, file=sys.stderr)
    for robot, split, start, n in todo:
        pairs = sample_pairs(n, p.ranges, cfg.seed, split, start)
        values = engines[robot.name].volumes(pairs, **_progress_hooks(bar, f"{robot.name}/{split}"))
        _save_part(_part_path(folder, p.key, robot.name, split, start), values)
    if bar is not None:
        bar.close()


def _progress_hooks(bar, label: str) -> dict:
    """Pairs done on the bar; within a long chunk (tiny h), its time steps done in the bar's postfix."""
    if bar is None:
        return {}
    bar.set_postfix_str(label)

    def steps(done: int, total: int) -> None:
        bar.set_postfix_str(f"{label}, time steps {done / total:.0%}")

    return {"progress": bar.update, "step_progress": steps}


def _assemble(p: Plan, folder: Path, engines: dict, notes: list[str], seconds: float, provenance: dict) -> Path:
    cfg = p.config
    sizes = {"train": cfg.n_train, "eval": cfg.n_eval}
    splits = {}
    for split, n_total in sizes.items():
        pairs = sample_pairs(n_total, p.ranges, cfg.seed, split, 0)
        labels = {}
        for robot in p.robots:
            parts = [_load_part(_part_path(folder, p.key, robot.name, split, s), min(PART, n_total - s))
                     for s in range(0, n_total, PART)]
            if any(v is None for v in parts):
                raise DatasetError(f"{folder}/.parts: a part changed while assembling; rerun the same command")
            labels[robot.name] = np.concatenate(parts)
        splits[split] = (pairs, labels)
    info = dict(p.info)
    if notes:  # only when there is something to say: other datasets' metadata stays as it was
        info["notes"] = list(notes)
    provenance = {"device": next(iter(engines.values())).device, "generation_seconds": round(seconds, 3), **provenance}
    write_dataset(folder, splits, info, provenance)
    shutil.rmtree(folder / ".parts", ignore_errors=True)  # this run holds the folder's lock: no other writer
    return folder
