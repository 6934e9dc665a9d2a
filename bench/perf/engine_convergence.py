"""Swept-volume convergence in the voxel size h on real arms.

    python -m sv_bench.perf.engine_convergence --robots-dir ROBOTS --n 50 --hs 0.04,0.02,0.01 [--device cuda]

For the same Table I pairs, SVs at each h are compared with the finest h:
mean and max relative difference, and the mean SV. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from sv.robots.catalogue import PAPER_ROBOTS, resolve
from sv.robots.limits import TABLE_I
from sv.sweep import SweepConfig, SweptVolumeEngine
from sv.trajectories import sample_pairs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default=",".join(PAPER_ROBOTS))
    ap.add_argument("--robots-dir", default=None)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--hs", default="0.04,0.02,0.01")
    ap.add_argument("--device", default=None)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    hs = sorted((float(h) for h in args.hs.split(",")), reverse=True)
    pairs = sample_pairs(args.n, TABLE_I, seed=777)
    rows = []
    for name in args.robots.split(","):
        robot = resolve(name, robots_dir=args.robots_dir)
        sv = {}
        for h in hs:
            t0 = time.perf_counter()
            sv[h] = SweptVolumeEngine(robot, SweepConfig(h=h, device=args.device), cache_dir=args.cache_dir).volumes(pairs)
            print(f"{name} h={h}: {time.perf_counter() - t0:.1f}s", file=sys.stderr, flush=True)
        ref = sv[hs[-1]]
        for h in hs:
            rel = np.abs(sv[h] - ref) / ref
            rows.append({"robot": name, "h": h, "ref_h": hs[-1], "mean_sv_l": float(sv[h].mean()),
                         "mean_rel_diff": float(rel.mean()), "max_rel_diff": float(rel.max())})
    print(f"\n| robot | h (m) | mean SV (L) | mean rel. diff vs h={hs[-1]} | max rel. diff |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['robot']} | {r['h']} | {r['mean_sv_l']:.2f} | {100 * r['mean_rel_diff']:.2f} % | {100 * r['max_rel_diff']:.2f} % |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
