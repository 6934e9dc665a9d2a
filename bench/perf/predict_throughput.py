"""Prediction throughput: SV predictions per second of a trained net vs computing the SVs with the engine.

    python -m sv_bench.perf.predict_throughput --device cpu --robots-dir ROBOTS --engine-pairs 100
    python -m sv_bench.perf.predict_throughput --device cuda --engine-json reports/perf/engine_h100.json

The net is a baseline SVNet (14-1024-512-256-1) of ``--robot`` trained by sv.train for
``--epochs`` epochs on the first ``--datasize`` rows of ``--data`` (default: the committed
paper dataset; the timing does not depend on the weights, the accuracy is printed so the
net is seen to be a working predictor). Inputs are the dataset's eval pairs, tiled to the
batch size. For every batch size B of ``--sizes`` the forward pass is timed under
``torch.inference_mode`` over enough calls to cover at least ``--min-rows`` rows (one
warm-up pass first), median of ``--repeats``:

* ``resident``: inputs already on the device, predictions left there (one sync at the end);
* ``from host`` (CUDA only): a numpy batch copied to the GPU and the predictions copied back, per call;
* ``resident, graph`` (CUDA, ``--graph``): the resident forward captured once as a CUDA graph and replayed
  (no per-layer launches from Python).

``--precisions fp32,tf32,bf16`` times each: ``fp32`` IEEE float32, ``tf32`` float32 tensors with TF32 tensor-core
matmuls (CUDA; CPU kernels ignore it), ``bf16`` a bfloat16 copy of the net fed bfloat16 inputs. Each precision's
eval accuracy is printed beside fp32's (the net is the same; only the arithmetic differs), so the speed-up is
seen with what it costs.

The engine rate is SV/s for the same robot at the dataset's h on the same device: measured
here (``--robots-dir``, with warp-lang; same method as ``python -m sv_bench.perf.engine_throughput``, on
``--engine-pairs`` Table I pairs) or read from a JSON file written by
``python -m sv_bench.perf.engine_throughput --json`` (``--engine-json``; then say where it was measured).
The last column is predictions/s divided by that rate.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from sv.datasets import load
from sv.datasets.generate import DataConfig
from sv.sweep import DEFAULT_ESTIMATOR
from sv.predict import PRECISIONS, at_precision
from sv.train import TrainConfig, pick_device, precision_mode, train



def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def time_calls(fn, calls: int, device: str, repeats: int) -> float:
    """Median seconds for ``calls`` calls of fn (after one untimed call)."""
    fn()
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def graphed(net, x_dev: torch.Tensor):
    """The forward on ``x_dev`` captured as a CUDA graph: a call replays it (same input buffer, same output)."""
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):  # warm-up off the default stream, as capture requires
        for _ in range(2):
            net(x_dev)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        net(x_dev)
    return graph.replay


def time_batch(net, host: np.ndarray, calls: int, device: str, repeats: int, dtype=torch.float32,
               graph: bool = False) -> list[dict]:
    """The timing rows of one batch size: ``resident``, and on CUDA ``from host`` (and ``resident, graph``).

    The device copy of the batch is local here, so it is freed on return, before the next
    (larger) batch is allocated, and no closure outlives the tensor it reads.
    """
    B = len(host)
    x_dev = torch.from_numpy(host).to(device, dtype)
    modes = [("resident", lambda: net(x_dev))]
    rows = []
    with torch.inference_mode():
        if device.startswith("cuda"):
            modes.append(("from host", lambda: net(torch.from_numpy(host).to(device, dtype)).float().cpu()))
            if graph:
                modes.append(("resident, graph", graphed(net, x_dev)))
        for mode, fn in modes:
            t = time_calls(fn, calls, device, repeats)
            rows.append({"B": B, "mode": mode, "calls": calls, "seconds": t, "per_s": B * calls / t,
                         "us_per_call": 1e6 * t / calls})
    return rows


def eval_accuracy(net, dtype, x: np.ndarray, y_litres: np.ndarray, scale: float, device: str) -> float:
    """Eval accuracy (percent, sv.train's definition) of ``net`` fed ``dtype`` inputs."""
    with torch.inference_mode():
        pred = net(torch.from_numpy(x).to(device, dtype)).float().cpu().numpy().astype(np.float64) * scale
    return float(100.0 * (1.0 - np.mean(np.abs(pred - y_litres) / y_litres)))


def engine_rate(args, robot: str, h: float, device: str, estimator: str) -> tuple[float | None, str]:
    """Engine SV/s for ``robot`` on ``device`` with the dataset's estimator: measured here or read from --engine-json."""
    if args.engine_json:
        rows = json.loads(Path(args.engine_json).read_text())
        kind = "cuda" if device.startswith("cuda") else "cpu"
        for r in rows:
            # rows written before engine_throughput had --estimator are of the count estimator
            if (r["robot"] == robot and r["device"].split(":")[0] == kind and abs(r["h"] - h) < 1e-12
                    and r.get("estimator", DEFAULT_ESTIMATOR) == estimator):
                return float(r["sv_per_s"]), f"{args.engine_json} ({r['pairs']} pairs)"
        return None, f"no {robot}/{kind}/h={h}/{estimator} row in {args.engine_json}"
    if not args.robots_dir:
        return None, "not measured (give --robots-dir or --engine-json)"
    from sv.robots.catalogue import resolve
    from sv.robots.limits import TABLE_I
    from sv.sweep import SweepConfig, SweptVolumeEngine, warp_runtime
    from sv.trajectories import sample_pairs

    wp = warp_runtime()
    engine = SweptVolumeEngine(resolve(robot, robots_dir=args.robots_dir),
                               SweepConfig(h=h, device=device, estimator=estimator))
    pairs = sample_pairs(args.engine_pairs, TABLE_I, seed=12345, split="train")
    engine.volumes(pairs[:4])  # compile + warm-up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        engine.volumes(pairs)
        if device.startswith("cuda"):
            wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return args.engine_pairs / statistics.median(times), f"measured in this run ({args.engine_pairs} pairs)"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--data", default="data/paper", help="dataset folder (default: the committed paper dataset)")
    ap.add_argument("--robot", default="kuka")
    ap.add_argument("--datasize", type=int, default=10_000, help="training rows for the net")
    ap.add_argument("--epochs", type=int, default=5, help="training epochs for the net")
    ap.add_argument("--sizes", default="1,10,100,1000,10000,100000,1000000", help="batch sizes B")
    ap.add_argument("--min-rows", type=int, default=1_000_000, help="rows predicted per timing, at least")
    ap.add_argument("--max-calls", type=int, default=2000, help="cap on calls per timing (small B)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--robots-dir", default=None, help="CAD robots, to time the engine here (needs warp-lang)")
    ap.add_argument("--engine-pairs", type=int, default=100)
    ap.add_argument("--engine-json", default=None, help="engine rates from sv_bench.perf.engine_throughput --json")
    ap.add_argument("--precisions", default="fp32", help=f"comma-separated, of {', '.join(PRECISIONS)}")
    ap.add_argument("--graph", action="store_true", help="CUDA: also time the resident forward as a CUDA graph")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    precisions = args.precisions.split(",")
    for p in precisions:
        if p not in PRECISIONS:
            ap.error(f"--precisions: {p!r} is not one of {', '.join(PRECISIONS)}")
    device = pick_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)

    ds = load(args.data)
    t0 = time.perf_counter()
    res = train(TrainConfig("baseline", target=args.robot, datasize=args.datasize, epochs=args.epochs, device=device), ds)
    train_s = time.perf_counter() - t0
    net = res.model.eval()
    x_eval = ds.inputs("eval", None).astype(np.float32)
    data_cfg = DataConfig.from_record(ds.meta["config"]) if "config" in ds.meta else None  # the engine that made it
    h = data_cfg.h if data_cfg else None
    estimator = data_cfg.estimator if data_cfg else DEFAULT_ESTIMATOR

    y_eval = ds.labels("eval", args.robot, None).astype(np.float64)
    rows, accuracy = [], {}
    for precision in precisions:
        model, dtype = at_precision(net, precision)
        with precision_mode(precision):
            accuracy[precision] = eval_accuracy(model, dtype, x_eval, y_eval, res.normaliser_litres, device)
            print(f"measured: eval accuracy at {precision}: {accuracy[precision]:.4f} %", file=sys.stderr, flush=True)
            for B in (int(s) for s in args.sizes.split(",")):
                host = np.resize(x_eval, (B, x_eval.shape[1]))  # the eval pairs, tiled
                calls = max(1, min(args.max_calls, -(-args.min_rows // B)))
                for r in time_batch(model, host, calls, device, args.repeats, dtype, args.graph):
                    rows.append({"precision": precision, **r})
                    # as it goes, so that a run cut off by its time limit still shows what it measured
                    print(f"measured: {precision} B={B} {r['mode']}: {r['per_s']:.4g}/s", file=sys.stderr, flush=True)

    rate, source = engine_rate(args, args.robot, h, device, estimator)
    dev = torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu"
    print(f"device {device} ({dev}), torch {torch.__version__}, {torch.get_num_threads()} CPU threads; "
          f"net: baseline {args.robot}, {args.datasize} rows x {args.epochs} epochs ({train_s:.1f} s), "
          f"eval accuracy {res.accuracy:.2f} %; median of {args.repeats}")
    print(f"engine ({args.robot}, h = {h}, {estimator} estimator, {device}): "
          + (f"{rate:.1f} SV/s, {source}" if rate else source) + "\n")
    for p in precisions:
        print(f"eval accuracy at {p}: {accuracy[p]:.4f} % ({accuracy[p] - accuracy[precisions[0]]:+.4f} points "
              f"against {precisions[0]})")
    print("\n| precision | batch B | mode | calls timed | predictions/s | us per call | x engine |")
    print("| --- | ---: | --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        r["x_engine"] = r["per_s"] / rate if rate else None
        ratio = "-" if rate is None else f"{r['x_engine']:.3g}"
        print(f"| {r['precision']} | {r['B']} | {r['mode']} | {r['calls']} | {r['per_s']:.4g} | {r['us_per_call']:.4g} "
              f"| {ratio} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "device_name": dev, "accuracy": res.accuracy,
                                               "train_s": train_s, "engine_sv_per_s": rate, "engine_source": source,
                                               "engine_estimator": estimator, "accuracy_by_precision": accuracy,
                                               "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
