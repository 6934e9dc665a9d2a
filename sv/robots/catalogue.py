"""The paper's four arms by name, resolved to CAD URDFs or to built-in approximations.

``resolve("kuka")`` loads the CAD description from the robots folder (flag,
$SV_BENCH_ROBOTS_DIR or sv-bench.toml) when one is configured, else the
built-in primitive approximation shipped in sv/robots/builtin (labelled
``approximate=True`` wherever it is used). Any other URDF is given as
``path/to/arm.urdf:root_link:tip_link`` (optionally ``name=`` in front).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import settings
from ..errors import RobotError
from .limits import TABLE_I
from .urdf import Robot, load_robot

BUILTIN_DIR = Path(__file__).parent / "builtin"

# Slack for the Table I check: the paper prints degrees rounded to 0.1 deg
# (e.g. 97.5 deg vs Baxter's left_s0 limit of 97.4971 deg).
TABLE_I_SLACK = 1e-3  # radians


@dataclass(frozen=True)
class Entry:
    folder: str  # sub-folder of the robots folder
    urdf: str  # URDF file inside it
    root: str
    tip: str


CATALOGUE: dict[str, Entry] = {
    "kuka": Entry("kuka_iiwa14", "kuka_iiwa14.urdf", "iiwa_link_0", "iiwa_link_ee"),
    "baxter": Entry("baxter", "baxter.urdf", "left_arm_mount", "left_hand"),
    "sawyer": Entry("sawyer", "sawyer.urdf", "base", "right_hand"),
    "wam": Entry("wam", "wam.urdf", "wam/base_link", "wam/wrist_palm_stump_link"),
}
PAPER_ROBOTS = ("kuka", "baxter", "sawyer", "wam")


def _parse_spec(spec: str) -> tuple[str, Path, str, str]:
    name = None
    if "=" in spec:
        name, spec = spec.split("=", 1)
    parts = spec.rsplit(":", 2)
    if len(parts) != 3 or not parts[0].endswith(".urdf"):
        raise RobotError(
            f"unknown robot {spec!r}: use one of {', '.join(CATALOGUE)} or 'path/to/arm.urdf:root_link:tip_link'"
        )
    path = Path(parts[0]).expanduser()
    name = name or path.stem
    if not name.isidentifier():
        raise RobotError(f"robot name {name!r} must be a Python identifier (it names a dataset column); use name=path.urdf:root:tip")
    return name, path, parts[1], parts[2]


def spec_name(spec: str) -> str | None:
    """The name a spec gives its robot (its dataset column), without loading it; None if the spec is malformed."""
    if spec in CATALOGUE:
        return spec
    try:
        return _parse_spec(spec)[0]
    except RobotError:
        return None  # resolve() reports it


def resolve(spec: str, *, robots_dir: str | Path | None = None, geometry: str = "visual", package_path=None) -> Robot:
    """Load a robot by catalogue name or URDF spec; package_path: see settings.package_path."""
    packages = settings.package_path(package_path)
    if spec in CATALOGUE:
        entry = CATALOGUE[spec]
        folder = settings.robots_dir(robots_dir)
        if folder is None:
            return load_robot(BUILTIN_DIR / f"{spec}.urdf", entry.root, entry.tip, name=spec, geometry=geometry, approximate=True)
        return load_robot(folder / entry.folder / entry.urdf, entry.root, entry.tip, name=spec, geometry=geometry,
                          package_path=packages)
    name, path, root, tip = _parse_spec(spec)
    return load_robot(path, root, tip, name=name, geometry=geometry, package_path=packages)


def check_ranges(robot: Robot, ranges: np.ndarray = TABLE_I) -> None:
    """Every sampled configuration must be valid: ranges (dof, 2) inside the URDF limits."""
    limits = robot.limits
    if len(ranges) != len(limits):
        raise RobotError(f"{robot.urdf}: {len(limits)} joints but {len(ranges)} sampling ranges")
    for j, ((lo, hi), (llo, lhi)) in enumerate(zip(ranges, limits)):
        if lo < llo - TABLE_I_SLACK or hi > lhi + TABLE_I_SLACK:
            raise RobotError(
                f"{robot.urdf}: joint {robot.joint_names[j]} limits [{llo:.4f}, {lhi:.4f}] rad do not contain "
                f"the sampling range J{j} [{lo:.4f}, {hi:.4f}] rad (Table I)"
            )
