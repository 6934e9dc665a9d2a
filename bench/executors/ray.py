"""Run a grid's tasks as Ray tasks (``sv-bench run --executor ray [--address ADDR]``).

``RayExecutor`` implements the executor interface of ``sv_bench.executors.base``
(``run(tasks, fn, done=None, on_done=None)``) with the same rules as the local
executor: a task is submitted once all its dependencies have an outcome; a task
whose dependency is not ok is ``blocked`` without running; tasks are submitted in
list order (priority). Each task is one ``ray.remote`` call declaring its
resources: ``num_cpus`` = the torch threads of a task (``threads``, default 1) and
``num_gpus`` = ``gpus_per_task`` (default 1 on a cuda device, else 0), so Ray
places them on a cluster by resources. The resume rules (skip FINISHED runs, mark
stale RUNNING runs) live in ``sv_bench.run.run_grid`` and are unchanged: only the
place where ``fn(task, deps)`` runs differs.

With no ``address`` a local Ray instance is started (``ray.init(num_cpus=...)``,
no dashboard) and shut down by ``close()``; with an address (``auto``,
``ray://host:10001`` or ``host:6379``) the executor connects to that cluster and
only disconnects. Workers must be able to import ``sv`` and ``sv_bench`` and reach the tracking
URI (use an MLflow tracking server, ``http://...``, for a multi-host cluster: a
sqlite file is only shared on one host). A worker that dies (node lost, OOM kill)
gives a ``failed`` outcome for its task; rerunning the grid retries it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from sv.errors import ConfigError, failure_reason

from ..outcomes import Outcome
from ..tasks import Task
from .base import Ledger


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'ray>=2.40'") from None
    return ray


@dataclass
class RayExecutor:
    """Ray tasks; ``workers``: at most this many tasks in flight (None: as many as Ray's CPUs allow)."""

    address: str | None = None
    workers: int | None = None
    threads: int = 1
    gpus_per_task: float = 0.0
    num_cpus: int | None = None  # of a local instance (default: workers, else os.cpu_count())
    _started: bool = field(default=False, init=False, repr=False)
    _remote: object = field(default=None, init=False, repr=False)

    def _init(self):
        ray = _ray()
        if not ray.is_initialized():
            env = {k: v for k, v in os.environ.items() if k.startswith("SV_BENCH_") or k == "MPLBACKEND"}
            runtime_env = {"env_vars": env} if env else None
            if self.address:
                ray.init(address=self.address, runtime_env=runtime_env, log_to_driver=False)
            else:
                n = self.num_cpus or self.workers or os.cpu_count() or 1
                ray.init(num_cpus=n, num_gpus=0 if not self.gpus_per_task else None, include_dashboard=False,
                         runtime_env=runtime_env, log_to_driver=False, configure_logging=False,
                         object_store_memory=128 * 1024 * 1024)
            self._started = True
        return ray

    def _submit(self, ray, fn, task, deps):
        if self._remote is None:
            self._remote = ray.remote(max_retries=0)(_run_one)
        opts = {"num_cpus": max(1, self.threads), "num_gpus": self.gpus_per_task}
        return self._remote.options(name=task.label()[:100], **opts).remote(fn, task, deps)

    def close(self, wait: bool = True) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False
            self._remote = None

    def kill(self) -> None:
        self.close(wait=False)

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def run(self, tasks: Sequence[Task], fn: Callable[[Task, Mapping[str, Outcome]], Outcome],
            done: Mapping[str, Outcome] | None = None,
            on_done: Callable[[Task, Outcome], None] | None = None) -> dict[str, Outcome]:
        book = Ledger(tasks, done, on_done)
        if not book.pending:
            return book.results
        ray = self._init()
        limit = self.workers or 10**9
        running: dict[object, Task] = {}
        try:
            while book.pending or running:
                for task in book.runnable():
                    if len(running) >= limit:
                        break
                    book.pending.remove(task)
                    running[self._submit(ray, fn, task, book.deps(task))] = task
                if not running:
                    continue
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    task = running.pop(ref)
                    try:
                        out = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - worker died, task raised past execute()
                        out = Outcome(task.key, "failed", reason=failure_reason(exc, "ray: "))
                    book.finish(task, out)
        except BaseException:
            for ref in running:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001
                    pass
            raise
        return book.results


def _run_one(fn, task, deps):
    return fn(task, deps)
