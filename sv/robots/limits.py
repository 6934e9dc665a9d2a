"""The paper's Table I: joint limits common to Kuka, WAM, Baxter and Sawyer."""

from __future__ import annotations

import numpy as np

# Degrees, as printed in the paper (Table I), joints J0..J6: (min, max).
TABLE_I_DEG = np.array(
    [
        (-97.5, 97.5),
        (-114.6, 60.0),
        (-160.5, 160.5),
        (-2.865, 120.0),
        (-170.0, 74.5),
        (-90.0, 91.63),
        (-171.9, 171.9),
    ]
)
TABLE_I = np.deg2rad(TABLE_I_DEG)  # radians, shape (7, 2); code works in radians

RANGE_KEYS = tuple(f"J{j}" for j in range(len(TABLE_I_DEG)))


def read_ranges_file(path) -> tuple[tuple[int, float, float], ...]:
    """A TOML file of sampling ranges in degrees, ``J3 = [-170, -10]`` per joint (any subset of J0..J6).

    Returns ((joint, min_deg, max_deg), ...) sorted by joint. Raises ConfigError naming the file and key.
    """
    from pathlib import Path

    from ..settings import read_toml

    path = Path(path).expanduser()
    where = f"ranges file {path}"
    table = read_toml(path, where)
    return ranges_from_table(table, where)


def ranges_from_table(table: dict, where: str) -> tuple[tuple[int, float, float], ...]:
    """A ranges file's table, ``{"J3": [-170, -10], ...}`` in degrees (also a grid file's inline ``data.ranges``),
    as ((joint, min_deg, max_deg), ...) sorted by joint; a ConfigError starts with ``where``."""
    import math

    from ..errors import ConfigError

    out = []
    for key, value in table.items():
        if key not in RANGE_KEYS:
            raise ConfigError(f"{where}: unknown key {key!r}; give joints as {RANGE_KEYS[0]}..{RANGE_KEYS[-1]} = [min, max] (degrees)")
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
        if not ok:
            raise ConfigError(f"{where}: {key} must be [min, max] in degrees (two finite numbers), got {value!r}")
        lo, hi = (float(v) for v in value)
        if lo > hi:
            raise ConfigError(f"{where}: {key} has min {lo:g} > max {hi:g} deg")
        out.append((RANGE_KEYS.index(key), lo, hi))
    if not out:
        raise ConfigError(f"{where}: gives no ranges; write one line per joint such as J3 = [-170, -10] (degrees)")
    return tuple(sorted(out))
