"""The modern protocol's baseline floors on a dataset: every arm, every size, several seeds, no tracking store.

    python -m sv_bench.perf.modern_floors --data data/paper --seeds 5 --device cuda --out floors.json
    python -m sv_bench.perf.modern_floors --sizes 1000 --seeds 1 --first-seed 3 --device cpu --out s3.json
    python -m sv_bench.perf.modern_floors --merge s0.json s1.json s2.json --out floors.json

The [references] floors (mean of the four arms, eval split): >= 82 % at n = 100, >= 91 % at n = 1,000, >= 98 %
at full data (under ``modern``: the training file less its validation rows). The nets are trained by the stacked
engine (``sv.train_batched``: the same numbers as ``sv.train.train``, CUDA graphs on a GPU), one group per data
size, and nothing is logged to MLflow, so this runs where only torch, numpy, pandas, pyarrow and scipy are
installed (the GPU machine before any wheel arrives). Prints and writes per-run accuracies, per-seed means over
the arms, and the mean over seeds with its 95 % t-interval.

A seed's nets do not depend on which other nets share their stacked group (seed 0 of a 5-seed group equals the
one-seed run to the last digit), so seeds can be run apart (``--first-seed``), where one long run would not finish,
and their files combined with ``--merge``, which recomputes the statistics from the runs.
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


def summarise(runs: list[dict], robots: list[str], floor) -> dict:
    """Per-seed means over the arms, their mean and 95 % t-interval, per-robot means, from one size's runs."""
    seeds = sorted({x["seed"] for x in runs})
    # a seed counts when every arm's run finished (a failed run is never averaged)
    per_seed = [float(np.mean([x["final_accuracy"] for x in runs if x["seed"] == s])) for s in seeds
                if all(x["status"] == "finished" for x in runs if x["seed"] == s)]
    lo, hi = ci95(per_seed)
    return {"seeds": seeds, "per_seed_mean_of_arms": per_seed, "mean": float(np.mean(per_seed)) if per_seed else None,
            "ci95": [lo, hi], "floor": floor, "per_robot_mean": {
                r: float(np.mean([x["final_accuracy"] for x in runs if x["robot"] == r
                                  and x["final_accuracy"] is not None])) for r in robots}}


# what must agree for two files' runs to be pooled
_SAME = ("data", "content_hash", "precision", "epochs", "protocol", "robots")


def merge(paths: list[str], sizes_kept: list[str] | None = None) -> dict:
    """One result from several files of this script: runs pooled per size (those in ``sizes_kept``, default all),
    statistics recomputed."""
    docs = [json.loads(Path(p).read_text()) for p in paths]
    out = {k: v for k, v in docs[0].items() if k != "sizes"}
    for p, d in zip(paths, docs):
        for k in _SAME:
            if d.get(k) != out.get(k):
                raise SystemExit(f"modern_floors: {p}: field {k!r} is {d.get(k)!r}, {paths[0]} has {out.get(k)!r}")
    out["merged_from"] = [{"file": str(p), "device": d["device"], "seeds": d["seeds"]} for p, d in zip(paths, docs)]
    out["device"] = sorted({d["device"] for d in docs})
    sizes: dict[str, dict] = {}
    for p, d in zip(paths, docs):
        for n, block in d["sizes"].items():
            if sizes_kept is not None and n not in sizes_kept:
                continue
            into = sizes.setdefault(n, {"seconds": 0.0, "runs": [], "floor": block["floor"]})
            have = {(x["robot"], x["seed"]) for x in into["runs"]}
            dup = sorted(have & {(x["robot"], x["seed"]) for x in block["runs"]})
            if dup:
                raise SystemExit(f"modern_floors: {p}: n = {n} has run {dup[0]} (robot, seed) already in another file")
            into["runs"] += block["runs"]
            into["seconds"] = round(into["seconds"] + block["seconds"], 1)
    if not sizes:
        raise SystemExit(f"modern_floors: none of the sizes {sizes_kept} is in {', '.join(paths)}")
    out["sizes"] = {n: {"seconds": b["seconds"], "runs": b["runs"], **summarise(b["runs"], out["robots"], b["floor"])}
                    for n, b in sizes.items()}
    out["seeds"] = max(len(b["seeds"]) for b in out["sizes"].values())
    return out


def report(n, block: dict) -> str:
    lo, hi = block["ci95"]
    return (f"n = {n}: mean of the arms {block['mean']:.2f} % (95 % CI {lo:.2f} .. {hi:.2f}, "
            f"{len(block['per_seed_mean_of_arms'])} seeds), floor {block['floor']}, {block['seconds']:.1f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/paper")
    ap.add_argument("--seeds", type=int, default=5, help="how many seeds")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--merge", nargs="+", metavar="JSON", help="combine files of this script into --out and stop")
    ap.add_argument("--sizes", default=None,
                    help="comma-separated data sizes; 'full' = n_fit (default 100,1000,full; with --merge: all)")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "tf32"])
    ap.add_argument("--graphs", default="auto", choices=["auto", "off"], help="CUDA graphs (auto: on a GPU)")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    args = ap.parse_args(argv)
    if args.merge:
        kept = None if args.sizes is None else [
            str(load(args.data).n_fit) if s == "full" else str(int(s)) for s in args.sizes.split(",")]
        out = merge(args.merge, kept)
        for n, block in out["sizes"].items():
            print(report(n, block), flush=True)
        if args.out:
            Path(args.out).write_text(json.dumps(out, indent=1))
        return 0
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    ds = load(args.data)
    robots = list(ds.robots)
    sizes = [ds.n_fit if s == "full" else int(s) for s in (args.sizes or "100,1000,full").split(",")]
    device_name = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu"
    out = {"data": str(args.data), "content_hash": ds.content_hash, "device": device_name, "torch": torch.__version__,
           "precision": args.precision, "graphs": args.graphs, "epochs": args.epochs, "seeds": seeds, "protocol": "modern",
           "robots": robots, "sizes": {}}
    for n in sizes:
        cfgs = [TrainConfig("baseline", target=r, datasize=n, epochs=args.epochs, seed=s, device=args.device,
                            precision=args.precision, protocol="modern") for s in seeds for r in robots]
        t0 = time.perf_counter()
        results = train_batched(cfgs, ds, [None] * len(cfgs), cuda_graphs=None if args.graphs == "auto" else False)
        seconds = time.perf_counter() - t0
        runs = [{"robot": c.target, "seed": c.seed, "status": r.status, "final_accuracy": r.accuracy if r.ok else None,
                 "best_epoch": r.best_epoch, "epochs_run": len(r.epochs)} for c, r in zip(cfgs, results)]
        key = "full" if n == ds.n_fit else n
        block = {"seconds": round(seconds, 1), "runs": runs, **summarise(runs, robots, FLOORS.get(key))}
        out["sizes"][str(n)] = block
        print(report(n, block), flush=True)
        if args.out:  # written after every size: a cut-off run keeps what finished
            Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
