"""The fast paths of sv.train_batched: mixed batch sizes in one group, the CUDA-graph step, precision.

Same style as tests/sv/test_train_batched.py: every batched task must give sv.train.train's numbers.
The CUDA-graph path is exercised on the CPU with a stand-in for the graph (``_capture`` replaced by
one that replays the step eagerly), which runs the graph path's own code (the same ``_step``, the
warm-up, the static buffers, gradients zeroed in place, a capture again after tasks retire); the
tests marked ``cuda`` compare the real graphs with the eager path on a GPU.
"""

import numpy as np
import pytest
import torch

import sv.train_batched as tb
from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError
from sv.models import MTNet
from sv.train import TrainConfig, precision_mode, train
from sv.train_batched import group_configs, group_key, train_batched

from .test_train_batched import RTOL, assert_same

CPU = {"epochs": 3, "device": "cpu"}
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds400")
    make_synthetic(folder, n_train=400, n_eval=50, seed=0)
    return load(folder)


@pytest.fixture(scope="module")
def mt_source():
    torch.manual_seed(11)
    return MTNet(("kuka", "wam"), 2)


def _mixed_svnets(**opts):
    """SVNet configs of 10 steps per epoch at batch sizes 4, 40 and 20 (one with a ragged last batch)."""
    opts = {**CPU, **opts}
    return [TrainConfig("baseline", target="kuka", seed=1, datasize=40, batch_size=4, **opts),
            TrainConfig("baseline", target="wam", seed=2, datasize=400, batch_size=40, **opts),
            TrainConfig("transfer", target="baxter", hl=2, seed=3, datasize=200, batch_size=20, **opts),
            TrainConfig("baseline", target="sawyer", seed=4, datasize=38, batch_size=4, **opts)]  # last batch: 2 rows


def _mixed_mts(**opts):
    """MT-Nets of 10 steps per epoch at batch sizes 4 and 40. Seeds where training is not chaotic: with
    some (e.g. 2), 3 epochs at batch 40 blow bmm-vs-addmm rounding up to percents even one at a time."""
    opts = {**CPU, **opts}
    return [TrainConfig("mt", robots=("kuka", "wam", "sawyer"), sl=2, seed=0, datasize=40, batch_size=4, **opts),
            TrainConfig("mt", robots=("baxter", "kuka", "wam"), sl=2, seed=0, datasize=400, batch_size=40, **opts),
            TrainConfig("mt", robots=("wam", "baxter", "sawyer"), sl=2, seed=3, datasize=400, batch_size=40,
                        **{**opts, "epochs": 2})]  # retires after epoch 2


def test_mixed_batch_sizes_match_one_at_a_time(ds, mt_source):
    cfgs = _mixed_svnets()
    sources = [None, None, mt_source, None]
    assert len({group_key(c) for c in cfgs}) == 1 and len({group_key(c, mix_batch_sizes=False) for c in cfgs}) == 3
    got = train_batched(cfgs, ds, sources)
    for cfg, src, res in zip(cfgs, sources, got):
        assert res.config.batch_size == cfg.batch_size
        assert_same(train(cfg, ds, src), res)


def test_mixed_batch_sizes_mt_nets_match_one_at_a_time(ds):
    cfgs = _mixed_mts()
    got = train_batched(cfgs, ds)
    for cfg, res in zip(cfgs, got):
        assert_same(train(cfg, ds), res)
    assert got[2].epochs == [1, 2] and got[0].epochs == [1, 2, 3]


def test_grouping_with_and_without_mixed_batch_sizes(ds):
    cfgs = [TrainConfig("baseline", target="kuka", datasize=400, device="cpu"),  # bs 4, 100 steps
            TrainConfig("baseline", target="wam", datasize=100, device="cpu"),  # bs 1, 100 steps
            TrainConfig("baseline", target="kuka", datasize=400, batch_size=40, device="cpu"),  # 10 steps
            TrainConfig("baseline", target="kuka", datasize=100, precision="tf32", device="cpu"),  # other precision
            TrainConfig("mt", robots=("kuka", "wam"), sl=1, datasize=400, device="cpu"),
            TrainConfig("mt", robots=("sawyer", "wam"), sl=1, datasize=100, device="cpu"),
            TrainConfig("mt", robots=("sawyer", "wam"), sl=1, datasize=100, gradnorm_lr=0.01, device="cpu")]
    assert group_configs(cfgs, ds) == [[0, 1], [2], [3], [4, 5], [6]]
    assert group_configs(cfgs, ds, mix_batch_sizes=False) == [[0], [1], [2], [3], [4], [5], [6]]
    with pytest.raises(ConfigError, match="share shape"):
        train_batched(cfgs[1:3], ds)


def _fake_graphs(monkeypatch):
    """Run the CUDA-graph path on the CPU: ``_capture`` runs the warm-up, then returns a stand-in whose
    ``replay`` runs the step eagerly and checks that the tensors a real graph would have baked in
    (weights, gradients, optimiser state, batch buffers) are the same ones at every replay."""
    captures = []

    def static_ids(step):
        objs = step.args  # functools.partial(_step, stack, batch, x, y, opt)
        stack = next(o for o in objs if isinstance(o, tb._Stack))
        opt = next(o for o in objs if isinstance(o, tb._Optimiser))
        batch = next(o for o in objs if isinstance(o, tb._Batch))
        tensors = [*stack.params, *(p.grad for p in stack.params), *opt.accum, *opt.neg_lr,
                   batch.perm, batch.step, batch.loss_sum]
        return [t.data_ptr() for t in tensors]

    class Graph:
        def __init__(self, step):
            self.step, self.ids = step, static_ids(step)

        def replay(self):
            self.step()
            assert static_ids(self.step) == self.ids, "a tensor the graph reads or writes was replaced"

    def capture(step, warmup, device):
        for _ in range(warmup):
            step()
        captures.append(Graph(step))
        return captures[-1]

    monkeypatch.setattr(tb, "_use_graphs", lambda flag, device: flag is not False)
    monkeypatch.setattr(tb, "_capture", capture)
    return captures


@pytest.mark.parametrize("kind", ["svnet", "mt"])
def test_graph_path_gives_the_eager_numbers(ds, mt_source, monkeypatch, kind):
    """The graph path's code (warm-up, replays, in-place gradients, capture again after a task retires)
    on the CPU: bitwise the eager path's curves, and sv.train's within tolerance."""
    if kind == "svnet":
        cfgs, sources = _mixed_svnets(), [None, None, mt_source, None]
        cfgs[1] = TrainConfig("baseline", target="wam", seed=2, datasize=400, batch_size=40, epochs=2, device="cpu")
    else:
        cfgs, sources = _mixed_mts(), None
    eager = train_batched(cfgs, ds, sources, cuda_graphs=False)
    captures = _fake_graphs(monkeypatch)
    graphed = train_batched(cfgs, ds, sources, cuda_graphs=True)
    assert len(captures) == 2  # once, and again after the 2-epoch task retired
    for e, g in zip(eager, graphed):
        assert g.curves == e.curves and g.status == e.status
    for cfg, src, res in zip(cfgs, sources or [None] * len(cfgs), graphed):
        assert_same(train(cfg, ds, src), res)


def test_graph_path_with_fewer_steps_than_the_warm_up_stays_eager(ds, monkeypatch):
    captures = _fake_graphs(monkeypatch)
    cfg = TrainConfig("baseline", target="kuka", datasize=40, batch_size=20, epochs=2, device="cpu")  # 2 steps
    res = train_batched([cfg], ds, cuda_graphs=True)[0]
    assert captures == []
    assert_same(train(cfg, ds), res)


def test_cuda_graphs_option_and_its_default():
    use = tb._use_graphs
    assert use(None, "cuda") and use(True, "cuda:0") and not use(False, "cuda")
    assert not use(None, "cpu") and not use(True, "cpu")  # never on the CPU
    with tb.batched_options(cuda_graphs=False):  # for calls that cannot pass it (sv.runs.run_tasks_batched)
        assert not use(None, "cuda") and use(True, "cuda")
    assert use(None, "cuda")


def test_precision_option(ds):
    with pytest.raises(ConfigError, match="precision must be one of fp32, tf32, bf16, got precision='fp16'"):
        TrainConfig("baseline", target="kuka", precision="fp16")
    cfg = TrainConfig("baseline", target="kuka", datasize=40, batch_size=4, epochs=2, device="cpu")
    tf32 = TrainConfig("baseline", target="kuka", datasize=40, batch_size=4, epochs=2, device="cpu", precision="tf32")
    assert cfg.resolve(ds).params()["precision"] == "fp32" and tf32.resolve(ds).params()["precision"] == "tf32"
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    with precision_mode("tf32"):
        assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    with precision_mode("fp32"):
        assert not torch.backends.cuda.matmul.allow_tf32
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == before
    # On the CPU TF32 changes nothing.
    assert train(tf32, ds).curves == train(cfg, ds).curves
    assert train_batched([tf32], ds)[0].curves == train_batched([cfg], ds)[0].curves


def test_task_keys_carry_a_precision_other_than_fp32():
    from sv_bench.tasks import Task, baseline_task, data_task, mt_task, transfer_task

    from sv.datasets.generate import DataConfig

    data = data_task(DataConfig(robots=("kuka", "baxter", "wam"), n_train=1000, n_eval=10), "0123456789")
    base = baseline_task("kuka", 100, epochs=10, seed=0, data=data)
    assert base.key == "baseline/tgt=kuka/n=100/ep=10/seed=0/data=0123456789"  # unchanged by default
    fast = baseline_task("kuka", 100, epochs=10, seed=0, data=data, batch_size=4, precision="tf32")
    assert fast.key == "baseline/tgt=kuka/n=100/ep=10/bs=4/prec=tf32/seed=0/data=0123456789"
    assert fast.train_config("cpu").precision == "tf32" and base.train_config("cpu").precision == "fp32"
    mt = mt_task(("kuka", "wam"), 1, 1000, epochs=10, seed=0, data=data, precision="tf32")
    tr = transfer_task(mt, 1, "baxter", 100, data=data)
    assert tr.precision == "tf32" and tr.needs == (data.key, mt.key) and "/prec=tf32/" in tr.key
    assert tr.train_config().precision == "tf32"
    with pytest.raises(ConfigError, match="precision"):
        Task("baseline", target="kuka", datasize=10, epochs=4, precision="fp16")


def test_batched_executor_mixes_batch_sizes_unless_told_not_to():
    from sv_bench.executors.batched import BatchedExecutor
    from sv_bench.tasks import baseline_task, data_task

    from sv.datasets.generate import DataConfig

    data = data_task(DataConfig(robots=("kuka", "wam", "sawyer"), n_train=50, n_eval=10), "abc")
    tasks = [baseline_task("kuka", 50, epochs=4, seed=0, data=data, batch_size=5),  # 10 steps
             baseline_task("wam", 20, epochs=4, seed=0, data=data, batch_size=2),  # 10 steps
             baseline_task("sawyer", 20, epochs=4, seed=0, data=data, batch_size=2)]
    assert BatchedExecutor(max_batch=None)._next_group(tasks, "cpu") == tasks
    assert BatchedExecutor(mix_batch_sizes=False)._next_group(tasks, "cpu") == tasks[1:]


def test_batched_executor_starts_first_the_group_others_wait_on():
    from sv_bench.executors.base import Ledger
    from sv_bench.executors.batched import BatchedExecutor
    from sv_bench.tasks import baseline_task, data_task, mt_task, transfer_task

    from sv.datasets.generate import DataConfig

    data = data_task(DataConfig(robots=("kuka", "wam", "sawyer"), n_train=50, n_eval=10), "abc")
    baselines = [baseline_task(r, 50, epochs=4, seed=0, data=data) for r in ("kuka", "wam", "sawyer")]
    mt = mt_task(("kuka", "wam"), 1, 50, epochs=4, seed=0, data=data)
    transfer = transfer_task(mt, 1, "sawyer", 50, data=data)
    waiting = Ledger([data, *baselines, mt, transfer], None).waiting
    assert waiting[mt.key] == 1 and waiting[data.key] == 5
    ready = [*baselines, mt]  # three baselines in one group, one MT-Net that the transfer waits on
    assert BatchedExecutor(max_batch=None, order="unblocking")._next_group(ready, "cpu", waiting) == [mt]
    assert BatchedExecutor(max_batch=None)._next_group(ready, "cpu", waiting) == baselines  # largest first
    assert BatchedExecutor(max_batch=None, order="unblocking")._next_group(baselines, "cpu", waiting) == baselines
    with pytest.raises(ConfigError, match="order must be one of"):
        BatchedExecutor(order="fifo")


# ---------------------------------------------------------------- on a GPU
@cuda
@pytest.mark.parametrize("kind", ["svnet", "mt"])
def test_cuda_graphs_match_eager_on_cuda(tmp_path_factory, monkeypatch, kind):
    """Real CUDA graphs: the curves of the eager CUDA path (SVNets: the same kernels, so all but bitwise;
    MT-Nets: GradNorm's Adam is torch's capturable one under graphs) and of sv.train.train on CUDA;
    one capture, then one more after a task retired."""
    folder = tmp_path_factory.mktemp("ds_cuda")
    make_synthetic(folder, n_train=400, n_eval=50, seed=0)
    data = load(folder)
    opts = {"device": "cuda"}
    if kind == "svnet":
        torch.manual_seed(11)
        cfgs, sources = _mixed_svnets(**opts), [None, None, MTNet(("kuka", "wam"), 2), None]
        cfgs[1] = TrainConfig("baseline", target="wam", seed=2, datasize=400, batch_size=40, epochs=2, device="cuda")
    else:
        cfgs, sources = _mixed_mts(**opts), [None] * 3
    calls = []
    real = tb._capture
    monkeypatch.setattr(tb, "_capture", lambda *args: calls.append(1) or real(*args))
    graphed = train_batched(cfgs, data, sources, cuda_graphs=True)
    assert len(calls) == 2
    eager = train_batched(cfgs, data, sources, cuda_graphs=False)
    for cfg, src, g, e in zip(cfgs, sources, graphed, eager):
        assert g.status == e.status == "finished" and g.epochs == e.epochs
        for key, values in e.curves.items():
            np.testing.assert_allclose(g.curves[key], values, rtol=RTOL, err_msg=key)
        assert_same(train(cfg, data, src), g, rtol=1e-3)  # one at a time on CUDA: other kernels, other rounding


@cuda
def test_tf32_on_cuda_is_close_to_fp32(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds_tf32")
    make_synthetic(folder, n_train=400, n_eval=50, seed=0)
    data = load(folder)
    fp32 = _mixed_mts(device="cuda")
    tf32 = _mixed_mts(device="cuda", precision="tf32")
    a, b = train_batched(fp32, data), train_batched(tf32, data)
    for x, y in zip(a, b):
        assert y.ok and y.config.precision == "tf32"
        for robot, acc in x.final_accuracy.items():
            assert abs(y.final_accuracy[robot] - acc) < 2.0, robot  # points of accuracy
    assert not torch.backends.cuda.matmul.allow_tf32  # restored


def test_grid_benchmark_counts_flops_and_keeps_keys():
    """bench/perf/grid_gpu.py: FLOPs from the layer shapes, the peaks table, and a grid at a precision
    (fp32: the registered grid's keys; tf32: /prec=tf32 on every training task, dependencies intact)."""
    from sv_bench.grids import get
    from sv_bench.perf import grid_gpu
    from sv_bench.tasks import check_graph

    svnet = 14 * 1024 + 1024 * 512 + 512 * 256 + 256
    assert grid_gpu.forward_macs("baseline") == grid_gpu.forward_macs("transfer") == svnet
    assert grid_gpu.forward_macs("mt", 2, 1) == 14 * 1024 + 2 * (svnet - 14 * 1024)
    assert grid_gpu.forward_macs("mt", 3, 3) == svnet - 256 + 3 * 256
    assert grid_gpu.run_flops("baseline", 1, None, 100, 2, 10) == (6.0 * svnet * 200, 2.0 * svnet * 20)
    assert grid_gpu.peak_flops("NVIDIA H100 80GB HBM3", "fp32") == 67e12
    assert grid_gpu.peak_flops("NVIDIA H200", "tf32") == 494.5e12
    assert grid_gpu.peak_flops("NVIDIA H100 PCIe", "tf32") == 378e12 and grid_gpu.peak_flops(None, "fp32") is None
    full = get("full")
    keys = [t.key for t in full.stage1(1, "0123456789")]
    assert [t.key for t in grid_gpu.part_grid(full, None, "fp32").stage1(1, "0123456789")] == keys
    tf32 = grid_gpu.part_grid(full, 10, "tf32")
    assert tf32.name == "full-ep10" and tf32.epochs == 10
    tasks = [*tf32.stage1(1, "0123456789"), *tf32.stage2({2: (1, 1), 3: (1, 1)}, 1, "0123456789")]
    check_graph(tasks)
    trained = [t for t in tasks if t.kind in ("baseline", "mt", "transfer")]
    assert len(trained) == 12 + 30 + 96 + 32
    assert all("/prec=tf32/" in t.key and "/ep=10/" in t.key for t in trained)
    assert all(t.train_config().precision == "tf32" for t in trained)
