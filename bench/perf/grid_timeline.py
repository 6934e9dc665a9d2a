"""Where a grid's wall time went: its task runs grouped by start time and task shape.

    python -m sv_bench.perf.grid_timeline reports/perf/grid_full_h100_partial_run_times.csv
    python -m sv_bench.perf.grid_timeline reports/perf/grid_full_h200_run_times.csv --until 400   # the first seed only

Input: a ``run_times.csv`` (task_key, status, start_ms, end_ms, seconds), as written by
``bench/perf/gpu_full_grid.sh watch`` straight from the MLflow store. The batched executor trains
ready tasks of one shape together, so runs that start within a second of each other with the
same shape (robots and targets masked out of the key) are one group. Prints a Markdown table:
per group its start and end (seconds from the first run's start), its size and the median run
time; then the finished/unfinished counts per kind. Unfinished runs have no end. ``--until S``
keeps the runs started within S seconds of the first (one invocation of a resumed, several-seed grid).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pandas as pd

COLUMNS = ("task_key", "status", "start_ms", "end_ms", "seconds")


def shape(key: str) -> str:
    """The task key less what varies inside one batched group (robots, targets, seed, dataset)."""
    return re.sub(r"\b(src|tgt|robots)=[a-z0-9_+]+", r"\1=*", key.split("/seed=")[0])


def timeline(df: pd.DataFrame) -> pd.DataFrame:
    t0 = df["start_ms"].min()
    d = df.assign(start=((df["start_ms"] - t0) / 1000).round(0), end=(df["end_ms"] - t0) / 1000,
                  shape=df["task_key"].map(shape))
    g = d.groupby(["start", "shape"], sort=True)
    return g.agg(runs=("task_key", "size"), unfinished=("status", lambda s: int((s != "FINISHED").sum())),
                 end=("end", "max"), median_s=("seconds", "median")).reset_index()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("csv", type=Path)
    ap.add_argument("--until", type=float, default=None, metavar="S",
                    help="only runs that started within S seconds of the first run's start")
    args = ap.parse_args(argv)
    try:
        df = pd.read_csv(args.csv)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        print(f"grid_timeline: {args.csv}: cannot read ({exc.__class__.__name__})", file=sys.stderr)
        return 2
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing or df.empty:
        print(f"grid_timeline: {args.csv}: needs columns {', '.join(COLUMNS)} and at least one row"
              f"{'; missing ' + ', '.join(missing) if missing else ''}", file=sys.stderr)
        return 2
    if args.until is not None:
        df = df[df["start_ms"] - df["start_ms"].min() <= args.until * 1000]
    t = timeline(df)
    print("| start (s) | group (task shape) | runs | unfinished | end (s) | median run (s) |")
    print("| ---: | --- | ---: | ---: | ---: | ---: |")
    for r in t.itertuples():
        end = "-" if pd.isna(r.end) else f"{r.end:.0f}"
        med = "-" if pd.isna(r.median_s) else f"{r.median_s:.1f}"
        print(f"| {r.start:.0f} | `{r.shape}` | {r.runs} | {r.unfinished} | {end} | {med} |")
    kinds = df.assign(kind=df["task_key"].str.split("/").str[0]).groupby(["kind", "status"]).size()
    span = (df["end_ms"].max() - df["start_ms"].min()) / 1000
    print(f"\nruns by kind and status: {', '.join(f'{k} {s} {n}' for (k, s), n in kinds.items())}; "
          f"last end {span:.0f} s after the first start")
    return 0


if __name__ == "__main__":
    sys.exit(main())
