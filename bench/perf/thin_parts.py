"""Parts thinner than h/4: what `--step-fraction` and `--link-division` buy, on a closed form and on the CAD arms.

    python -m sv_bench.perf.thin_parts [--variants 4:0.5,4:0.25,8:0.5,8:0.25] [--json OUT]
    SV_BENCH_ROBOTS_DIR=ROBOTS python -m sv_bench.perf.thin_parts --cad-reference-cache reports/perf/sv_estimators_cad_reference.json

Each variant is (link division N: link grids at h / N, step fraction F: no point moves more than F x h between steps)
for the ``fraction`` estimator at h = 0.02 (N = 4, F = 0.5 are the defaults).

1. A plate t thick (--thicknesses, in h) moved 0.2 m along its normal: mean signed error over the grid phases of
   tests/sv/test_sweep_estimators.py against its closed form (0.2 x 0.2 x (0.2 + t) m^3).
2. With $SV_BENCH_ROBOTS_DIR: the CAD arms' SVs of the Table I pairs of sv_estimators (seed PAIRS_SEED) against the
   same reference as there (fraction at h = 0.005, h/2 link grids; read from --cad-reference-cache when it has them),
   and SV/s (one timed pass after a warm-up pair, on this machine). A variant whose link grids exceed the memory
   limit ($SV_BENCH_MAX_MEMORY_GB) is recorded as skipped, with the engine's one-line reason.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from sv.errors import ConfigError
from sv.robots.catalogue import PAPER_ROBOTS, resolve
from sv.robots.limits import TABLE_I
from sv.robots.solids import voxelize_link
from sv.robots.urdf import Geometry, MovingLink
from sv.sweep import Grid, SweepConfig, SweptVolumeEngine, link_margin, sweep_poses
from sv.trajectories import sample_pairs

from .sv_estimators import PAIRS_SEED, _reference

H = 0.02
PHASES = np.random.default_rng(7).random((8, 3))  # in voxels: the closed-form tests' phases


def parse_variants(text: str) -> list[tuple[int, float]]:
    try:
        out = [(int(n), float(f)) for n, f in (v.split(":") for v in text.split(","))]
    except ValueError:
        raise SystemExit(f"--variants must be N:F,N:F,... (link division : step fraction), got {text!r}") from None
    for n, f in out:
        SweepConfig(h=H, step_fraction=f, link_division=n)  # a bad one is a one-line ConfigError here
    return out


def plate_error(t: float, division: int, fraction: float, travel: float = 0.2) -> float:
    """Mean signed relative error of a plate t thick moved ``travel`` along its normal in steps of fraction x h."""
    cfg = SweepConfig(h=H, estimator="fraction", link_division=division, step_fraction=fraction)
    body = MovingLink("plate", 0, np.eye(4), (Geometry("box", np.eye(4), (0.2, 0.2, t)),))
    solid = voxelize_link(body, H / division, link_margin(cfg))
    n = math.ceil(travel / (fraction * H))  # the engine's step rule for a pure translation
    poses = np.tile(np.eye(4), (n + 1, 1, 1))
    poses[:, 2, 3] = np.linspace(0, travel, n + 1)
    grid = Grid.around(np.array([0.0, 0.0, travel / 2]), 0.2, H)
    got = sweep_poses([solid], [poses[:, None]] * len(PHASES), grid, device="cpu", phases=PHASES * H,
                      estimator="fraction")
    want = 0.2 * 0.2 * (travel + t) * 1000
    return float(np.mean((got - want) / want))


def cad(robots_dir, robots, variants, n, cache_dir, ref_cache) -> list[dict]:
    pairs = sample_pairs(n, TABLE_I, seed=PAIRS_SEED)
    rows = []
    for name in robots:
        robot = resolve(name, robots_dir=robots_dir)
        ref = _reference(name, robot, pairs, 0.005, "cpu", cache_dir, ref_cache)
        for division, fraction in variants:
            cfg = SweepConfig(h=H, device="cpu", estimator="fraction", link_division=division, step_fraction=fraction)
            try:
                engine = SweptVolumeEngine(robot, cfg, cache_dir)
            except ConfigError as exc:  # finer link grids of a big CAD link can exceed the memory limit
                rows.append({"robot": name, "link_division": division, "step_fraction": fraction, "skipped": str(exc)})
                print(f"{name} h/{division} F={fraction}: skipped: {exc}", file=sys.stderr, flush=True)
                continue
            engine.volumes(pairs[:1])  # solids made, kernels compiled: the rate is the sweep's
            t0 = time.perf_counter()
            sv = engine.volumes(pairs)
            rate = len(pairs) / (time.perf_counter() - t0)
            rel = (sv - ref) / ref
            rows.append({"robot": name, "link_division": division, "step_fraction": fraction,
                         "mean_abs": float(np.abs(rel).mean()), "mean_signed": float(rel.mean()), "sv_per_s": rate})
            print(f"{name} h/{division} F={fraction}: {100 * rel.mean():+.2f} %, {rate:.2f} SV/s", file=sys.stderr,
                  flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="4:0.5,4:0.25,8:0.5,8:0.25", help="N:F,...: link division : step fraction")
    ap.add_argument("--thicknesses", default="0.25,0.5,1", help="plate thicknesses, in h")
    ap.add_argument("--robots", default=",".join(PAPER_ROBOTS), help="CAD arms (with $SV_BENCH_ROBOTS_DIR)")
    ap.add_argument("--pairs", type=int, default=5, help="CAD pairs (the reference cache holds 5)")
    ap.add_argument("--cache-dir", default=None, help="link-solid cache of the CAD runs")
    ap.add_argument("--cad-reference-cache", type=Path, default=None, help="as sv_estimators' (per-pair reference SVs)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    variants = parse_variants(args.variants)
    out = {"h": H, "variants": variants,
           "plates": [{"t_over_h": float(t), "link_division": n, "step_fraction": f,
                       "mean_signed": plate_error(float(t) * H, n, f)}
                      for t in args.thicknesses.split(",") for n, f in variants]}
    print("| plate t | link grids | step fraction | mean signed error |\n| ---: | ---: | ---: | ---: |")
    for r in out["plates"]:
        print(f"| {r['t_over_h']:g} h | h/{r['link_division']} | {r['step_fraction']:g} | {100 * r['mean_signed']:+.2f} % |")
    if os.environ.get("SV_BENCH_ROBOTS_DIR"):
        out["cad"] = cad(os.environ["SV_BENCH_ROBOTS_DIR"], args.robots.split(","), variants, args.pairs,
                         args.cache_dir, args.cad_reference_cache)
        print("\n| arm | link grids | step fraction | mean signed | mean abs | SV/s |\n| --- | ---: | ---: | ---: | ---: | ---: |")
        for r in out["cad"]:
            if "skipped" in r:
                print(f"| {r['robot']} | h/{r['link_division']} | {r['step_fraction']:g} | skipped: {r['skipped']} | | |")
                continue
            print(f"| {r['robot']} | h/{r['link_division']} | {r['step_fraction']:g} | {100 * r['mean_signed']:+.2f} % "
                  f"| {100 * r['mean_abs']:.2f} % | {r['sv_per_s']:.2f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
