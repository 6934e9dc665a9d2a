"""The paper's four arms by name, resolved to CAD URDFs or to built-in approximations.

``resolve("kuka")`` loads the CAD description from the robots folder (flag,
$SV_BENCH_ROBOTS_DIR or sv-bench.toml) when one is configured, else the
built-in primitive approximation shipped in sv/robots/builtin (labelled
``approximate=True`` wherever it is used). Any other URDF is given as
``path/to/arm.urdf:root_link:tip_link`` (optionally ``name=`` in front).

Further arms resolve by name from a robot-description package on the package index, with its
meshes (PACKAGE_ROBOTS: ``xarm7``, ``panda`` from example-robot-data, the ``robots`` extra);
without the package installed, resolving one is a one-line error naming what to install.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata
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


@dataclass(frozen=True)
class PackageEntry:
    """An arm shipped, meshes included, by a distribution on the package index."""

    distribution: str  # what `pip install` takes
    share: str  # the folder, inside the installed distribution, that holds the package:// packages
    urdf: str  # the URDF, relative to share
    root: str
    tip: str


ERD = "example-robot-data"  # cmeel wheel: data only (no Python module), laid out under cmeel.prefix/share
ERD_SHARE = "cmeel.prefix/share"
# Chains end at the flange or hand: grippers hang off them by prismatic joints (the Panda's fingers, one a
# <mimic> of the other), which the 7-revolute chain leaves out, so a gripper never sweeps.
PACKAGE_ROBOTS: dict[str, PackageEntry] = {
    "xarm7": PackageEntry(ERD, ERD_SHARE, f"{ERD}/robots/xarm_description/urdf/xarm7.urdf", "link_base", "link_eef"),
    # Its J4 limits [-176, -4] deg leave Table I's [-2.9, 120]: it needs --ranges urdf or a ranges file, and it
    # cannot share a dataset with the Baxter (J4 [-2.9, 150] deg) at all.
    "panda": PackageEntry(ERD, ERD_SHARE, f"{ERD}/robots/panda_description/urdf/panda.urdf", "panda_link0",
                          "panda_hand_tcp"),
}
NAMES = (*CATALOGUE, *PACKAGE_ROBOTS)  # every robot a bare name resolves to
EXTRA = "robots"  # pyproject's optional extra that installs the PACKAGE_ROBOTS' distributions


def is_catalogue_name(spec: str) -> bool:
    return spec in CATALOGUE or spec in PACKAGE_ROBOTS


def package_share(name: str) -> Path:
    """PACKAGE_ROBOTS[name]'s share folder, installed; a one-line RobotError naming what to install if it is absent."""
    entry = PACKAGE_ROBOTS[name]
    try:
        dist = metadata.distribution(entry.distribution)
    except metadata.PackageNotFoundError:
        raise RobotError(f"robot {name!r} needs the {entry.distribution!r} package, which is not installed: "
                         f"pip install {entry.distribution} (or pip install 'sv-bench[{EXTRA}]')") from None
    share = Path(dist.locate_file(entry.share)).absolute()  # absolute: mesh paths must not depend on the cwd
    if not (share / entry.urdf).is_file():  # another layout (an old or future release)
        raise RobotError(f"{entry.distribution} {dist.version} has no {entry.urdf} under {share}; "
                         f"install the version sv-bench's '{EXTRA}' extra names")
    return share


def _parse_spec(spec: str) -> tuple[str, Path, str, str]:
    name = None
    if "=" in spec:
        name, spec = spec.split("=", 1)
    parts = spec.rsplit(":", 2)
    if len(parts) != 3 or not parts[0].endswith(".urdf"):
        raise RobotError(
            f"unknown robot {spec!r}: use one of {', '.join(NAMES)} or 'path/to/arm.urdf:root_link:tip_link'"
        )
    path = Path(parts[0]).expanduser()
    name = name or path.stem
    if not name.isidentifier():
        raise RobotError(f"robot name {name!r} must be a Python identifier (it names a dataset column); use name=path.urdf:root:tip")
    return name, path, parts[1], parts[2]


def spec_name(spec: str) -> str | None:
    """The name a spec gives its robot (its dataset column), without loading it; None if the spec is malformed."""
    if is_catalogue_name(spec):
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
    if spec in PACKAGE_ROBOTS:
        entry = PACKAGE_ROBOTS[spec]
        share = package_share(spec)
        # Its own share folder first: the meshes the package ships, whatever else the package path holds.
        return load_robot(share / entry.urdf, entry.root, entry.tip, name=spec, geometry=geometry,
                          package_path=(share, *packages))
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
