"""``sv-bench run --tuned``: grid baselines with an Optuna study's best hyperparameters (issue #7)."""

import json
from pathlib import Path

import pandas as pd
import pytest

from sv_bench.cli import main
from sv_bench.run import run_grid
from sv_bench.grids import get
from sv_bench.reports.grid import TUNED_FILE, build_report
from sv_bench.tables import recompute
from sv_bench.tasks import Task
from sv.tracking import Tracker
from sv.tuning import best_params, tune
from sv_bench.reports.tuned import compare_grid
from tests.conftest import copy_tiny_store, fake_study

ROOT = Path(__file__).resolve().parents[2]
COMMITTED = ROOT / "reports" / "tuned_vs_untuned" / "grid"
STUDY = "baseline-kuka-n10"  # the default name for the tiny grid's kuka baseline at its reduced size


@pytest.fixture(scope="module")
def store(tmp_path_factory, tiny_store):
    """The tiny grid run untuned, and a 3-trial study of its kuka baseline at n=10 (the grid's epochs, dataset).

    The untuned run is a copy of the session's tiny store (tests/conftest.py): the tuned run adds runs to it.
    """
    tmp = tmp_path_factory.mktemp("tuned")
    grid = get("tiny")
    untuned = copy_tiny_store(tiny_store, tmp / "store")
    uri, res = untuned.uri, untuned.result
    assert res.count("finished") == len(res.outcomes)
    tracker = Tracker(uri)
    data_run = tracker.find_run(grid.data_task(grid.data_id()).key)
    storage = f"sqlite:///{tmp}/tune.db"
    study = tune("baseline", "kuka", 10, 3, storage, dataset=data_run.tags["dataset_path"], epochs=grid.epochs,
                 batch_size=grid.batch_size(10), tracking_uri=f"sqlite:///{tmp}/tune-mlflow.db", threads=1)
    return {"tmp": tmp, "uri": uri, "untuned": res, "storage": storage, "best": best_params(study),
            "dataset_hash": data_run.tags["dataset_hash"], "grid": grid}


def test_untuned_task_keys_are_unchanged():
    grid = get("smoke")
    keys = [t.key for t in grid.stage1(1, "x")]
    assert keys == [t.key for t in grid.stage1(1, "x", {})] == [t.key for t in grid.stage1(1, "x", None)]
    assert "baseline/tgt=kuka/n=100/ep=12/bs=4/seed=0/data=x" in keys
    t = Task("baseline", target="kuka", datasize=100, epochs=12, batch_size=8, lr=0.03, adagrad_init=0.5,
             tuned_study="s")
    assert t.key == "baseline/tgt=kuka/n=100/ep=12/bs=8/lr=0.03/ai=0.5/seed=0/data="
    assert t.tags()["sv_tuned_study"] == "s" and t.label().endswith("-tuned")
    assert (t.train_config().lr, t.train_config().adagrad_init, t.train_config().batch_size) == (0.03, 0.5, 8)


@pytest.mark.timeout(300)
def test_tuned_grid_trains_tuned_baselines_as_new_tasks(store, tmp_path, monkeypatch):
    grid, uri, best = store["grid"], store["uri"], store["best"]
    untuned = store["untuned"].outcomes
    res = run_grid(grid, workers=2, tracking_uri=uri, progress=False, tuned=[STUDY], tune_storage=store["storage"])
    tuned_keys = [k for k in res.outcomes if k not in untuned]
    assert len(tuned_keys) == 1 and res.outcomes[tuned_keys[0]].status == "finished"
    key = tuned_keys[0]
    assert key.startswith("baseline/tgt=kuka/n=10/") and f"/lr={best['lr']!r}/ai={best['adagrad_init']!r}/" in key
    assert f"/bs={best['batch_size']}/" in key
    # Everything else (the other baselines, every MT-Net and transfer) was reused, not retrained.
    assert all(o.status == "done" for k, o in res.outcomes.items() if k != key)
    transfers = {k: o.run_id for k, o in untuned.items() if k.startswith("transfer/")}
    assert {k: o.run_id for k, o in res.outcomes.items() if k.startswith("transfer/")} == transfers
    # The tuned baseline was trained with the study's best values (MLflow params), and says so.
    tracker = Tracker(uri)
    run = tracker.get_run(res.outcomes[key].run_id)
    assert float(run.params["lr"]) == best["lr"] and float(run.params["adagrad_init"]) == best["adagrad_init"]
    assert int(run.params["batch_size"]) == best["batch_size"]
    assert run.tags["sv_tuned_study"] == STUDY and run.tags["task_key"] == key and run.tags["sv_kind"] == "baseline"
    assert tracker.get_run(res.parent_run_id).tags["sv_tuned"] == f"kuka:n10={STUDY}"
    untuned_key = next(k for k in untuned if k.startswith("baseline/tgt=kuka/n=10/"))
    assert "/lr=" not in untuned_key and untuned_key != key
    assert tracker.find_run(untuned_key).run_id == untuned[untuned_key].run_id  # the untuned baseline is still there
    # `auto` finds the same study by its default name; a rerun does nothing.
    again = run_grid(grid, workers=1, tracking_uri=uri, progress=False, tuned=["auto"], tune_storage=store["storage"])
    assert again.count("done") == len(again.outcomes) and again.outcomes[key].run_id == res.outcomes[key].run_id

    # The report of the tuned run (its own default folder) pairs the transfers with the tuned baseline.
    monkeypatch.chdir(tmp_path)
    folder = build_report(grid, tracking_uri=uri, tuned=[STUDY], tune_storage=store["storage"])
    assert folder == Path("reports") / "tiny-tuned"
    readme = (folder / "README.md").read_text()
    assert "## Tuned baselines" in readme and f"`{STUDY}`" in readme and "optimistically biased" in readme
    hp = pd.read_csv(folder / TUNED_FILE)
    assert hp.iloc[0]["study"] == STUDY and hp.iloc[0]["batch_size"] == best["batch_size"]
    assert json.loads((folder / "spec.json").read_text())["tuned"][0]["lr"] == best["lr"]
    occ = pd.read_csv(folder / "occurrences.csv", dtype=str, keep_default_na=False)
    kuka = occ[(occ["target"] == "kuka") & (occ["datasize"] == "10")]
    assert len(kuka) and set(kuka["baseline_run_id"]) == {res.outcomes[key].run_id}
    assert set(occ["transfer_run_id"]) <= set(transfers.values())
    for name, text in recompute(folder).items():
        assert (folder / name).read_text() == text

    # Side by side with the untuned report.
    plain = build_report(grid, tracking_uri=uri, out=tmp_path / "untuned")
    cmp = compare_grid(plain, folder, out=tmp_path / "cmp")
    t4 = pd.read_csv(cmp / "table4.csv", dtype=str, keep_default_na=False)
    row = t4[(t4["row"] == "baseline (all robots)") & (t4["datasize"] == "10")].iloc[0]
    assert row["untuned"] != "" and row["tuned"] != ""
    assert "survive" in (cmp / "README.md").read_text() and (cmp / "table3.csv").is_file()
    occ_cmp = pd.read_csv(cmp / "occurrences.csv", dtype=str)
    assert (occ_cmp["same_transfer_run"] == "1").all()



def _n_runs(uri: str) -> int:
    return sum(len(Tracker(uri, exp).find_runs(status=None)) for exp in ("sv-bench",))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("field,value", [("kind", "transfer"), ("robot", "baxter"), ("datasize", 20),
                                         ("epochs", 4), ("dataset_hash", "0" * 64)])
def test_mismatched_study_is_refused_in_one_line(store, tmp_path, capsys, field, value):
    storage = f"sqlite:///{tmp_path}/bad.db"
    name = f"bad-{field}"
    fake_study(storage, name, **{"dataset_hash": store["dataset_hash"], field: value})
    before = _n_runs(store["uri"])
    for cmd in (["run", "--quiet"], ["tasks"], ["report", "--out", str(tmp_path / "rep")]):
        rc = main([*cmd, "--grid", "tiny", "--tuned", name, "--tune-storage", storage, "--tracking-uri", store["uri"]])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1, (cmd, err)
        assert err[0].startswith("sv-bench: error: study ") and name in err[0] and f"{field} is" in err[0]
    assert _n_runs(store["uri"]) == before and not (tmp_path / "rep").exists()
    # The same study with the grid's config is accepted (the check is on the field, not the study).
    good = f"good-{field}"
    fake_study(storage, good, dataset_hash=store["dataset_hash"])
    assert main(["tasks", "--grid", "tiny", "--tuned", good, "--tune-storage", storage,
                 "--tracking-uri", store["uri"]]) == 0
    assert "/lr=0.05/ai=0.2/" in capsys.readouterr().out


def test_tuned_option_errors(store, tmp_path, capsys):
    uri = store["uri"]
    missing = tmp_path / "missing.db"
    cases = [(["--tuned", STUDY], "--tuned needs --tune-storage"),
             (["--tune-storage", store["storage"]], "needs --tuned STUDY"),
             (["--tuned", STUDY, "--tune-storage", f"sqlite:///{missing}"], "no such file"),
             (["--tuned", "nope", "--tune-storage", store["storage"]], "no Optuna study 'nope'")]
    for extra, msg in cases:
        assert main(["tasks", "--grid", "tiny", "--tracking-uri", uri, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert not missing.exists()


@pytest.mark.skipif(not (COMMITTED / "README.md").is_file(), reason="no committed grid-level comparison")
def test_committed_grid_comparison_recomputes_exactly(tmp_path):
    from tests.e2e.test_report_regression import assert_recomputed

    for side in ("untuned", "tuned"):
        for name, text in recompute(COMMITTED / side).items():
            assert_recomputed(name, (COMMITTED / side / name).read_text(), text, side)
    out = compare_grid(COMMITTED / "untuned", COMMITTED / "tuned", out=tmp_path)
    for name in ("table3.csv", "table4.csv", "occurrences.csv", "baselines.csv"):
        assert_recomputed(name, (COMMITTED / name).read_text(), (out / name).read_text(), "tuned_vs_untuned/grid")
