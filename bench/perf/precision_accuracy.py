"""What another matmul precision does to the results: two reports of one grid, paired task by task.

    python -m sv_bench.perf.precision_accuracy REPORT_A REPORT_B [--json FILE]

REPORT_A and REPORT_B are report folders (``raw_runs.csv``), or the per-task accuracy CSVs of
``sv_bench.perf.grid_gpu`` (``*_accuracies.csv``: task, robot, kind, datasize, final_acc), of the same grid and dataset, trained at two
precisions (e.g. reports/full-fp32 in float32, reports/full in TF32). Tasks pair by key with ``/prec=..``
removed (same kind, robots, layers, data size, seed); per task kind and data size the final eval accuracies
give the paired difference B - A (MT-Nets: the mean over their robots), its 95 % CI and the paired t-test's
verdict (``sv_bench.significance``). Batch-1 runs (n = 100 in the paper's grid) are chaotic: a rounding
difference moves them by points, so their rows measure that chaos as much as the precision.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from sv_bench.significance import paired_verdict
from sv_bench.tables import RAW_FILE, read_raw

_PREC = re.compile(r"/prec=[^/]+")


def _finals(folder: Path) -> dict[str, tuple[str, str, float, str]]:
    """{key without precision: (kind, datasize, final accuracy, precision)} of the finished training runs."""
    out = {}
    for _, r in read_raw(folder / RAW_FILE).iterrows():
        if r["kind"] not in ("baseline", "mt", "transfer") or r["status"] != "finished":
            continue
        if r["kind"] == "mt":
            acc = json.loads(r["eval_acc_json"] or "{}")
            value = float(np.mean([v[-1] for v in acc.values()])) if acc else float("nan")
        else:
            value = float(r["final_accuracy"]) if r["final_accuracy"] else float("nan")
        key = _PREC.sub("", r["task_key"])
        out[key.rsplit("/data=", 1)[0]] = (r["kind"], r["datasize"], value, r.get("precision", "") or "fp32")
    return out


def _finals_csv(path: Path) -> dict[str, tuple[str, str, float, str]]:
    """The same from a grid_gpu accuracies CSV (one row per task and robot: MT-Nets averaged over their robots)."""
    import pandas as pd

    df = pd.read_csv(path)
    out = {}
    for task, rows in df.groupby("task", sort=False):
        prec = m.group(0).split("=", 1)[1] if (m := _PREC.search(task)) else "not in its keys"
        key = _PREC.sub("", task).rsplit("/data=", 1)[0]
        out[key] = (rows["kind"].iloc[0], str(rows["datasize"].iloc[0]), float(rows["final_acc"].mean()), prec)
    return out


def _read(source: Path) -> dict[str, tuple[str, str, float, str]]:
    return _finals_csv(source) if source.suffix == ".csv" else _finals(source)


def compare(a: Path, b: Path) -> list[dict]:
    fa, fb = _read(a), _read(b)
    common = sorted(set(fa) & set(fb))
    if not common:
        raise SystemExit(f"sv-bench: error: {a} and {b} have no finished training task in common")
    groups: dict[tuple[str, str], list[float]] = {}
    for k in common:
        groups.setdefault((fa[k][0], fa[k][1]), []).append(fb[k][2] - fa[k][2])
    rows = []
    for (kind, size), diffs in sorted(groups.items(), key=lambda kv: (kv[0][0], int(kv[0][1]))):
        v = paired_verdict(diffs)
        rows.append({"kind": kind, "datasize": int(size), "pairs": v.n, "mean_diff_pp": v.mean, "ci_low": v.ci_low,
                     "ci_high": v.ci_high, "p_value": v.p_value, "verdict": v.verdict,
                     "max_abs_diff_pp": float(np.max(np.abs(diffs)))})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path, help="report folder at the first precision (e.g. float32)")
    p.add_argument("b", type=Path, help="report folder at the second precision (e.g. TF32)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = p.parse_args(argv)
    for f in (args.a, args.b):
        need = f if f.suffix == ".csv" else f / RAW_FILE
        if not need.is_file():
            print(f"sv-bench: error: {need}: no such file (a report folder or an accuracies CSV)", file=sys.stderr)
            return 2
    rows = compare(args.a, args.b)
    precisions = sorted({v[3] for v in _read(args.a).values()}), sorted({v[3] for v in _read(args.b).values()})
    print(f"B - A final eval accuracy (pp): A = {args.a} {precisions[0]}, B = {args.b} {precisions[1]}")
    for r in rows:
        print(f"{r['kind']:9s} n={r['datasize']:<7d} pairs {r['pairs']:3d}  mean {r['mean_diff_pp']:+7.3f}  "
              f"CI [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]  max |d| {r['max_abs_diff_pp']:.3f}  {r['verdict']}")
    if args.json:
        args.json.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "a_precision": precisions[0],
                                         "b_precision": precisions[1], "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
