"""``sv-bench tasks``: every task of a grid with what the tracking store holds for it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sv import settings
from sv.errors import ConfigError
from sv.tracking import DEFAULT_EXPERIMENT

from . import selection
from .collect import collect_runs
from .run import DEFAULT_MAX_ATTEMPTS
from .session import GridSession
from .state import scan
from .tasks import Task


@dataclass
class TaskRow:
    task: Task
    status: str  # done | pending | retry | stale | running | failed | waiting
    run_id: str | None
    reason: str | None


def task_table(grid, *, seeds: int = 1, tracking_uri=None, experiment: str | None = None, robots_dir=None,
               max_attempts: int = DEFAULT_MAX_ATTEMPTS, data=None, tuned=(), tune_storage: str | None = None,
               data_dir=None) -> tuple[list[TaskRow], dict | None, str]:
    """Every task of the grid with its status (``sv-bench tasks``); stage 2 once selectable.

    Returns (rows, selection or None, note about stage 2)."""
    if max_attempts < 1:
        raise ConfigError(f"--max-attempts must be >= 1, got {max_attempts}")
    # A reader: the store is only read (it may be read-only) and never created; none yet: all pending.
    session = GridSession.open(grid, seeds=seeds, tracking_uri=tracking_uri, experiment=experiment,
                               robots_dir=robots_dir, data_dir=data_dir, data=data, tuned=tuned,
                               tune_storage=tune_storage, create=False, optional=True)
    if session.tracker is None:
        rows = [TaskRow(t, "pending", None, None) for t in session.stage1()]
        return rows, None, (f"no MLflow store or experiment at {settings.tracking_uri(tracking_uri)} yet "
                            f"(experiment {experiment or DEFAULT_EXPERIMENT!r}): every task is pending; stage 2 "
                            "is listed once the stage-1 baselines and transfers are done or failed")
    rows = _rows(session.tracker, session.stage1(), max_attempts)
    needed = [r for r in rows if r.task.kind in selection.INPUT_KINDS]
    open_ = [r for r in needed if r.status not in ("done", "failed")]
    if open_:
        return rows, None, (f"stage 2 (reduced-data transfers of the selected triplets) is listed once the "
                            f"{len(needed)} stage-1 baselines and transfers are done or failed "
                            f"({len(open_)} still open)")
    chosen, stage2 = selection.stage2(session, collect_runs(session.tracker, [r.task for r in needed]))
    return rows + _rows(session.tracker, stage2, max_attempts), chosen, ""


def _rows(tracker, tasks: Sequence[Task], max_attempts: int) -> list[TaskRow]:
    states = scan(tracker, [t.key for t in tasks])
    out = []
    for t in tasks:
        st = states[t.key]
        status = st.status(max_attempts)
        run = (st.finished or st.running or st.failed or st.stale or [None])[0]
        out.append(TaskRow(t, status, run.run_id if run else None, st.reason if status in ("failed", "retry") else None))
    return out
