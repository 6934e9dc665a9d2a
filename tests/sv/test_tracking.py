import pytest
import torch

import sv
from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError
from sv.models import MTNet
from sv.tracking import Tracker
from sv.train import TrainConfig
from sv.runs import load_mt_net, run_task

PARAMS = {"kind", "robots", "target", "sl", "hl", "datasize", "seed", "lr", "batch_size", "epochs",
          "dataset_hash", "device"}
FAST = dict(batch_size=20, device="cpu")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """One database shared by the module (creating one costs ~2 s): a grid parent with an
    MT-Net child, a transfer from it, and a diverged baseline."""
    root = tmp_path_factory.mktemp("tracking")
    make_synthetic(root / "ds", n_train=200, n_eval=50)
    ds = load(root / "ds")
    tracker = Tracker(f"sqlite:///{root}/mlflow.db", "test")
    parent = tracker.start_run({"grid": "test"}, run_name="grid")
    mt = run_task(TrainConfig("mt", robots=("kuka", "wam"), sl=2, epochs=3, **FAST), ds, tracker,
                  task_key="mt/kuka,wam/sl2", parent_run_id=parent.run_id)
    trf = run_task(TrainConfig("transfer", target="baxter", hl=2, datasize=100, epochs=4, **FAST), ds, tracker,
                   task_key="trf/baxter", parent_run_id=parent.run_id, source_run_id=mt.run_id)
    bad = run_task(TrainConfig("baseline", target="kuka", lr=1e6, datasize=100, epochs=3, **FAST), ds, tracker,
                   task_key="base/kuka")
    parent.end()
    return dict(root=root, ds=ds, tracker=tracker, parent=parent.run_id, mt=mt, trf=trf, bad=bad)


def test_params_and_tags(env):
    tr = env["tracker"]
    run = tr.get_run(env["trf"].run_id)
    assert PARAMS <= set(run.params)
    p = run.params
    assert (p["kind"], p["robots"], p["target"], p["sl"], p["hl"]) == ("transfer", "kuka,wam", "baxter", "2", "2")
    assert (p["datasize"], p["batch_size"], p["epochs"], p["lr"], p["seed"]) == ("100", "20", "4", "0.1", "0")
    assert p["dataset_hash"] == env["ds"].content_hash and p["device"] == "cpu"
    assert p["normaliser_robot"] == "kuka"
    assert run.status == "FINISHED"
    assert run.tags["task_key"] == "trf/baxter"
    assert run.tags["code_version"] == sv.__version__
    assert run.tags["source_run_id"] == env["mt"].run_id
    assert run.tags["status"] == "finished" and "failure_reason" not in run.tags
    # The MT-Net's config is recoverable from its params.
    mp = tr.get_run(env["mt"].run_id).params
    assert (mp["kind"], mp["robots"], mp["sl"], mp["target"], mp["hl"]) == ("mt", "kuka,wam", "2", "none", "none")


def test_per_epoch_metrics_and_fit(env):
    tr = env["tracker"]
    trf, mt = env["trf"], env["mt"]
    for key in ("train_loss", "eval_loss_baxter", "eval_acc_baxter"):
        steps, values = tr.metric_history(trf.run_id, key)
        assert steps == [1, 2, 3, 4] and values == pytest.approx(trf.curves[key])
    run = tr.get_run(trf.run_id)
    assert run.metrics["fit_c"] == pytest.approx(trf.fits["baxter"].c)
    assert {"fit_a", "fit_b"} <= set(run.metrics)
    for robot in ("kuka", "wam"):
        for key in ("eval_loss_", "eval_acc_", "gradnorm_w_"):
            assert tr.metric_history(mt.run_id, key + robot)[0] == [1, 2, 3]
        # 3 epochs are too few to fit a, b, c: reported as a tag, not a crash.
        assert tr.get_run(mt.run_id).tags[f"fit_failed_{robot}"] == "true"


def test_artifacts(env):
    tr, trf = env["tracker"], env["trf"]
    state = tr.load_state_dict(trf.run_id)
    assert state.keys() == trf.model.state_dict().keys()
    assert torch.equal(state["hidden.0.weight"], trf.model.hidden[0].weight.detach())
    png = next((env["root"] / "mlartifacts").glob(f"{trf.run_id}/artifacts/curves.png"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # artifacts live next to the database


def test_diverged_run_is_failed_with_reason(env):
    run = env["tracker"].get_run(env["bad"].run_id)
    assert run.status == "FAILED"
    assert run.tags["status"] == "failed"
    assert run.tags["failure_reason"].startswith("diverged at epoch")
    assert "fit_c" not in run.metrics


def test_find_runs_by_task_key(env):
    tr = env["tracker"]
    assert tr.find_run("trf/baxter").run_id == env["trf"].run_id
    assert tr.find_run("base/kuka") is None  # only finished runs count by default
    assert tr.find_run("base/kuka", status=None).run_id == env["bad"].run_id
    assert tr.find_run("no/such/key") is None
    assert tr.find_run("it's quoted") is None  # quotes in values are handled


def test_nested_runs(env):
    tr = env["tracker"]
    children = {r.run_id for r in tr.children(env["parent"])}
    assert children == {env["mt"].run_id, env["trf"].run_id}
    assert tr.get_run(env["mt"].run_id).parent_run_id == env["parent"]
    with pytest.raises(ConfigError, match="no MLflow run"):
        tr.start_run({}, parent_run_id="0" * 32)


def test_load_mt_net_round_trip_and_refusals(env):
    tr = env["tracker"]
    net = load_mt_net(tr, env["mt"].run_id)
    assert isinstance(net, MTNet) and net.robots == ("kuka", "wam") and net.sl == 2
    for key, value in env["mt"].model.state_dict().items():
        assert torch.equal(net.state_dict()[key], value)
    with pytest.raises(ConfigError, match="not an MT-Net"):
        load_mt_net(tr, env["trf"].run_id)
    with pytest.raises(ConfigError, match="no MLflow run"):
        load_mt_net(tr, "f" * 32)


def test_exception_ends_run_failed(env):
    tr = env["tracker"]
    with pytest.raises(RuntimeError):
        with tr.start_run({"kind": "mt"}, tags={"task_key": "boom"}) as run:
            raise RuntimeError("out of memory")
    rec = tr.find_run("boom", status=None)
    assert rec.run_id == run.run_id and rec.status == "FAILED"
    assert rec.tags["failure_reason"] == "RuntimeError: out of memory"
    with pytest.raises(ConfigError, match="did not finish"):
        load_mt_net(tr, run.run_id)


def test_newest_finished_run_wins_and_cwd_is_untouched(env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tr = Tracker(env["tracker"].uri, "test")  # reopens the same experiment
    first = tr.start_run({}, tags={"task_key": "dup"})
    first.end()
    second = tr.start_run({}, tags={"task_key": "dup"})
    second.end()
    assert tr.find_run("dup").run_id == second.run_id
    assert len(tr.find_runs({"task_key": "dup"})) == 2
    assert list(tmp_path.iterdir()) == []


def test_readers_refuse_a_store_that_is_not_there(env, tmp_path, capsys):
    # A mistyped --tracking-uri must not create an empty store and overwrite a report with "all missing".
    from sv_bench.cli import main

    out = tmp_path / "rep"
    empty = f"sqlite:///{tmp_path}/empty.db"
    Tracker(empty)  # a store with the default experiment and no runs
    cases = [(f"sqlite:///{tmp_path}/nope/mlflow.db", "no MLflow store at"),
             (f"sqlite:///{env['root']}/mlflow.db", "no experiment 'sv-bench'"),  # the env store holds 'test'
             (empty, "none of its")]
    for uri, message in cases:
        for cmd in (["report", "--out", str(out)], ["analyze", "--out", str(out)]):
            rc = main([*cmd, "--grid", "tiny", "--tracking-uri", uri])
            err = capsys.readouterr().err.strip().splitlines()
            expected = "no finished full-data baseline" if cmd[0] == "analyze" and uri == empty else message
            assert rc == 2 and len(err) == 1 and expected in err[0], (cmd, uri, err)
    assert not out.exists() and not (tmp_path / "nope").exists()


def test_runs_carry_their_kind_and_dataset_inputs(env):
    tr, ds = env["tracker"], env["ds"]
    trf = tr.get_run(env["trf"].run_id)
    assert (trf.tags["sv_kind"], trf.tags["sv_protocol"]) == ("transfer", "paper")
    assert tr.get_run(env["mt"].run_id).tags["sv_kind"] == "mt"
    folder = str((env["root"] / "ds").resolve())
    inputs = {d.context: d for d in tr.inputs(trf.run_id)}
    assert set(inputs) == {"train", "eval"}  # the paper protocol never reads the validation split
    train, ev = inputs["train"], inputs["eval"]
    assert (train.name, train.rows, ev.name, ev.rows) == ("ds/train[:100]", 100, "ds/eval", 50)
    assert train.digest == ds.content_hash[:32] and ev.digest == train.digest
    assert train.source == folder and ev.source == folder
    assert train.columns["c1_0"] == "double" and train.columns["sv_baxter"] == "double"
    assert len(train.columns) == len(ds.train.columns)
    mt_train = next(d for d in tr.inputs(env["mt"].run_id) if d.context == "train")
    assert (mt_train.name, mt_train.rows) == ("ds/train[:200]", 200)  # the whole file: another dataset record


def test_dataset_inputs_are_mlflow_datasets(env):
    # What the UI and mlflow.search_runs see: a filter on the digest and the rows, the local source resolved.
    import mlflow

    tr, ds = env["tracker"], env["ds"]
    run = tr.client.get_run(env["trf"].run_id)
    source = mlflow.data.get_source(run.inputs.dataset_inputs[0])
    assert source.uri == str((env["root"] / "ds").resolve())
    found = tr.client.search_runs([tr.experiment_id], f"datasets.digest = '{ds.content_hash[:32]}' "
                                                      f"and datasets.name = 'ds/train[:100]'")
    assert {r.info.run_id for r in found} == {env["trf"].run_id, env["bad"].run_id}


def test_modern_and_tuning_inputs_include_the_validation_split(env):
    from sv.runs import config_inputs, data_inputs

    ds = env["ds"]
    cfg = TrainConfig("baseline", target="kuka", datasize=50, protocol="modern", **FAST).resolve(ds)
    got = [(d.context, d.name, d.rows) for d in config_inputs(cfg, ds)]
    assert got == [("train", "ds/train[:50]", 50), ("val", "ds/val", ds.n_val), ("eval", "ds/eval", 50)]
    assert [d.context for d in data_inputs(ds, 10, validate=True)] == ["train", "val", "eval"]


def test_experiment_kind_opens_the_model_training_view(env, tmp_path):
    from sv.tracking import EXPERIMENT_KIND, EXPERIMENT_KIND_TAG

    uri = f"sqlite:///{tmp_path}/kind.db"
    tr = Tracker(uri, "new")
    client = tr.client
    tags = lambda eid: client.get_experiment(eid).tags  # noqa: E731
    assert tags(tr.experiment_id)[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND == "custom_model_development"
    old = client.create_experiment("old")  # made before sv-bench set the kind
    guessed = client.create_experiment("guessed", tags={EXPERIMENT_KIND_TAG: "genai_development_inferred"})
    chosen = client.create_experiment("chosen", tags={EXPERIMENT_KIND_TAG: "genai_development"})
    assert EXPERIMENT_KIND_TAG not in tags(Tracker(uri, "old", create=False).experiment_id)  # readers write nothing
    for name, eid in (("old", old), ("guessed", guessed)):
        assert Tracker(uri, name).experiment_id == eid and tags(eid)[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
    Tracker(uri, "chosen")
    assert tags(chosen)[EXPERIMENT_KIND_TAG] == "genai_development"  # a user's choice is kept


def test_a_dataset_inserted_by_a_concurrent_writer_is_reused_not_a_failure(env, monkeypatch):
    # Grid workers logging one new dataset at once: the store looks it up, finds none, and inserts it, so
    # the slower of two writers violates the unique key (seen in CI as a failed batched group). Forced
    # here: the first call lets "another process" log the same dataset, then fails as the store does.
    from mlflow.exceptions import MlflowException

    from sv.runs import data_inputs

    tr, ds = env["tracker"], env["ds"]
    inputs = data_inputs(ds, 37)  # a slice no other run read: a new dataset record
    other, run = tr.start_run({"case": "other"}), tr.start_run({"case": "this"})
    real, calls = tr.client.log_inputs, []

    def racing(run_id, datasets):
        calls.append(run_id)
        if len(calls) == 1:
            real(other.run_id, datasets=datasets)
            raise MlflowException("(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, "
                                  "datasets.name, datasets.digest")
        return real(run_id, datasets=datasets)

    monkeypatch.setattr(tr.client, "log_inputs", racing)
    run.log_inputs(inputs)
    assert calls == [run.run_id, run.run_id]
    got = {d.context: (d.name, d.rows) for d in tr.inputs(run.run_id)}
    assert got == {"train": ("ds/train[:37]", 37), "eval": ("ds/eval", 50)}
    assert {d.name for d in tr.inputs(other.run_id)} == {"ds/train[:37]", "ds/eval"}

    def broken(run_id, datasets):  # any other store error is the caller's, at once
        calls.append(run_id)
        raise MlflowException("no such table: datasets")

    monkeypatch.setattr(tr.client, "log_inputs", broken)
    calls.clear()
    with pytest.raises(MlflowException, match="no such table"):
        run.log_inputs(inputs)
    assert calls == [run.run_id]
    for r in (other, run):
        r.end()


def _png(fig) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, dpi=80, format="png")
    return buf.getvalue()


def test_curves_figure_is_redrawn_whole_for_each_run():
    """The figure is one per thread, redrawn: a run's curves.png has nothing of the runs drawn before it."""
    import threading

    import numpy as np

    import sv.figures as figures

    epochs = list(range(1, 41))

    def curves(scale, robots=("kuka",)):
        c = {"train_loss": list(scale * np.exp(-np.linspace(0, 4, 40)) + 1e-3), "eval_loss": list(np.linspace(2, 0.1, 40))}
        c.update({f"eval_acc_{r}": list(np.linspace(40 + 5 * i, 90 - scale, 40)) for i, r in enumerate(robots)})
        return c

    fresh = {}
    thread = threading.Thread(target=lambda: fresh.setdefault("png", _png(figures.curves_figure(epochs, curves(3)))))
    thread.start()
    thread.join()  # drawn on a new thread: a canvas of its own, nothing drawn on it before
    wide = curves(100, ("kuka", "wam", "sawyer"))
    wide["train_loss"] = [float("nan")] * 40  # a diverged run between the two
    figures.curves_figure(epochs[:20], {k: v[:20] for k, v in wide.items()})
    assert _png(figures.curves_figure(epochs, curves(3))) == fresh["png"]
    assert _png(figures.curves_figure(epochs, curves(5))) != fresh["png"]


def test_curves_pngs_in_a_pool_are_the_ones_drawn_here():
    """A group's figures drawn in worker processes are byte for byte the ones drawn here; a pool that is shut down
    (or whose worker died) only costs the time: those figures are drawn here."""
    import concurrent.futures as cf
    import multiprocessing as mp

    import numpy as np

    from sv.figures import curves_png, curves_pngs

    epochs = list(range(1, 31))
    items = [(epochs, {"train_loss": list(np.geomspace(10 * k, 1, 30)), "eval_acc_kuka": list(np.linspace(40, 80 + k, 30))})
             for k in range(1, 4)]
    here = [curves_png(*item) for item in items]
    assert len(set(here)) == 3
    with cf.ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        thunks = curves_pngs(items, pool)
        assert all(f.args[0] is not None for f in thunks)  # submitted to the pool
        assert [t() for t in thunks] == here
    assert [t() for t in curves_pngs(items, pool)] == here  # shut down: drawn here
    assert [t() for t in curves_pngs(items[:1], pool)] == here[:1]


def test_metric_histories_equal_one_query_per_run(tmp_path, monkeypatch):
    """The bulk read gives each run's curve as metric_history does, every run id present; without a bulk call
    (a tracking server's store) it reads run by run."""
    tracker = Tracker(f"sqlite:///{tmp_path}/mlflow.db", "bulk")
    ids = []
    for i in range(3):
        run = tracker.start_run({"i": str(i)})
        for epoch in (2, 1, 3) if i < 2 else ():  # out of order; the third run logs no curve
            run.log_metrics(epoch, {"eval_acc_kuka": 10.0 * i + epoch, "train_loss": 1.0 / epoch})
        run.end("finished")
        ids.append(run.run_id)
    want = {r: tracker.metric_history(r, "eval_acc_kuka") for r in ids}
    assert want[ids[0]] == ([1, 2, 3], [1.0, 2.0, 3.0]) and want[ids[2]] == ([], [])
    monkeypatch.setattr("sv.tracking.BULK_RUNS", 2)  # two queries for the three runs
    assert tracker.metric_histories(ids, "eval_acc_kuka") == want
    monkeypatch.setattr(type(tracker.client._tracking_client.store), "get_metric_history_bulk", None)
    assert tracker.metric_histories(ids, "eval_acc_kuka") == want
