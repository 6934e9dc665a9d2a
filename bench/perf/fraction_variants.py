"""Variants of the fraction estimator's volume pass, in numpy, on the engine's own distance fields.

    SV_BENCH_ROBOTS_DIR=ROBOTS python -m sv_bench.perf.fraction_variants --robots kuka --pairs 5 \
        --hs 0.04,0.02,0.01,0.005 --json OUT

The engine's sweep (kernels/fraction.py, ``min_distance_sweep``) is run as it is; its per-voxel minimum distance
field (band h) is then summed by several rules instead of one, so a rule can be tried on the CAD arms without
changing a kernel. Each variant is scored against itself at the smallest h (its own reference; h <= 0.005 runs
with h/2 link grids, which fit in memory). ``fit_gap>0.2`` is the committed rule (revision 5): the script checks
that it equals the kernel's volume. This is how revision 5's rule was chosen (reports/performance.md, 2026-12-21).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

import sv.sweep as sweep
from sv.robots.catalogue import PAPER_ROBOTS, resolve
from sv.robots.limits import TABLE_I
from sv.trajectories import sample_pairs
from sv_bench.perf.sv_estimators import PAIRS_SEED


def _neighbours(d: np.ndarray, h: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(minus, plus) neighbour distances along x, y, z; h (beyond the band) outside the grid, as the kernel."""
    pad = np.pad(d, 1, constant_values=h)
    out = []
    for ax in range(3):
        lo, hi = [slice(1, -1)] * 3, [slice(1, -1)] * 3
        lo[ax], hi[ax] = slice(0, -2), slice(2, None)
        out.append((pad[tuple(lo)], pad[tuple(hi)]))
    return out


def variants(d: np.ndarray, h: float, rows: slice) -> dict[str, float]:
    """Summed voxel fractions of ``d[rows]`` (x planes) by each rule; the planes beside ``rows`` are neighbours."""
    d = d.astype(np.float64)
    ramp = np.clip(0.5 - d / h, 0.0, 1.0)
    nb = _neighbours(d, h)
    inside = d <= 0
    interior = inside.copy()
    for m, p in nb:
        interior &= (m <= 0) & (p <= 0)
    rev4 = np.where(interior, 1.0, ramp)  # ramp + interior rule
    # plane fitted to the outward neighbours (kernels/fraction.py, plane_depth)
    s, q, k = (np.zeros_like(d) for _ in range(3))
    near = np.ones(d.shape, bool)
    for m, p in nb:
        D = np.maximum(m, p)
        pos = D > 0
        near &= ~(pos & (D >= 0.999 * h))
        s += np.where(pos, D, 0.0)
        q += np.where(pos, D * D, 0.0)
        k += pos
    disc = s * s - k * (q - h * h)
    fitted = inside & ~interior & near & (k > 0) & (disc >= 0)
    phi = np.where(fitted, (s - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(k, 1.0), h)
    deeper = fitted & (phi < d)
    fit = np.clip(0.5 - phi / h, 0.0, 1.0)
    gap = np.where(deeper, (d - phi) / h, 0.0)
    pin_all, pin_any = np.ones(d.shape, bool), np.zeros(d.shape, bool)
    for m, p in nb:  # "pinned": the inward neighbour is no deeper than the voxel (a thin part's plateau)
        out_ax, pinned = np.maximum(m, p) > 0, np.minimum(m, p) >= d - 0.02 * h
        pin_all &= ~out_ax | pinned
        pin_any |= out_ax & pinned
    use = {"rev4": np.zeros(d.shape, bool), "fit": deeper, "fit_k1": deeper & (k == 1),
           "pin_all": deeper & pin_all, "pin_any": deeper & pin_any}
    use.update({f"fit_gap>{g}": deeper & (gap > g) for g in (0.1, 0.2, 0.3)})
    return {name: float(np.where(u, fit, rev4)[rows].sum()) for name, u in use.items()}


def field_variants(d: np.ndarray, h: float, slab: int = 32) -> dict[str, float]:
    """``variants`` over x slabs of one trajectory's field, one plane of neighbours each side (bounded memory)."""
    total: dict[str, float] = {}
    for x0 in range(0, d.shape[0], slab):
        lo, hi = max(0, x0 - 1), min(d.shape[0], x0 + slab + 1)
        part = variants(d[lo:hi], h, slice(x0 - lo, x0 - lo + min(slab, d.shape[0] - x0)))
        for name, v in part.items():
            total[name] = total.get(name, 0.0) + v
    return total


def run(robot, pairs: np.ndarray, h: float, cache_dir) -> list[dict[str, float]]:
    """Per pair: litres by each variant and by the kernel (``kernel``), from one sweep."""
    seen: list[dict[str, float]] = []
    kernel = sweep._fraction_litres

    def capture(grid, dist, n_traj, device):
        fields = sweep.key_distances(dist.numpy()).reshape(n_traj, *grid.dims)
        for b in range(n_traj):
            seen.append({k: v * grid.h**3 * 1000.0 for k, v in field_variants(fields[b], grid.h).items()})
        return kernel(grid, dist, n_traj, device)

    cfg = sweep.SweepConfig(h=h, device="cpu", estimator="fraction", link_division=2 if h <= 0.005 else None)
    engine = sweep.SweptVolumeEngine(robot, cfg, cache_dir)
    out = []
    sweep._fraction_litres = capture
    try:
        for i in range(len(pairs)):  # one pair a sweep: bounded memory at small h
            seen.clear()
            litres = engine.volumes(pairs[i:i + 1])
            out.append({**seen[0], "kernel": float(litres[0])})
    finally:
        sweep._fraction_litres = kernel
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default=",".join(PAPER_ROBOTS))
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--hs", default="0.04,0.02,0.01,0.005")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    hs = sorted((float(h) for h in args.hs.split(",")), reverse=True)
    pairs = sample_pairs(args.pairs, TABLE_I, seed=PAIRS_SEED)  # the pairs of sv_estimators' CAD part
    out: dict = {}
    for name in args.robots.split(","):
        robot = resolve(name, robots_dir=os.environ.get("SV_BENCH_ROBOTS_DIR"))
        out[name] = {str(h): run(robot, pairs, h, args.cache_dir) for h in hs}
        worst = max(abs(r["fit_gap>0.2"] - r["kernel"]) / r["kernel"] for rows in out[name].values() for r in rows)
        print(f"{name}: the kernel against its numpy copy (fit_gap>0.2): {worst:.1e} relative at most", file=sys.stderr)
        ref = out[name][str(hs[-1])]
        print(f"\n| {name}: variant | " + " | ".join(f"h={h}" for h in hs[:-1]) + f" | reference h={hs[-1]} (L) |")
        print("|---|" + "---|" * len(hs))
        for v in ref[0]:
            base = np.array([r[v] for r in ref])
            cells = [f"{100 * np.mean((np.array([r[v] for r in out[name][str(h)]]) - base) / base):+.2f} %" for h in hs[:-1]]
            print(f"| {v} | " + " | ".join(cells) + f" | {base.mean():.2f} |")
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
