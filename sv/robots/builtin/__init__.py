"""Built-in robot descriptions: primitive-shape APPROXIMATIONS of the paper's four arms.

``kuka.urdf``, ``baxter.urdf``, ``sawyer.urdf`` and ``wam.urdf`` keep the public
kinematics (joint origins, axes, limits, link and joint names) of the arms'
published ROS descriptions, but replace the manufacturers' CAD meshes with a few
boxes/cylinders per link, sized from those meshes. They let sv-bench run without
the CAD folder; swept volumes computed from them are approximate.

The files are generated, not hand-written: ``python -m sv.robots.builtin.derive
--from /path/to/robots --out sv/robots/builtin`` rebuilds them (and README.md,
the per-link volume table) deterministically from the CAD descriptions.
"""

from __future__ import annotations

from pathlib import Path

BUILTIN_DIR = Path(__file__).resolve().parent

# robot -> (root link, tip link) of the paper's 7-DOF chain; same names as the CAD URDFs.
CHAINS = {
    "kuka": ("iiwa_link_0", "iiwa_link_ee"),
    "baxter": ("left_arm_mount", "left_hand"),
    "sawyer": ("base", "right_hand"),
    "wam": ("wam/base_link", "wam/wrist_palm_stump_link"),
}


def urdf_path(robot: str) -> Path:
    """Path of the built-in URDF of ``robot`` (one of CHAINS)."""
    if robot not in CHAINS:
        raise KeyError(f"no built-in robot {robot!r}; choose one of {', '.join(CHAINS)}")
    return BUILTIN_DIR / f"{robot}.urdf"
