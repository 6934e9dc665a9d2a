"""Batched multi-model training (sv.batched) gives sv.train.train's numbers, task by task."""

from pathlib import Path

import numpy as np
import pytest
import torch

from sv_bench.executors.batched import BatchedExecutor

from sv.train_batched import group_configs, train_batched, train_many

from sv.runs import run_tasks_batched
from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError
from sv.models import MTNet, SVNet
from sv.tracking import Tracker
from sv.train import TrainConfig, train
from sv.runs import run_task

FAST = dict(epochs=3, batch_size=20, device="cpu")  # 10 steps per epoch on 200 rows
RTOL = 1e-4  # bmm vs addmm kernels: not bitwise, but float-close after 3 epochs


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds")
    make_synthetic(folder, n_train=200, n_eval=50, seed=0)
    return load(folder)


@pytest.fixture(scope="module")
def mt_source():
    torch.manual_seed(11)
    return MTNet(("kuka", "wam"), 2)


def assert_same(ref, got, rtol=RTOL, atol=1e-5, x=None, curve_atol=0.0):
    """Same results; the nets' weights, or (``x`` given) their predictions on ``x``. ``curve_atol``: for curves
    that shrink towards 0 (a relative-error train loss), where a relative tolerance alone is too strict."""
    assert got.status == ref.status and got.failure_reason == ref.failure_reason
    assert got.config == ref.config and got.epochs == ref.epochs
    assert set(got.curves) == set(ref.curves)
    for key, values in ref.curves.items():
        np.testing.assert_allclose(got.curves[key], values, rtol=rtol, atol=curve_atol, err_msg=key)
    assert set(got.final_accuracy) == set(ref.final_accuracy)
    for robot, acc in ref.final_accuracy.items():
        assert got.final_accuracy[robot] == pytest.approx(acc, rel=rtol)
    assert set(got.fits) == set(ref.fits)
    for robot, fit in ref.fits.items():
        assert got.fits[robot].ok == fit.ok
    assert got.best_epoch == ref.best_epoch
    assert (got.normaliser_robot, got.normaliser_litres) == (ref.normaliser_robot, ref.normaliser_litres)
    assert type(got.model) is type(ref.model)
    a, b = ref.model.state_dict(), got.model.state_dict()
    assert a.keys() == b.keys()
    if x is not None:
        with torch.no_grad():
            torch.testing.assert_close(got.model(x), ref.model(x), rtol=rtol, atol=atol)
        return
    for key in a:
        torch.testing.assert_close(b[key], a[key], rtol=rtol, atol=atol)


def test_baselines_and_transfer_match_one_at_a_time(ds, mt_source):
    cfgs = [TrainConfig("baseline", target="kuka", seed=1, **FAST),
            TrainConfig("baseline", target="wam", seed=2, **FAST),
            TrainConfig("transfer", target="baxter", hl=2, seed=3, **FAST),
            # another data size with the same batch size and steps per epoch: a ragged last batch
            TrainConfig("baseline", target="sawyer", seed=4, datasize=190, **FAST)]
    sources = [None, None, mt_source, None]
    seen = []
    got = train_batched(cfgs, ds, sources, on_epoch=lambda i, epoch, m: seen.append((i, epoch, set(m))))
    for cfg, src, res in zip(cfgs, sources, got):
        assert_same(train(cfg, ds, src), res)
        assert isinstance(res.model, SVNet)
    assert sorted((i, e) for i, e, _ in seen) == [(i, e) for i in range(4) for e in (1, 2, 3)]
    # The transferred layer was copied from the source, then trained (not frozen).
    assert not torch.equal(got[2].model.hidden[1].weight, mt_source.shared[1].weight)


def test_fused_cpu_adagrad_takes_each_tasks_own_lr(ds, monkeypatch):
    """On a CPU SVNets step with torch's fused Adagrad (one lr per call), applied to runs of tasks that share an
    lr: lrs 0.1, 0.05, 0.05, 0.1 still give each task the numbers of its own net, trained alone."""
    import sv.train_batched as tb

    calls = []
    real = torch._fused_adagrad_
    monkeypatch.setattr(torch, "_fused_adagrad_", lambda *a, **k: (calls.append(k["lr"]), real(*a, **k))[1])
    cfgs = [TrainConfig("baseline", target=r, seed=i, lr=lr, **FAST)
            for i, (r, lr) in enumerate([("kuka", 0.1), ("wam", 0.05), ("sawyer", 0.05), ("baxter", 0.1)])]
    got = tb.train_batched(cfgs, ds)
    assert calls[:3] == [0.1, 0.05, 0.1]  # one call per run of equal lrs, every step
    calls.clear()
    for cfg, res in zip(cfgs, got):
        assert_same(train(cfg, ds), res)
    assert calls and set(calls) <= {0.1, 0.05}  # sv.train's optimiser is the fused one too
    monkeypatch.setattr(tb, "fused_adagrad", lambda device, kind: False)  # the unfused update: other numbers
    other = tb.train_batched(cfgs[:1], ds)[0]
    assert other.curves["train_loss"] != got[0].curves["train_loss"]


def test_adagrad_one_tensor_at_a_time_is_the_foreach_update(ds, monkeypatch):
    """The update that compile_optimiser compiles (per tensor, -lr broadcast per task) gives, run eagerly, the
    foreach update's numbers to the bit: on random stacked tensors, and through a whole batched training."""
    import sv.train_batched as tb

    gen = torch.Generator().manual_seed(0)
    shapes = [(4, 14, 32), (4, 1, 32), (4, 32, 1), (4, 1, 1)]
    lrs = torch.tensor([0.1, 0.05, 0.05, 0.2])
    p1 = [torch.randn(s, generator=gen) for s in shapes]
    g = [torch.randn(s, generator=gen) for s in shapes]
    a1 = [torch.rand(s, generator=gen) + 0.1 for s in shapes]
    p2, a2 = [t.clone() for t in p1], [t.clone() for t in a1]
    neg = [-lrs[:, None, None].expand(s).contiguous() for s in shapes]
    torch._foreach_addcmul_(a1, g, g, value=1)
    std = torch._foreach_sqrt(a1)
    torch._foreach_add_(std, tb.ADAGRAD_EPS)
    torch._foreach_addcdiv_(p1, torch._foreach_mul(g, neg), std)
    tb._adagrad_lists(p2, g, a2, [-lrs[:, None, None]] * len(shapes))
    assert all(torch.equal(x, y) for x, y in zip(p1 + a1, p2 + a2))

    monkeypatch.setattr(tb, "fused_adagrad", lambda device, kind: False)  # the foreach update, as on CUDA
    cfgs = [TrainConfig("baseline", target=r, seed=i, lr=lr, **FAST)
            for i, (r, lr) in enumerate([("kuka", 0.1), ("wam", 0.05)])]
    foreach = tb.train_batched(cfgs, ds)
    # on any device and without graphs (the CPU), and eager: the operations torch.compile gets
    monkeypatch.setattr(tb, "_compiles", lambda part, device, graphs, is_mt: part in tb._COMPILED.get())
    calls = []
    monkeypatch.setattr(tb, "_compiled", lambda part: lambda *a: (calls.append(part), tb._adagrad_lists(*a)))
    per_tensor = tb.train_batched(cfgs, ds, compiled=["optimiser"])
    assert calls == ["optimiser"] * FAST["epochs"] * 10  # every step (10 an epoch)
    assert [r.curves for r in per_tensor] == [r.curves for r in foreach]
    assert tb._COMPILED.get() == frozenset()  # the option ends with the call


def test_compiled_step_traces_whole_and_trains_like_the_eager_one(ds, monkeypatch):
    """Both compiled parts under torch.compile's tracing (dynamo and AOT autograd, fullgraph, dynamic shapes;
    backend aot_eager, so no code generation on the CI machine) give the eager step's curves; a task that stops
    early (fewer epochs) shrinks the stack without failing. Unknown parts are refused by name."""
    import sv.train_batched as tb

    monkeypatch.setattr(tb, "fused_adagrad", lambda device, kind: False)
    monkeypatch.setattr(tb, "_compiles", lambda part, device, graphs, is_mt: part in tb._COMPILED.get() and not is_mt)
    monkeypatch.setattr(tb, "COMPILE_BACKEND", "aot_eager")
    tb._compiled.cache_clear()
    cfgs = [TrainConfig("baseline", target=r, seed=i, **{**FAST, "epochs": e})
            for i, (r, e) in enumerate([("kuka", 3), ("wam", 2), ("sawyer", 3)])]
    eager = tb.train_batched(cfgs, ds)
    try:
        got = tb.train_batched(cfgs, ds, compiled=tb.COMPILE_PARTS)
        assert tb._compiled.cache_info().currsize == 2  # both parts were made and run
    finally:
        tb._compiled.cache_clear()
    for a, b in zip(got, eager):
        assert a.ok and a.epochs == b.epochs
        for key, curve in b.curves.items():
            np.testing.assert_allclose(a.curves[key], curve, rtol=1e-5, atol=1e-6, err_msg=key)
    with pytest.raises(ConfigError, match="compiled parts must be among forward, optimiser, got 'fwd'"):
        tb.train_batched(cfgs, ds, compiled=["fwd"])


def test_mt_nets_with_gradnorm_match(ds):
    """Stacked MT-Nets are sv.train's, whole runs to float tolerance, at a small GradNorm lr. At the default lr
    (0.025) the runs part within 10 steps in some configs: GradNorm's weight gradient is sign(G_i - target_i)
    times a norm, so where G_i sits at its target, a last-bit difference of the two engines' kernels (bmm
    against addmm) is a step of 2 lr on that task's weight (Adam's steps are about lr whatever the gradient).
    At lr 1e-4 such a flip moves the losses by about 1e-5, so every other part of the step is checked tightly."""
    two = {**FAST, "epochs": 2, "gradnorm_lr": 1e-4}
    cfgs = [TrainConfig("mt", robots=("kuka", "wam", "sawyer"), sl=2, seed=0, **two),
            TrainConfig("mt", robots=("baxter", "kuka", "wam"), sl=2, seed=0, **two),
            TrainConfig("mt", robots=("wam", "baxter", "sawyer"), sl=2, seed=2, **{**two, "epochs": 1})]
    got = train_batched(cfgs, ds)
    for cfg, res in zip(cfgs, got):
        ref = train(cfg, ds)
        assert_same(ref, res)
        assert isinstance(res.model, MTNet) and res.model.robots == cfg.robots
        w = np.array([res.curves[f"gradnorm_w_{r}"] for r in cfg.robots])
        assert np.allclose(w.sum(axis=0), 3.0, atol=1e-4) and not np.allclose(w, 1.0, rtol=0, atol=1e-4)
    assert got[2].epochs == [1]  # fewer epochs: retired early, the others went on


MODERN = dict(epochs=2, device="cpu", protocol="modern")  # |err| is not smooth: a ragged last batch (masked mean) parts the engines within ~50 steps at full lr


def test_modern_protocol_matches_one_at_a_time(ds, mt_modern):
    """AdamW with its schedule, the relative-error loss, the input map and early stopping by hand, stacked:
    the same numbers as sv.train (|err| is not smooth, so a little looser than the paper's MSE)."""
    assert ds.n_fit == 180
    # batch 20: 18 steps an epoch over the 2n reversed-pair rows (|err| parts the two engines' rounding after ~100 steps)
    cfgs = [TrainConfig("baseline", target="kuka", seed=1, datasize=180, batch_size=20, **MODERN),
            TrainConfig("baseline", target="wam", seed=2, datasize=144, batch_size=16, **MODERN),  # 18 steps of 16
            # a ragged last batch (2 x 178 rows in 18 steps of 20), and reversed rows mapped past the 180 shared ones
            TrainConfig("baseline", target="sawyer", seed=4, datasize=178, batch_size=20, **MODERN),
            TrainConfig("transfer", target="baxter", hl=1, seed=3, datasize=180, batch_size=20, **MODERN)]
    sources = [None, None, None, mt_modern]
    got = train_batched(cfgs, ds, sources)
    for cfg, src, res in zip(cfgs, sources, got):
        ref = train(cfg, ds, src)
        assert_same(ref, res, rtol=2e-3, atol=1e-3, x=torch.tensor(ds.inputs("eval")), curve_atol=2e-4)
        assert ref.best_epoch is not None and f"val_acc_{cfg.target}" in res.curves
        assert res.model.input_map is not None


@pytest.fixture(scope="module")
def mt_modern(ds):
    return train(TrainConfig("mt", robots=("kuka", "wam"), sl=1, seed=0, datasize=180, **MODERN), ds).model


def test_modern_mt_nets_match_first_epoch(ds):
    """GradNorm with the |err| loss parts runs at ~1e-4 after one epoch and more after (rounding, amplified)."""
    # batch 20: 18 steps over the 2n rows (at 36 steps of 10 GradNorm parts the engines by 3 % on (baxter, wam))
    cfgs = [TrainConfig("mt", robots=("kuka", "wam"), sl=1, seed=0, datasize=180, batch_size=20, **{**MODERN, "epochs": 1}),
            TrainConfig("mt", robots=("baxter", "wam"), sl=1, seed=1, datasize=180, batch_size=20, **{**MODERN, "epochs": 1})]
    for cfg, res in zip(cfgs, train_batched(cfgs, ds)):
        assert_same(train(cfg, ds), res, rtol=2e-3, atol=1e-3, x=torch.tensor(ds.inputs("eval")))


def test_diverging_task_fails_alone(ds):
    # Batch 20, not the paper's batch 1 at 100 rows: at batch 1 and lr 0.1 the first epoch is chaotic
    # (a 1e-7 change of the initial weights moves epoch 2's loss by ~1 %), so only kernels
    # identical to sv.train's could match there.
    opts = dict(epochs=5, batch_size=20, device="cpu")
    good = [TrainConfig("baseline", target="kuka", seed=1, **opts),
            TrainConfig("baseline", target="wam", seed=2, **opts)]
    bad = TrainConfig("baseline", target="kuka", lr=1e6, **opts)
    got = train_batched([good[0], bad, good[1]], ds)
    alone = train_batched(good, ds)  # without the bad task: bitwise the same curves
    ref_bad = train(bad, ds)
    assert ref_bad.status == "failed"
    assert got[1].status == "failed" and not got[1].ok
    assert got[1].failure_reason == ref_bad.failure_reason  # same epoch, same reason
    assert got[1].failure_reason.startswith("diverged at epoch") and got[1].fits == {}
    assert len(got[1].epochs) < 5
    for cfg, res in zip(good, (got[0], got[2])):
        assert res.ok and res.epochs == [1, 2, 3, 4, 5]
        assert_same(train(cfg, ds), res)
    assert [r.curves for r in alone] == [got[0].curves, got[2].curves]


def test_grouping(ds, mt_source):
    cfgs = [TrainConfig("baseline", target="kuka", **FAST),
            TrainConfig("mt", robots=("kuka", "wam"), sl=1, **FAST),
            TrainConfig("transfer", target="baxter", hl=1, **FAST),
            TrainConfig("baseline", target="kuka", datasize=100, device="cpu"),  # batch 1: its own group
            TrainConfig("mt", robots=("sawyer", "baxter"), sl=1, **FAST),
            TrainConfig("mt", robots=("kuka", "wam"), sl=2, **FAST),
            TrainConfig("baseline", target="wam", **FAST)]
    sources = [None, None, mt_source, None, None, None, None]
    assert group_configs(cfgs, ds, sources) == [[0, 2, 6], [1, 4], [3], [5]]
    assert group_configs(cfgs, ds, sources, max_batch=2) == [[0, 2], [6], [1, 4], [3], [5]]
    with pytest.raises(ConfigError, match="share shape"):
        train_batched(cfgs[:2], ds)
    res = train_many([cfgs[0], cfgs[4], cfgs[6]], ds, max_batch=1)
    assert [r.config.kind for r in res] == ["baseline", "mt", "baseline"]


def _run_view(tracker, run_id):
    r = tracker.get_run(run_id)
    drop = {"mlflow.runName", "mlflow.parentRunId", "mlflow.user", "mlflow.source.name", "mlflow.source.type",
            "mlflow.source.git.commit"}
    tags = {k: v for k, v in r.tags.items() if k not in drop}
    arts = sorted(a.path for a in tracker.client.list_artifacts(run_id))
    hist = {k: tracker.metric_history(run_id, k) for k in r.metrics}
    return r.status, r.params, tags, arts, hist


def test_run_tasks_batched_logs_like_run_task(ds):
    tracker = Tracker()
    parent = tracker.start_run({"grid": "test"}, run_name="parent")
    mt = run_task(TrainConfig("mt", robots=("kuka", "wam"), sl=1, epochs=1, batch_size=20, device="cpu"), ds, tracker)
    cfgs = [TrainConfig("baseline", target="sawyer", seed=1, **FAST),
            TrainConfig("transfer", target="baxter", hl=1, **FAST),
            TrainConfig("baseline", target="kuka", lr=1e6, epochs=3, batch_size=20, device="cpu")]  # fails
    keys = ["k-base", "k-transfer", "k-bad"]
    srcs = [None, mt.run_id, None]
    got = run_tasks_batched(cfgs, ds, tracker, task_keys=keys, parent_run_id=parent.run_id, source_run_ids=srcs)
    refs = [run_task(c, ds, tracker, task_key=k, parent_run_id=parent.run_id, source_run_id=s)
            for c, k, s in zip(cfgs, keys, srcs)]
    assert [r.status for r in got] == ["finished", "finished", "failed"]
    for ref, res in zip(refs, got):
        assert res.run_id and res.run_id != ref.run_id
        a, b = _run_view(tracker, ref.run_id), _run_view(tracker, res.run_id)
        assert b[:4] == a[:4]  # status, params, tags, artifacts
        assert b[4].keys() == a[4].keys()
        for key, (steps, values) in a[4].items():
            assert b[4][key][0] == steps
            np.testing.assert_allclose(b[4][key][1], values, rtol=RTOL, err_msg=key)
        assert tracker.get_run(res.run_id).parent_run_id == parent.run_id
    state = tracker.load_state_dict(got[1].run_id)
    assert state.keys() == SVNet().state_dict().keys()


@pytest.mark.parametrize("workers,kind,cpu_workers", [(1, "process", 0), (2, "process", 0), (2, "thread", 0),
                                                     (2, "thread", 1)])
def test_tiny_grid_with_batched_executor(tmp_path, workers, kind, cpu_workers):
    """workers=2: groups trained at once in two worker processes, or two threads of this process; the same
    runs and numbers. cpu_workers=1: the reference fits and the groups' curves.png files in a process beside."""
    import json
    from collections import Counter

    from sv_bench.executors.batched import BatchedExecutor
    from sv_bench.run import run_grid
    from sv_bench.grids import get
    from sv_bench.reports.grid import build_report
    from sv_bench.tables import RAW_FILE, read_raw

    grid = get("tiny")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    res = run_grid(grid, tracking_uri=uri, data_dir=tmp_path / "data", progress=False,
                   executor=BatchedExecutor(workers=workers, worker_kind=kind, cpu_workers=cpu_workers))
    data_id = grid.data_id(None)
    tasks = [*grid.stage1(1, data_id), *grid.stage2({2: (1, 1)}, 1, data_id)]
    assert res.count("finished") == len(tasks), {k: o.reason for k, o in res.outcomes.items() if not o.ok}
    assert res.selection == {2: (1, 1)}
    runs = [r for r in Tracker(uri).find_runs({"sv_grid": "tiny"}, status=None) if "task_key" in r.tags]
    assert Counter(r.tags["task_key"] for r in runs if r.status == "FINISHED") == {t.key: 1 for t in tasks}
    for r in runs:
        assert r.parent_run_id == res.parent_run_id and r.tags["sv_kind"] in ("data", "baseline", "mt", "transfer")
    trained = [r for r in runs if r.tags["sv_kind"] != "data"]
    client = Tracker(uri).client
    for r in trained[:3] + trained[-3:]:
        png = Path(client.download_artifacts(r.run_id, "curves.png", str(tmp_path / r.run_id)))
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Same numbers as the one-at-a-time grid, within the regression test's accuracy tolerance, where
    # training is not chaotic: at batch 1 (n=10 here) a 1e-7 change of the initial weights already
    # moves sv.train.train's own final accuracy by points, so those runs are only checked for being finite.
    folder = build_report(grid, tracking_uri=uri, out=tmp_path / "report")
    expected = json.loads((Path(__file__).resolve().parents[1] / "data" / "expected_tiny.json").read_text())["final_accuracy"]
    got = {r["task_key"].rsplit("/data=", 1)[0]: float(r["final_accuracy"])
           for _, r in read_raw(folder / RAW_FILE).iterrows() if r["final_accuracy"]}
    assert set(got) == set(expected)
    for key, want in expected.items():
        assert np.isfinite(got[key])
        if "/bs=1/" in key:
            continue
        assert abs(got[key] - float(want)) <= 1.0, f"{key}: {got[key]} vs one at a time {want}"


def _never_called(task, deps, ctx):
    raise AssertionError(f"{task.key} should not run")


def test_batched_executor_when_every_ready_task_is_blocked():
    """A failed dataset blocks all its training tasks at once: nothing is ready to train, which the
    executor must take as "nothing to do", not as an empty group."""
    import functools

    from sv.datasets.generate import DataConfig
    from sv_bench.outcomes import Context, Outcome
    from sv_bench.tasks import baseline_task, data_task

    data = data_task(DataConfig(robots=("kuka", "wam"), n_train=50, n_eval=10), "abc")
    tasks = [baseline_task(r, 50, epochs=4, seed=0, data=data) for r in ("kuka", "wam")]
    fn = functools.partial(_never_called, ctx=Context("sqlite:///unused.db", "e", "g"))
    out = BatchedExecutor().run(tasks, fn, done={data.key: Outcome(data.key, "failed", reason="disk full")})
    assert {o.status for o in out.values()} == {"blocked"} and len(out) == 2


def _worker_inputs(robots):
    """Baseline tasks of ``robots``, their finished data task and a task function the executors' stub
    ``_train_group`` never calls: what the worker-process tests below hand to ``run``."""
    import functools

    from sv.datasets.generate import DataConfig
    from sv_bench.outcomes import Context, Outcome
    from sv_bench.tasks import baseline_task, data_task

    data = data_task(DataConfig(robots=("kuka", "wam", "sawyer"), n_train=50, n_eval=10), "abc")
    done = {data.key: Outcome(data.key, "finished", info={"dataset": "unused"})}
    fn = functools.partial(_never_called, ctx=Context("sqlite:///unused.db", "e", "g", device="cpu"))
    return [baseline_task(r, 50, epochs=4, seed=0, data=data) for r in robots], done, fn


class _DyingExecutor(BatchedExecutor):
    """A BatchedExecutor whose worker process dies (os._exit) on the wam group. Module level, for spawn."""

    @staticmethod
    def _train_group(group, outcomes, ctx, figures=None):
        import os

        from sv_bench.outcomes import Outcome

        if group[0].target == "wam":
            os._exit(1)
        return [Outcome(t.key, "finished", f"run-{t.target}", None) for t in group]


@pytest.mark.faults
def test_batched_workers_survive_a_dead_worker_process():
    """A worker killed mid-group fails its group with a reason, and the executor goes on with a fresh
    pool (a grid's two stages share one executor)."""
    (wam, sawyer), done, fn = _worker_inputs(("wam", "sawyer"))
    ex = _DyingExecutor(max_batch=1, workers=2)
    try:
        dead = ex.run([wam], fn, done=done)[wam.key]
        alive = ex.run([sawyer], fn, done=done)[sawyer.key]
    finally:
        ex.close()
    assert dead.status == "failed" and "worker process" in dead.reason and "BrokenProcessPool" in dead.reason
    assert alive.status == "finished" and alive.run_id == "run-sawyer"


class _SlowExecutor(BatchedExecutor):
    """A BatchedExecutor whose groups end only once the time limit has passed (SV_TEST_GROUPS_END_AFTER, a
    time.monotonic() value: one clock for every process on Linux). Module level, for spawn."""

    @staticmethod
    def _train_group(group, outcomes, ctx, figures=None):
        import os
        import time

        from sv_bench.outcomes import Outcome

        while time.monotonic() <= float(os.environ["SV_TEST_GROUPS_END_AFTER"]):
            time.sleep(0.05)
        return [Outcome(t.key, "finished", f"run-{t.target}", None) for t in group]


def test_batched_workers_time_limit_lets_running_groups_finish(monkeypatch):
    """--time-limit with workers: the groups already running finish, the rest are stopped (not failed)."""
    import time

    from sv_bench.outcomes import STOPPED_REASON

    tasks, done, fn = _worker_inputs(("kuka", "wam", "sawyer"))
    # kuka and wam are submitted at once (milliseconds; 3 s is generous on a loaded box) and end after the limit
    # by construction, whatever the workers' start-up takes: sawyer can only start past it.
    deadline = time.monotonic() + 3.0
    monkeypatch.setenv("SV_TEST_GROUPS_END_AFTER", repr(deadline))
    ex = _SlowExecutor(max_batch=1, workers=2, deadline=deadline)
    try:
        out = ex.run(tasks, fn, done=done)
    finally:
        ex.close()
    status = {t.target: (out[t.key].status, out[t.key].reason) for t in tasks}
    assert status == {"kuka": ("finished", None), "wam": ("finished", None), "sawyer": ("stopped", STOPPED_REASON)}


def _wait_for(path, seconds: float) -> bool:
    import time

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if path.exists():
            return True
        time.sleep(0.02)
    return False


def _fit_beside(task, deps, ctx):
    """A stub reference fit (module level, for spawn): marks its start, then waits for a group to start."""
    import os

    from sv_bench.outcomes import Outcome

    folder = Path(os.environ["SV_TEST_SIDE_DIR"])
    (folder / f"fit-{task.target}").write_text(str(os.getpid()))
    return Outcome(task.key, "finished", "overlap" if _wait_for(folder / "group", 60) else "alone", None)


class _OverlapExecutor(BatchedExecutor):
    """Its groups mark their start, then wait for a reference fit to have started. Module level, for spawn."""

    @staticmethod
    def _train_group(group, outcomes, ctx, figures=None):
        import os

        from sv_bench.outcomes import Outcome

        folder = Path(os.environ["SV_TEST_SIDE_DIR"])
        (folder / "group").write_text(str(os.getpid()))
        seen = _wait_for(folder / "fit-kuka", 60)
        return [Outcome(t.key, "finished", "overlap" if seen else "alone", None) for t in group]


@pytest.mark.parametrize("workers", [1, 2])
def test_cpu_workers_run_the_reference_fits_beside_the_training_groups(tmp_path, monkeypatch, workers):
    """cpu_workers=1: a ready reference fit runs in a process of its own while a group trains (each waits,
    by an event file, for the other to have started: run one after the other, neither would see it)."""
    import functools

    from sv_bench.outcomes import Context
    from sv_bench.tasks import reference_task

    monkeypatch.setenv("SV_TEST_SIDE_DIR", str(tmp_path))
    tasks, done, _ = _worker_inputs(("kuka", "wam"))
    data_key = tasks[0].needs[0]
    refs = [reference_task("ridge", r, 50, seed=0, data=_data_of(tasks[0])) for r in ("kuka", "wam")]
    fn = functools.partial(_fit_beside, ctx=Context("sqlite:///unused.db", "e", "g", device="cpu"))
    ex = _OverlapExecutor(max_batch=None, workers=workers, cpu_workers=1)
    try:
        out = ex.run([*refs, *tasks], fn, done=done)
    finally:
        ex.close()
    assert all(out[t.key].status == "finished" for t in [*refs, *tasks]) and len(out) == 4 and data_key in done
    assert out[refs[0].key].run_id == "overlap" and out[tasks[0].key].run_id == "overlap"
    assert int((tmp_path / "fit-kuka").read_text()) != int((tmp_path / "group").read_text()) != 0
    with pytest.raises(Exception, match=r"--cpu-workers is for --executor batched"):
        from sv_bench.executors.base import make_executor
        make_executor("local", cpu_workers=2)


def _data_of(task):
    """The data task a baseline task of ``_worker_inputs`` needs (rebuilt from the same config)."""
    from sv.datasets.generate import DataConfig
    from sv_bench.tasks import data_task

    data = data_task(DataConfig(robots=("kuka", "wam", "sawyer"), n_train=50, n_eval=10), "abc")
    assert data.key == task.needs[0]
    return data


def test_groups_in_threads_match_one_at_a_time(ds):
    """Two groups trained at once in two threads (the executor's thread workers): each gets the numbers it
    gets alone (net init under the lock, flags held by both), and the flags are restored after both."""
    import concurrent.futures as cf

    a = [TrainConfig("baseline", target="kuka", seed=1, **FAST), TrainConfig("baseline", target="wam", seed=2, **FAST)]
    b = [TrainConfig("mt", robots=("kuka", "wam"), sl=1, seed=3, **FAST)]
    alone = [train_batched(a, ds), train_batched(b, ds)]
    was = torch.are_deterministic_algorithms_enabled()
    with cf.ThreadPoolExecutor(2) as pool:
        both = [f.result() for f in [pool.submit(train_batched, a, ds), pool.submit(train_batched, b, ds)]]
    for ref, got in zip(alone, both):
        for r, g in zip(ref, got):
            assert_same(r, g, rtol=0, atol=0)
    assert torch.are_deterministic_algorithms_enabled() == was


def test_process_flags_are_held_until_the_last_thread_leaves():
    """sv.train's precision and deterministic blocks entered by two threads: the first one out must not
    switch the flag off under the other; a thread wanting the other precision meanwhile is a ConfigError."""
    import threading

    from sv.train import _TF32, deterministic_kernels, precision_mode

    entered, release = threading.Event(), threading.Event()
    seen = {}

    def other():
        with precision_mode("tf32"), deterministic_kernels():
            entered.set()
            release.wait(10)
            seen["tf32"] = torch.backends.cuda.matmul.allow_tf32
            seen["det"] = torch.are_deterministic_algorithms_enabled()

    before = (torch.backends.cuda.matmul.allow_tf32, torch.are_deterministic_algorithms_enabled())
    t = threading.Thread(target=other)
    with precision_mode("tf32"), deterministic_kernels():
        t.start()
        assert entered.wait(10)
        with pytest.raises(ConfigError, match=r"precision fp32 asked for while a block running at the same time holds tf32"):
            with precision_mode("fp32"):
                pass
    release.set()  # this thread left first: the other one still holds both flags
    t.join(10)
    assert seen == {"tf32": True, "det": True}
    assert (torch.backends.cuda.matmul.allow_tf32, torch.are_deterministic_algorithms_enabled()) == before
    assert _TF32._count == 0


def test_stop_event_ends_a_group_after_its_epoch(ds):
    """batched_options(stop=...): how the executor stops groups in threads it cannot kill."""
    import threading

    from sv.train_batched import batched_options

    stop, epochs = threading.Event(), []
    stop.set()
    with batched_options(stop=stop), pytest.raises(KeyboardInterrupt):
        train_batched([TrainConfig("baseline", target="kuka", **FAST)], ds,
                      on_epoch=lambda i, epoch, metrics: epochs.append(epoch))
    assert epochs == [1]


def test_bf16_trains_under_autocast_on_both_paths(ds):
    """precision="bf16": the forward pass in bfloat16 (autocast), losses and weights in float32; the stacked
    path and sv.train.train agree as at fp32, to bfloat16's tolerance, and the numbers differ from fp32's."""
    from sv.train import autocast

    a, b = torch.randn(4, 8), torch.randn(8, 3)
    with autocast("bf16", "cpu"):
        assert torch.mm(a, b).dtype == torch.bfloat16
    with autocast("fp32", "cpu"):
        assert torch.mm(a, b).dtype == torch.float32
    for kind, extra in (("baseline", {"target": "kuka"}), ("mt", {"robots": ("kuka", "wam"), "sl": 1})):
        cfg = TrainConfig(kind, seed=1, precision="bf16", **extra, **FAST)
        ref, got = train(cfg, ds), train_batched([cfg], ds)[0]
        assert ref.ok and got.ok
        assert all(p.dtype == torch.float32 for p in got.model.parameters())
        assert_same(ref, got, rtol=2e-2, atol=2e-2)
        fp32 = train(TrainConfig(kind, seed=1, **extra, **FAST), ds)
        assert fp32.curves["train_loss"] != ref.curves["train_loss"]


class _ThreadExecutor(BatchedExecutor):
    """Thread workers whose wam group raises and whose other groups finish (or, SV_TEST_WAIT_STOP set, wait
    for the stop event the executor sets when it is interrupted)."""

    events: list = []

    @staticmethod
    def _train_group(group, outcomes, ctx, figures=None):
        from sv.train_batched import _STOP
        from sv_bench.outcomes import Outcome

        if group[0].target == "wam":
            raise RuntimeError("no wam today")
        stop = _STOP.get()
        _ThreadExecutor.events.append(("started", group[0].target, stop is not None))
        if group[0].target == "kuka" and stop is not None and stop.wait(0) is False and _ThreadExecutor.hold:
            assert stop.wait(30), "the executor never set the stop event"
            raise KeyboardInterrupt("stopped")
        return [Outcome(t.key, "finished", f"run-{t.target}", None) for t in group]

    hold = False


def test_thread_workers_fail_a_raising_group_alone_and_stop_on_interrupt():
    """worker_kind="thread": an exception in one group fails that group only (with its reason); a Ctrl-C in
    the executor sets the stop event the groups' loops read, and the executor waits for them to end."""
    tasks, done, fn = _worker_inputs(("kuka", "wam", "sawyer"))
    ex = _ThreadExecutor(max_batch=1, workers=2, worker_kind="thread")
    try:
        out = ex.run(tasks, fn, done=done)
    finally:
        ex.close()
    status = {t.target: out[t.key].status for t in tasks}
    assert status == {"kuka": "finished", "wam": "failed", "sawyer": "finished"}
    assert out[tasks[1].key].reason.startswith("worker thread failed: ") and "no wam today" in out[tasks[1].key].reason
    assert all(has_stop for _, _, has_stop in _ThreadExecutor.events)

    # Ctrl-C (here: raised by on_done when sawyer ends) while kuka's group runs: the executor sets the stop
    # event, which kuka's group waits for, and returns only once that thread has ended.
    def interrupt(task, outcome):
        if task.target == "sawyer":
            raise KeyboardInterrupt

    _ThreadExecutor.hold, _ThreadExecutor.events = True, []
    ex = _ThreadExecutor(max_batch=1, workers=2, worker_kind="thread")
    try:
        with pytest.raises(KeyboardInterrupt):
            ex.run([tasks[0], tasks[2]], fn, done=done, on_done=interrupt)
    finally:
        _ThreadExecutor.hold = False
        ex.close()
    assert ex._procs.stop.is_set() and ex._procs._pool is None
    assert sorted(e[1] for e in _ThreadExecutor.events) == ["kuka", "sawyer"]


def test_worker_kind_is_checked():
    with pytest.raises(ConfigError, match="worker_kind must be one of process, thread, got 'fiber'"):
        BatchedExecutor(worker_kind="fiber")


def test_batched_executor_checks_its_compiled_parts():
    with pytest.raises(ConfigError, match="compiled parts must be among forward, optimiser, got 'fwd'"):
        BatchedExecutor(compiled=["fwd"])
    with BatchedExecutor(compiled=["optimiser", "forward"]) as ex:
        assert ex.compiled == ("forward", "optimiser")
