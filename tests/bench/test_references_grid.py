"""Reference estimators as tasks of a grid: one MLflow run each, in the report's tables and tested claims."""

import dataclasses
import math

import pandas as pd
import pytest

from sv.datasets import load
from sv.references import accuracy, fit
from sv.tracking import Tracker
from sv_bench.grids import GRIDS, get, register
from sv_bench.reports.grid import build_report
from sv_bench.run import run_grid

ESTIMATORS = ("constant", "metric", "ridge")


@pytest.fixture(scope="module")
def refs_grid():
    grid = register(dataclasses.replace(get("tiny"), name="tiny-refs", references=ESTIMATORS))
    yield grid
    GRIDS.pop(grid.name)


def test_reference_tasks_run_log_and_reach_the_report(refs_grid, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    res = run_grid(refs_grid, workers=1, progress=False, tracking_uri=uri, data_dir=tmp_path / "data")
    refs = {k: o for k, o in res.outcomes.items() if k.startswith("reference/")}
    sizes = (refs_grid.full_size, *refs_grid.small_sizes)
    assert len(refs) == len(ESTIMATORS) * len(sizes) * len(refs_grid.robots)
    assert all(o.status == "finished" for o in refs.values())

    # Each run's accuracy is the estimator's, recomputed here from the dataset (nothing else feeds the tables).
    tracker = Tracker(uri)
    data = next(o for k, o in res.outcomes.items() if k.startswith("data/"))
    ds = load(data.info["dataset"])
    key = f"reference/est=ridge/tgt=wam/n={refs_grid.full_size}/seed=0/data={refs_grid.data_id()}"
    run = tracker.find_run(key)
    assert run.params["kind"] == "reference" and run.params["estimator"] == "ridge"
    want = accuracy(fit("ridge", ds.inputs("train"), ds.labels("train", "wam"))(ds.inputs("eval")),
                    ds.labels("eval", "wam"))
    assert tracker.metric_history(run.run_id, "eval_acc_wam")[1] == [pytest.approx(want, abs=1e-9)]

    folder = build_report(refs_grid, tracking_uri=uri, out=tmp_path / "report")
    table = pd.read_csv(folder / "references.csv")
    assert sorted(set(table["estimator"])) == sorted(ESTIMATORS)
    assert sorted(set(table["datasize"])) == sorted(sizes)
    assert (table.groupby("datasize")["best"].sum() == 1).all()
    t4 = pd.read_csv(folder / "table4.csv")
    best_rows = t4[t4["model"].str.startswith("reference:")]
    assert len(best_rows) == len(sizes)
    tested = pd.read_csv(folder / "claims_tested.csv")
    assert set(tested["id"]) == {"baseline_beats_best_reference", "transfer_beats_baseline",
                                 "transfer_beats_best_reference"}
    assert set(tested["verdict"]) <= {"holds", "fails", "not significant"}
    assert all(math.isfinite(x) for x in tested["mean_diff"])
    text = (folder / "README.md").read_text()
    assert "## References: what a learned model has to beat" in text and "Best reference" in text
