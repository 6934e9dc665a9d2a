"""Where things live: robots folder, data folder, tracking URI.

Resolution order for each setting: explicit argument (CLI flag) > environment
variable > ``sv-bench.toml`` in the working directory > built-in default.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

from .errors import ConfigError

CONFIG_FILE = "sv-bench.toml"

ENV_ROBOTS_DIR = "SV_BENCH_ROBOTS_DIR"
ENV_DATA_DIR = "SV_BENCH_DATA_DIR"
ENV_TRACKING_URI = "SV_BENCH_TRACKING_URI"
ENV_CACHE_DIR = "SV_BENCH_CACHE_DIR"
ENV_MAX_MEMORY = "SV_BENCH_MAX_MEMORY_GB"
ENV_PACKAGE_PATH = "SV_BENCH_PACKAGE_PATH"
DEFAULT_MEMORY_FRACTION = 0.8  # of physical memory: what one engine run may plan to use
FALLBACK_MEMORY = 8 << 30  # where physical memory cannot be read
BUILTIN = "builtin"  # robots_dir value that selects the built-in approximations explicitly


def read_toml(path, where: str | None = None, noun: str = "file") -> dict:
    """A TOML file's table, or one ConfigError starting with ``where`` (default: the path): no such ``noun``,
    a folder, or not valid TOML. The one reader of sv-bench.toml, ranges files and grid files."""
    file = Path(path).expanduser()
    where = str(path) if where is None else where
    if not file.is_file():
        kind = "a folder" + ("" if noun == "file" else f", not a {noun}")
        raise ConfigError(f"{where}: {kind if file.is_dir() else 'no such ' + noun}")
    try:
        return tomllib.loads(file.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None


def _config() -> dict:
    path = Path.cwd() / CONFIG_FILE
    return read_toml(path) if path.is_file() else {}


def _resolve(explicit, env: str, key: str, default):
    if explicit not in (None, ""):
        return explicit
    if os.environ.get(env):
        return os.environ[env]
    value = _config().get("sv-bench", {}).get(key)
    return value if value not in (None, "") else default


def robots_dir(explicit: str | os.PathLike | None = None) -> Path | None:
    """Folder of CAD robot descriptions, or None to use the built-in approximations."""
    value = _resolve(explicit, ENV_ROBOTS_DIR, "robots_dir", None)
    if value is None or str(value) == BUILTIN:
        return None
    path = Path(value).expanduser()
    if not path.is_dir():
        what = "is a file, not a folder" if path.exists() else "does not exist"
        raise ConfigError(f"robots folder {path} {what} (set by flag, ${ENV_ROBOTS_DIR} or {CONFIG_FILE})")
    return path


def package_path(explicit=None) -> tuple[Path, ...]:
    """Folders that resolve URDFs' ``package://NAME/...`` mesh URIs: each holds NAME/ or is the NAME folder itself.

    From ``--package-path`` (repeatable), else ${ENV_PACKAGE_PATH} (os.pathsep-separated, like
    $ROS_PACKAGE_PATH), else ``package_path`` (a list) in sv-bench.toml; none by default.
    """
    value = _resolve(list(explicit) if explicit else None, ENV_PACKAGE_PATH, "package_path", [])
    if isinstance(value, str):
        value = [v for v in value.split(os.pathsep) if v]
    if not isinstance(value, list) or not all(isinstance(v, (str, os.PathLike)) and str(v).strip() for v in value):
        raise ConfigError(f"package_path in {CONFIG_FILE} must be a list of folders, got {value!r}")
    out = []
    for v in value:
        path = Path(v).expanduser()
        if not path.is_dir():
            what = "is a file, not a folder" if path.exists() else "does not exist"
            raise ConfigError(f"--package-path {path} {what} (set by flag, ${ENV_PACKAGE_PATH} or {CONFIG_FILE})")
        out.append(path)
    return tuple(out)


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    return Path(_resolve(explicit, ENV_DATA_DIR, "data_dir", "sv-data")).expanduser()


def cache_dir(explicit: str | os.PathLike | None = None) -> Path:
    """Cache for per-link voxelised solids (cheap to rebuild, keyed by content hash)."""
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sv-bench"
    return Path(_resolve(explicit, ENV_CACHE_DIR, "cache_dir", default)).expanduser()


def tracking_uri(explicit: str | None = None) -> str:
    """MLflow tracking URI; default is ./mlflow.db, which `mlflow ui` opens from the same folder."""
    return str(_resolve(explicit, ENV_TRACKING_URI, "tracking_uri", "sqlite:///mlflow.db"))


def physical_memory() -> int:
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return FALLBACK_MEMORY


def memory_limit() -> tuple[int, str]:
    """(bytes, where the figure comes from): the most memory a run may plan to need before it is refused."""
    value = _resolve(None, ENV_MAX_MEMORY, "max_memory_gb", None)
    if value is None:
        return int(DEFAULT_MEMORY_FRACTION * physical_memory()), \
            f"{DEFAULT_MEMORY_FRACTION:.0%} of physical memory; set ${ENV_MAX_MEMORY} to change it"
    try:
        gb = float(value)
    except (TypeError, ValueError):
        gb = float("nan")
    if not (gb > 0 and gb != float("inf")):
        raise ConfigError(f"${ENV_MAX_MEMORY} (or max_memory_gb in {CONFIG_FILE}) must be a positive number of GB, got {value!r}")
    return int(gb * (1 << 30)), f"${ENV_MAX_MEMORY}"


# ---------------------------------------------------------------- output folders
def _why_not_writable(folder: Path) -> str:
    """'Read-only file system' or 'Permission denied': why ``os.access`` refused an existing folder."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "Read-only file system"
    except OSError:
        pass
    return "Permission denied"


def folder_problem(path: str | os.PathLike) -> str | None:
    """Why the folder ``path`` cannot be created or written into, or None if it can. Creates nothing.

    Refused: a file where the folder (or one of its parents) should be, an existing folder that is
    not writable, a missing folder whose nearest existing parent is not writable (a read-only
    folder or file system). ``os.access`` answers for the real user, root included (root is refused
    only by a read-only mount or an immutable folder, exactly where its writes would fail too)."""
    p = Path(path).expanduser()
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            return f"{p} is not writable ({_why_not_writable(p)})"
        return None
    if p.exists() or p.is_symlink():
        return f"cannot create folder {p} (File exists): a file is in the way"
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        return f"cannot create folder {p} (Not a directory): {parent} is a file"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot create folder {p} ({_why_not_writable(parent)}): {parent} is not writable"
    return None


def check_output_folder(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a Path if the folder can be created and written (see ``folder_problem``), else a
    one-line ``ConfigError`` naming ``what`` (e.g. ``--out``) and the path. Creates nothing: call it
    before any work, so that a bad ``--out`` fails in a second, not after the work is done."""
    problem = folder_problem(path)
    if problem is not None:
        raise ConfigError(f"{what} {path}: {problem}")
    return Path(path).expanduser()
