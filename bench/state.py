"""What the tracking store holds for each task key: finished, failed, running, stale; whose invocation is alive."""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from .outcomes import STALE_REASON


def _pid_start(pid: int) -> str | None:
    """Start time of a process (clock ticks since boot), to tell a reused pid apart; None if gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def owner_tags() -> dict[str, str]:
    """Tags naming this process, put on an invocation's parent run."""
    return {"sv_host": socket.gethostname(), "sv_pid": str(os.getpid()), "sv_pid_start": _pid_start(os.getpid()) or ""}


def owner_alive(tags: Mapping[str, str]) -> bool | None:
    """True/False for a process on this host; None when it ran on another host (unknown)."""
    if tags.get("sv_host") != socket.gethostname():
        return None if tags.get("sv_host") else False
    try:
        pid = int(tags.get("sv_pid", ""))
    except ValueError:
        return False
    start = _pid_start(pid)
    return start is not None and start == tags.get("sv_pid_start", start)


@dataclass
class TaskState:
    """What the tracking store holds for one task key."""

    key: str
    finished: list = field(default_factory=list)  # RunRecords, newest first
    failed: list = field(default_factory=list)  # genuine failures (not stale, not killed)
    running: list = field(default_factory=list)  # live elsewhere
    stale: list = field(default_factory=list)  # RUNNING but their invocation is gone
    other: list = field(default_factory=list)  # KILLED, stale-marked FAILED

    def status(self, max_attempts: int) -> str:
        if self.finished:
            return "done"
        if self.running:
            return "running"
        if len(self.failed) >= max_attempts:
            return "failed"
        if self.stale:
            return "stale"
        return "retry" if self.failed else "pending"

    @property
    def reason(self) -> str | None:
        return self.failed[0].tags.get("failure_reason") if self.failed else None


def _stale(run, parents: Mapping[str, object], reclaim: bool) -> bool:
    if reclaim:
        return True
    owner = run if run.tags.get("sv_role") == "invocation" else parents.get(run.parent_run_id)
    if owner is None:
        return True  # no invocation to ask: the process that started it is gone
    if owner is not run and owner.status != "RUNNING":
        return True  # the invocation ended but left this run open (its worker died)
    return owner_alive(owner.tags) is False


def scan(tracker, keys: Sequence[str], *, reclaim: bool = False) -> dict[str, TaskState]:
    """Read every run of the experiment once and sort the runs of ``keys`` by state."""
    runs = tracker.find_runs({}, status=None)
    by_id = {r.run_id: r for r in runs}
    states = {k: TaskState(k) for k in keys}
    for r in runs:
        st = states.get(r.tags.get("task_key"))
        if st is None:
            continue
        if r.status == "FINISHED":
            st.finished.append(r)
        elif r.status == "RUNNING":
            (st.stale if _stale(r, by_id, reclaim) else st.running).append(r)
        elif r.status == "FAILED" and not str(r.tags.get("failure_reason", "")).startswith("stale:"):
            st.failed.append(r)
        else:
            st.other.append(r)
    return states


def stale_invocations(tracker, grid: str, *, reclaim: bool = False) -> list:
    """RUNNING parent runs of ``grid`` whose process is gone."""
    runs = tracker.find_runs({"sv_role": "invocation", "sv_grid": grid}, status="RUNNING")
    return [r for r in runs if _stale(r, {}, reclaim)]


def mark_failed(tracker, run_id: str, reason: str = STALE_REASON) -> None:
    """End a run FAILED with ``reason`` (used for runs left RUNNING by a killed invocation)."""
    tracker.end_run(run_id, "failed", reason)
