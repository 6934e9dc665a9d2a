"""Grid wall time with the batched executor: one group at a time vs K groups at once.

    python -m sv_bench.perf.grid_workers --grid tiny --workers 1,2 --device cpu
    python -m sv_bench.perf.grid_workers --grid full --data data/paper --workers 1,4 --device cuda --max-batch 48

Every K of ``--workers`` runs the whole grid (both stages, ``--seeds``) into a fresh
MLflow store, on one dataset made (or given by ``--data``) before any timing, so the
times are training and logging only. ``--workers 1`` is ``sv-bench run --executor
batched``; K > 1 trains up to K groups at once, each in a spawn worker process
(``sv_bench.executors.batched.BatchedExecutor``). Ratios are against the first K, measured in this run.
``max |dacc|`` is the largest difference in final accuracy (points) from the first K's
run of the same task: groups are made up differently, which moves numbers only within
float tolerance, except where training is chaotic (batch 1; see tests/sv/test_train_batched.py).
One run per K (a grid is long); prints a Markdown table, ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from sv.datasets.generate import generate
from sv.tracking import Tracker
from sv_bench.executors.batched import BatchedExecutor
from sv_bench.grids import get
from sv_bench.run import run_grid


def final_accuracies(uri: str, grid) -> dict[str, float]:
    """Per finished training task: its last eval accuracy, averaged over its robots (MT-Nets have several)."""
    out = {}
    for r in Tracker(uri).find_runs({"sv_grid": grid.name}, status="FINISHED"):
        acc = [v for k, v in r.metrics.items() if k.startswith("eval_acc_")]
        if "task_key" in r.tags and acc:
            out[r.tags["task_key"]] = sum(acc) / len(acc)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", default="tiny")
    p.add_argument("--workers", default="1,2", help="comma-separated K values; the first is the baseline")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--max-batch", type=int, default=16)
    p.add_argument("--data", default=None, help="a finished dataset of the grid (default: made here first)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    grid = get(args.grid)
    ks = [int(k) for k in args.workers.split(",")]
    rows, base = [], None
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or str(generate(grid.data, data_dir=Path(tmp) / "data", progress=False))
        for k in ks:
            uri = f"sqlite:///{tmp}/k{k}.db"
            t0 = time.perf_counter()
            res = run_grid(grid, seeds=args.seeds, device=args.device, tracking_uri=uri, progress=False, data=data,
                           executor=BatchedExecutor(max_batch=args.max_batch, workers=k))
            wall = time.perf_counter() - t0
            acc = final_accuracies(uri, grid)
            base = base or (wall, acc)
            common = set(acc) & set(base[1])
            rows.append({"workers": k, "tasks": len(res.outcomes), "finished": res.count("finished"),
                         "seconds": round(wall, 2), "speedup": round(base[0] / wall, 2),
                         "max_dacc": round(max((abs(acc[t] - base[1][t]) for t in common), default=0.0), 4)})
            print(f"workers={k}: {rows[-1]}", file=sys.stderr)
    print(f"| workers | tasks | finished | seconds | speed-up vs {ks[0]} | max abs dacc (points) |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['workers']} | {r['tasks']} | {r['finished']} | {r['seconds']} | {r['speedup']}x | {r['max_dacc']} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"grid": args.grid, "device": args.device, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
