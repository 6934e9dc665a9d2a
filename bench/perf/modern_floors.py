"""The modern protocol's baseline floors on a dataset: every arm, every size, several seeds, no tracking store.

    python -m sv_bench.perf.modern_floors --data data/paper --seeds 5 --device cuda --out floors.json

The [references] floors (mean of the four arms, eval split): >= 82 % at n = 100, >= 91 % at n = 1,000, >= 98 %
at full data (under ``modern``: the training file less its validation rows). The nets are trained by the stacked
engine (``sv.train_batched``: the same numbers as ``sv.train.train``, CUDA graphs on a GPU), one group per data
size, and nothing is logged to MLflow, so this runs where only torch, numpy, pandas, pyarrow and scipy are
installed (the GPU machine before any wheel arrives). Prints and writes per-run accuracies, per-seed means over
the arms, and the mean over seeds with its 95 % t-interval.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from sv.datasets.store import load
from sv.train import TrainConfig
from sv.train_batched import train_batched
from sv_bench.tables import mean_ci

FLOORS = {100: 82.0, 1000: 91.0, "full": 98.0}


def ci95(values) -> tuple[float, float]:
    m, half = mean_ci(values)
    return m - half, m + half


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/paper")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--sizes", default="100,1000,full", help="comma-separated data sizes; 'full' = n_fit")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "tf32"])
    ap.add_argument("--graphs", default="auto", choices=["auto", "off"], help="CUDA graphs (auto: on a GPU)")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    args = ap.parse_args(argv)
    ds = load(args.data)
    robots = list(ds.robots)
    sizes = [ds.n_fit if s == "full" else int(s) for s in args.sizes.split(",")]
    device_name = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu"
    out = {"data": str(args.data), "content_hash": ds.content_hash, "device": device_name, "torch": torch.__version__,
           "precision": args.precision, "graphs": args.graphs, "epochs": args.epochs, "seeds": args.seeds, "protocol": "modern",
           "robots": robots, "sizes": {}}
    for n in sizes:
        cfgs = [TrainConfig("baseline", target=r, datasize=n, epochs=args.epochs, seed=s, device=args.device,
                            precision=args.precision, protocol="modern") for s in range(args.seeds) for r in robots]
        t0 = time.perf_counter()
        results = train_batched(cfgs, ds, [None] * len(cfgs), cuda_graphs=None if args.graphs == "auto" else False)
        seconds = time.perf_counter() - t0
        runs = [{"robot": c.target, "seed": c.seed, "status": r.status, "final_accuracy": r.accuracy if r.ok else None,
                 "best_epoch": r.best_epoch, "epochs_run": len(r.epochs)} for c, r in zip(cfgs, results)]
        # a seed counts when every arm's run finished (a failed run is never averaged)
        per_seed = [float(np.mean([x["final_accuracy"] for x in runs if x["seed"] == s])) for s in range(args.seeds)
                    if all(x["status"] == "finished" for x in runs if x["seed"] == s)]
        key = "full" if n == ds.n_fit else n
        floor = FLOORS.get(key)
        lo, hi = ci95(per_seed)
        out["sizes"][str(n)] = {"seconds": round(seconds, 1), "runs": runs, "per_seed_mean_of_arms": per_seed,
                                "mean": float(np.mean(per_seed)) if per_seed else None, "ci95": [lo, hi],
                                "floor": floor, "per_robot_mean": {
                                    r: float(np.mean([x["final_accuracy"] for x in runs if x["robot"] == r
                                                      and x["final_accuracy"] is not None])) for r in robots}}
        mean = out["sizes"][str(n)]["mean"]
        print(f"n = {n}: mean of the arms {mean:.2f} % (95 % CI {lo:.2f} .. {hi:.2f}, {len(per_seed)} seeds), "
              f"floor {floor}, {seconds:.1f} s", flush=True)
        if args.out:  # written after every size: a cut-off run keeps what finished
            Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
