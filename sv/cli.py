"""Thin command-line front end: parse arguments, call the library, print results.

User errors (SVBenchError) print one line and exit 2; no tracebacks.
"""

from __future__ import annotations

import argparse
import sys

from .errors import SVBenchError


def _robots_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of robot names")
    return names


# ---------------------------------------------------------------- data (engine)
def _add_data(sub) -> None:
    p = sub.add_parser("data", help="generate (or reuse) an SV dataset with the Warp engine")
    p.add_argument("--robots", type=_robots_list, default=["kuka", "baxter", "sawyer", "wam"],
                   help="comma-separated catalogue names or URDF specs (default: the paper's four)")
    p.add_argument("--train", type=int, default=100_000, help="training pairs (default 100000)")
    p.add_argument("--eval", type=int, default=10_000, help="evaluation pairs (default 10000)")
    p.add_argument("--h", type=float, default=None, help="voxel size in metres (default 0.02)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--geometry", choices=["visual", "collision"], default="visual")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if present)")
    p.add_argument("--robots-dir", default=None, help="folder of CAD robots (default: $SV_BENCH_ROBOTS_DIR or built-in)")
    p.add_argument("--data-dir", default=None, help="where datasets are stored (default ./sv-data)")
    p.add_argument("--out", default=None, help="explicit dataset folder (default: <data-dir>/<config hash>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_data)


def _cmd_data(args) -> int:
    from .datasets.generate import DataConfig, generate

    cfg = DataConfig.from_cli(args)
    path = generate(cfg, robots_dir=args.robots_dir, data_dir=args.data_dir, out=args.out,
                    device=args.device, progress=not args.quiet)
    print(path)
    return 0


# ---------------------------------------------------------------- train (learn)
# [learn] adds `sv-bench train baseline|mt|transfer` here.


# ---------------------------------------------------------------- grid (harness)
# [harness] adds `sv-bench grids|tasks|run|report` here.


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sv-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in ADDERS:
        add(sub)
    return parser


ADDERS = [_add_data]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SVBenchError as exc:
        print(f"sv-bench: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sv-bench: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
