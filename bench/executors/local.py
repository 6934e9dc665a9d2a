"""``LocalExecutor``: tasks in this process (workers=1) or in a spawn pool of worker processes."""

from __future__ import annotations

import concurrent.futures as cf
from dataclasses import dataclass, field

from ..outcomes import Outcome, Status
from ..tasks import Task
from .base import Ledger, torch_threads
from .procs import SpawnPool, collect


@dataclass
class LocalExecutor:
    """Run on this machine: in-process (workers=1) or in a spawn process pool (``procs.SpawnPool``).

    The pool is started on first use and kept across ``run`` calls (a grid's two
    stages share it: workers keep their open tracking store and dataset); ``close()``
    ends it."""

    workers: int = 1
    threads: int = 1
    deadline: float | None = None  # time.monotonic() after which no task is started (--time-limit)
    _procs: SpawnPool | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        self._procs = SpawnPool(self.workers, self.threads)

    def close(self, wait: bool = True) -> None:
        self._procs.close(wait=wait)

    def kill(self) -> None:
        self._procs.kill()

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close(wait=exc[0] is None)

    def run(self, tasks, fn, done=None, on_done=None) -> dict[str, Outcome]:
        book = Ledger(tasks, done, on_done)
        if self.workers <= 1:
            with torch_threads(self.threads):
                while book.pending and not book.stop_if_past(self.deadline):
                    for task in book.runnable()[:1]:
                        book.pending.remove(task)
                        book.finish(task, fn(task, book.deps(task)))
            return book.results

        pool = self._procs.get()
        running: dict[cf.Future, Task] = {}
        try:
            while book.pending or running:
                book.stop_if_past(self.deadline)
                for task in book.runnable():
                    if len(running) >= self.workers:
                        break
                    book.pending.remove(task)
                    running[pool.submit(fn, task, book.deps(task))] = task
                if not running:
                    continue
                finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                collect(finished, running, self._procs, book.finish,
                        lambda task, reason: book.finish(task, Outcome(task.key, Status.FAILED, reason=reason)))
                pool = self._procs.get()  # the same pool, or a fresh one when a worker died
        except BaseException:
            self.kill()
            raise
        return book.results
