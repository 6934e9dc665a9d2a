"""Reading a grid's curves back from a SQLite store: one query per run against one per metric (``Tracker.metric_histories``).

    python -m sv_bench.perf.curve_reads [--runs 540] [--epochs 100] [--robots 4] [--repeats 3] [--json FILE]

Builds a store of ``--runs`` runs, each with ``--epochs`` steps of eval_acc_<robot>, eval_loss_<robot> (per robot)
and train_loss, as the grid's runs log them (five seeds' stage-1 baselines and transfers are 540), then reads
eval_acc and eval_loss of one robot for every run, as the stage-1 selection and ``sv-bench report`` do
(``bench.collect.collect_runs``): per run (``Tracker.metric_history``) and per metric (``metric_histories``), in
turn, median of ``--repeats``. Prints both times, their ratio and whether the curves are equal.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from sv.tracking import Tracker

ROBOTS = ("kuka", "baxter", "sawyer", "wam")


def build(uri: str, runs: int, epochs: int, robots: int) -> list[str]:
    """A store with ``runs`` runs of per-epoch curves; returns their ids."""
    tracker = Tracker(uri, experiment="curve-reads")
    keys = [f"eval_acc_{r}" for r in ROBOTS[:robots]] + [f"eval_loss_{r}" for r in ROBOTS[:robots]] + ["train_loss"]
    ids = []
    for i in range(runs):
        run = tracker.start_run({"i": str(i)})
        for e in range(1, epochs + 1):
            run.log_metrics(e, {k: (i % 97) + e / epochs for k in keys})
        run.end("finished")  # writes the buffered curves in batches, as a grid's runs do
        ids.append(run.run_id)
    return ids


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=540)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--robots", type=int, default=4, choices=range(1, len(ROBOTS) + 1))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        uri = f"sqlite:///{tmp}/mlflow.db"
        t0 = time.perf_counter()
        ids = build(uri, args.runs, args.epochs, args.robots)
        built = time.perf_counter() - t0
        tracker = Tracker(uri, experiment="curve-reads", create=False)
        keys = ("eval_acc_kuka", "eval_loss_kuka")
        per_run, per_metric, same = [], [], True
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            one = {k: {r: tracker.metric_history(r, k) for r in ids} for k in keys}
            per_run.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            bulk = {k: tracker.metric_histories(ids, k) for k in keys}
            per_metric.append(time.perf_counter() - t0)
            same = same and one == bulk
    row = {"runs": args.runs, "epochs": args.epochs, "metric_rows": args.runs * args.epochs * (2 * args.robots + 1),
           "build_s": built, "per_run_s": statistics.median(per_run), "per_metric_s": statistics.median(per_metric),
           "same_curves": same}
    row["ratio"] = row["per_run_s"] / row["per_metric_s"]
    print(f"{args.runs} runs x {len(keys)} curves ({row['metric_rows']:,} metric rows in the store): per run "
          f"{row['per_run_s']:.2f} s, per metric {row['per_metric_s']:.2f} s ({row['ratio']:.1f}x), same curves: {same}")
    if args.json:
        args.json.write_text(json.dumps(row, indent=2) + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
