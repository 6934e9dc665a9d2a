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
    p.add_argument("--ranges", choices=["common", "strict"], default="common",
                   help="common: Table I narrowed to the robots' URDF limits (reported); strict: Table I or an error")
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
def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train one network (baseline, MT-Net or transfer) with MLflow tracking")
    kinds = p.add_subparsers(dest="kind", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--dataset", required=True, help="dataset folder (made by `sv-bench data`)")
    common.add_argument("--epochs", type=int, default=100, help="training epochs (default 100)")
    common.add_argument("--seed", type=int, default=0)
    common.add_argument("--lr", type=float, default=0.1, help="Adagrad learning rate (default 0.1)")
    common.add_argument("--batch-size", type=int, default=None, help="default: max(1, datasize // 100)")
    common.add_argument("--device", default="auto", help="auto (cuda if present), cpu, cuda or cuda:N")
    common.add_argument("--tracking-uri", default=None, help="MLflow URI (default: $SV_BENCH_TRACKING_URI or sqlite:///mlflow.db)")
    common.add_argument("--experiment", default=None, help="MLflow experiment (default sv-bench)")
    size = "training samples: the first N rows of the train split (default: all)"

    b = kinds.add_parser("baseline", parents=[common], help="one robot, random init")
    b.add_argument("--robot", required=True)
    b.add_argument("--datasize", type=int, default=None, help=size)
    m = kinds.add_parser("mt", parents=[common], help="MT-Net over several source robots (GradNorm)")
    m.add_argument("--robots", type=_robots_list, required=True, help="comma-separated source robots (>= 2)")
    m.add_argument("--sl", type=int, required=True, help="shared hidden layers, 1..3")
    m.add_argument("--datasize", type=int, default=None, help=size)
    t = kinds.add_parser("transfer", parents=[common], help="copy one shared layer of an MT-Net run, then train")
    t.add_argument("--source", required=True, help="run id of a finished MT-Net run")
    t.add_argument("--hl", type=int, required=True, help="hidden layer to transfer, 1..sl of the source")
    t.add_argument("--target", required=True, help="unseen robot to learn")
    t.add_argument("--datasize", type=int, default=None, help=size)
    p.set_defaults(func=_cmd_train)


def _cmd_train(args) -> int:
    from .datasets import load
    from .tracking import DEFAULT_EXPERIMENT, Tracker
    from .train import TrainConfig, run_task

    common = dict(datasize=args.datasize, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
                  seed=args.seed, device=args.device)
    if args.kind == "baseline":
        cfg = TrainConfig("baseline", target=args.robot, **common)
    elif args.kind == "mt":
        cfg = TrainConfig("mt", robots=tuple(args.robots), sl=args.sl, **common)
    else:
        cfg = TrainConfig("transfer", target=args.target, hl=args.hl, **common)
    dataset = load(args.dataset)
    if cfg.kind != "transfer":  # a transfer is checked once its source is loaded
        cfg.resolve(dataset)  # a bad robot or data size fails before MLflow is touched
    tracker = Tracker(args.tracking_uri, args.experiment or DEFAULT_EXPERIMENT)
    result = run_task(cfg, dataset, tracker, source_run_id=getattr(args, "source", None))
    print(f"run {result.run_id}")
    if not result.ok:
        print(f"sv-bench: run {result.run_id} failed: {result.failure_reason}", file=sys.stderr)
        return 1
    for robot, acc in result.final_accuracy.items():
        print(f"accuracy {robot} {acc:.2f} %")
    return 0


# ---------------------------------------------------------------- grid (harness)
# [harness] adds `sv-bench grids|tasks|run|report` here.


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sv-bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in ADDERS:
        add(sub)
    return parser


ADDERS = [_add_data, _add_train]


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
