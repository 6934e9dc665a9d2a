"""Processes logging one new MLflow dataset at once (a race first seen as a failed CI run).

Grid workers (``BatchedExecutor(workers=2)``, Ray, ``LocalExecutor``) log the dataset inputs of their
runs to one store; the first runs to read a new slice race to insert its dataset record. The store
looks the record up and inserts it when absent, so without ``TrackedRun.log_inputs``' retry one writer
fails on the unique key and its whole training group ends FAILED. Here several spawn processes, held
at a barrier, log the same fresh datasets round after round: every run must end with its inputs.
"""

import multiprocessing as mp

import pytest

from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.runs import data_inputs
from sv.tracking import Tracker

pytestmark = pytest.mark.faults
PROCS, ROUNDS = 4, 12


def _writer(uri, folder, barrier, retries, queue):
    import sv.tracking

    sv.tracking.INPUT_RETRIES = retries  # 1: the store's behaviour without the retry (to see the race)
    tracker, ds = Tracker(uri, "race"), load(folder)
    failures = 0
    for n in range(1, ROUNDS + 1):
        run = tracker.start_run({"round": str(n)})
        barrier.wait()
        try:
            run.log_inputs(data_inputs(ds, n))  # train[:n] is new in every round: all insert it at once
        except Exception:  # noqa: BLE001 - counted, the test decides
            failures += 1
        run.end()
    queue.put(failures)


def run_writers(tmp_path, retries=None):
    import sv.tracking

    make_synthetic(tmp_path / "ds", n_train=50, n_eval=10)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    Tracker(uri, "race")  # the store and experiment exist before the writers start
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(PROCS), ctx.Queue()
    procs = [ctx.Process(target=_writer, args=(uri, str(tmp_path / "ds"), barrier,
                                               retries or sv.tracking.INPUT_RETRIES, queue)) for _ in range(PROCS)]
    for p in procs:
        p.start()
    failures = [queue.get(timeout=300) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    return uri, failures


def test_concurrent_writers_of_one_new_dataset_all_log_it(tmp_path):
    uri, failures = run_writers(tmp_path)
    assert failures == [0] * PROCS
    tracker = Tracker(uri, "race")
    runs = tracker.find_runs({}, status=None)
    assert len(runs) == PROCS * ROUNDS
    for r in runs:
        n = int(r.params["round"])
        assert sorted(d.name for d in tracker.inputs(r.run_id)) == ["ds/eval", f"ds/train[:{n}]"]
