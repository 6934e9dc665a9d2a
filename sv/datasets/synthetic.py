"""Small synthetic datasets with the real column layout, for fast tests and development.

The label is a smooth, SV-like function of the pair (static volume plus a
joint-weighted amount of motion), different but related per robot, so that
multitask and transfer code paths have something learnable. It is NOT a swept
volume; datasets made here say so in their metadata (``synthetic: true``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..robots.limits import TABLE_I
from .store import write_dataset

# Per-robot (static litres, per-joint motion weights in litres/rad): loosely arm-like.
_PROFILES = {
    "kuka": (25.0, [60, 45, 20, 25, 8, 6, 2]),
    "wam": (28.0, [65, 50, 18, 22, 9, 5, 2]),
    "sawyer": (30.0, [70, 40, 25, 20, 10, 6, 3]),
    "baxter": (35.0, [90, 55, 35, 25, 14, 8, 4]),
}


def synthetic_labels(pairs: np.ndarray, robot: str) -> np.ndarray:
    static, weights = _PROFILES.get(robot, (30.0, [60, 45, 20, 20, 8, 6, 2]))
    c1, c2 = pairs[:, :7], pairs[:, 7:]
    delta = np.abs(c2 - c1)
    # Reach shrinks as the elbow folds: couple motion with the mean posture of joint 3.
    fold = 1.0 + 0.25 * np.cos(0.5 * (c1[:, 3] + c2[:, 3]))
    return static + fold * (delta @ np.asarray(weights, dtype=np.float64))


def make_synthetic(folder: Path, robots=("kuka", "baxter", "sawyer", "wam"), n_train=200, n_eval=50, seed=0) -> dict:
    rng = np.random.default_rng(seed)
    lo, hi = TABLE_I[:, 0], TABLE_I[:, 1]
    splits = {}
    for split, n in (("train", n_train), ("eval", n_eval)):
        pairs = rng.uniform(np.tile(lo, 2), np.tile(hi, 2), size=(n, 14))
        splits[split] = (pairs, {r: synthetic_labels(pairs, r) for r in robots})
    info = {"synthetic": True, "config": {"seed": seed, "train": n_train, "eval": n_eval}, "robot_info": {}}
    return write_dataset(Path(folder), splits, info)
