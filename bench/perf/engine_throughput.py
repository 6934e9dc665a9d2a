"""Swept-volume engine throughput: SV samples per second per robot and device, peak memory.

    python -m sv_bench.perf.engine_throughput --robots-dir ROBOTS --n 200 --devices cpu,cuda [--estimator fraction]
        [--link-division D] [--grid-bytes B] [--kernel-times]

For each robot the engine is built once (link voxelisation, cached), warmed up
on a few pairs (kernel compile), then timed on N Table I pairs, ``--repeats``
times (median reported). With more than one device the same pairs run on each
and the script prints the ratio to the first device and the largest relative
difference between devices. Prints a Markdown table; ``--json`` writes the rows.
``--grid-bytes``: the trajectory grids held per chunk (``SweepConfig.grid_bytes``; default 2 GiB on CUDA, 256 MiB on
the CPU), so a chunk of fewer pairs can be timed against one of all N (the fraction's int32 grids fill HBM where the
count's bits fit a GPU's L2). ``--kernel-times``: one more pass on a CUDA device under Warp's activity timing, so that a row says which kernels
(and memsets, copies) its time goes to (``kernel_ms``, summed by name; None on the CPU, which Warp does not time).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from sv.robots.catalogue import PAPER_ROBOTS, resolve
from sv.robots.limits import TABLE_I
from sv.sweep import (
    DEFAULT_ESTIMATOR,
    DEFAULT_H,
    ESTIMATORS,
    SweepConfig,
    SweptVolumeEngine,
    link_division,
    warp_runtime,
)
from sv.trajectories import sample_pairs


def peak_host_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def kernel_times(engine: SweptVolumeEngine, pairs: np.ndarray) -> dict[str, float] | None:
    """Milliseconds per Warp activity (kernel, memset, copy) of one ``engine.volumes(pairs)`` on CUDA; None on the CPU."""
    if not engine.device.startswith("cuda"):
        return None
    wp = warp_runtime(engine.device)
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    try:
        engine.volumes(pairs)
    finally:
        results = wp.timing_end()
    out: dict[str, float] = {}
    for r in results:
        out[r.name] = out.get(r.name, 0.0) + float(r.elapsed)
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default=",".join(PAPER_ROBOTS))
    ap.add_argument("--robots-dir", default=None, help="CAD robots folder (default: built-in approximations)")
    ap.add_argument("--n", type=int, default=200, help="pairs timed per robot and device")
    ap.add_argument("--h", type=float, default=DEFAULT_H)
    ap.add_argument("--devices", default="cpu")
    ap.add_argument("--estimator", default=DEFAULT_ESTIMATOR, choices=ESTIMATORS)
    ap.add_argument("--link-division", type=int, default=None,
                    help="link grids at h / D (default: the estimator's, sv.sweep.LINK_DIVISIONS)")
    ap.add_argument("--grid-bytes", type=int, default=None, help="trajectory grids per chunk (default: SweepConfig's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--kernel-times", action="store_true", help="one more pass timed per Warp activity (CUDA only)")
    args = ap.parse_args(argv)

    wp = warp_runtime()
    pairs = sample_pairs(args.n, TABLE_I, seed=12345, split="train")
    rows, values = [], {}
    for name in args.robots.split(","):
        robot = resolve(name, robots_dir=args.robots_dir)
        for device in args.devices.split(","):
            t0 = time.perf_counter()
            cfg = SweepConfig(h=args.h, device=device, estimator=args.estimator, link_division=args.link_division,
                              grid_bytes=args.grid_bytes)
            engine = SweptVolumeEngine(robot, cfg, cache_dir=args.cache_dir)
            build = time.perf_counter() - t0
            engine.volumes(pairs[:4])  # compile + warm-up
            if device.startswith("cuda"):
                wp.synchronize_device(device)
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                v = engine.volumes(pairs)
                if device.startswith("cuda"):
                    wp.synchronize_device(device)
                times.append(time.perf_counter() - t0)
            values[(name, device)] = v
            med = statistics.median(times)
            dev_peak = wp.get_mempool_used_mem_high(device) / 2**20 if device.startswith("cuda") else None
            rows.append({
                "robot": name, "device": device, "h": args.h, "estimator": args.estimator, "pairs": args.n,
                "link_division": link_division(cfg), "link_grid_mib": engine.link_grid_bytes / 2**20,
                "sv_per_s": args.n / med, "median_s": med, "min_s": min(times), "max_s": max(times),
                "build_s": build, "mean_steps": float(engine.intervals(pairs).mean() + 1),
                "chunk": engine.chunk, "grid_bytes": cfg.budgets(device)[0], "bound_mib": engine.memory_bound() / 2**20,
                "peak_host_mib": peak_host_mib(), "peak_device_mib": dev_peak,
                "mean_sv_l": float(v.mean()), "approximate": robot.approximate,
            })
            if args.kernel_times:
                rows[-1]["kernel_ms"] = kernel_times(engine, pairs)
            print(json.dumps(rows[-1]), flush=True)
    devices = args.devices.split(",")
    print("\n| robot | device | SV/s | ratio vs " + devices[0] + " | max rel diff vs " + devices[0]
          + " | mean steps | peak host MiB | peak device MiB | bound MiB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        base = next(b for b in rows if b["robot"] == r["robot"] and b["device"] == devices[0])
        a, b = values[(r["robot"], r["device"])], values[(r["robot"], devices[0])]
        diff = float(np.max(np.abs(a - b) / np.maximum(b, 1e-9)))
        dev = "-" if r["peak_device_mib"] is None else f"{r['peak_device_mib']:.0f}"
        print(f"| {r['robot']} | {r['device']} | {r['sv_per_s']:.1f} | {r['sv_per_s'] / base['sv_per_s']:.3g} | "
              f"{diff:.2e} | {r['mean_steps']:.0f} | {r['peak_host_mib']:.0f} | {dev} | {r['bound_mib']:.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
