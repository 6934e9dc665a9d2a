"""The Ray executor runs the tiny grid on a local 2-CPU Ray instance and gives the local executor's tables.

The local executor's values are tests/data/expected_tiny.json (written by the local
executor, see tests/e2e/test_report_regression.py); training runs with one torch thread
per task either way, so the numbers do not depend on the executor.
"""


import pytest

ray = pytest.importorskip("ray")

from sv_bench.executors.base import make_executor

from sv_bench.run import run_grid  # noqa: E402
from sv_bench.grids import get  # noqa: E402
from sv_bench.executors.ray import RayExecutor  # noqa: E402
from sv_bench.reports.grid import build_report  # noqa: E402
from sv_bench.tables import recompute  # noqa: E402
from sv_bench.outcomes import Outcome
from sv_bench.tasks import Task  # noqa: E402
from sv.tracking import Tracker  # noqa: E402
from tests.e2e.test_report_regression import _values, assert_matches_expected  # noqa: E402


def _double(task, deps):
    return Outcome(task.key, "finished", info={"deps": sorted(deps)})


def test_make_executor_names():
    assert isinstance(make_executor("ray", workers=2), RayExecutor)
    with pytest.raises(Exception, match="unknown executor"):
        make_executor("slurm")


@pytest.mark.timeout(240)
def test_tiny_grid_on_local_ray_matches_local_executor(tmp_path):
    grid = get("tiny")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    with RayExecutor(workers=2, num_cpus=2) as ex:
        res = run_grid(grid, workers=2, tracking_uri=uri, data_dir=tmp_path / "data", progress=False, executor=ex)
        n_tasks = len(grid.stage1(1, "x")) + len(grid.stage2({2: (1, 1)}, 1, "x"))
        assert res.count("finished") == n_tasks and res.selection == {2: (1, 1)}
        # Resume rules are run_grid's: a second invocation finds every task done and runs nothing.
        again = run_grid(grid, workers=2, tracking_uri=uri, data_dir=tmp_path / "data", progress=False, executor=ex)
        assert again.count("done") == n_tasks and again.count("finished") == 0
        # Dependencies: a task whose dependency failed is blocked, never submitted.
        a, b = Task("baseline", target="kuka", datasize=1, epochs=1), Task("baseline", target="wam", datasize=1, epochs=1)
        b = Task("baseline", target="wam", datasize=1, epochs=1, needs=(a.key,))
        out = ex.run([b], _double, done={a.key: Outcome(a.key, "failed")})
        assert out[b.key].status == "blocked"
        out = ex.run([a, b], _double)
        assert out[b.key].info == {"deps": [a.key]}
    assert not ray.is_initialized()
    tracker = Tracker(uri)
    runs = tracker.children(res.parent_run_id)
    assert len(runs) == n_tasks and all(r.status == "FINISHED" for r in runs)

    folder = build_report(grid, tracking_uri=uri, out=tmp_path / "report")
    for name, text in recompute(folder).items():
        assert (folder / name).read_text() == text
    assert_matches_expected(_values(folder))
