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
BUILTIN = "builtin"  # robots_dir value that selects the built-in approximations explicitly


def _config() -> dict:
    path = Path.cwd() / CONFIG_FILE
    if not path.is_file():
        return {}
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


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
        raise ConfigError(f"robots folder {path} does not exist (set by flag, ${ENV_ROBOTS_DIR} or {CONFIG_FILE})")
    return path


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    return Path(_resolve(explicit, ENV_DATA_DIR, "data_dir", "sv-data")).expanduser()


def cache_dir(explicit: str | os.PathLike | None = None) -> Path:
    """Cache for per-link voxelised solids (cheap to rebuild, keyed by content hash)."""
    default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sv-bench"
    return Path(_resolve(explicit, ENV_CACHE_DIR, "cache_dir", default)).expanduser()


def tracking_uri(explicit: str | None = None) -> str:
    """MLflow tracking URI; default is ./mlflow.db, which `mlflow ui` opens from the same folder."""
    return str(_resolve(explicit, ENV_TRACKING_URI, "tracking_uri", "sqlite:///mlflow.db"))
