"""bench/perf/predict_throughput.py's precision modes (the timing itself is a benchmark, not a test)."""

import importlib

import numpy as np
import torch

from sv.models import SVNet


def _module():
    return importlib.import_module("sv_bench.perf.predict_throughput")


def test_eval_accuracy_is_sv_trains_definition_and_sees_the_precision():
    m = _module()
    torch.manual_seed(0)
    net = SVNet().eval()
    x = np.random.default_rng(0).uniform(-2, 2, (256, 14)).astype(np.float32)
    with torch.inference_mode():
        pred = net(torch.from_numpy(x)).numpy().astype(np.float64)
    scale = 300.0
    y = np.abs(pred) * scale + 50.0  # labels in litres, away from zero
    want = 100 * (1 - np.mean(np.abs(pred * scale - y) / y))
    assert abs(m.eval_accuracy(net, torch.float32, x, y, scale, "cpu") - want) < 1e-4
    bf16, dtype = m.at_precision(net, "bf16")
    got = m.eval_accuracy(bf16, dtype, x, y, scale, "cpu")
    assert got != want and abs(got - want) < 5.0  # rounded arithmetic, the same predictor


def test_engine_rate_reads_the_row_of_the_datasets_estimator(tmp_path):
    import json
    from types import SimpleNamespace

    m = _module()
    rows = [{"robot": "kuka", "device": "cuda:0", "h": 0.02, "sv_per_s": 100.0, "pairs": 5},  # before --estimator: count
            {"robot": "kuka", "device": "cuda:0", "h": 0.02, "estimator": "fraction", "sv_per_s": 40.0, "pairs": 5},
            {"robot": "kuka", "device": "cpu", "h": 0.02, "estimator": "fraction", "sv_per_s": 2.0, "pairs": 5}]
    f = tmp_path / "engine.json"
    f.write_text(json.dumps(rows))
    args = SimpleNamespace(engine_json=str(f))
    assert m.engine_rate(args, "kuka", 0.02, "cuda", "count")[0] == 100.0
    assert m.engine_rate(args, "kuka", 0.02, "cuda:1", "fraction")[0] == 40.0
    assert m.engine_rate(args, "kuka", 0.02, "cpu", "fraction")[0] == 2.0
    rate, why = m.engine_rate(args, "kuka", 0.02, "cpu", "count")
    assert rate is None and "kuka/cpu/h=0.02/count" in why
