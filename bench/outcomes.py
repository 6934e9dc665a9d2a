"""What became of a task: an ``Outcome`` with a ``Status``, and the ``Context`` a worker runs it in."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class Status(enum.StrEnum):
    """An outcome's status. A ``StrEnum``: it equals its text, so MLflow tags, frames and logs read as before."""

    FINISHED = "finished"  # ran now
    DONE = "done"  # a FINISHED run existed
    FAILED = "failed"  # ran and failed, or its earlier attempts are used up
    BLOCKED = "blocked"  # a dependency is not ok
    BUSY = "busy"  # a live invocation elsewhere is running it
    STOPPED = "stopped"  # not started: --time-limit (runs next time)


OK_STATUSES = (Status.FINISHED, Status.DONE)  # the task's result exists
GRID_STATUSES = tuple(Status)  # the counts an invocation logs (n_<status>)
STALE_REASON = "stale: invocation killed"
STOPPED_REASON = "not started: the --time-limit was reached (rerun to resume)"


@dataclass(frozen=True)
class Outcome:
    """What became of one task in one invocation (``status``: a ``Status``)."""

    key: str
    status: str
    run_id: str | None = None
    reason: str | None = None
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status in OK_STATUSES


@dataclass(frozen=True)
class Context:
    """Everything a worker needs besides the task (picklable; no open handles)."""

    tracking_uri: str
    experiment: str
    grid: str
    parent_run_id: str | None = None
    robots_dir: str | None = None
    data_dir: str | None = None
    device: str = "auto"
    threads: int = 1
    progress: bool = False  # the data task's own progress bar (it runs alone: nothing else is ready)
    data_path: str | None = None  # a dataset pinned with --data: used instead of generating
    reuse: tuple[str, ...] = ()  # finished datasets whose labels the data task takes (--reuse; checked up front)
