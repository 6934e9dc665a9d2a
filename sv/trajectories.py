"""Straight-line C-space trajectories: seeded configuration pairs and adaptive time steps.

Pairs are drawn uniformly inside the sampling ranges (the paper's Table I) in
fixed blocks of BLOCK pairs, each block from its own child of the seed: pair i
is the same whatever the dataset size, so a 1,000-pair dataset is the first
1,000 pairs of the 100,000-pair one, and all robots get the same pairs.
"""

from __future__ import annotations

import numpy as np

from .robots.urdf import Robot

BLOCK = 1000
# independent streams so train and eval never overlap; "planner": the roadmaps of bench/planner.py, never a dataset pair
SPLIT_STREAM = {"train": 0, "eval": 1, "planner": 2}


def sample_pairs(n: int, ranges: np.ndarray, seed: int, split: str = "train", start: int = 0) -> np.ndarray:
    """Pairs start..start+n-1 of a split's stream: (n, 2 * dof) = (c1, c2) in radians."""
    ranges = np.asarray(ranges, dtype=np.float64)
    bad = [j for j, (a, b) in enumerate(ranges) if not (np.isfinite([a, b]).all() and a <= b)]
    if bad:  # numpy would say only "high - low < 0" (datasets.generate refuses these earlier, with the reason)
        j = bad[0]
        raise ValueError(f"sampling range of J{j} [{ranges[j, 0]}, {ranges[j, 1]}] rad is empty or unbounded")
    lo, hi = np.tile(ranges[:, 0], 2), np.tile(ranges[:, 1], 2)
    first, last = start // BLOCK, (start + n - 1) // BLOCK if n > 0 else start // BLOCK - 1
    blocks = []
    for block in range(first, last + 1):
        rng = np.random.default_rng(np.random.SeedSequence([seed, SPLIT_STREAM[split], block]))
        blocks.append(rng.uniform(lo, hi, size=(BLOCK, len(lo))))
    if not blocks:
        return np.empty((0, len(lo)))
    allp = np.concatenate(blocks)
    off = start - first * BLOCK
    return allp[off : off + n]


def reach_bounds(robot: Robot, link_radius: dict[str, float]) -> np.ndarray:
    """R_j: an upper bound on the distance from joint j's origin to any point that joint j moves.

    Configuration-independent: sum of the joint-origin offsets down the chain to
    each link's frame, plus that link's geometry radius about its frame.
    """
    offsets = [float(np.linalg.norm(j.origin[:3, 3])) for j in robot.joints]
    R = np.zeros(len(robot.joints))  # every chain joint, mimic joints included (they move links too)
    for link in robot.links:
        r_link = float(np.linalg.norm(link.offset[:3, 3])) + link_radius.get(link.name, 0.0)
        for j in range(link.joint + 1):
            R[j] = max(R[j], sum(offsets[j + 1 : link.joint + 1]) + r_link)
    return R


def step_counts(c1: np.ndarray, c2: np.ndarray, reach: np.ndarray, max_move: float) -> np.ndarray:
    """Intervals per trajectory so that no point moves more than max_move between steps.

    Along c(t) = (1-t) c1 + t c2 a point moves at most sum_j |dq_j| * R_j over the
    whole trajectory (each joint rotates points within R_j of its axis), so n
    equal intervals move it at most that / n.
    """
    travel = np.abs(np.asarray(c2) - np.asarray(c1)) @ np.asarray(reach)
    return np.maximum(1, np.ceil(travel / max_move - 1e-12)).astype(np.int64)


def step_schedule(n_intervals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(trajectory index, t) for every time step t = k / n, k = 0..n, of every trajectory."""
    n_intervals = np.asarray(n_intervals, dtype=np.int64)
    counts = n_intervals + 1
    traj = np.repeat(np.arange(len(counts), dtype=np.int32), counts)
    starts = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - np.repeat(starts, counts)
    t = k / np.repeat(n_intervals, counts)
    return traj, t.astype(np.float64)

