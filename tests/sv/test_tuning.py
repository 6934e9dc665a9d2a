"""``sv-bench tune``: Optuna studies over the training hyperparameters, resumable, pruned, tracked in MLflow."""

import optuna
import pytest

from sv_bench.cli import main
from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError
from sv.tracking import Tracker
from sv.train import TrainConfig
from sv.runs import run_task
from sv.tuning import TUNE_EXPERIMENT_PREFIX, batch_choices, best_params, load_study, summary, tune
from tests.conftest import fake_study

EPOCHS = 4


@pytest.fixture
def setup(tmp_path):
    make_synthetic(tmp_path / "ds", robots=("kuka", "baxter", "wam"), n_train=120, n_eval=40)
    return {"dataset": str(tmp_path / "ds"), "storage": f"sqlite:///{tmp_path}/tune.db",
            "tracking_uri": f"sqlite:///{tmp_path}/mlflow.db"}


def _states(study):
    return [t.state for t in study.get_trials(deepcopy=False)]


def test_batch_choices_around_the_default_rule():
    assert batch_choices(100) == [1, 2, 4]  # default max(1, 100 // 100) = 1
    assert batch_choices(100, 4) == [1, 2, 4, 8, 16]
    assert batch_choices(1000) == [2, 5, 10, 20, 40]
    assert max(batch_choices(10, 8)) == 10  # never above the data size


@pytest.mark.timeout(180)
def test_baseline_study_resumes_prunes_and_tracks_every_trial(setup):
    kw = dict(dataset=setup["dataset"], epochs=EPOCHS, seed=3, batch_size=4, tracking_uri=setup["tracking_uri"])
    study = tune("baseline", "kuka", 80, 3, setup["storage"], study_name="s", **kw)
    assert len(study.trials) == 3 and set(_states(study)) <= {optuna.trial.TrialState.COMPLETE,
                                                              optuna.trial.TrialState.PRUNED}
    assert study.trials[0].params == {"lr": 0.1, "batch_size": 4, "adagrad_init": 0.1}  # the paper's values first
    first = [(t.number, t.params, t.value) for t in study.trials]
    # A hopeless configuration: once 3 trials are in, the median pruner stops it early.
    study.enqueue_trial({"lr": 1e-3, "batch_size": 16, "adagrad_init": 1.0})
    again = tune("baseline", "kuka", 80, 5, setup["storage"], study_name="s", **kw)  # resume: 2 more trials
    assert len(again.trials) == 5
    assert [(t.number, t.params, t.value) for t in again.trials[:3]] == first
    assert again.trials[3].state == optuna.trial.TrialState.PRUNED
    assert max(again.trials[3].intermediate_values) < EPOCHS
    assert tune("baseline", "kuka", 80, 5, setup["storage"], study_name="s", **kw).trials == again.trials  # done

    tracker = Tracker(setup["tracking_uri"], TUNE_EXPERIMENT_PREFIX + "s")
    runs = tracker.find_runs({"optuna_study": "s"}, status=None)
    assert sorted(int(r.tags["optuna_trial"]) for r in runs) == list(range(5))
    for r in runs:
        trial = again.trials[int(r.tags["optuna_trial"])]
        assert trial.user_attrs["mlflow_run_id"] == r.run_id
        assert r.tags["optuna_state"] == trial.state.name
        assert r.status == {"COMPLETE": "FINISHED", "PRUNED": "KILLED"}[trial.state.name]
        assert float(r.params["lr"]) == pytest.approx(trial.params["lr"])
        steps, acc = tracker.metric_history(r.run_id, "val_acc_kuka")  # pruning reports the validation accuracy
        assert steps == sorted(trial.intermediate_values) and acc == pytest.approx(
            [trial.intermediate_values[s] for s in steps])

    best = best_params("s", setup["storage"])
    assert best == best_params(again) and set(best) == {"lr", "batch_size", "adagrad_init"}
    assert again.best_value == max(t.value for t in again.trials if t.value is not None
                                   and t.state == optuna.trial.TrialState.COMPLETE)
    # The tuned values plug into TrainConfig.
    TrainConfig("baseline", target="kuka", datasize=80, epochs=1, **best).resolve(load(setup["dataset"]))
    with pytest.raises(ConfigError, match="was made for"):  # another configuration, same study name
        tune("baseline", "wam", 80, 5, setup["storage"], study_name="s", **kw)
    with pytest.raises(ConfigError, match="no Optuna study"):
        load_study("nope", setup["storage"])


@pytest.mark.timeout(180)
def test_transfer_study_and_cli(setup, capsys):
    ds = load(setup["dataset"])
    tracker = Tracker(setup["tracking_uri"])
    mt = run_task(TrainConfig("mt", robots=("kuka", "wam"), sl=1, epochs=2, seed=0, device="cpu"), ds, tracker)
    assert mt.ok
    # A RUNNING run of a killed tuner (its trial is not running) is closed on the next start.
    orphan = Tracker(setup["tracking_uri"], TUNE_EXPERIMENT_PREFIX + "t").start_run(
        {}, tags={"optuna_study": "t", "optuna_trial": "7"})
    rc = main(["tune", "--kind", "transfer", "--robot", "baxter", "--datasize", "60", "--trials", "2",
               "--storage", setup["storage"], "--study", "t", "--dataset", setup["dataset"], "--source", mt.run_id,
               "--hl", "1", "--epochs", "3", "--tracking-uri", setup["tracking_uri"]])
    assert rc == 0
    out = capsys.readouterr().out
    assert '"study": "t"' in out and '"best_params"' in out
    study = load_study("t", setup["storage"])
    assert len(study.trials) == 2 and study.user_attrs["sv_config"]["source"] == mt.run_id
    runs = Tracker(setup["tracking_uri"], TUNE_EXPERIMENT_PREFIX + "t").find_runs({"optuna_study": "t"}, status=None)
    by_id = {r.run_id: r for r in runs}
    assert by_id[orphan.run_id].status == "FAILED"
    trial_runs = [r for r in runs if r.run_id != orphan.run_id]
    assert all(r.params["kind"] == "transfer" and r.params["hl"] == "1" and r.tags["source_run_id"] == mt.run_id
               for r in trial_runs)
    # A transfer study needs its source; a baseline takes none.
    assert main(["tune", "--kind", "transfer", "--robot", "baxter", "--datasize", "60", "--trials", "1",
                 "--storage", setup["storage"], "--dataset", setup["dataset"]]) == 2
    assert main(["tune", "--kind", "baseline", "--robot", "baxter", "--datasize", "60", "--trials", "1",
                 "--storage", setup["storage"], "--dataset", setup["dataset"], "--hl", "1"]) == 2


@pytest.fixture
def small(tmp_path):
    """60 training rows: the validation split is the last 10 (n_val = clip(6, 10, 2000)), n_fit = 50."""
    make_synthetic(tmp_path / "ds", robots=("kuka", "wam"), n_train=60, n_eval=20, seed=0)
    ds = load(tmp_path / "ds")
    assert (ds.n_val, ds.n_fit) == (10, 50)
    return {"dataset": str(tmp_path / "ds"), "storage": f"sqlite:///{tmp_path}/tune.db",
            "tracking_uri": f"sqlite:///{tmp_path}/mlflow.db", "ds": ds, "tmp": tmp_path}


@pytest.mark.timeout(120)
def test_study_selects_on_the_validation_split_not_the_eval_split(small):
    # n_fit itself is the largest accepted size: every training row before the validation split.
    study = tune("baseline", "kuka", 50, 2, small["storage"], study_name="v", dataset=small["dataset"], epochs=3,
                 seed=0, batch_size=5, tracking_uri=small["tracking_uri"])
    assert study.user_attrs["sv_config"]["select_on"] == "val" and summary(study)["select_on"] == "val"
    tracker = Tracker(small["tracking_uri"], TUNE_EXPERIMENT_PREFIX + "v")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert done
    for t in done:
        run_id = t.user_attrs["mlflow_run_id"]
        steps, val = tracker.metric_history(run_id, "val_acc_kuka")
        _, ev = tracker.metric_history(run_id, "eval_acc_kuka")  # still logged, never selected on
        assert steps == [1, 2, 3] and len(ev) == 3
        assert t.value == pytest.approx(val[-1]) and t.value != pytest.approx(ev[-1])
        assert [t.intermediate_values[s] for s in steps] == pytest.approx(val)  # pruning sees validation too
    assert study.best_value == max(t.value for t in done)
    # The value is the accuracy on the validation rows: retraining the best trial gives it again.
    from sv.train import train, val_acc_key

    cfg = TrainConfig("baseline", target="kuka", datasize=50, epochs=3, seed=0, **best_params(study))
    again = train(cfg, small["ds"], validate=True)
    assert again.curves[val_acc_key("kuka")][-1] == pytest.approx(study.best_value)
    assert again.accuracy != pytest.approx(study.best_value)  # the eval accuracy is another number


def test_datasize_overlapping_the_validation_split_is_refused(small, capsys):
    with pytest.raises(ConfigError, match=r"--datasize 51 overlaps the validation split .* last 10 of the 60 "
                                          r"training rows .*n_val = clip\(n_train // 10, 10, 2000\).* n_fit = 50"):
        tune("baseline", "kuka", 51, 1, small["storage"], dataset=small["dataset"], epochs=1,
             tracking_uri=small["tracking_uri"])
    assert not (small["tmp"] / "tune.db").exists()  # refused before any study or trial
    rc = main(["tune", "--kind", "baseline", "--robot", "kuka", "--datasize", "60", "--trials", "1", "--storage",
               small["storage"], "--dataset", small["dataset"], "--epochs", "1", "--tracking-uri", small["tracking_uri"]])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--datasize 60 overlaps the validation split" in err[0]
    assert "n_fit = 50" in err[0] and "pass --datasize <= 50" in err[0]
    assert not (small["tmp"] / "tune.db").exists()


def test_a_study_that_selected_on_the_eval_split_is_not_continued(small):
    # A study made before tuning selected on the validation split records no select_on.
    fake_study(small["storage"], "old", dataset_hash=small["ds"].content_hash)
    assert summary(load_study("old", small["storage"]))["select_on"] == "eval"
    with pytest.raises(ConfigError, match="study old selected on the eval split"):
        tune("baseline", "kuka", 10, 2, small["storage"], study_name="old", dataset=small["dataset"], epochs=8,
             batch_size=1, tracking_uri=small["tracking_uri"])
    assert len(load_study("old", small["storage"]).trials) == 1  # nothing ran


@pytest.mark.faults
def test_tuners_creating_one_new_storage_at_once_all_succeed(tmp_path):
    """Optuna builds a new SQLite schema in steps; two tuners starting together on a new file used to
    crash one of them. The storage is now built aside and linked into place."""
    import subprocess
    import sys
    import time

    # Six tuner processes, each importing sv.tuning and optuna once (the imports are most of the cost on
    # 2 cores); for each round the parent, once all six are idle, sends a new file and a start time 0.5 s
    # ahead, so the six storage_for calls start together.
    code = ("import sys, time; from sv.tuning import storage_for, _optuna\n"
            "optuna = _optuna(); print('ready', flush=True)\n"
            "for line in sys.stdin:\n"
            "    db, t = line.rstrip('\\n').split('\\t'); time.sleep(max(0, float(t) - time.time()))\n"
            "    optuna.create_study(study_name='s', storage=storage_for(db), load_if_exists=True)\n"
            "    print('done', flush=True)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(6)]

    def errors():
        for p in procs:
            p.kill()
        return [p.communicate(timeout=120)[1][-3000:] for p in procs]

    try:
        assert [p.stdout.readline() for p in procs] == ["ready\n"] * 6, errors()
        for round_ in range(2):  # without the fix, 6 at once failed in 4 of 5 rounds on a 2-core box
            db = tmp_path / f"tune{round_}.db"
            start = time.time() + 0.5
            for p in procs:
                p.stdin.write(f"{db}\t{start!r}\n")
                p.stdin.flush()
            assert [p.stdout.readline() for p in procs] == ["done\n"] * 6, errors()
            assert [s.study_name for s in optuna.get_all_study_summaries(f"sqlite:///{db}")] == ["s"]
        outs = [p.communicate(timeout=120)[1] for p in procs]  # closes stdin: the loop ends, the process exits
        assert [p.returncode for p in procs] == [0] * 6, outs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert not list(tmp_path.glob(".tune*.tmp"))  # no temporary file left behind
