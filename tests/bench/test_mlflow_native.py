"""Runs of `sv-bench train` and of a grid are found by the same MLflow filters (task key, kind, dataset)."""

import pytest

from sv.tracking import DEFAULT_EXPERIMENT, EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, Tracker
from sv_bench.cli import main
from sv_bench.grids import get
from sv_bench.run import run_grid


@pytest.fixture
def mlflow_at(monkeypatch):
    """mlflow's fluent API pointed at a store for one test (its URI is process-global)."""
    import mlflow

    def point(uri: str):
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)  # restored after the test
        mlflow.set_tracking_uri(uri)
        return mlflow

    yield point
    mlflow.set_tracking_uri(None)


@pytest.mark.timeout(300)
def test_train_and_grid_runs_are_found_by_task_key_kind_and_dataset(tmp_path, mlflow_at):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    res = run_grid(get("tiny"), tracking_uri=uri, data_dir=tmp_path / "data", progress=False, workers=1,
                   kinds=("baseline",))
    assert res.count("finished") > 1
    tracker = Tracker(uri, create=False)
    folder = next(r.tags["dataset_path"] for r in tracker.find_runs({"sv_kind": "data"}))
    rc = main(["train", "baseline", "--dataset", folder, "--robot", "kuka", "--datasize", "10", "--epochs", "2",
               "--device", "cpu", "--tracking-uri", uri, "--quiet"])
    assert rc == 0
    hand = [r for r in tracker.find_runs({"sv_kind": "baseline"}) if "sv_grid" not in r.tags]
    assert len(hand) == 1 and hand[0].tags["task_key"].startswith("baseline/")

    mlflow = mlflow_at(uri)
    found = mlflow.search_runs(experiment_names=[DEFAULT_EXPERIMENT], filter_string="tags.task_key LIKE 'baseline/%'")
    grid_runs = found[found["tags.sv_grid"] == "tiny"]
    assert hand[0].run_id in set(found["run_id"]) and len(grid_runs) == res.count("finished") - 1  # less the data task
    assert set(found["tags.sv_kind"]) == {"baseline"} and set(found["tags.sv_protocol"]) == {"paper"}
    labels = {t.key: t.label() for t in get("tiny").stage1(1, get("tiny").data_id(None))}
    assert all(r["tags.mlflow.runName"] == labels[r["tags.task_key"]] for _, r in grid_runs.iterrows())  # today's names
    assert hand[0].tags["mlflow.runName"] == "baseline-kuka-n10-s0"

    # Both kinds of run read the same dataset: one digest, the rows in the name.
    digest = tracker.inputs(hand[0].run_id)[0].digest
    same = mlflow.search_runs(experiment_names=[DEFAULT_EXPERIMENT],
                              filter_string=f"datasets.digest = '{digest}' and datasets.name LIKE '%/train[:10]'")
    assert hand[0].run_id in set(same["run_id"]) and (same["tags.sv_grid"] == "tiny").any()
    assert mlflow.get_experiment_by_name(DEFAULT_EXPERIMENT).tags[EXPERIMENT_KIND_TAG] == EXPERIMENT_KIND
