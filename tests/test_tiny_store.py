"""The session's shared tiny grid (tests/conftest.py ``tiny_store``) and its private copies.

Tests that only read the tiny grid's results share one run per session; tests that write
take ``tiny_store_copy``. These tests guard that arrangement: the shared store holds one
finished invocation of the whole grid, and a copy is a store of its own (artifacts and
dataset included), so writing through it never reaches the shared one.
"""

from pathlib import Path

import torch

from sv.tracking import Tracker
from tests.conftest import _store_fingerprint


def test_shared_store_is_one_finished_invocation_of_the_tiny_grid(tiny_store):
    grid, res = tiny_store.grid, tiny_store.result
    tracker = Tracker(tiny_store.uri)
    invocations = tracker.find_runs({"sv_role": "invocation", "sv_grid": grid.name}, status=None)
    assert [r.run_id for r in invocations] == [res.parent_run_id] and invocations[0].status == "FINISHED"
    children = tracker.children(res.parent_run_id)
    assert sorted(r.tags["task_key"] for r in children) == sorted(res.outcomes)
    assert all(r.status == "FINISHED" for r in children) and res.count("finished") == len(res.outcomes)
    data_run = tracker.find_run(grid.data_task(grid.data_id()).key)
    assert Path(data_run.tags["dataset_path"]) == tiny_store.dataset
    assert tiny_store.dataset.resolve().is_relative_to(tiny_store.data_dir.resolve())
    assert (tiny_store.dataset / "meta.json").is_file()


def test_copy_is_a_store_of_its_own(tiny_store, tiny_store_copy):
    copy, grid = tiny_store_copy, tiny_store.grid
    before = _store_fingerprint(tiny_store)
    assert copy.root != tiny_store.root and copy.result is tiny_store.result
    tracker = Tracker(copy.uri)
    runs = tracker.find_runs({}, status=None)
    assert {r.run_id for r in runs} == {r.run_id for r in Tracker(tiny_store.uri).find_runs({}, status=None)}
    # Every location the database holds now points into the copy.
    own = copy.root.resolve().as_uri() + "/"
    assert tracker.client.get_experiment(tracker.experiment_id).artifact_location.startswith(own)
    assert all(tracker.client.get_run(r.run_id).info.artifact_uri.startswith(own) for r in runs)
    data_run = tracker.find_run(grid.data_task(grid.data_id()).key)
    assert Path(data_run.tags["dataset_path"]) == copy.dataset and (copy.dataset / "meta.json").is_file()
    assert copy.dataset.resolve().is_relative_to(copy.root.resolve())
    transfer = next(o.run_id for k, o in copy.result.outcomes.items() if k.startswith("transfer/"))
    assert tracker.load_state_dict(transfer)  # the models came along
    # Writing through the copy leaves the shared store as it was.
    with tracker.start_run({"kind": "baseline"}, tags={"task_key": "copy-only"}) as run:
        run.log_state_dict({"w": torch.zeros(2)})
    assert tracker.find_run("copy-only").run_id == run.run_id
    assert Tracker(tiny_store.uri).find_run("copy-only", status=None) is None
    assert list(copy.root.glob(f"mlartifacts/{run.run_id}/artifacts/*"))
    assert _store_fingerprint(tiny_store) == before
