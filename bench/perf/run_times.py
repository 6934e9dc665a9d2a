"""The start and end of every task run in a store, for ``grid_timeline``:

    python -m sv_bench.perf.run_times sqlite:///path/mlflow.db run_times.csv

Columns task_key, status, start_ms, end_ms, seconds (empty while a run has no end), oldest first. Used by the
GPU scripts after a run, or after one cut off by a time limit, to show where the wall time went.
"""

from __future__ import annotations

import argparse
import sys

from sv.errors import ConfigError
from sv.tracking import Tracker

from .grid_gpu import run_times


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("uri", help="MLflow tracking URI of the store (only read)")
    ap.add_argument("out", help="CSV file to write")
    args = ap.parse_args(argv)
    try:
        tracker = Tracker(args.uri, create=False)
    except ConfigError as exc:
        print(f"run_times: {exc}", file=sys.stderr)
        return 2
    runs = [r for r in tracker.find_runs({}, status=None) if "task_key" in r.tags]
    run_times(runs).to_csv(args.out, index=False)
    print(f"run_times: {len(runs)} task runs -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
