"""Thin command-line front end: parse arguments, call the library, print results.

User errors (SVBenchError) print one line and exit 2; no tracebacks.
"""

from __future__ import annotations

import argparse
import sys

from sv import __version__
from sv.errors import ConfigError, SVBenchError
from sv.protocols import PRECISIONS, PROTOCOLS

PROG = "sv-bench"


class Parser(argparse.ArgumentParser):
    """argparse with the CLI's one error form: a bad or missing argument prints ONE line,
    ``sv-bench: error: <message>``, and exits 2 (no usage block), like every other user error.
    ``add_subparsers`` makes its sub-parsers of the same class, so the rule holds at every level."""

    def error(self, message: str):
        # "argument --seeds: must be >= 1, got 0" (a type function's message) -> "--seeds must be >= 1, got 0"
        if message.startswith("argument ") and ": " in message:
            name, rest = message[len("argument "):].split(": ", 1)
            if rest.startswith(("must ", "is ")):
                message = f"{name.split('/')[-1]} {rest}"
        self.exit(2, f"{PROG}: error: {' '.join(message.split())}\n")


# ---------------------------------------------------------------- argument types (checked while parsing)
def _int_type(lo: int, hi: int | None = None):
    """An int in lo..hi (hi None: no upper bound); argparse reports a refusal as ``--flag must ...``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if hi is not None and not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {value}")
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value

    return parse


positive_int = _int_type(1)
nonneg_int = _int_type(0)
layer_int = _int_type(1, 3)  # a hidden layer (SL, HL) of the paper's 3-hidden-layer nets


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be > 0 and finite, got {text}")
    return value


def text(value: str) -> str:
    """A non-empty string (a name, an id, a URL)."""
    if not value.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return value


def torch_device(value: str) -> str:
    import re

    if not re.fullmatch(r"auto|cpu|cuda(:\d+)?", value):
        raise argparse.ArgumentTypeError(f"must be auto, cpu, cuda or cuda:N, got {value!r}")
    return value


def _robots_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("must be a comma-separated list of robot names")
    return names


def _ranges_value(value: str) -> str:
    """A --ranges policy, or a ranges file (read by sv.datasets.generate.ranges_option, which names what is wrong)."""
    if value in ("common", "strict", "urdf") or value.endswith(".toml"):
        return value
    raise argparse.ArgumentTypeError(f"must be common, strict, urdf or a ranges file FILE.toml, got {value!r}")


def _check_out(path, what: str = "--out") -> None:
    """An output folder that cannot be created or written fails now, before any work (sv.settings)."""
    from sv.settings import check_output_folder

    check_output_folder(path, what)


# ---------------------------------------------------------------- data (engine)
_STEP_HELP = ("time steps: no point of a moving link moves more than F x h between two steps (default 0.5, in (0, 1]; "
              "recorded in the dataset key). A part thinner than F x h that moves across its thickness leaves "
              "voxels between steps: use a smaller F (e.g. 0.25: twice the steps)")
_DIVISION_HELP = ("link grids at h / N (default: the estimator's, count 2, fraction 4; recorded in the dataset key): "
                  "parts thinner than h/4 need finer ones (e.g. 8, with a step fraction below their thickness / h; "
                  "N^3 times the link grids' memory)")


def _add_data(sub) -> None:
    p = sub.add_parser("data", help="generate (or reuse) an SV dataset with the Warp engine")
    p.add_argument("--robots", type=_robots_list, default=["kuka", "baxter", "sawyer", "wam"],
                   help="comma-separated catalogue names or URDF specs (default: the paper's four)")
    p.add_argument("--train", type=int, default=100_000, help="training pairs (default 100000)")
    p.add_argument("--eval", type=int, default=10_000, help="evaluation pairs (default 10000)")
    p.add_argument("--h", type=float, default=None, help="voxel size in metres (default 0.02)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed of the configuration pairs (default 0)")
    p.add_argument("--geometry", choices=["visual", "collision"], default="visual",
                   help="URDF geometry to voxelise: visual (default) or collision")
    p.add_argument("--estimator", choices=["count", "fraction"], default="count",
                   help="SV estimator: count (voxel centres inside, default) or fraction (sub-voxel, from the "
                        "min signed distance; O(h^2), continuous in the pair; recorded in the dataset key)")
    p.add_argument("--step-fraction", type=float, default=None, metavar="F", help=_STEP_HELP)
    p.add_argument("--link-division", type=int, default=None, metavar="N", help=_DIVISION_HELP)
    p.add_argument("--ranges", type=_ranges_value, default="common",
                   help="common: Table I narrowed to the robots' URDF limits (reported); strict: Table I or an error; "
                        "urdf: the robots' own limits; FILE.toml: ranges in degrees (J3 = [min, max]; others: urdf)")
    p.add_argument("--package-path", action="append", type=text, default=None, metavar="DIR",
                   help="folder resolving package:// mesh URIs (repeatable; default $SV_BENCH_PACKAGE_PATH)")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if present)")
    p.add_argument("--robots-dir", default=None, help="folder of CAD robots (default: $SV_BENCH_ROBOTS_DIR or built-in)")
    p.add_argument("--data-dir", default=None, help="where datasets are stored (default ./sv-data)")
    p.add_argument("--out", default=None, help="explicit dataset folder (default: <data-dir>/<config hash>)")
    p.add_argument("--reuse", action="append", type=text, default=[], metavar="DIR",
                   help="a finished dataset whose labels of the same robots, pairs and engine are taken as they are "
                        "(repeatable; e.g. data/paper when adding an arm: only the new arm's SVs are computed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_data, interrupted="rerun the same command to resume (finished parts are kept)")


def _cmd_data(args) -> int:
    from sv.datasets.generate import DataConfig, generate

    cfg = DataConfig.from_cli(args)
    path = generate(cfg, robots_dir=args.robots_dir, data_dir=args.data_dir, out=args.out,
                    device=args.device, progress=not args.quiet, package_path=args.package_path, reuse=args.reuse)
    print(path)
    return 0


# ---------------------------------------------------------------- train (learn)
def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train one network (baseline, MT-Net or transfer) with MLflow tracking")
    kinds = p.add_subparsers(dest="kind", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--dataset", type=text, required=True, help="dataset folder (made by `sv-bench data`)")
    common.add_argument("--epochs", type=positive_int, default=100, help="training epochs (default 100)")
    common.add_argument("--seed", type=nonneg_int, default=0,
                        help="seed of the initial weights and the data order (default 0)")
    common.add_argument("--protocol", choices=list(PROTOCOLS), default="paper",
                        help="training protocol (sv/protocols.py): paper (default) or modern")
    common.add_argument("--lr", type=positive_float, default=None,
                        help="learning rate (default: the protocol's, paper 0.1 Adagrad, modern 1e-3 AdamW)")
    common.add_argument("--batch-size", type=positive_int, default=None,
                        help="default: the protocol's rule (paper max(1, datasize // 100))")
    common.add_argument("--device", type=torch_device, default="auto", help="auto (cuda if present), cpu, cuda or cuda:N")
    common.add_argument("--tracking-uri", type=text, default=None,
                        help="MLflow URI: sqlite:///path/mlflow.db or http(s)://host:port "
                             "(default: $SV_BENCH_TRACKING_URI or sqlite:///mlflow.db)")
    common.add_argument("--experiment", type=text, default=None, help="MLflow experiment (default sv-bench)")
    common.add_argument("--quiet", action="store_true", help="no progress bar (it is shown on a terminal only)")
    common.add_argument("--register", type=text, default=None, metavar="NAME",
                        help="also put the run's model (its MLflow Model model/) in the Model Registry as a new "
                             "version of NAME")
    size = "training samples: the first N rows of the train split (default: all)"

    b = kinds.add_parser("baseline", parents=[common], help="one robot, random init")
    b.add_argument("--robot", type=text, required=True, help="the robot to learn (a robot of the dataset)")
    b.add_argument("--datasize", type=positive_int, default=None, help=size)
    m = kinds.add_parser("mt", parents=[common], help="MT-Net over several source robots (GradNorm)")
    m.add_argument("--robots", type=_robots_list, required=True, help="comma-separated source robots (>= 2)")
    m.add_argument("--sl", type=layer_int, required=True, help="shared hidden layers, 1..3")
    m.add_argument("--datasize", type=positive_int, default=None, help=size)
    t = kinds.add_parser("transfer", parents=[common], help="copy one shared layer of an MT-Net run, then train")
    t.add_argument("--source", type=text, required=True,
                   help="run id of a finished MT-Net run in the --tracking-uri store")
    t.add_argument("--hl", type=layer_int, required=True, help="hidden layer to transfer, 1..sl of the source")
    t.add_argument("--target", type=text, required=True, help="unseen robot to learn")
    t.add_argument("--datasize", type=positive_int, default=None, help=size)
    p.set_defaults(func=_cmd_train, interrupted="the MLflow run, if one had started, is marked KILLED; `sv-bench "
                                                 "train` does not resume: rerun the command to train again from the start")


def _cmd_train(args) -> int:
    from sv import settings
    from sv.datasets.store import load
    from sv.errors import ConfigError
    from sv.runs import load_mt_net, run_task
    from sv.tracking import DEFAULT_EXPERIMENT, MissingStoreError, Tracker, check_uri
    from sv.train import TrainConfig, pick_device

    # Checked in order of cost, all before anything is written: the store (no network but a health check
    # for a server; nothing created), the device, the config, the dataset, the transfer's source run.
    uri = settings.tracking_uri(args.tracking_uri)
    check_uri(uri, create=True)
    pick_device(args.device)
    if args.register is not None:
        from sv.predict import check_model_name

        check_model_name(args.register)
    common = dict(datasize=args.datasize, epochs=args.epochs, lr=args.lr, batch_size=args.batch_size,
                  seed=args.seed, device=args.device, protocol=args.protocol)
    if args.kind == "baseline":
        cfg = TrainConfig("baseline", target=args.robot, **common)
    elif args.kind == "mt":
        cfg = TrainConfig("mt", robots=tuple(args.robots), sl=args.sl, **common)
    else:
        cfg = TrainConfig("transfer", target=args.target, hl=args.hl, **common)
    dataset = load(args.dataset)
    source = None
    if cfg.kind == "transfer":  # read the source from the store as it is: a wrong id or store creates nothing
        try:
            store = Tracker(uri, create=False, need_experiment=False)
        except MissingStoreError:
            raise ConfigError(f"--source {args.source}: no MLflow store at {uri} to find it in; train the MT-Net "
                              f"there first (`sv-bench train mt`) or fix --tracking-uri") from None
        source = load_mt_net(store, args.source)
    resolved = cfg.resolve(dataset, source)  # a bad robot, size or layer fails before MLflow is written
    experiment = args.experiment or DEFAULT_EXPERIMENT
    tracker = Tracker(uri, experiment)  # a writer: checks the artifact folder too, before the run starts
    bar = _EpochBar(resolved, quiet=args.quiet)
    try:
        result = run_task(cfg, dataset, tracker, task_key=train_task_key(resolved, dataset, args),
                          source_run_id=getattr(args, "source", None), on_epoch=bar)
    finally:
        bar.close()
    print(f"run {result.run_id}")
    if not result.ok:
        print(f"sv-bench: run {result.run_id} failed: {result.failure_reason}", file=sys.stderr)
        return 1
    for robot, acc in result.final_accuracy.items():
        print(f"accuracy {robot} {acc:.2f} %")
    if args.register is not None:
        from sv.predict import register

        print(f"registered models:/{args.register}/{register(uri, result.run_id, args.register)}")
    return 0


def train_task_key(cfg, dataset, args) -> str:
    """The ``task_key`` tag of a ``sv-bench train`` run: the harness's key format (``sv_bench.tasks``) of
    its resolved config, with ``data=`` the first 10 hex digits of the dataset's *content* hash (a grid's
    keys use its generation key, so a hand-trained run is never mistaken for a grid task). ``bs=`` and
    ``lr=`` appear when given (``--batch-size``, ``--lr``); ``proto=`` for a protocol other than the paper's."""
    from .tasks import Task

    sources = cfg.robots if cfg.kind in ("mt", "transfer") else ()
    return Task(cfg.kind, sources=sources, sl=cfg.sl, hl=cfg.hl, target=cfg.target, datasize=cfg.datasize,
                seed=cfg.seed, epochs=cfg.epochs, batch_size=args.batch_size, data_id=dataset.content_hash[:10],
                lr=args.lr, protocol=cfg.protocol).key


class _EpochBar:
    """A per-epoch tqdm bar on stderr for ``sv-bench train`` (on a terminal, unless --quiet); an
    ``on_epoch`` callback."""

    def __init__(self, cfg, quiet: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=cfg.epochs, desc=cfg.label(), unit="epoch", file=sys.stderr, dynamic_ncols=True,
                        disable=True if quiet else None)  # None: shown on a terminal only

    def __call__(self, epoch: int, metrics: dict[str, float]) -> None:
        acc = [f"{k[len('eval_acc_'):]} {v:.1f} %" for k, v in metrics.items() if k.startswith("eval_acc_")]
        self.bar.set_postfix_str(", ".join(acc), refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


# ---------------------------------------------------------------- trained nets and exact SVs (sv.predict)
_PAIRS_HELP = ("CSV or Parquet (by suffix) with the columns c1_0..c1_6, c2_0..c2_6 in radians; sv_<robot> label "
               "columns may be there (a dataset's train/eval.parquet is such a file)")
_OUT_HELP = "a .csv or .parquet file: the pairs and one sv_<robot> column (litres) per robot (default: CSV on stdout)"


def _add_predict(sub) -> None:
    p = sub.add_parser("predict", help="SVs of given pairs by a trained net (the MLflow Model of a training run)")
    p.add_argument("--model", type=text, required=True, metavar="URI",
                   help="runs:/<run id>/model, models:/<name>/<version> or a local model folder")
    p.add_argument("--pairs", type=text, required=True, metavar="FILE", help=_PAIRS_HELP)
    p.add_argument("--robot", type=text, default=None, help="only this robot's output of the net (default: all)")
    p.add_argument("--out", type=text, default=None, metavar="FILE", help=_OUT_HELP)
    p.add_argument("--device", type=torch_device, default="cpu", help="cpu (default), auto, cuda or cuda:N")
    p.add_argument("--precision", choices=list(PRECISIONS), default="fp32",
                   help="fp32 (default: the run's own numbers), tf32 (CUDA matmuls) or bf16 (a bfloat16 copy of "
                        "the net: faster on GPUs and on CPUs with AVX-512 BF16, about 0.01 points of accuracy)")
    p.add_argument("--tracking-uri", type=text, default=None,
                   help="the store of runs:/ and models:/ URIs, only read (default: $SV_BENCH_TRACKING_URI or "
                        "sqlite:///mlflow.db)")
    p.set_defaults(func=_cmd_predict)


def _cmd_predict(args) -> int:
    import numpy as np
    import pandas as pd

    from sv.datasets.store import sv_column
    from sv.predict import check_out_file, load, read_pairs, table
    from sv.train import pick_device

    if args.out:  # checked in order of cost, all before the model is downloaded or anything written
        check_out_file(args.out)
    pick_device(args.device)
    x, labels = read_pairs(args.pairs)
    predictor = load(args.model, device=args.device, tracking_uri=args.tracking_uri, precision=args.precision)
    robots = [args.robot] if args.robot else list(predictor.robots)
    columns = [predictor.column(r) for r in robots]  # a robot the net does not predict fails before any work
    y = predictor(x)
    values = {r: y[:, j] for r, j in zip(robots, columns)}
    _emit(table(x, values), args.out)
    for r in robots:  # the file's own labels, if it has them: the net's accuracy on it (sv.train's definition)
        true = pd.to_numeric(labels[sv_column(r)], errors="coerce").to_numpy() if sv_column(r) in labels else None
        if true is not None and np.isfinite(true).all() and (true > 0).all():  # else they are no SV labels
            acc = 100.0 * (1.0 - np.mean(np.abs(values[r] - true) / true))
            print(f"accuracy {r} {acc:.4f} % (against the {sv_column(r)} column of {args.pairs})", file=sys.stderr)
    return 0


def _emit(df, out) -> None:
    from sv.predict import write_table

    if out:
        write_table(df, out)
        print(out)  # like `sv-bench data`'s folder: what was written, on stdout
    else:
        df.to_csv(sys.stdout, index=False, float_format="%.17g")


def _add_sv(sub) -> None:
    p = sub.add_parser("sv", help="the engine's exact SVs of given pairs, as `sv-bench data` computes its labels")
    p.add_argument("--robot", type=text, required=True, help="a catalogue name or a URDF spec (as in `sv-bench data`)")
    p.add_argument("--pairs", type=text, required=True, metavar="FILE", help=_PAIRS_HELP)
    p.add_argument("--h", type=positive_float, default=None,
                   help="voxel size in metres (default 0.02); a dataset's labels reproduce at its own h")
    p.add_argument("--device", type=text, default=None, help="cpu, cuda or cuda:N (default: cuda if present)")
    p.add_argument("--geometry", choices=["visual", "collision"], default="visual",
                   help="URDF geometry to voxelise: visual (default) or collision")
    p.add_argument("--estimator", choices=["count", "fraction"], default="count",
                   help="SV estimator, as `sv-bench data --estimator`: count (default) or fraction (sub-voxel)")
    p.add_argument("--step-fraction", type=positive_float, default=None, metavar="F",
                   help="as `sv-bench data --step-fraction` (default 0.5); a dataset's labels reproduce at its own")
    p.add_argument("--link-division", type=positive_int, default=None, metavar="N",
                   help="as `sv-bench data --link-division` (default: the estimator's)")
    p.add_argument("--robots-dir", type=text, default=None,
                   help="folder of CAD robots (default: $SV_BENCH_ROBOTS_DIR or built-in)")
    p.add_argument("--out", type=text, default=None, metavar="FILE", help=_OUT_HELP)
    p.add_argument("--quiet", action="store_true", help="no progress bar (it is shown on a terminal only)")
    p.set_defaults(func=_cmd_sv)


def _cmd_sv(args) -> int:
    from tqdm import tqdm

    from sv.predict import check_out_file, exact_sv, read_pairs, table
    from sv.robots.catalogue import resolve
    from sv.sweep import resolve_device

    if args.out:  # checked in order of cost, all before the engine voxelises anything
        check_out_file(args.out)
    x, _ = read_pairs(args.pairs)
    device = resolve_device(args.device)
    robot = resolve(args.robot, robots_dir=args.robots_dir, geometry=args.geometry)  # an unknown robot fails here
    if robot.approximate:
        print(f"sv-bench: {robot.name}: using the built-in APPROXIMATION (primitive shapes); set --robots-dir for CAD",
              file=sys.stderr)
    bar = tqdm(total=len(x), unit="SV", desc=robot.name, file=sys.stderr, dynamic_ncols=True,
               disable=True if args.quiet else None)
    try:
        values = exact_sv(robot, x, h=args.h, device=device, robots_dir=args.robots_dir, geometry=args.geometry,
                          progress=bar.update, estimator=args.estimator,
                          step_fraction=args.step_fraction, link_division=args.link_division)
    finally:
        bar.close()
    _emit(table(x, {robot.name: values}), args.out)
    return 0


# ---------------------------------------------------------------- grid (harness)
_SEEDS_HELP = {"run": "repeat every training task with seeds 0..N-1 (default 1)",
               "tasks": "list the tasks of seeds 0..N-1 (default 1)",
               "report": "report seeds 0..N-1 (default 1); each must have runs",
               "analyze": "analyse the full-data baselines of seeds 0..N-1 (default 1); each must have them"}


def _grid_common(p, command: str) -> None:
    p.add_argument("--grid", type=text, required=True,
                   help="grid name (see `sv-bench grids`) or a grid file FILE.toml (`sv-bench grids --show NAME`)")
    p.add_argument("--seeds", type=positive_int, default=1, help=_SEEDS_HELP[command])
    p.add_argument("--robots-dir", type=text, default=None,
                   help="folder of CAD robots (default: $SV_BENCH_ROBOTS_DIR or built-in)")
    if command == "run":
        data_help = ("train on this finished dataset (e.g. data/paper) instead of generating one; it must match "
                     "the grid's data config. Needs neither the robots nor the engine")
    else:
        data_help = "the finished dataset the grid was run with (`sv-bench run --data DIR`), if it was"
    p.add_argument("--data", type=text, default=None, metavar="DIR", help=data_help)
    writer = "; created if absent" if command == "run" else "; only read, never created"
    p.add_argument("--tracking-uri", type=text, default=None,
                   help="MLflow URI: sqlite:///path/mlflow.db or http(s)://host:port (default: $SV_BENCH_TRACKING_URI "
                        f"or sqlite:///mlflow.db){writer}")
    p.add_argument("--experiment", type=text, default=None, help="MLflow experiment (default sv-bench)")
    p.add_argument("--protocol", choices=list(PROTOCOLS), default=None,
                   help="protocol of the grid's nets (sv/protocols.py; default: the grid's): modern = the <grid>-modern grid")
    p.add_argument("--precision", choices=list(PRECISIONS), default=None,
                   help="matmul precision of the grid's nets (default: the grid's, fp32); tf32: TF32 on CUDA; bf16: bfloat16 autocast")


def _grid(args):
    """The grid a grid command names (a built-in grid or a grid file), under its --protocol and --precision."""
    from .grid_files import resolve_grid

    return resolve_grid(args.grid).variant(protocol=args.protocol, precision=args.precision)


def _tuned_args(p, command: str) -> None:
    if command == "run":
        tuned_help = ("train the baselines tuned by this Optuna study (made by `sv-bench tune --kind baseline`) "
                      "with its best lr, batch size and initial accumulator; the study applies to the robot and "
                      "data size it was made for and must match the grid's epochs and dataset. Repeatable; "
                      "`auto`: every baseline with a study of the default name baseline-<robot>-n<size>. "
                      "Other baselines, MT-Nets and transfers keep the paper's values")
    else:
        tuned_help = ("the grid was run with the baselines tuned by this Optuna study (`sv-bench run --tuned`); "
                      "repeatable, or `auto`, as given to `run`")
    p.add_argument("--tuned", type=text, action="append", default=[], metavar="STUDY", help=tuned_help)
    p.add_argument("--tune-storage", type=text, default=None, metavar="URL",
                   help="Optuna storage holding the --tuned studies, e.g. sqlite:///tune.db (only read)")


def _add_grids(sub) -> None:
    p = sub.add_parser("grids", help="list the named grids, or print one as a grid file (--show)")
    p.add_argument("--show", type=text, default=None, metavar="GRID",
                   help="print this grid (a name, or a grid file) as a grid file FILE.toml, which --grid takes")
    p.add_argument("--out", type=text, default=None, metavar="FILE.toml",
                   help="with --show: write the grid file here instead of to stdout")
    p.set_defaults(func=_cmd_grids)


def _cmd_grids(args) -> int:
    from .grids import GRIDS

    if args.out is not None and args.show is None:
        raise ConfigError("--out goes with --show GRID (the grid to write)")
    if args.show is not None:
        from .grid_files import grid_toml, resolve_grid, write_grid

        grid = resolve_grid(args.show)
        if args.out is None:
            sys.stdout.write(grid_toml(grid))
        else:
            print(write_grid(grid, args.out))
        return 0
    for g in GRIDS.values():
        n_mt = sum(len(g.source_sets(n)) for n in g.n_sources) * len(g.sls)
        print(f"{g.name:6s} {g.description}")
        print(f"{'':6s} {n_mt} MT-Nets, {len(g.robots) * (1 + len(g.small_sizes))} baselines and the transfers per "
              f"seed; {g.epochs} epochs; thresholds {g.thresholds[0]:g}..{g.thresholds[-1]:g} %")
    return 0


def _add_tasks(sub) -> None:
    p = sub.add_parser("tasks", help="list a grid's tasks and their status (done/pending/failed/...); only reads")
    _grid_common(p, "tasks")
    p.add_argument("--max-attempts", type=positive_int, default=2,
                   help="attempts before a failed task is final, as given to `run` (default 2)")
    _tuned_args(p, "tasks")
    p.set_defaults(func=_cmd_tasks)


def _cmd_tasks(args) -> int:
    from collections import Counter

    from .listing import task_table

    rows, selection, note = task_table(_grid(args), seeds=args.seeds, tracking_uri=args.tracking_uri,
                                       experiment=args.experiment, robots_dir=args.robots_dir,
                                       max_attempts=args.max_attempts, data=args.data, tuned=args.tuned,
                                       tune_storage=args.tune_storage)
    for r in rows:
        extra = f"  ({r.reason})" if r.reason else ""
        print(f"{r.status:8s} {r.task.key}{extra}")
    counts = Counter(r.status for r in rows)
    print(f"{len(rows)} tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    if selection is not None:
        print("selection: " + (", ".join(f"{n} src -> SL{sl} HL{hl}" for n, (sl, hl) in sorted(selection.items()))
                               or "none"))
    if note:
        print(note)
    return 0


def _add_run(sub) -> None:
    p = sub.add_parser("run", help="run a grid (resumable: finished tasks are skipped)")
    _grid_common(p, "run")
    p.add_argument("--workers", type=positive_int, default=None, help="parallel worker processes (default: CPU cores, max 8; 1 on cuda); with --executor batched: groups trained at once, each in a worker process (default 1: in this process; 8 threads under --executor auto on CUDA)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads per task (default 1; results do not depend on --workers)")
    p.add_argument("--device", type=torch_device, default="auto", help="auto (cuda if present), cpu, cuda or cuda:N")
    p.add_argument("--data-dir", type=text, default=None,
                   help="where generated datasets are stored (default: $SV_BENCH_DATA_DIR or ./sv-data)")
    p.add_argument("--max-attempts", type=positive_int, default=2,
                   help="attempts per task over all invocations; a failed task is retried until then (default 2)")
    p.add_argument("--reclaim", action="store_true",
                   help="treat every RUNNING run of this grid as stale (e.g. left by a killed run on another host)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--executor", choices=["auto", "local", "ray", "batched"], default="auto",
                   help="auto (default): batched with the GPU settings on a CUDA device, else local; local: worker "
                        "processes on this machine; ray: Ray tasks (bench/executors/ray.py); batched: same-shape tasks "
                        "trained together in one process (bench/executors/batched.py, for a GPU)")
    p.add_argument("--address", type=text, default=None,
                   help="Ray cluster address (auto, host:6379, ray://host:10001); default: start a local Ray instance")
    p.add_argument("--max-batch", type=positive_int, default=None,
                   help="--executor batched: at most this many tasks trained together (default 16; 100000 under --executor auto on CUDA)")
    p.add_argument("--cpu-workers", type=nonneg_int, default=None, metavar="N",
                   help="--executor batched: run the reference fits in N processes of their own beside the training "
                        "groups (default 0: one at a time in the main process, ahead of the next group; a quarter of the cores, at most 4, "
                        "under --executor auto on CUDA)")
    p.add_argument("--worker-kind", choices=["process", "thread"], default=None,
                   help="--executor batched with --workers N: train the N groups in worker processes (default) or in "
                        "threads of this process (on a GPU their kernels then run side by side; see README; thread under --executor auto)")
    p.add_argument("--compiled", type=text, default=None, metavar="PARTS",
                   help="--executor batched on CUDA: parts of the baseline/transfer groups' step under torch.compile "
                        "(optimiser, forward; comma-separated). optimiser: one fused Adagrad kernel per tensor; with "
                        "--precision bf16 the fastest GPU setting measured (see README); compiling takes ~10 s once")
    p.add_argument("--reuse", action="append", type=text, default=[], metavar="DIR",
                   help="the data task takes a finished dataset's labels of the same robots, pairs and engine as they "
                        "are (repeatable; as sv-bench data --reuse, e.g. data/paper for a grid that adds an arm)")
    p.add_argument("--kinds", type=text, default=None, metavar="KIND[,KIND]",
                   help="run only tasks of these kinds (data, baseline, mt, transfer, reference) and the dataset, "
                        "e.g. --kinds reference on a CPU for a grid trained on a GPU; stage 2 needs transfer")
    p.add_argument("--time-limit", type=positive_float, default=None, metavar="SECONDS",
                   help="start no task after this many seconds (local, batched); the rest is left for the next "
                        "invocation, which resumes (exit status 3)")
    _tuned_args(p, "run")
    p.set_defaults(func=_cmd_run, interrupted="rerun the same command to resume (finished tasks are kept)")


def _cmd_run(args) -> int:
    from .executors.base import auto_executor, make_executor
    from .outcomes import GRID_STATUSES
    from .run import run_grid

    grid = _grid(args)
    executor = None
    name = auto_executor(args.device) if args.executor == "auto" else args.executor
    if (name != "local" or args.address or args.time_limit is not None or args.max_batch is not None
            or args.cpu_workers is not None or args.worker_kind is not None or args.compiled):
        executor = make_executor(args.executor, workers=args.workers, threads=args.threads, device=args.device,
                                 address=args.address, max_batch=args.max_batch, time_limit=args.time_limit,
                                 cpu_workers=args.cpu_workers, worker_kind=args.worker_kind, compiled=args.compiled)
    if args.executor == "auto" and name == "batched" and not args.quiet:
        print(f"sv-bench: CUDA: --executor batched --workers {executor.workers} --worker-kind {executor.worker_kind} "
              f"--max-batch {executor.max_batch} --cpu-workers {executor.cpu_workers}"
              f"{' --compiled ' + ','.join(executor.compiled) if executor.compiled else ''} (--executor auto's GPU "
              "settings; --executor local for one task per process)", file=sys.stderr)
    try:
        res = run_grid(grid, seeds=args.seeds, workers=args.workers, device=args.device,
                       tracking_uri=args.tracking_uri, experiment=args.experiment, robots_dir=args.robots_dir,
                       data_dir=args.data_dir, threads=args.threads, max_attempts=args.max_attempts,
                       reclaim=args.reclaim, progress=not args.quiet, executor=executor, data=args.data,
                       tuned=args.tuned, tune_storage=args.tune_storage, reuse=args.reuse,
                       kinds=None if args.kinds is None else [k.strip() for k in args.kinds.split(",") if k.strip()])
    finally:
        if executor is not None:
            executor.close()
    counts = {s: res.count(s) for s in GRID_STATUSES}
    print(f"grid {grid.name}: {len(res.outcomes)} tasks: " + ", ".join(f"{v} {k}" for k, v in counts.items())
          + f" in {res.seconds:.0f} s (parent run {res.parent_run_id})")
    if res.stale_marked:
        print(f"marked {len(res.stale_marked)} stale run(s) of a killed invocation FAILED")
    if res.selection is not None:
        print("selection: " + (", ".join(f"{n} src -> SL{sl} HL{hl}" for n, (sl, hl) in sorted(res.selection.items()))
                               or "none"))
    for key, out in res.outcomes.items():
        if not out.ok and out.status != "stopped":
            print(f"sv-bench: {out.status}: {key}: {out.reason}", file=sys.stderr)
    if counts["stopped"]:
        print(f"sv-bench: --time-limit reached: {counts['stopped']} task(s) not started (stage 2 waits for stage 1); "
              "rerun the same command to resume", file=sys.stderr)
        return 3
    return 1 if counts["failed"] or counts["blocked"] or counts["busy"] else 0


def _add_report(sub) -> None:
    p = sub.add_parser("report", help="write reports/<grid>/ (tables, figures, claims) from the MLflow runs; "
                                      "only reads the store")
    _grid_common(p, "report")
    p.add_argument("--out", type=text, default=None,
                   help="report folder (default reports/<grid>; with --tuned reports/<grid>-tuned)")
    _tuned_args(p, "report")
    p.add_argument("--raw-from", type=text, default=None, metavar="FILE",
                   help="a raw_runs.csv of another store: tasks with no run here take their row from it (by task key), "
                        "e.g. references run on this CPU beside a grid whose nets ran on a GPU machine")
    p.add_argument("--rebuild", type=text, default=None, metavar="FOLDER",
                   help="rewrite the tables, figures and README of an existing report folder from its raw_runs.csv "
                        "and spec.json alone (no store: e.g. after a new table was added); takes no other option")
    next(a for a in p._actions if a.dest == "grid").required = False  # --rebuild needs none; checked below
    p.set_defaults(func=_cmd_report, interrupted="rerun the same command (a report is rebuilt from the runs)")


def _cmd_report(args) -> int:
    from .reports.grid import build_report, rebuild_report

    if args.rebuild:
        given = [o for o, v in (("--grid", args.grid), ("--out", args.out), ("--data", args.data),
                                ("--tracking-uri", args.tracking_uri), ("--tuned", args.tuned),
                                ("--raw-from", args.raw_from)) if v]
        if given:
            raise ConfigError(f"--rebuild takes no {', '.join(given)}: it reads only the folder's raw_runs.csv")
        print(rebuild_report(args.rebuild) / "README.md")
        return 0
    if not args.grid:
        raise ConfigError("report needs --grid NAME (or --rebuild FOLDER)")
    folder = build_report(_grid(args), seeds=args.seeds, tracking_uri=args.tracking_uri,
                          experiment=args.experiment, robots_dir=args.robots_dir, out=args.out, data=args.data,
                          tuned=args.tuned, tune_storage=args.tune_storage, raw_from=args.raw_from)
    print(folder / "README.md")
    return 0


# ---------------------------------------------------------------- tune (Optuna)
def _add_tune(sub) -> None:
    p = sub.add_parser("tune", help="Optuna study over lr, batch size and Adagrad's initial accumulator (resumable)")
    p.add_argument("--kind", choices=["baseline", "transfer"], required=True,
                   help="tune a baseline, or a transfer from an MT-Net run (--source, --hl)")
    p.add_argument("--robot", type=text, required=True, help="the robot learnt (a transfer's unseen target)")
    p.add_argument("--datasize", type=positive_int, required=True,
                   help="training rows (the first N of the train split), at most the rows before its validation split "
                        "(the last n_val rows, which the study selects on)")
    p.add_argument("--trials", type=positive_int, required=True, help="run until this many trials are complete or pruned")
    p.add_argument("--storage", type=text, required=True,
                   help="Optuna RDB storage, e.g. sqlite:///tune.db (a plain path is a SQLite file)")
    p.add_argument("--study", type=text, default=None, help="study name (default: kind-robot-nN[-hlK-from-RUN])")
    p.add_argument("--dataset", type=text, required=True,
                   help="dataset folder (made by `sv-bench data` or a grid's data task)")
    p.add_argument("--source", type=text, default=None, help="transfer: run id of a finished MT-Net run")
    p.add_argument("--source-tracking-uri", type=text, default=None,
                   help="transfer: the store holding --source, only read (default: --tracking-uri)")
    p.add_argument("--hl", type=layer_int, default=None, help="transfer: hidden layer to transfer, 1..sl of the source")
    p.add_argument("--epochs", type=positive_int, default=100, help="fixed training epochs per trial (default 100)")
    p.add_argument("--batch-size", type=positive_int, default=None,
                   help="centre of the batch-size choices (x1/4..x4; default max(1, datasize // 100))")
    p.add_argument("--seed", type=nonneg_int, default=0, help="TPE sampler and training seed (default 0)")
    p.add_argument("--device", type=torch_device, default="cpu", help="training device: cpu (default), auto, cuda or cuda:N")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    p.add_argument("--tracking-uri", type=text, default=None,
                   help="MLflow URI of the trials' runs: sqlite:///path/mlflow.db or http(s)://host:port "
                        "(default: $SV_BENCH_TRACKING_URI or sqlite:///mlflow.db)")
    p.set_defaults(func=_cmd_tune, interrupted="rerun the same command to resume the study")


def _cmd_tune(args) -> int:
    import json

    from sv.tuning import summary, tune

    study = tune(args.kind, args.robot, args.datasize, args.trials, args.storage, study_name=args.study,
                 dataset=args.dataset, source=args.source, hl=args.hl, epochs=args.epochs, seed=args.seed,
                 batch_size=args.batch_size, device=args.device, tracking_uri=args.tracking_uri,
                 source_tracking_uri=args.source_tracking_uri, threads=args.threads)
    print(json.dumps(summary(study), indent=1))
    return 0


def _add_compare_tuned(sub) -> None:
    p = sub.add_parser("compare-tuned", help="Tables III/IV of an untuned and a --tuned report of one grid, side by side")
    p.add_argument("untuned", type=text, help="report folder of the grid run untuned (e.g. reports/smoke)")
    p.add_argument("tuned", type=text, help="report folder of the same grid run with --tuned (e.g. reports/smoke-tuned)")
    p.add_argument("--out", type=text, default="reports/tuned_vs_untuned/grid", help="output folder (default %(default)s)")
    p.add_argument("--datasize", type=positive_int, action="append", default=None,
                   help="data size(s) to compare (default: every size with a tuned baseline)")
    p.set_defaults(func=_cmd_compare_tuned)


def _cmd_compare_tuned(args) -> int:
    from .reports.tuned import compare_grid

    print(compare_grid(args.untuned, args.tuned, out=args.out, datasizes=args.datasize) / "README.md")
    return 0


def _add_compare_protocols(sub) -> None:
    p = sub.add_parser("compare-protocols",
                       help="Table IV rows and tested claims of a paper- and a modern-protocol report of one grid, "
                            "side by side")
    p.add_argument("paper_dir", metavar="PAPER_DIR", type=text,
                   help="report folder of the grid under the paper protocol (e.g. reports/full)")
    p.add_argument("modern_dir", metavar="MODERN_DIR", type=text,
                   help="report folder of the same grid under the modern protocol (e.g. reports/full-modern)")
    p.add_argument("--out", type=text, default="reports/protocols", help="output folder (default %(default)s)")
    p.set_defaults(func=_cmd_compare_protocols)


def _cmd_compare_protocols(args) -> int:
    from .reports.protocols import compare

    print(compare(args.paper_dir, args.modern_dir, args.out) / "README.md")
    return 0


def _add_analyze(sub) -> None:
    p = sub.add_parser("analyze", help="network analysis of the full-data baselines (paper Sec. V-D: Table V, Figs. 5, 6)")
    _grid_common(p, "analyze")
    p.add_argument("--out", type=text, default=None, help="analysis folder (default reports/<grid>/analysis; with "
                                                          "--tuned reports/<grid>-tuned/analysis)")
    p.add_argument("--increments", type=positive_int, default=200, help="increments per joint sweep (default 200, the paper)")
    p.add_argument("--fixed", choices=["zero", "midpoint"], default="zero",
                   help="where the other joints stay during a sweep: 0 clipped into the range (default) or the midpoint")
    p.add_argument("--sequence", choices=["consecutive", "from-start"], default="consecutive",
                   help="SV sequence: SV(q_n, q_n+1) of each motion step (default) or SV(q_0, q_n)")
    p.add_argument("--device", type=torch_device, default="cpu",
                   help="engine device for the true SVs: cpu (default), auto, cuda or cuda:N")
    p.add_argument("--true-sv", type=text, default=None, metavar="FILE",
                   help="a .npz of the sweeps' true SVs: read if it exists (no robots or engine needed), else written")
    p.add_argument("--engine-only", action="store_true",
                   help="only compute the true SVs into --true-sv FILE (no runs needed), then stop")
    _tuned_args(p, "analyze")
    p.set_defaults(func=_cmd_analyze, interrupted="rerun the same command (the analysis is rebuilt from the runs)")


def _cmd_analyze(args) -> int:
    from .reports.analysis import (
        AnalysisOptions,
        analysis_folder,
        run_analysis,
        save_true_svs,
    )
    from .session import GridSession

    options = AnalysisOptions(increments=args.increments, fixed=args.fixed, sequence=args.sequence,
                              device=None if args.device == "auto" else args.device, true_sv=args.true_sv)
    grid = _grid(args)
    if args.true_sv:  # a file that is there must be one, a new one writable: checked before the store
        from .reports.analysis import check_true_sv_file

        check_true_sv_file(args.true_sv)
    if args.engine_only:
        session = GridSession.open(grid, seeds=args.seeds, tracking_uri=args.tracking_uri, experiment=args.experiment,
                                   robots_dir=args.robots_dir, data=args.data, create=False)
        print(save_true_svs(session, options))
        return 0
    _check_out(analysis_folder(grid, args.out, args.tuned), "--out" if args.out else "analysis folder")
    if args.device != "cpu":  # an engine device that is not there fails before the runs are read
        from sv.sweep import resolve_device

        resolve_device(options.device)
    session = GridSession.open(grid, seeds=args.seeds, tracking_uri=args.tracking_uri,
                               experiment=args.experiment, robots_dir=args.robots_dir, data=args.data,
                               tuned=args.tuned, tune_storage=args.tune_storage, create=False)
    print(run_analysis(session, options, out=args.out) / "README.md")
    return 0


def _add_planner(sub) -> None:
    p = sub.add_parser("planner", help="planner benchmark: rank roadmap neighbours by predicted SV, joint distance and "
                                       "the metric of [9] against the exact SV (recall@k, Spearman's rho, queries/s)")
    p.add_argument("--data", type=text, required=True, metavar="DIR",
                   help="the dataset the nets were trained on (its robots, ranges and h give the truth)")
    p.add_argument("--model", type=text, action="append", default=[], metavar="ROBOT=URI",
                   help="a net per robot (runs:/<id>/model, models:/<name>/<version> or a folder); repeatable. "
                        "Default: each robot's newest finished baseline on --data at its largest data size in the store")
    p.add_argument("--tracking-uri", type=text, default=None,
                   help="the store the nets are read from, only read (default: $SV_BENCH_TRACKING_URI or "
                        "sqlite:///mlflow.db)")
    p.add_argument("--experiment", type=text, default=None, help="MLflow experiment searched for baselines (default sv-bench)")
    p.add_argument("--protocol", choices=list(PROTOCOLS), default="paper", help="protocol of the baselines searched for")
    p.add_argument("--run-seed", type=nonneg_int, default=0, help="seed of the baselines searched for (default 0)")
    p.add_argument("--robots-dir", type=text, default=None,
                   help="folder of CAD robots the dataset was made from (default: $SV_BENCH_ROBOTS_DIR or built-in)")
    p.add_argument("--queries", type=positive_int, default=20, help="query configurations (default 20)")
    p.add_argument("--candidates", type=positive_int, default=50, help="roadmap candidates per query (default 50)")
    p.add_argument("--ks", type=text, default="1,5,10", help="comma-separated k of recall@k (default 1,5,10)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the roadmap (default 0)")
    p.add_argument("--device", type=torch_device, default="cpu", help="device of the nets: cpu (default), auto, cuda")
    p.add_argument("--engine-device", type=torch_device, default="cpu",
                   help="device of the exact SVs: cpu (default), auto, cuda or cuda:N")
    p.add_argument("--out", type=text, default="reports/planner", help="report folder (default reports/planner)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_planner, interrupted="rerun the same command (exact SVs already computed are kept)")


def _cmd_planner(args) -> int:
    from sv.tracking import Tracker

    from .planner import PlannerConfig, find_baselines, parse_models
    from .planner import run as run_planner
    from .reports.planner import write

    try:
        ks = tuple(int(k) for k in args.ks.split(","))
    except ValueError:
        raise ConfigError(f"--ks must be comma-separated integers, got {args.ks!r}") from None
    cfg = PlannerConfig(queries=args.queries, candidates=args.candidates, ks=ks, seed=args.seed)
    _check_out(args.out)  # checked in order of cost, all before a net is loaded or an SV computed
    models, chosen = parse_models(args.model), {}
    from sv.datasets import load
    from sv.settings import robots_dir
    from sv.sweep import resolve_device
    from sv.train import pick_device

    pick_device(args.device)
    engine_device = resolve_device(None if args.engine_device == "auto" else args.engine_device)
    robots_dir(args.robots_dir)
    dataset = load(args.data)
    if not models:

        from sv.tracking import DEFAULT_EXPERIMENT

        tracker = Tracker(args.tracking_uri, experiment=args.experiment or DEFAULT_EXPERIMENT, create=False)
        models, chosen = find_baselines(tracker, dataset, protocol=args.protocol, seed=args.run_seed)
    result = run_planner(args.data, models, args.out, cfg, robots_dir=args.robots_dir, tracking_uri=args.tracking_uri,
                         device=args.device, engine_device=engine_device, chosen=chosen, progress=not args.quiet)
    print(write(result, args.out) / "README.md")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in ADDERS:
        add(sub)
    return parser


ADDERS = [_add_data, _add_train, _add_predict, _add_sv, _add_grids, _add_tasks, _add_run, _add_report, _add_tune, _add_analyze,
          _add_compare_tuned, _add_compare_protocols, _add_planner]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version (0) or a bad argument (2, one line already printed)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        return int(args.func(args) or 0)
    except SVBenchError as exc:
        print(f"sv-bench: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"sv-bench: interrupted; {getattr(args, 'interrupted', 'rerun the same command')}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
