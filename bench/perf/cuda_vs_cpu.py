"""The engine on CUDA against the engine on the CPU, on the CAD arms: the GPU-marked checks as one script.

    python -m sv_bench.perf.cuda_vs_cpu --robots-dir ROBOTS --data data/paper --n 100 --json reports/perf/cuda_vs_cpu.json
    python -m sv_bench.perf.cuda_vs_cpu --robots-dir ROBOTS --data data/paper --n 100 --live   # on a GPU machine

The pairs are the dataset's own: the first ``--n`` rows of its eval split, regenerated from its seed in float64
(``sv.trajectories.sample_pairs``: the pairs the labels were computed from; checked against the stored float32
inputs). The CPU engine computes their SVs with the dataset's h, step rule and estimator on the robots it was
made from (checked by the dataset key). The CUDA side is either

* the dataset's stored labels, when its meta.json says they were made on CUDA (data/paper: ``cuda:0``): a CPU
  machine checks the committed CUDA data against the engine it tests, or
* ``--live``: the same engine on ``cuda`` in the same run (needs warp-lang with CUDA), and the stored labels
  compared too.

Per arm: how many SVs are equal to the last bit, the largest difference in voxels and relative, and the
mean relative difference. Exit status 1 when any difference exceeds ``--tol-voxels`` voxels and ``--tol-rel``
(the tolerance of tests/sv/test_paper_labels.py: 2 voxels or 0.1 %, whichever is larger).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from sv import settings
from sv.datasets import load
from sv.datasets.generate import DataConfig, plan
from sv.sweep import SweptVolumeEngine, robot_shapes
from sv.trajectories import sample_pairs


def compare(got: np.ndarray, want: np.ndarray, voxel_litres: float) -> dict:
    diff = np.abs(got - want)
    return {"equal": int((diff == 0).sum()), "n": len(got), "max_voxels": float(diff.max() / voxel_litres),
            "max_rel": float((diff / want).max()), "mean_rel": float((diff / want).mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/paper", help="a dataset made on CUDA (meta.json device cuda:N)")
    ap.add_argument("--robots-dir", required=True, help="the CAD robots the dataset was made from")
    ap.add_argument("--n", type=int, default=100, help="eval pairs per arm (default 100)")
    ap.add_argument("--live", action="store_true", help="also run the engine on cuda here")
    ap.add_argument("--tol-voxels", type=float, default=2.0)
    ap.add_argument("--tol-rel", type=float, default=1e-3)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    ds = load(args.data)
    if not str(ds.meta.get("device", "")).startswith("cuda"):
        print(f"{args.data}: its labels were made on {ds.meta.get('device')!r}, not CUDA", file=sys.stderr)
        return 2
    cfg = DataConfig.from_record(ds.meta["config"])
    p = plan(cfg, robots_dir=args.robots_dir)
    if p.key != ds.meta["key"]:
        print(f"{args.data}: made from other robots than {args.robots_dir} (dataset key differs)", file=sys.stderr)
        return 2
    pairs = sample_pairs(args.n, p.ranges, cfg.seed, "eval")
    np.testing.assert_array_equal(pairs.astype(np.float32), ds.inputs("eval")[: args.n])
    voxel = cfg.h**3 * 1000.0
    devices = ["cpu"] + (["cuda"] if args.live else [])
    out = {"data": args.data, "dataset_device": ds.meta["device"], "content_hash": ds.content_hash, "pairs": args.n,
           "h": cfg.h, "estimator": cfg.estimator, "devices": devices, "machine": platform.platform(),
           "tolerance": {"voxels": args.tol_voxels, "rel": args.tol_rel}, "robots": {}}
    bad = False
    for arm in p.robots:
        want = ds.labels("eval", arm.name)[: args.n]
        row = {}
        svs = {}
        for device in devices:
            engine = SweptVolumeEngine(arm, cfg.sweep_config(device),
                                       settings.cache_dir(args.cache_dir),
                                       shapes=robot_shapes(arm))
            engine.volumes(pairs[:2])  # kernel compile, not timed
            t0 = time.perf_counter()
            svs[device] = engine.volumes(pairs)
            row[f"{device}_sv_per_s"] = args.n / (time.perf_counter() - t0)
            row[f"{device}_vs_stored_cuda"] = compare(svs[device], want, voxel)
        if args.live:
            row["cpu_vs_live_cuda"] = compare(svs["cpu"], svs["cuda"], voxel)
        tol = np.maximum(args.tol_voxels * voxel, args.tol_rel * want)
        row["within_tolerance"] = bool(np.all(np.abs(svs["cpu"] - want) <= tol))
        bad |= not row["within_tolerance"]
        out["robots"][arm.name] = row
        c = row["cpu_vs_stored_cuda"]
        print(f"{arm.name}: CPU vs stored CUDA labels: {c['equal']}/{c['n']} equal, max {c['max_voxels']:.1f} voxels "
              f"({c['max_rel']:.2e} relative), mean {c['mean_rel']:.2e}; CPU {row['cpu_sv_per_s']:.1f} SV/s", flush=True)
        if args.json:  # after every arm: a cut-off run keeps what finished
            Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
