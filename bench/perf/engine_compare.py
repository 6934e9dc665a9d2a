"""Two engine_throughput JSONs side by side: an A/B of the engine on the same pairs (gpu_engine.sh's SV_AB_TREE).

    python -m sv_bench.perf.engine_compare NEW.json OLD.json [--json OUT]

Rows are matched by robot, device, h and estimator. Per arm: both rates, NEW / OLD, whether the mean SV is the same
(a kernel change meant to keep the numbers must give the same mean to the last digit), and, where the rows carry
``kernel_ms`` (``engine_throughput --kernel-times``), each one's three largest Warp activities.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

KEY = ("robot", "device", "h", "estimator")


def _rows(path: str) -> list[dict]:
    try:
        rows = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not an engine_throughput JSON ({exc})") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and all(k in r for k in (*KEY, "sv_per_s"))
                                             for r in rows):
        raise ValueError(f"{path}: not an engine_throughput JSON (a list of rows with {', '.join(KEY)}, sv_per_s)")
    return rows


def _top(kernel_ms: dict | None, n: int = 3) -> str:
    if not kernel_ms:
        return "-"
    return ", ".join(f"{name} {ms:.1f} ms" for name, ms in sorted(kernel_ms.items(), key=lambda kv: -kv[1])[:n])


def compare(new: list[dict], old: list[dict]) -> list[dict]:
    """One row per (robot, device, h, estimator) present in both."""
    by_key = {tuple(r[k] for k in KEY): r for r in old}
    out = []
    for a in new:
        b = by_key.get(tuple(a[k] for k in KEY))
        if b is None:
            continue
        out.append({**{k: a[k] for k in KEY}, "new_sv_per_s": a["sv_per_s"], "old_sv_per_s": b["sv_per_s"],
                    "ratio": a["sv_per_s"] / b["sv_per_s"], "same_mean_sv": a.get("mean_sv_l") == b.get("mean_sv_l"),
                    "new_top": _top(a.get("kernel_ms")), "old_top": _top(b.get("kernel_ms"))})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("new")
    ap.add_argument("old")
    ap.add_argument("--json", default=None, help="write the compared rows here")
    args = ap.parse_args(argv)
    try:
        rows = compare(_rows(args.new), _rows(args.old))
    except ValueError as exc:
        print(f"engine_compare: {exc}", file=sys.stderr)
        return 2
    if not rows:
        print(f"engine_compare: {args.new} and {args.old} share no (robot, device, h, estimator)", file=sys.stderr)
        return 2
    print("| robot | device | h | estimator | new SV/s | old SV/s | new / old | same mean SV | new's largest | old's largest |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['robot']} | {r['device']} | {r['h']:g} | {r['estimator']} | {r['new_sv_per_s']:.1f} | "
              f"{r['old_sv_per_s']:.1f} | {r['ratio']:.3f} | {'yes' if r['same_mean_sv'] else 'NO'} | "
              f"{r['new_top']} | {r['old_top']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
