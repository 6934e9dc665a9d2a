"""One seed of a grid (or N at once), trained by the new batched path and by today's: wall time, runs/s, FLOP/s vs peak.

    python -m sv_bench.perf.grid_gpu --device cuda --out reports/perf                  # full grid, both paths
    python -m sv_bench.perf.grid_gpu --device cuda --out reports/perf --only new --precision tf32
    python -m sv_bench.perf.grid_gpu --device cuda --only new --workers 4 --worker-kind thread --precision bf16
    python -m sv_bench.perf.grid_gpu --device cuda --out reports/perf --only baseline  # adds today's path
    python -m sv_bench.perf.grid_gpu --device cuda --out reports/perf --epochs 20      # a part: 20 epochs
    python -m sv_bench.perf.grid_gpu --device cuda --only new --seeds 5 --json OUT.json  # 5 seeds in one run
    python -m sv_bench.perf.grid_gpu --grid tiny --device cpu --out /tmp/grid-perf      # smoke check on a CPU
    python -m sv_bench.perf.grid_gpu --check --device cuda [--precision tf32]          # graphs vs eager, ms/step

``--check`` (no grid, no store): on a synthetic dataset, (1) a mixed-batch-size SVNet group and an
MT-Net group, each with a task that retires early, trained with CUDA graphs and eagerly: the largest
relative difference of their curves (and against ``sv.train.train``), and how often a graph was
captured; exit status 1 if a run fails or, at fp32, graphs and eager differ by more than 1e-4 (at tf32 or bf16
the difference is shown, not judged: kernels chosen under capture may round differently); (2) per-step times (ms, the
epoch's evaluation included; median over epochs 2..) of groups shaped like the grid's, eager vs graphs.

Paths (``sv_bench.run.run_grid``, both stages, seed 0 (``--seeds N``: seeds 0..N-1 in one run, as ``sv-bench
run --seeds N``; ``seconds_per_seed`` is then the wall time over N), each in a fresh SQLite store under ``--work``):

* **new**: ``BatchedExecutor(workers=--workers, worker_kind=--worker-kind, max_batch=None, cuda_graphs=True,
  mix_batch_sizes=True, cpu_workers=4)``: groups of one shape and steps per epoch whatever their batch sizes, each
  step replayed from a CUDA graph, at ``--precision``, ``--workers`` groups at once in processes or (``--worker-kind
  thread``) threads of one process, the reference fits in ``--cpu-workers`` processes beside the groups (they ran
  ahead of the training, about 90 s of a 203 s seed, in the first H200 measurement);
* **baseline**: today's ``sv-bench run --executor batched --max-batch 48 --workers 4`` (one batch size per
  group, eager steps), float32.

The full grid trains on the committed dataset ``--data data/paper``; a grid without one (``tiny``) generates
its data once into ``--work``, before the timed runs. ``--epochs N`` runs a fixed part of the grid (every task N epochs: a derived
grid named ``<grid>-epN``), for both paths, named in the JSON (``part``).

FLOPs are counted from the layer shapes, not measured: per sample, a net's forward pass is the sum of
``in x out`` multiply-adds of its layers (an MT-Net: its shared layers once, the rest once per head), 2 FLOPs
each; a training step is 3 forward passes' worth (forward, then input and weight gradients), over the rows
each task really trains on (its own batch size, not the padding of a mixed group; a ragged last batch counts
its rows), so ``6 x MACs x datasize x epochs`` per task. GradNorm adds, per robot, W's gradient (W the last
shared layer's weight) from the output gradient the one backward left at that robot's copy of the shared output
(``sv.gradnorm.SharedTap``): ``2 x R x W MACs`` per sample (``gradnorm_macs``; JSONs written before the tap
counted one more backward per robot through its head too, the work that step did then). Evaluation (a forward pass over the eval split every epoch) is reported
separately (``eval_flops``) and is not in ``flops_fraction``. Biases, activations, losses and optimiser
updates are not counted. Epochs are those trained (a diverged run: until it failed).

Peaks are NVIDIA's datasheet figures, dense (without sparsity): H100 SXM and H200 SXM: FP32 67 TFLOP/s,
TF32 tensor core 495 (989 with sparsity), BF16 tensor core 989; H100 PCIe: 51, 378 and 756; H100 NVL / H200 NVL:
60, 418 and 835. At bf16 the counted FLOPs are all taken at the BF16 peak, though autocast leaves the
elementwise work in float32 where it must.
``flops_fraction`` = counted training FLOPs / wall seconds / peak at the path's precision (float32 for
today's path); None on a card not in the table, or a CPU.

Writes ``<out>/grid_<grid>_<gpu|cpu>.json`` (``--json`` to name it; the full grid on CUDA:
``reports/perf/grid_full_gpu.json``) with keys ``gpu``, ``seconds_per_seed``, ``baseline_seconds_per_seed``,
``flops_fraction``, ``precision`` and ``part``, the details of each path (``new``, ``baseline``) and
``accuracy_diff``: the final eval accuracy of every task that finished in both stores, new minus
baseline, per task kind and per kind and data size (max and mean absolute difference, in points). Next
to it, per path, the per-group timeline (``sv_bench.perf.grid_timeline``; ``<stem>_timeline.csv``,
``<stem>_baseline_timeline.csv``) and the task run times read from the store (``..._run_times.csv``).
``--only new`` / ``--only baseline`` runs one path and merges it into an existing JSON of the same part and
card (so both fit in separate device calls); the accuracy comparison needs both stores in ``--work``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import torch

from sv.errors import ConfigError
from sv.models import HIDDEN, N_INPUT
from sv.protocols import PROTOCOLS
from sv.tracking import Tracker
from sv.train import PRECISIONS, pick_device
from sv.train_batched import compile_parts

from ..executors.batched import ORDERS, WORKER_KINDS, BatchedExecutor
from ..grids import Grid, get
from ..run import run_grid
from .grid_timeline import timeline

# (substring of torch.cuda.get_device_name, {precision: dense FLOP/s}); first match wins (NVIDIA datasheets)
PEAKS = (
    ("H100 PCIe", {"fp32": 51e12, "tf32": 378e12, "bf16": 756e12}),
    ("NVL", {"fp32": 60e12, "tf32": 417.5e12, "bf16": 835e12}),
    ("H100", {"fp32": 67e12, "tf32": 494.5e12, "bf16": 989.4e12}),
    ("H200", {"fp32": 67e12, "tf32": 494.5e12, "bf16": 989.4e12}),
)
PATHS = ("new", "baseline")
TRAIN_KINDS = ("baseline", "mt", "transfer")


def peak_flops(gpu: str | None, precision: str) -> float | None:
    for name, peaks in PEAKS:
        if gpu and name in gpu:
            return peaks[precision]
    return None


# ---------------------------------------------------------------- FLOPs from the layer shapes
def layer_macs() -> list[int]:
    widths = [N_INPUT, *HIDDEN, 1]
    return [a * b for a, b in itertools.pairwise(widths)]


def forward_macs(kind: str, n_robots: int = 1, sl: int | None = None) -> int:
    """Multiply-adds of one sample's forward pass (an MT-Net: shared layers once, the rest per head)."""
    macs = layer_macs()
    if kind != "mt":
        return sum(macs)
    return sum(macs[:sl]) + n_robots * sum(macs[sl:])


def gradnorm_macs(n_robots: int, sl: int) -> int:
    """GradNorm's extra work per sample: per robot, W's gradient from its tapped output gradient
    (``sv.gradnorm.SharedTap``). Before the tap it was one more backward per robot through the heads, and the
    FLOP/s of JSONs written before 2026-12-22's sixteenth session count that work."""
    return n_robots * layer_macs()[sl - 1]


def run_flops(kind: str, n_robots: int, sl: int | None, datasize: int, epochs: int, n_eval: int) -> tuple[float, float]:
    """(training FLOPs, evaluation FLOPs) of one run (module docstring)."""
    f = forward_macs(kind, n_robots, sl)
    train = 6.0 * f * datasize * epochs
    if kind == "mt":
        train += 2.0 * gradnorm_macs(n_robots, sl) * datasize * epochs
    return train, 2.0 * f * n_eval * epochs


# ---------------------------------------------------------------- a grid at a precision / with fewer epochs
def part_grid(grid: Grid, epochs: int | None, precision: str) -> Grid:
    """The grid at ``precision`` (``Grid.variant``: keys carry it unless fp32), with ``epochs`` if given."""
    out = grid.variant(precision=precision)
    if epochs is not None and epochs != grid.epochs:
        out = replace(out, name=f"{grid.name}-ep{epochs}", epochs=epochs)
    return out


# ---------------------------------------------------------------- one path
def executor_opts(path: str, args) -> dict:
    if path == "new":
        return {"workers": args.workers, "max_batch": args.max_batch, "cuda_graphs": True, "mix_batch_sizes": True,
                "cpu_workers": args.cpu_workers, "worker_kind": args.worker_kind,
                "compiled": sorted(compile_parts(args.compiled)), "order": args.order}
    return {"workers": args.baseline_workers, "max_batch": 48, "cuda_graphs": False, "mix_batch_sizes": False}


def executor_for(path: str, args) -> tuple[BatchedExecutor, dict]:
    opts = executor_opts(path, args)
    return BatchedExecutor(threads=args.threads, **opts), opts


def store_runs(uri: str, grid_name: str) -> tuple[list, Tracker]:
    tr = Tracker(uri)
    return [r for r in tr.find_runs({"sv_grid": grid_name}, status=None) if "task_key" in r.tags], tr


def run_times(runs) -> pd.DataFrame:
    rows = [(r.tags["task_key"], r.status, r.start_time, r.end_time,
             None if r.end_time is None else (r.end_time - r.start_time) / 1000.0) for r in runs]
    return pd.DataFrame(rows, columns=["task_key", "status", "start_ms", "end_ms", "seconds"]).sort_values("start_ms")


def count_flops(runs, tracker, n_eval: int) -> tuple[float, float]:
    train = evals = 0.0
    for r in runs:
        p = r.params
        if p.get("kind") not in TRAIN_KINDS:
            continue
        if r.status == "FINISHED":
            epochs = int(p["epochs"])
        else:  # failed (or cut off): the epochs it logged
            epochs = len(tracker.metric_history(r.run_id, "train_loss")[0])
        n_robots = len(p["robots"].split(",")) if p["kind"] == "mt" else 1
        sl = int(p["sl"]) if p["kind"] == "mt" else None
        rows = PROTOCOLS[p.get("protocol", "paper")].rows(int(p["datasize"]))  # 2n with reversed pairs
        t, e = run_flops(p["kind"], n_robots, sl, rows, epochs, n_eval)
        train, evals = train + t, evals + e
    return train, evals


def run_path(path: str, grid: Grid, args, work: Path, gpu: str | None, stem: Path) -> dict:
    folder = work / path
    shutil.rmtree(folder, ignore_errors=True)  # a fresh store every time
    folder.mkdir(parents=True)
    uri = f"sqlite:///{folder}/mlflow.db"
    precision = args.precision if path == "new" else "fp32"
    g = part_grid(grid, args.epochs, precision)
    ex, opts = executor_for(path, args)
    print(f"grid_gpu: {path} path: grid {g.name} at {precision}, executor {opts}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        res = run_grid(g, seeds=args.seeds, device=args.device, tracking_uri=uri, data=args.data, data_dir=work / "data",
                       threads=args.threads, progress=not args.quiet, executor=ex)
    finally:
        ex.close()
    wall = time.perf_counter() - t0
    if args.device.startswith("cuda"):
        torch.cuda.empty_cache()
    runs, tracker = store_runs(uri, g.name)
    times = run_times(runs)
    tl_file = write_times(times, stem, path)
    # the store stays where it ran (a GPU machine is given back): each task's final accuracy travels with the JSON
    acc_file = side_file(stem, path, "accuracies")
    accuracy_table(final_accuracies(uri)).to_csv(acc_file, index=False)
    train_flops, eval_flops = count_flops(runs, tracker, g.data.n_eval)
    trained = [r for r in runs if r.params.get("kind") in TRAIN_KINDS]
    finished = sum(r.status == "FINISHED" for r in trained)
    peak = peak_flops(gpu, precision)
    other = times[~times["task_key"].str.split("/").str[0].isin(TRAIN_KINDS)]  # data (and any other) tasks
    (folder / "part.json").write_text(json.dumps(part_of(args, grid)))
    return {"seconds": wall, "grid_seconds": res.seconds, "precision": precision, "executor": opts,
            "runs": len(trained), "finished": finished, "failed": len(trained) - finished,
            "runs_per_second": finished / wall, "train_flops": train_flops, "eval_flops": eval_flops,
            "flops_per_second": train_flops / wall, "peak_flops": peak,
            "seconds_in_other_tasks": float(other["seconds"].sum()),  # run one at a time, not training
            "flops_fraction": None if peak is None else train_flops / wall / peak,
            "flops_fraction_with_eval": None if peak is None else (train_flops + eval_flops) / wall / peak,
            "selection": {str(k): list(v) for k, v in (res.selection or {}).items()},
            "outcomes": {s: res.count(s) for s in sorted({o.status for o in res.outcomes.values()})},
            "store": uri, "timeline_csv": tl_file.name, "accuracies_csv": acc_file.name}


def cut_path(csv: Path, runs: int, stem: Path) -> dict:
    """Today's path cut off by a time limit (no JSON of its own), from its store's run times (``run_times.py``):
    how many of the grid's ``runs`` training runs had finished, and a lower bound on its wall time: the span
    from its first run's start to the last start or end the store recorded (the process ran longer)."""
    times = pd.read_csv(csv)
    kind = times["task_key"].str.split("/").str[0]
    trained = kind.isin(TRAIN_KINDS)
    done = times["status"] == "FINISHED"
    last = max(times["start_ms"].max(), times["end_ms"].max())
    tl_file = write_times(times, stem, "baseline")
    return {"seconds": None, "seconds_at_least": float((last - times["start_ms"].min()) / 1000.0),
            "cut_off": True, "precision": "fp32", "runs": runs, "finished": int((trained & done).sum()),
            "unfinished_by_kind": {k: int(v) for k, v in kind[trained & ~done].value_counts().items()},
            "timeline_csv": tl_file.name}


def side_file(stem: Path, path: str, what: str) -> Path:
    """``<stem>_<what>.csv`` for the new path, ``<stem>_baseline_<what>.csv`` for today's."""
    return stem.with_name(f"{stem.name}{'' if path == 'new' else '_baseline'}_{what}.csv")


def write_times(times: pd.DataFrame, stem: Path, path: str) -> Path:
    """A path's run times and their per-group timeline beside the JSON; returns the timeline's file."""
    times.to_csv(side_file(stem, path, "run_times"), index=False)
    tl_file = side_file(stem, path, "timeline")
    timeline(times).to_csv(tl_file, index=False)
    return tl_file


# ---------------------------------------------------------------- accuracy: new vs baseline, per task
def accuracy_table(acc: dict) -> pd.DataFrame:
    """``final_accuracies`` as rows: task (key less /prec=..), robot, kind, datasize, final eval accuracy (%)."""
    rows = [(key, robot, kind, n, a) for (key, robot), (kind, n, a) in sorted(acc.items())]
    return pd.DataFrame(rows, columns=["task", "robot", "kind", "datasize", "final_acc"])


def final_accuracies(uri: str) -> dict[tuple[str, str], tuple[str, int, float]]:
    """{(task key less /prec=.., robot): (kind, datasize, final eval accuracy)} of the finished training runs."""
    tr = Tracker(uri)
    out = {}
    for r in tr.find_runs({}, status="FINISHED"):
        kind = r.params.get("kind")
        if kind not in TRAIN_KINDS or "task_key" not in r.tags:
            continue
        key = "/".join(part for part in r.tags["task_key"].split("/") if not part.startswith("prec="))
        for name, value in r.metrics.items():
            if name.startswith("eval_acc_"):
                out[(key, name.removeprefix("eval_acc_"))] = (kind, int(r.params["datasize"]), value)
    return out


def accuracy_diff(new_uri: str, base_uri: str) -> dict:
    a, b = final_accuracies(new_uri), final_accuracies(base_uri)
    rows = [(kind, n, a[k][2] - b[k][2]) for k, (kind, n, _) in a.items() if k in b]
    df = pd.DataFrame(rows, columns=["kind", "datasize", "diff"])

    def stats(d):
        return {"n": len(d), "max_abs": float(d.abs().max()), "mean_abs": float(d.abs().mean()),
                "mean": float(d.mean())}

    return {"points": "final eval accuracy, new minus baseline, per task and robot (percentage points)",
            "only_in_new": len(set(a) - set(b)), "only_in_baseline": len(set(b) - set(a)),
            "per_kind": {k: stats(d["diff"]) for k, d in df.groupby("kind")},
            "per_kind_and_size": {f"{k}/n={n}": stats(d["diff"]) for (k, n), d in df.groupby(["kind", "datasize"])}}


# ---------------------------------------------------------------- --check: graphs vs eager on one card
def _max_rel(a, b) -> float:
    import numpy as np

    return max(float(np.max(np.abs(np.asarray(a.curves[k]) - np.asarray(b.curves[k])) /
                            np.maximum(np.abs(np.asarray(b.curves[k])), 1e-12))) for k in b.curves)


def check(args) -> int:
    import tempfile
    from unittest import mock

    import sv.train_batched as tb

    captures = []
    real_capture = tb._capture
    with tempfile.TemporaryDirectory() as tmp, \
            mock.patch.object(tb, "_capture", lambda *a: captures.append(1) or real_capture(*a)):
        ok = _check_same(args, Path(tmp), captures)
        if args.device.startswith("cuda") and not args.no_speed:  # the timed groups are the grid's: too big for a CPU
            _check_speed(args, Path(tmp))
        elif not args.device.startswith("cuda"):
            print("\nno CUDA: graphs are never used on a CPU, so this only ran the code; no timings")
    print("\ncheck", "passed" if ok else "FAILED: graphs and eager differ")
    return 0 if ok else 1


def _check_same(args, tmp: Path, captures: list) -> bool:
    import sv.train_batched as tb
    from sv.datasets import load
    from sv.datasets.synthetic import make_synthetic
    from sv.models import MTNet
    from sv.train import TrainConfig, train

    dev, prec = args.device, args.precision
    make_synthetic(tmp / "small", n_train=400, n_eval=50, seed=0)
    small = load(tmp / "small")
    torch.manual_seed(11)
    src = MTNet(("kuka", "wam"), 2)
    c = {"device": dev, "precision": prec, "epochs": 3}
    groups = {
        "svnets bs 4/40/20 (one retires)": (
            [TrainConfig("baseline", target="kuka", seed=1, datasize=40, batch_size=4, **c),
             TrainConfig("baseline", target="wam", seed=2, datasize=400, batch_size=40, **{**c, "epochs": 2}),
             TrainConfig("transfer", target="baxter", hl=2, seed=3, datasize=200, batch_size=20, **c),
             TrainConfig("baseline", target="sawyer", seed=4, datasize=38, batch_size=4, **c)],
            [None, None, src, None]),
        "mt-nets bs 4/40 (one retires)": (
            [TrainConfig("mt", robots=("kuka", "wam", "sawyer"), sl=2, seed=0, datasize=40, batch_size=4, **c),
             TrainConfig("mt", robots=("baxter", "kuka", "wam"), sl=2, seed=0, datasize=400, batch_size=40, **c),
             TrainConfig("mt", robots=("wam", "baxter", "sawyer"), sl=2, seed=3, datasize=400, batch_size=40,
                         **{**c, "epochs": 2})],
            [None] * 3),
        # the modern protocol's step (hand AdamW, device-side schedule, input map, validation) under graphs
        "modern svnets bs 10/20 (one retires)": (
            [TrainConfig("baseline", target="kuka", seed=1, datasize=100, protocol="modern", **c),
             TrainConfig("transfer", target="baxter", hl=2, seed=3, datasize=200, batch_size=20, protocol="modern", **c),
             TrainConfig("baseline", target="wam", seed=2, datasize=200, batch_size=20, protocol="modern",
                         **{**c, "epochs": 2})],
            [None, src, None]),
        "modern mt-nets bs 10/20": (
            [TrainConfig("mt", robots=("kuka", "wam", "sawyer"), sl=2, seed=0, datasize=100, protocol="modern", **c),
             TrainConfig("mt", robots=("baxter", "kuka", "wam"), sl=2, seed=1, datasize=200, batch_size=20,
                         protocol="modern", **c)],
            [None] * 2),
    }
    print(f"{torch.cuda.get_device_name(dev) if dev.startswith('cuda') else 'cpu'}, {prec}\n")
    print("| group | captures | max rel diff graphs vs eager | max rel diff graphs vs sv.train.train |")
    print("| --- | ---: | ---: | ---: |")
    ok = True
    for name, (cfgs, srcs) in groups.items():
        captures.clear()
        graphed = tb.train_batched(cfgs, small, srcs, cuda_graphs=True)
        n_cap = len(captures)
        eager = tb.train_batched(cfgs, small, srcs, cuda_graphs=False)
        d_eager = max(_max_rel(g, e) for g, e in zip(graphed, eager))
        d_train = max(_max_rel(g, train(cf, small, s)) for g, cf, s in zip(graphed, cfgs, srcs))
        # Judged at fp32 only: under tf32, cuBLAS may pick other kernels while capturing, and small-batch training
        # amplifies their rounding (H100, 2026-12-21: 0.26 on the MT-Nets at tf32, 4.4e-5 at fp32).
        ok = ok and all(g.ok for g in graphed) and (prec != "fp32" or d_eager <= 1e-4)
        print(f"| {name} | {n_cap} | {d_eager:.2g} | {d_train:.2g} |")
    if prec != "fp32":
        print(f"\n{prec}: graphs vs eager is shown, not judged (run --precision fp32 for the verdict)")
    # sv.train.train is another float32 computation of the same runs (per-task matmuls, torch's optimisers): at
    # batch 4-20 the two part within a few dozen steps (AdamW's first steps are sign-like), so that column
    # is a sanity check, not a verdict; tests/sv/test_train_batched.py holds it where runs are not chaotic.
    return ok


def _check_speed(args, tmp: Path) -> None:
    import sv.train_batched as tb
    from sv.datasets import load
    from sv.datasets.synthetic import make_synthetic
    from sv.train import TrainConfig

    make_synthetic(tmp / "big", n_train=100_000, n_eval=10_000, seed=0)
    big = load(tmp / "big")
    robots = ("kuka", "baxter", "sawyer", "wam")
    e = {"device": args.device, "precision": args.precision, "epochs": args.check_epochs}
    pairs = [(a, b) for i, a in enumerate(robots) for b in robots[i + 1:]]
    timing = {
        "4 SVNets n=100k bs 1000": [TrainConfig("baseline", target=r, seed=0, **e) for r in robots],
        "6 MT-Nets 2 robots SL1 n=100k bs 1000": [TrainConfig("mt", robots=p, sl=1, **e) for p in pairs],
        "48 SVNets n=100k bs 1000": [TrainConfig("baseline", target=robots[i % 4], seed=i, **e) for i in range(48)],
        "40 SVNets n=100/1000 bs 1/10": [TrainConfig("baseline", target=robots[i % 4], seed=i,
                                                     datasize=100 if i % 2 else 1000, **e) for i in range(40)],
    }
    print(f"\nper step, the epoch's evaluation included (median over epochs 2..{args.check_epochs})\n")
    print("| group | eager ms/step | graphs ms/step | speedup |")
    print("| --- | ---: | ---: | ---: |")
    for name, cfgs in timing.items():
        ms, steps = {}, tb.steps_per_epoch(cfgs[0].resolve(big))
        for graphs in (False, True):
            stamps: list[float] = []
            # task 0's epochs, stamped after each epoch's host sync (the device is done with it)
            tb.train_batched(cfgs, big, cuda_graphs=graphs,
                             on_epoch=lambda i, epoch, metrics, out=stamps: i == 0 and out.append(time.perf_counter()))
            per_epoch = sorted(b - a for a, b in itertools.pairwise(stamps))
            ms[graphs] = 1000 * per_epoch[len(per_epoch) // 2] / steps if per_epoch else float("nan")
        print(f"| {name} | {ms[False]:.2f} | {ms[True]:.2f} | {ms[False] / ms[True]:.2f}x |", flush=True)


# ---------------------------------------------------------------- report
def part_of(args, grid: Grid) -> dict:
    return {"grid": grid.name, "name": part_grid(grid, args.epochs, "fp32").name, "epochs": args.epochs or grid.epochs,
            "full_epochs": args.epochs in (None, grid.epochs), "seeds": args.seeds, "data": args.data}


def print_table(result: dict) -> None:
    seeds = result["part"].get("seeds", 1)
    print(f"\n{result['gpu'] or 'cpu'}; grid {result['part']['grid']}, {result['part']['epochs']} epochs, "
          f"{'one seed' if seeds == 1 else f'{seeds} seeds at once'}\n")
    print("| path | precision | executor | wall (s) | runs finished | runs/s | train TFLOP | TFLOP/s | of peak |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for path in PATHS:
        r = result.get(path)
        if not r:
            continue
        ex = r["executor"]
        desc = (f"workers {ex['workers']} ({ex.get('worker_kind', 'process')} workers), max batch {ex['max_batch']}, "
                f"graphs {ex['cuda_graphs']}, "
                f"mixed bs {ex['mix_batch_sizes']}")
        if r.get("cut_off"):
            print(f"| {path} | {r['precision']} | {desc} | > {r['seconds_at_least']:.1f} (cut off) | "
                  f"{r['finished']}/{r['runs']} | - | - | - | - |")
            continue
        frac = "-" if r["flops_fraction"] is None else f"{100 * r['flops_fraction']:.1f} %"
        print(f"| {path} | {r['precision']} | {desc} | {r['seconds']:.1f} | {r['finished']}/{r['runs']} | "
              f"{r['runs_per_second']:.2f} | {r['train_flops'] / 1e12:.1f} | {r['flops_per_second'] / 1e12:.2f} | {frac} |")
    if result.get("accuracy_diff"):
        print("\n| task kind | tasks x robots | max abs diff (pts) | mean abs diff (pts) |")
        print("| --- | ---: | ---: | ---: |")
        for k, s in result["accuracy_diff"]["per_kind_and_size"].items():
            print(f"| {k} | {s['n']} | {s['max_abs']:.3g} | {s['mean_abs']:.3g} |")


def summarise(result: dict) -> None:
    """The top-level keys from the paths' figures (a cut-off baseline: lower bounds only)."""
    new, base = result.get("new"), result.get("baseline")
    cut = bool(base and base.get("cut_off"))
    seeds = result["part"].get("seeds", 1)  # run together: a seed's share of the wall time
    result["precision"] = new["precision"] if new else None
    result["seconds_per_seed"] = new["seconds"] / seeds if new else None
    result["baseline_seconds_per_seed"] = base["seconds"] / seeds if base and not cut else None
    result["flops_fraction"] = new["flops_fraction"] if new else None
    result["baseline_flops_fraction"] = base.get("flops_fraction") if base else None
    result["speedup"] = base["seconds"] / new["seconds"] if new and base and not cut else None
    if cut:
        result["baseline_seconds_per_seed_at_least"] = base["seconds_at_least"] / seeds
        result["speedup_at_least"] = base["seconds_at_least"] / new["seconds"] if new else None


def record_cut(args) -> int:
    """--cut-baseline: today's path, cut off on the card of --json's new-path run, merged into that JSON."""
    if args.json is None or not args.json.is_file():
        print("grid_gpu: --cut-baseline needs --json FILE, the new path's JSON of the same card", file=sys.stderr)
        return 2
    result = json.loads(args.json.read_text())
    if not result.get("new"):
        print(f"grid_gpu: {args.json}: no new-path run to set the cut-off path beside", file=sys.stderr)
        return 2
    try:
        base = cut_path(args.cut_baseline, result["new"]["runs"], args.json.with_suffix(""))
    except (OSError, KeyError, pd.errors.ParserError) as exc:
        print(f"grid_gpu: --cut-baseline {args.cut_baseline}: not a run-times CSV ({exc})", file=sys.stderr)
        return 2
    result["baseline"] = {**base, "executor": executor_opts("baseline", args)}
    summarise(result)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    print(f"\nwrote {args.json}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    ap.add_argument("--grid", default="full")
    ap.add_argument("--data", default=None, help="dataset folder (default: data/paper for the full grid, else generate)")
    ap.add_argument("--out", type=Path, default=Path("reports/perf"))
    ap.add_argument("--json", type=Path, default=None, help="default: OUT/grid_<grid>_<gpu|cpu>.json")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sv-grid-gpu"), help="stores (and generated data) here")
    ap.add_argument("--precision", choices=PRECISIONS, default="fp32", help="of the new path (today's: fp32)")
    ap.add_argument("--only", choices=["new", "baseline", "both"], default="both")
    ap.add_argument("--epochs", type=int, default=None, help="a part of the grid: every task this many epochs")
    ap.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 in one run (as sv-bench run --seeds): "
                    "seconds_per_seed is the wall time over N")
    ap.add_argument("--workers", type=int, default=1, help="new path: groups trained at once (processes)")
    ap.add_argument("--max-batch", type=int, default=None, help="new path: tasks per group (default: no cap)")
    ap.add_argument("--worker-kind", choices=WORKER_KINDS, default="process",
                    help="new path: the --workers groups train in processes or in threads of one process")
    ap.add_argument("--cpu-workers", type=int, default=4,
                    help="new path: processes for the reference fits beside the groups (0: ahead of them, as today)")
    ap.add_argument("--compiled", default="", metavar="PARTS",
                    help="new path: parts of SVNet steps under torch.compile (sv.train_batched: forward,optimiser)")
    ap.add_argument("--order", choices=ORDERS, default="largest",
                    help="new path: which ready group first (BatchedExecutor: the largest, or those others wait on)")
    ap.add_argument("--baseline-workers", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    ap.add_argument("--check", action="store_true", help="graphs vs eager on synthetic data, then ms per step")
    ap.add_argument("--no-speed", action="store_true", help="--check: compare only, no timed groups")
    ap.add_argument("--check-epochs", type=int, default=4, help="--check: epochs of each timed group")
    ap.add_argument("--cut-baseline", type=Path, default=None, metavar="CSV",
                    help="no training: record today's path as cut off by a time limit, from its store's run times "
                         "(python -m sv_bench.perf.run_times), into --json, which holds the new path's run")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds must be at least 1, got {args.seeds}")
    try:
        compile_parts(args.compiled)
    except ConfigError as exc:
        ap.error(f"--compiled: {exc}")
    if args.cut_baseline is not None:
        return record_cut(args)
    args.device = pick_device(args.device)
    if args.check:
        return check(args)
    grid = get(args.grid)
    if args.data is None and grid.name == "full":
        args.data = "data/paper"
    cuda = args.device.startswith("cuda")
    gpu = torch.cuda.get_device_name(args.device) if cuda else None
    out_json = args.json or args.out / f"grid_{grid.name}_{'gpu' if cuda else 'cpu'}.json"
    out_json.parent.mkdir(parents=True, exist_ok=True)
    stem = out_json.with_suffix("")
    part = part_of(args, grid)

    if args.data is None:  # generated once, before either path is timed (each finds it in its cache)
        from sv.datasets.generate import generate

        generate(grid.data, robots_dir=grid.robots_source(None), data_dir=args.work / "data",
                 device=args.device, progress=False)
    result = {}
    if args.only != "both" and out_json.exists():
        old = json.loads(out_json.read_text())
        if old.get("part") == part and old.get("gpu") == gpu:
            result = old  # the other path's figures, from an earlier call
        else:
            print(f"grid_gpu: {out_json} is of another part or card: replaced", file=sys.stderr)
    result.update(gpu=gpu, device=args.device, part=part, torch=torch.__version__)
    for path in PATHS:
        if args.only in (path, "both"):
            result[path] = run_path(path, grid, args, args.work, gpu, stem)
    summarise(result)
    new, base = result.get("new"), result.get("baseline")
    stores = [args.work / p / "mlflow.db" for p in PATHS]
    same_part = all((args.work / p / "part.json").exists() and json.loads((args.work / p / "part.json").read_text())
                    == part for p in PATHS)
    result["accuracy_diff"] = (accuracy_diff(*(f"sqlite:///{s}" for s in stores))
                               if new and base and same_part and all(s.exists() for s in stores) else None)
    out_json.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result)
    print(f"\nwrote {out_json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
