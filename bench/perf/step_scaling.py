"""Where a batched training step's time goes: seconds per step against T (tasks stacked), and its kernels.

    python -m sv_bench.perf.step_scaling --device cuda --tasks 12,24,48,96 --precision tf32 --json OUT.json
    python -m sv_bench.perf.step_scaling --device cpu --tasks 2,4 --n-train 2000 --n-eval 200 --epochs 3

For each T, T full-size SVNets (the shape of the grid's baselines and transfers; seeds 0.., targets cycling
through the arms) train together in one ``sv.train_batched.train_batched`` call on a synthetic dataset with the
real column layout. The time of an epoch is taken between the first task's ``on_epoch`` calls, so epoch 1 (graph
capture, allocator warm-up) is left out; an epoch holds ``steps`` optimiser steps and one evaluation. If the time per
step grows in proportion to T the step is bound by arithmetic or memory traffic, if it stays flat by launches and the
host. Achieved FLOP/s count the layer shapes (``sv_bench.perf.grid_gpu.run_flops``: training and evaluation) and
are a fraction of the card's peak at the precision (``peak_flops``). ``--ab-deterministic`` repeats the largest T
with PyTorch's deterministic-kernel flag off, the same run's A/B of what determinism costs (the grid keeps it on).
``--ab-compile 'optimiser;forward;forward,optimiser'`` repeats the largest T with each ``compiled`` value of
``sv.train_batched`` (parts of the step under torch.compile) and gives the speedup and the largest difference in
final accuracy (points, mean over robots) against the uncompiled step of the same run (only CUDA with graphs
compiles: on the CPU every arm is the uncompiled step).
``--profile`` records a 2-epoch call of the largest T under ``torch.profiler`` (CUDA graphs off, so each kernel
is seen) and writes the kernels by total device time per optimiser step (evaluation included).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path

import torch

import sv.train_batched as tb
from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError
from sv.train import TrainConfig, pick_device

from .grid_gpu import peak_flops, run_flops

ROBOTS = ("kuka", "baxter", "sawyer", "wam")


def configs(n: int, args) -> list[TrainConfig]:
    return [TrainConfig("baseline", target=ROBOTS[i % len(ROBOTS)], seed=i, datasize=args.n_train, epochs=args.epochs,
                        device=args.device, precision=args.precision, protocol=args.protocol) for i in range(n)]


def epoch_times(cfgs, ds, cuda_graphs=None, compiled=None) -> tuple[list[float], list[float]]:
    """Wall seconds of each epoch after the first (the first task's on_epoch marks the ends), and each task's
    final accuracy (mean over its robots)."""
    marks = []

    def on_epoch(i, epoch, metrics):
        if i == 0:
            marks.append(time.perf_counter())

    results = tb.train_batched(cfgs, ds, on_epoch=on_epoch, cuda_graphs=cuda_graphs, compiled=compiled)
    if not all(r.ok for r in results):
        raise SystemExit(f"a task failed: {next(r.reason for r in results if not r.ok)}")
    finals = [sum(r.final_accuracy.values()) / len(r.final_accuracy) for r in results]
    return [b - a for a, b in zip(marks, marks[1:])], finals


def row(T: int, args, ds, gpu: str | None, **kw) -> dict:
    cfg = configs(1, args)[0].resolve(ds, None)
    steps = tb.steps_per_epoch(cfg)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(args.device)
    times, finals = epoch_times(configs(T, args), ds, **kw)
    per_epoch = sorted(times)[len(times) // 2]  # the median epoch after the first
    train, ev = run_flops("baseline", 1, None, tb.rows(cfg), 1, args.n_eval)
    peak = peak_flops(gpu, args.precision)
    flops = T * (train + ev) / per_epoch
    return {"T": T, "steps_per_epoch": steps, "batch": cfg.batch_size, "epochs_timed": len(times),
            "seconds_per_epoch": per_epoch, "ms_per_step": 1e3 * per_epoch / steps,
            "ms_per_step_per_task": 1e3 * per_epoch / steps / T, "flops_per_second": flops,
            "flops_fraction": flops / peak if peak else None,
            "peak_gpu_mib": torch.cuda.max_memory_allocated(args.device) / 2**20
            if args.device.startswith("cuda") else None, "final_accuracy": finals}


def profile(T: int, args, ds) -> list[dict]:
    """Kernels of a 2-epoch eager call by total device time (CPU: operators by CPU time), per optimiser step."""
    from torch.profiler import ProfilerActivity, profile as torch_profile

    cfgs = [TrainConfig(**{**c.__dict__, "epochs": 2}) for c in configs(T, args)]
    cuda = args.device.startswith("cuda")
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    steps = tb.steps_per_epoch(cfgs[0].resolve(ds, None))
    with torch_profile(activities=acts) as prof:
        epoch_times(cfgs, ds, cuda_graphs=False)
    out = []
    for e in prof.key_averages():
        t = e.device_time_total if cuda else e.self_cpu_time_total
        if t > 0 and (not cuda or e.device_type.name == "CUDA"):
            out.append({"name": e.key[:120], "calls_per_step": e.count / (2 * steps), "us_per_step": t / (2 * steps)})
    return sorted(out, key=lambda r: -r["us_per_step"])[:args.top]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu")
    ap.add_argument("--tasks", default="12,24,48,96", help="T values (tasks trained together)")
    ap.add_argument("--n-train", type=int, default=100_000)
    ap.add_argument("--n-eval", type=int, default=10_000)
    ap.add_argument("--epochs", type=int, default=4, help="epochs per call (the first is not timed)")
    ap.add_argument("--precision", default="tf32", choices=["fp32", "tf32", "bf16"])
    ap.add_argument("--protocol", default="paper", choices=["paper", "modern"])
    ap.add_argument("--ab-deterministic", action="store_true")
    ap.add_argument("--ab-compile", default="", metavar="ARMS",
                    help="arms, ';'-separated, each a `compiled` value of sv.train_batched (e.g. "
                         "'optimiser;forward;forward,optimiser'): the largest T again with each, compared")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--top", type=int, default=25, help="kernels listed by --profile")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.epochs < 2:
        ap.error(f"--epochs must be >= 2 (the first is not timed), got {args.epochs}")
    try:
        arms = [(arm, tb.compile_parts(arm)) for arm in filter(None, args.ab_compile.split(";"))]
    except ConfigError as exc:
        ap.error(f"--ab-compile: {exc}")
    args.device = pick_device(args.device)
    ts = [int(t) for t in args.tasks.split(",")]
    gpu = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else None
    out = {"gpu": gpu, "device": args.device, "torch": torch.__version__, "args": vars(args), "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        make_synthetic(Path(tmp), robots=ROBOTS, n_train=args.n_train, n_eval=args.n_eval, seed=0)
        ds = load(tmp)
        for T in ts:
            out["rows"].append(r := row(T, args, ds, gpu))
            print(json.dumps({k: v for k, v in r.items() if k != "final_accuracy"}), flush=True)
        if args.ab_deterministic:
            real = tb.deterministic_kernels
            tb.deterministic_kernels = contextlib.nullcontext  # this process only: the A/B's other arm
            try:
                out["nondeterministic"] = row(ts[-1], args, ds, gpu)
            finally:
                tb.deterministic_kernels = real
            print("nondeterministic", json.dumps({k: v for k, v in out["nondeterministic"].items()
                                                  if k != "final_accuracy"}), flush=True)
        out["compiled"] = {}
        for arm, parts in arms:
            t0 = time.perf_counter()
            try:
                ab = row(ts[-1], args, ds, gpu, compiled=parts)
                base = out["rows"][-1]
                ab["speedup_vs_eager"] = base["seconds_per_epoch"] / ab["seconds_per_epoch"]
                ab["max_abs_diff_final_accuracy"] = max(abs(a - b) for a, b in zip(ab["final_accuracy"],
                                                                                   base["final_accuracy"]))
            except Exception as exc:  # e.g. no compiler for torch.compile on this machine: say so, keep the rest
                ab = {"error": f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0][:300]}"}
            ab["call_seconds"] = time.perf_counter() - t0  # compiling included
            out["compiled"][arm] = ab
            print("compiled", arm, json.dumps({k: v for k, v in ab.items() if k != "final_accuracy"}), flush=True)
        if args.profile:
            out["profile"] = profile(ts[-1], args, ds)
            for k in out["profile"]:
                print(f"{k['us_per_step']:10.1f} us/step {k['calls_per_step']:6.1f} calls/step  {k['name']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
