"""Grids from TOML files: ``sv-bench run --grid path/to/grid.toml``, and ``sv-bench grids --show NAME``.

A grid file holds the fields of ``sv_bench.grids.Grid`` as top-level keys and those of its
``DataConfig`` in a ``[data]`` table, with the dataclasses' names and defaults (a key left out
takes the field's default; ``name`` defaults to the file's stem)::

    name = "my-arms"
    description = "the paper's grid with a UR5 for the Baxter"
    epochs = 100
    sls = [1, 2, 3]
    n_sources = [2, 3]
    small_sizes = [100, 1000]

    [data]
    robots = ["kuka", "sawyer", "wam", "ur5=arms/ur5.urdf:base_link:tool0"]
    ranges = "urdf"          # common | strict | urdf | a ranges file FILE.toml | {J3 = [-170, -10], ...}
    n_train = 100000
    n_eval = 10000

Robots and ``data.ranges`` take what ``sv-bench data --robots/--ranges`` take; relative paths
(URDF specs, a ranges file, ``robots_dir``) are resolved against the grid file's folder. The
file is checked whole before anything else happens: every error is one line naming the file
and the key. ``grid_toml`` writes a grid back as such a file; reading it gives an equal Grid,
so its tasks (and their keys) are the grid's.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import MISSING, fields
from pathlib import Path

from sv import __version__
from sv.datasets.generate import DataConfig
from sv.errors import ConfigError
from sv.protocols import PRECISIONS, PROTOCOLS
from sv.references import REFERENCES
from sv.robots.catalogue import NAMES, is_catalogue_name, spec_name
from sv.robots.limits import RANGE_KEYS, ranges_from_table, read_ranges_file
from sv.robots.urdf import GEOMETRY_CHOICES
from sv.settings import read_toml

from .grids import GRIDS, Grid, get

SUFFIX = ".toml"
DATA = "data"  # the [data] table: Grid.data, a DataConfig
RANGE_NAMES = ("common", "strict", "urdf")  # --ranges policies; "file" is what a ranges file or table becomes
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")  # a grid name is a report folder and an MLflow tag
ALLOW_EMPTY = {"references", "notes", "targets"}  # lists that may be empty: no references, no notes, no targets-only robots
FILE_ONLY = {"joint_ranges_deg"}  # folded into data.ranges (a table), not a key of its own

# Per-key checks beyond the type: (holds for each value, what it must be).
CHECKS: dict[str, tuple[typing.Callable[[object], bool], str]] = {
    "epochs": (lambda v: v >= 4, ">= 4 (the accuracy fit needs at least 4 epochs)"),
    "steps_per_epoch": (lambda v: v >= 1, ">= 1"),
    "sls": (lambda v: 1 <= v <= 3, "shared-layer counts in 1..3"),
    "n_sources": (lambda v: v >= 2, "source-set sizes >= 2"),
    "small_sizes": (lambda v: v >= 1, "data sizes >= 1"),
    "thresholds": (lambda v: 0 < v <= 100, "accuracies in (0, 100] %"),
    "references": (lambda v: v in REFERENCES, f"reference estimators among {', '.join(REFERENCES)}"),
    "protocol": (lambda v: v in PROTOCOLS, f"one of {', '.join(PROTOCOLS)}"),
    "precision": (lambda v: v in PRECISIONS, f"one of {', '.join(PRECISIONS)}"),
    "data.n_train": (lambda v: v >= 1, ">= 1"),
    "data.n_eval": (lambda v: v >= 1, ">= 1"),
    "data.h": (lambda v: v > 0, "> 0 (metres)"),
    "data.step_fraction": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "data.link_division": (lambda v: v >= 1, ">= 1 (link grids at h / link_division)"),
    "data.seed": (lambda v: 0 <= v <= 2**63 - 1, "in 0..2**63 - 1"),
    "data.geometry": (lambda v: v in GEOMETRY_CHOICES, f"one of {', '.join(GEOMETRY_CHOICES)}"),
}


def is_grid_file(value: str) -> bool:
    """``--grid`` takes a name or a file; as with ``--ranges``, a file is told by its suffix."""
    return value.endswith(SUFFIX)


def resolve_grid(value: str) -> Grid:
    """The grid ``--grid VALUE`` names: a grid file, else a built-in grid."""
    if is_grid_file(value):
        return load_grid(value)
    try:
        return get(value)
    except ConfigError as exc:
        raise ConfigError(f"{exc}; or give a grid file FILE{SUFFIX}") from None


# ---------------------------------------------------------------- reading
def _keys(cls) -> dict[str, object]:
    """The file keys of a dataclass (its fields, less FILE_ONLY and the [data] table): {name: type}."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls) if f.name not in FILE_ONLY and f.name != DATA}


def _unknown(key: str, where: str, known: list[str], other: list[str], other_is: str) -> ConfigError:
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    if key in other:  # a TOML table runs to the next header: a top-level key after [data] lands in it
        hint = f" ({key.split('.')[-1]!r} is {other_is})"
    elif close:
        hint = f" (did you mean {close[0]!r}?)"
    else:
        hint = f"; known keys: {', '.join(known)}"
    return ConfigError(f"{where}: unknown key {key!r}{hint}")


def _type_name(hint) -> str:
    plural = {str: "strings", int: "integers", float: "numbers"}
    if typing.get_origin(hint) is tuple:
        return f"a list of {plural.get(typing.get_args(hint)[0], 'values')}"
    return {str: "a string", int: "an integer", float: "a number"}.get(hint, str(hint))


def _optional(hint):
    """``X | None`` -> X (TOML has no null: a key left out is None); other hints unchanged."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return args[0] if len(args) == 1 else hint
    return hint


def _scalar(value, hint):
    """``value`` as ``hint`` (str, int, float), or None if it is not one (bool is no number here)."""
    if hint is str:
        return value if isinstance(value, str) else None
    if isinstance(value, bool):
        return None
    if hint is int:
        return value if isinstance(value, int) else None
    if hint is float and isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


def _convert(key: str, value, hint, where: str):
    """A TOML value as the field's type, checked (type, emptiness, duplicates, CHECKS); a ConfigError names the key."""
    hint = _optional(hint)
    wrong = ConfigError(f"{where}: {key} must be {_type_name(hint)}, got {value!r}")
    if typing.get_origin(hint) is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, list):
            raise wrong
        out = tuple(_scalar(v, item) for v in value)
        if any(v is None for v in out):
            raise wrong
        if not out and key.split(".")[-1] not in ALLOW_EMPTY:
            raise ConfigError(f"{where}: {key} must not be empty")
        dup = next((v for v in out if out.count(v) > 1), None)
        if dup is not None:
            raise ConfigError(f"{where}: {key} has {dup!r} twice")
        values = out
    else:
        out = _scalar(value, hint)
        if out is None:
            raise wrong
        values = (out,)
    if key in CHECKS:
        ok, must = CHECKS[key]
        bad = next((v for v in values if not ok(v)), None)
        if bad is not None:
            raise ConfigError(f"{where}: {key} must be {must}, got {bad!r}")
    return out


def _path(text: str, folder: Path) -> str:
    """A path of the grid file: ~ expanded, a relative one taken from the file's folder (not the cwd)."""
    path = Path(text).expanduser()
    return str(path if path.is_absolute() else (folder / path).resolve())


def _robot(spec: str, folder: Path, where: str, check_files: bool = True) -> str:
    """A catalogue name as is; a URDF spec with its path resolved and the file there (loaded later, by plan;
    ``check_files=False``: not required, for readers of a report that never load the robots)."""
    if is_catalogue_name(spec):
        return spec
    if spec_name(spec) is None:
        raise ConfigError(f"{where}: data.robots: unknown robot {spec!r}; use one of {', '.join(NAMES)} or "
                          "'name=path/to/arm.urdf:root_link:tip_link'")
    name, sep, rest = spec.partition("=") if "=" in spec else ("", "", spec)  # as catalogue._parse_spec
    urdf, root, tip = rest.rsplit(":", 2)
    path = _path(urdf, folder)
    if check_files and not Path(path).is_file():
        raise ConfigError(f"{where}: data.robots: {spec!r}: no URDF file {path}")
    return f"{name}{sep}{path}:{root}:{tip}"


def _ranges(value, folder: Path, where: str) -> tuple[str, tuple]:
    """data.ranges: a policy, a ranges file (read now), or an inline table of joints -> (policy, joint ranges)."""
    if isinstance(value, dict):
        return "file", ranges_from_table(value, f"{where}: data.ranges")
    if isinstance(value, str) and value in RANGE_NAMES:
        return value, ()
    if isinstance(value, str) and value.endswith(SUFFIX):
        try:
            return "file", read_ranges_file(_path(value, folder))
        except ConfigError as exc:
            raise ConfigError(f"{where}: data.ranges: {exc}") from None
    raise ConfigError(f"{where}: data.ranges must be {', '.join(RANGE_NAMES)}, a ranges file FILE{SUFFIX} or a "
                      f"table of joints such as {{J3 = [-170, -10]}} (degrees), got {value!r}")


def _data(table, folder: Path, where: str, check_files: bool = True) -> DataConfig:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: {DATA} must be a table ([{DATA}] with robots = [...] and the dataset's keys)")
    keys, grid_keys = _keys(DataConfig), list(_keys(Grid))
    out = {}
    for key, value in table.items():
        if key not in keys:
            raise _unknown(f"{DATA}.{key}", where, [f"{DATA}.{k}" for k in keys], [f"{DATA}.{k}" for k in grid_keys],
                           f"a top-level key: put it above [{DATA}]")
        if key == "ranges":
            out["ranges"], out["joint_ranges_deg"] = _ranges(value, folder, where)
        else:
            out[key] = _convert(f"{DATA}.{key}", value, keys[key], where)
    if "robots" in out:
        out["robots"] = tuple(_robot(r, folder, where, check_files) for r in out["robots"])
    try:
        return DataConfig(**out)
    except ConfigError as exc:  # what involves several keys (two robots of one name)
        raise ConfigError(f"{where}: [{DATA}]: {exc}") from None


def parse_grid(table: dict, *, where: str, folder: Path, default_name: str, check_files: bool = True) -> Grid:
    """A grid file's parsed TOML as a Grid; ``where`` starts every error, ``folder`` resolves relative paths;
    ``check_files=False`` does not require robots' URDF files to exist (a report rebuilt on another host)."""
    keys = _keys(Grid)
    data_keys = list(_keys(DataConfig))
    out = {}
    for key, value in table.items():
        if key == DATA:
            continue
        if key not in keys:
            raise _unknown(key, where, [*keys, DATA], data_keys, f"a key of the [{DATA}] table: put it under [{DATA}]")
        out[key] = _convert(key, value, keys[key], where)
    if DATA not in table:
        raise ConfigError(f"{where}: missing table [{DATA}] (robots = [...] and the dataset's keys)")
    data = _data(table[DATA], folder, where, check_files)  # first: a top-level key misplaced in [data] is named as such
    missing = [f.name for f in fields(Grid) if f.default is MISSING and f.default_factory is MISSING
               and f.name not in out and f.name not in ("name", "description", DATA)]
    if missing:
        raise ConfigError(f"{where}: missing key {missing[0]!r}")
    name = out.setdefault("name", default_name)
    if not NAME_RE.fullmatch(name):
        raise ConfigError(f"{where}: name {name!r} must be letters, digits, '.', '_' or '-' (it names the report "
                          "folder); set name = \"...\"")
    if "robots_dir" in out and out["robots_dir"] != "builtin":
        out["robots_dir"] = _path(out["robots_dir"], folder)
    out.setdefault("description", f"grid file {where}")
    try:
        grid = Grid(data=data, **out)
    except ConfigError as exc:  # what involves several keys (source-set sizes vs robots, sizes vs n_train)
        raise ConfigError(f"{where}: {exc}") from None
    builtin = GRIDS.get(grid.name)
    if builtin is not None and builtin != grid:  # one name, one grid: its reports, runs and lock are by name
        differ = [f.name for f in fields(Grid) if getattr(grid, f.name) != getattr(builtin, f.name)]
        raise ConfigError(f"{where}: name {grid.name!r} is a built-in grid's, and this grid differs from it "
                          f"(in {', '.join(differ)}); give it a name of its own")
    return grid


def load_grid(path: str | Path, check_files: bool = True) -> Grid:
    """The grid of a grid file; a ConfigError (one line, naming the file and the key) for anything wrong in it."""
    file = Path(path).expanduser()
    table = read_toml(path, str(path), "grid file")
    return parse_grid(table, where=str(path), folder=file.resolve().parent, default_name=file.stem,
                      check_files=check_files)


def parse_grid_text(text: str, *, where: str, folder: Path, default_name: str, check_files: bool = True) -> Grid:
    """``parse_grid`` of a grid file's text (one kept in a report's spec.json)."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not a grid file's TOML ({exc})") from None
    return parse_grid(table, where=where, folder=folder, default_name=default_name, check_files=check_files)


def is_registered(grid: Grid) -> bool:
    """Whether ``grid`` is a built-in grid (at any precision): its name alone gives it back."""
    builtin = GRIDS.get(grid.name)
    return builtin is not None and builtin.variant(precision=grid.precision) == grid


# ---------------------------------------------------------------- writing
def _toml(value) -> str:
    """A TOML value of the scalars and lists a grid holds (str, int, float, lists of them, a ranges table)."""
    if isinstance(value, str):
        # JSON's string escapes are TOML's basic-string escapes; TOML also bars a raw DEL.
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, bool):
        raise TypeError("a grid has no booleans")
    if isinstance(value, (int, float)):
        return repr(value)  # repr of a float reads back to the same float (TOML floats have repr's syntax)
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _lines(obj, keys) -> list[str]:
    out = []
    for key in keys:
        value = getattr(obj, key)
        if value is None:  # None is the default of every optional field: left out, it reads back as None
            continue
        line = f"{key} = {_toml(value)}"
        if len(line) > 100 and isinstance(value, tuple) and all(isinstance(v, str) for v in value):
            line = f"{key} = [\n" + "".join(f"    {_toml(v)},\n" for v in value) + "]"  # long notes: one a line
        out.append(line)
    return out


def grid_toml(grid: Grid) -> str:
    """``grid`` as a grid file (every field written out, so a later change of a default does not change it)."""
    data = grid.data
    ranges = (data.ranges if data.ranges != "file"
              else {RANGE_KEYS[j]: [lo, hi] for j, lo, hi in data.joint_ranges_deg})
    lines = [f"# sv-bench grid {grid.name!r}, written by `sv-bench grids --show` (sv-bench {__version__}).",
             f"# `sv-bench run --grid THIS{SUFFIX}` runs it; edited, it needs a name of its own.",
             *_lines(grid, _keys(Grid)), "", f"[{DATA}]",
             *_lines(data, [k for k in _keys(DataConfig) if k != "ranges"]), f"ranges = {_toml(ranges)}"]
    return "\n".join(lines) + "\n"


def write_grid(grid: Grid, out: str | Path) -> Path:
    """``grid_toml(grid)`` written to ``out`` (a FILE.toml) whole or not at all."""
    from sv.datasets.store import atomic_write_bytes
    from sv.settings import check_output_folder

    path = Path(out).expanduser()
    if not str(out).endswith(SUFFIX):
        raise ConfigError(f"--out {out}: a grid file ends in {SUFFIX} (so that --grid takes it as one)")
    if path.is_dir():
        raise ConfigError(f"--out {out}: is a folder")
    check_output_folder(path.parent, "--out")
    try:
        atomic_write_bytes(path, grid_toml(grid).encode())
    except OSError as exc:  # what check_output_folder cannot foresee (a full disk, /proc)
        raise ConfigError(f"--out {out}: cannot write it ({exc.strerror or exc})") from None
    return path
