"""Training throughput: tasks per hour, one at a time (sv.train.train) vs batched (sv.train_batched).

    python -m sv_bench.perf.train_throughput --device cpu --tasks 1,4,16 --n-train 1000 --epochs 1
    python -m sv_bench.perf.train_throughput --device cuda --tasks 1,4,16,32 --n-train 100000 --n-eval 10000 --epochs 1
    python -m sv_bench.perf.train_throughput --device cuda --kind mt --robots 3 --sl 1 --tasks 1,4,8

The same tasks (``--kind baseline``: SVNets with seeds 0.. and targets cycling through
the robots; ``--kind mt``: MT-Nets of ``--robots`` robots and ``--sl``) are trained on a
synthetic dataset with the real column layout (``sv.datasets.synthetic``), batch
size by sv.train's rule (n // 100) unless ``--batch-size``. One-at-a-time: the first
``--seq-tasks`` tasks trained in turn; batched: T tasks in one ``train_batched`` call,
for each T of ``--tasks``. Each timing is the median of ``--repeats`` runs after one
untimed warm-up; every ratio is against the one-at-a-time rate measured in this run
on this device. ``max |dacc|`` is the largest difference in final accuracy (points)
between the batched and the one-at-a-time run of the same task (float-level, except
in chaotic settings such as batch 1 at lr 0.1, see tests/sv/test_train_batched.py).
Prints a Markdown table; ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.train import TrainConfig, pick_device, train
from sv.train_batched import train_batched

ROBOTS = ("kuka", "baxter", "sawyer", "wam")


def configs(args, n: int) -> list[TrainConfig]:
    common = dict(datasize=args.n_train, epochs=args.epochs, batch_size=args.batch_size, device=args.device)
    if args.kind == "mt":
        out = []
        for i in range(n):
            robots = tuple(ROBOTS[(i + j) % len(ROBOTS)] for j in range(args.robots))
            out.append(TrainConfig("mt", robots=robots, sl=args.sl, seed=i, **common))
        return out
    return [TrainConfig("baseline", target=ROBOTS[i % len(ROBOTS)], seed=i, **common) for i in range(n)]


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def timed(fn, device: str, repeats: int):
    fn()  # warm-up (kernels, allocator)
    times, out = [], None
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--kind", choices=["baseline", "mt"], default="baseline")
    ap.add_argument("--robots", type=int, default=2, help="MT-Net source robots (--kind mt)")
    ap.add_argument("--sl", type=int, default=1, help="MT-Net shared layers (--kind mt)")
    ap.add_argument("--tasks", default="1,4,16", help="batch sizes T (tasks trained together)")
    ap.add_argument("--seq-tasks", type=int, default=2, help="tasks timed one at a time for the baseline rate")
    ap.add_argument("--n-train", type=int, default=1000, help="training rows per task (datasize)")
    ap.add_argument("--n-eval", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=None, help="default: sv.train's rule max(1, n // 100)")
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    args.device = pick_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    ts = [int(t) for t in args.tasks.split(",")]

    with tempfile.TemporaryDirectory() as tmp:
        make_synthetic(Path(tmp), robots=ROBOTS, n_train=args.n_train, n_eval=args.n_eval, seed=0)
        ds = load(tmp)
        seq_cfgs = configs(args, args.seq_tasks)
        t_seq, seq_res = timed(lambda: [train(c, ds) for c in seq_cfgs], args.device, args.repeats)
        seq_rate = 3600 * len(seq_cfgs) / t_seq
        rows = [{"mode": "one at a time", "T": 1, "seconds": t_seq, "tasks_per_hour": seq_rate, "ratio": 1.0,
                 "max_dacc": 0.0, "peak_gpu_mib": None}]
        for T in ts:
            cfgs = configs(args, T)
            if args.device.startswith("cuda"):
                torch.cuda.reset_peak_memory_stats(args.device)
            t_b, res = timed(lambda: train_batched(cfgs, ds), args.device, args.repeats)
            dacc = max(abs(a - b) for r, s in zip(res, seq_res) for a, b in
                       zip(r.final_accuracy.values(), s.final_accuracy.values())) if res else 0.0
            peak = torch.cuda.max_memory_allocated(args.device) / 2**20 if args.device.startswith("cuda") else None
            rate = 3600 * T / t_b
            rows.append({"mode": "batched", "T": T, "seconds": t_b, "tasks_per_hour": rate, "ratio": rate / seq_rate,
                         "max_dacc": dacc, "peak_gpu_mib": peak, "failed": sum(not r.ok for r in res)})
    dev = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu"
    print(f"device {args.device} ({dev}), torch {torch.__version__}, {torch.get_num_threads()} CPU threads; "
          f"kind {args.kind}{f' ({args.robots} robots, SL {args.sl})' if args.kind == 'mt' else ''}, "
          f"n_train {args.n_train}, batch {args.batch_size or max(1, args.n_train // 100)}, "
          f"n_eval {args.n_eval}, epochs {args.epochs}, median of {args.repeats}\n")
    print("| mode | T | s per call | tasks/hour | vs one at a time | max dacc (pts) | peak GPU MiB |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        peak = "-" if r["peak_gpu_mib"] is None else f"{r['peak_gpu_mib']:.0f}"
        print(f"| {r['mode']} | {r['T']} | {r['seconds']:.2f} | {r['tasks_per_hour']:.0f} | {r['ratio']:.2f}x | "
              f"{r['max_dacc']:.2g} | {peak} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "device_name": dev, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
