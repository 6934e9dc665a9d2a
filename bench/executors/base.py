"""The executor interface, the bookkeeping every executor shares, and the registry of executors.

Executor interface (a Ray or Slurm executor plugs in here)::

    class Executor(Protocol):
        def run(self, tasks, fn, done=None, on_done=None) -> dict[str, Outcome]

``fn(task, deps)`` runs one task and returns its ``Outcome`` (``deps``: the
outcomes of ``task.needs``); it is a picklable ``functools.partial`` of
``sv_bench.runners.execute``, so an executor only ships (task, deps) to a worker. A task
runs once all its dependencies are ok; a task whose dependency failed is
``blocked`` without running. ``done`` holds outcomes of tasks outside ``tasks``
(earlier stages, tasks skipped as already done).

``LocalExecutor(workers=K)``: K = 1 runs tasks in this process; K > 1 uses a
``ProcessPoolExecutor`` with the spawn start method. Workers run with
``torch.set_num_threads(threads)`` (default 1, also for K = 1, so that results do
not depend on K) and die with the invocation (Linux ``PR_SET_PDEATHSIG``, and a
watchdog thread elsewhere), so a killed invocation leaves no worker that could
still finish a run behind its back.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import torch

from sv.errors import REASON_LIMIT, ConfigError
from sv.train import pick_device

from ..outcomes import STOPPED_REASON, Outcome, Status
from ..tasks import Task, check_graph


class Executor(Protocol):
    def run(self, tasks: Sequence[Task], fn: Callable[[Task, Mapping[str, Outcome]], Outcome],
            done: Mapping[str, Outcome] | None = None,
            on_done: Callable[[Task, Outcome], None] | None = None) -> dict[str, Outcome]:
        ...


class Ledger:
    """The bookkeeping of one ``Executor.run``: outcomes known so far (``done`` plus this run's),
    the tasks still pending (priority = list order), and ``finish`` to record one and tell ``on_done``.
    ``waiting[key]``: how many of this run's tasks need that task (what finishing it can unblock)."""

    def __init__(self, tasks: Sequence[Task], done: Mapping[str, Outcome] | None, on_done=None):
        self.outcomes: dict[str, Outcome] = dict(done or {})
        check_graph(tasks, external=list(self.outcomes))
        self.pending = list(tasks)
        self.waiting = Counter(k for t in tasks for k in t.needs)
        self.results: dict[str, Outcome] = {}
        self.on_done = on_done

    def finish(self, task: Task, out: Outcome) -> None:
        self.outcomes[task.key] = self.results[task.key] = out
        if self.on_done is not None:
            self.on_done(task, out)

    def runnable(self) -> list[Task]:
        """Pending tasks whose dependencies all have an outcome and are ok; those with one not ok are
        recorded ``blocked`` and dropped. The caller removes from ``pending`` what it starts."""
        out = []
        for task in [t for t in self.pending if all(k in self.outcomes for k in t.needs)]:
            if (blocked := _blocked(task, self.outcomes)) is not None:
                self.pending.remove(task)
                self.finish(task, blocked)
            else:
                out.append(task)
        return out

    def deps(self, task: Task) -> dict[str, Outcome]:
        return {k: self.outcomes[k] for k in task.needs}

    def stop_if_past(self, deadline: float | None) -> bool:
        """``--time-limit``: past ``deadline``, every pending task gets a ``stopped`` outcome (they run next time)."""
        if deadline is None or time.monotonic() < deadline:
            return False
        for task in list(self.pending):
            self.pending.remove(task)
            self.finish(task, Outcome(task.key, Status.STOPPED, reason=STOPPED_REASON))
        return True


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to ``n`` for the block (results must not depend on the machine's cores)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _blocked(task: Task, outcomes: Mapping[str, Outcome]) -> Outcome | None:
    bad = [outcomes[k] for k in task.needs if not outcomes[k].ok]
    if not bad:
        return None
    return Outcome(task.key, Status.BLOCKED, reason="; ".join(f"{o.key} is {o.status}" for o in bad)[:REASON_LIMIT])


# ---------------------------------------------------------------- the registry (benchopt's parallel backends)
# name -> "module:class"; a backend is imported only when asked for, so Ray is loaded only for --executor ray.
EXECUTORS = {"local": "local:LocalExecutor", "ray": "ray:RayExecutor", "batched": "batched:BatchedExecutor"}


def check_workers(workers: int | None, threads: int) -> None:
    """None workers means the default; 0 or less is a typo, not "the default" (it used to run as such)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")


def default_workers(device: str = "auto") -> int:
    if device.startswith("cuda"):
        return 1
    return max(1, min(os.cpu_count() or 1, 8))


# ``--executor auto`` on a CUDA device: the settings measured fastest for the paper's grid (reports/performance.md,
# 2026-12-21: the groups in threads of one process, each on its own stream; every ready task of one shape in one
# group; the reference fits (and the groups' figures) in processes of their own beside them, a core of four each so
# training keeps its cores; 2026-12-22, sixteenth session: 8 threads, so that all seven first groups, the six MT-Net
# shapes and the baselines, start at once instead of the MT-Nets of three robots waiting behind transfers).
GPU_DEFAULTS = {"workers": 8, "worker_kind": "thread", "max_batch": 100_000}


def gpu_cpu_workers() -> int:
    return max(0, min(4, (os.cpu_count() or 1) // 4))


def auto_executor(device: str) -> str:
    """What ``--executor auto`` runs: ``batched`` on a CUDA device (the GPU path), ``local`` elsewhere."""
    return "batched" if pick_device(device).startswith("cuda") else "local"


def executor_class(name: str) -> type:
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r}; known: {', '.join(EXECUTORS)}")
    module, cls = EXECUTORS[name].split(":")
    return getattr(importlib.import_module(f"{__package__}.{module}"), cls)


def make_executor(name: str = "local", *, workers: int | None = None, threads: int = 1, device: str = "auto",
                  address: str | None = None, max_batch: int | None = None, time_limit: float | None = None,
                  cpu_workers: int | None = None, worker_kind: str | None = None, compiled: str | None = None):
    """An executor by name: ``local`` (``LocalExecutor``), ``ray`` (``RayExecutor``; ``address`` None
    starts a local Ray instance), ``batched`` (``BatchedExecutor``: ready tasks of one shape trained
    together, for a GPU; at most ``max_batch`` at once; ``workers`` groups at once, each in a worker
    process, where ``workers`` > 1; default 1: in this process) or ``auto`` (``auto_executor``: batched with
    ``GPU_DEFAULTS`` where an option is not given on a CUDA device, else local).
    ``time_limit`` (seconds from now; local and batched): no task or group is started after it, the
    rest get status ``stopped`` and run on the next invocation. ``cpu_workers`` (batched): processes for
    the reference fits beside the groups; ``worker_kind`` (batched): ``process`` (default) or ``thread``, what
    the ``workers`` groups train in (``BatchedExecutor``); ``compiled`` (batched): parts of an SVNet group's step
    under torch.compile, comma-separated (``sv.train_batched.compile_parts``). The caller closes it."""
    auto = name == "auto"
    if auto:
        name = auto_executor(device)
        if name == "batched":
            workers = workers or GPU_DEFAULTS["workers"]
            worker_kind = worker_kind or GPU_DEFAULTS["worker_kind"]
            max_batch = max_batch or GPU_DEFAULTS["max_batch"]
            cpu_workers = gpu_cpu_workers() if cpu_workers is None else cpu_workers
    why = " (--executor auto runs local without a CUDA device)" if auto else ""
    if time_limit is not None and not time_limit > 0:
        raise ConfigError(f"--time-limit must be > 0 seconds, got {time_limit}")
    check_workers(workers, threads)
    if max_batch is not None and max_batch < 1:
        raise ConfigError(f"--max-batch must be >= 1, got {max_batch}")
    if max_batch is not None and name != "batched":
        raise ConfigError(f"--max-batch is for --executor batched{why}")
    if cpu_workers is not None and name != "batched":
        raise ConfigError(f"--cpu-workers is for --executor batched{why}")
    if worker_kind is not None and name != "batched":
        raise ConfigError(f"--worker-kind is for --executor batched{why}")
    if compiled and name != "batched":
        raise ConfigError(f"--compiled is for --executor batched{why}")
    if cpu_workers is not None and cpu_workers < 0:
        raise ConfigError(f"--cpu-workers must be >= 0, got {cpu_workers}")
    if address and name != "ray":
        raise ConfigError("--address is for --executor ray")
    if time_limit is not None and name == "ray":
        raise ConfigError("--time-limit is for --executor local or batched (a Ray job has its own limits)")
    cls = executor_class(name)
    deadline = None if time_limit is None else time.monotonic() + time_limit
    if name == "local":
        return cls(workers=workers or default_workers(device), threads=threads, deadline=deadline)
    if name == "ray":
        return cls(address=address, workers=workers, threads=threads,
                   gpus_per_task=1.0 if device.startswith("cuda") else 0.0)
    return cls(max_batch=max_batch or 16, threads=threads, deadline=deadline, workers=workers or 1,
               cpu_workers=cpu_workers or 0, worker_kind=worker_kind or "process", compiled=compiled or ())
