"""``BatchedExecutor``: ready training tasks of one group trained together (``sv.runs.run_tasks_batched``)."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import time
from collections.abc import Sequence

from sv.errors import ConfigError, failure_reason
from sv.runs import run_tasks_batched
from sv.train_batched import CUDA_LOCK, batched_options, compile_parts, group_key

from ..outcomes import Outcome, Status
from ..runners import dataset_at, run_tags, tracker_for, training_outcome
from ..tasks import TRAIN_KINDS
from .base import Ledger, torch_threads
from .procs import SpawnPool, ThreadWorkers, collect

SERIAL_KINDS = ("data",)  # run here, one at a time: the training tasks wait on them
WORKER_KINDS = ("process", "thread")
ORDERS = ("unblocking", "largest")  # which ready group goes first (BatchedExecutor)


def _task_group_key(task, device: str, mix_batch_sizes: bool = True) -> tuple:
    """``sv.train_batched.group_key`` of a task's config, plus its dataset (the tasks of a group share one)."""
    return (*group_key(task.train_config(device), mix_batch_sizes), task.needs[0])


def _with_options(train_group, options: dict, *args):
    """``train_group(*args)`` with ``sv.train_batched.batched_options(**options)`` (here or in a worker)."""
    with batched_options(**options):
        return train_group(*args)


class BatchedExecutor:
    """An ``Executor`` (``executors.base``) that trains ready tasks of one group together, in this process.

    Data tasks (and anything ``fn`` is not a ``run`` partial for) run one at a
    time through ``fn``. Ready training tasks are grouped (shape, steps per epoch, device,
    precision, dataset; ``mix_batch_sizes=False``: also the batch size, the grouping before
    mixed batches) and each group of at most ``max_batch`` (None: no cap) goes through
    ``run_tasks_batched``: one MLflow run per task, tagged like ``runners._run_training``'s.
    The largest group goes first (``order="largest"``); ``order="unblocking"`` puts first the groups that
    other tasks wait on (an MT-Net group before transfers and baselines, so that its transfers start as
    early as they can), then the largest. On an H100 the full grid took 216 s that way against 208 s
    largest-first (reports/performance.md, 2026-12-22): the stage-1 transfers are bound by the card, not
    by when they start, so largest-first stays the default. An
    exception in a group fails that group's tasks (their runs end FAILED) and the grid
    goes on. ``Outcome.seconds`` of a batched task is its group's wall time.

    ``workers`` > 1 trains up to that many groups at once, each in a spawn worker
    process (``procs.SpawnPool``): a group of a few tasks leaves a GPU
    waiting on Python between kernel launches, which another process's group fills.
    Which tasks share a group then depends on which groups end first; a task's numbers
    depend on its group only within float tolerance (see tests/sv/test_train_batched.py).

    ``worker_kind="thread"``: the ``workers`` groups train in threads of this process instead
    (``ThreadWorkers``): on a GPU their graphs' kernels then run side by side on one card (one CUDA
    context, a stream per thread) where processes take turns on it; launches are few with graphs, so
    the threads hardly contend for the interpreter. Meant for CUDA with ``cuda_graphs``; on the CPU
    eager groups share the interpreter and the cores. While groups train in threads, data tasks run
    holding ``sv.train_batched.CUDA_LOCK`` (a dataset made by Warp on the GPU must not synchronise the
    device under another thread's graph capture).

    ``cuda_graphs``: each group's training step replayed from a CUDA graph (``sv.train_batched``;
    None: on for a CUDA device; never on the CPU). ``compiled``: parts of an SVNet group's step under
    torch.compile (``sv.train_batched.compile_parts``; CUDA with graphs only; default none).

    ``cpu_workers`` > 0 runs the tasks that train no net and that nothing here waits on (the reference
    fits: CPU work) in that many spawn processes of their own, beside the groups, instead of one at a
    time in this process ahead of the next group: on a GPU machine with spare cores the fits of a full
    grid (about 90 s in a row) then overlap the training. Data tasks always run here, first. The same
    processes draw the curves.png files of a group that trains here or in a thread (``sv.runs.run_tasks_batched``'s
    ``figures``): a group's runs are otherwise logged one after another while the tasks that wait on them wait.
    """

    def __init__(self, max_batch: int | None = 16, threads: int = 1, deadline: float | None = None, workers: int = 1,
                 cuda_graphs: bool | None = None, mix_batch_sizes: bool = True, cpu_workers: int = 0,
                 worker_kind: str = "process", compiled: Sequence[str] = (), order: str = "largest"):
        if worker_kind not in WORKER_KINDS:
            raise ConfigError(f"worker_kind must be one of {', '.join(WORKER_KINDS)}, got {worker_kind!r}")
        if order not in ORDERS:
            raise ConfigError(f"order must be one of {', '.join(ORDERS)}, got {order!r}")
        self.order = order
        self.max_batch = max_batch
        self.threads = threads
        self.deadline = deadline  # time.monotonic() after which no group is started (--time-limit)
        self.workers = workers
        self.cuda_graphs = cuda_graphs
        self.compiled = tuple(sorted(compile_parts(compiled)))  # checked here, before any task runs
        self.mix_batch_sizes = mix_batch_sizes
        self.cpu_workers = cpu_workers
        self.worker_kind = worker_kind
        # for workers > 1
        self._procs = ThreadWorkers(workers) if worker_kind == "thread" else SpawnPool(workers, threads)
        self._side = SpawnPool(cpu_workers, threads)  # for cpu_workers > 0

    def close(self, wait: bool = True) -> None:
        self._procs.close(wait=wait)
        self._side.close(wait=wait)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _next_group(self, ready, device, waiting=None) -> list:
        """The next group of same-key ready tasks (at most max_batch of them): the largest; with
        ``order="unblocking"``, the one that most tasks still wait on (``Ledger.waiting``), then the largest."""
        groups: dict[tuple, list] = {}
        for t in ready:
            groups.setdefault(_task_group_key(t, device, self.mix_batch_sizes), []).append(t)
        waiting = {} if waiting is None or self.order == "largest" else waiting
        return max(groups.values(), key=lambda g: (sum(waiting.get(t.key, 0) for t in g), len(g)))[: self.max_batch]

    def run(self, tasks, fn, done=None, on_done=None):
        ctx = getattr(fn, "keywords", {}).get("ctx")
        book = Ledger(tasks, done, on_done)

        def finish(group, outs, t0):
            for t, out in zip(group, outs):
                book.finish(t, Outcome(out.key, out.status, out.run_id, out.reason, time.perf_counter() - t0))

        def done(item, outs):  # a pool's result for (group, t0); a reference fit returns fn's one Outcome
            finish(item[0], [outs] if isinstance(outs, Outcome) else outs, item[1])

        def failed(item, reason):
            finish(item[0], [Outcome(t.key, Status.FAILED, None, reason) for t in item[0]], item[1])

        running: dict[cf.Future, tuple[list, float]] = {}  # training groups in worker processes
        side: dict[cf.Future, tuple[list, float]] = {}  # reference fits in the cpu_workers processes
        options = {"cuda_graphs": self.cuda_graphs, "compiled": self.compiled}
        in_threads = self.workers > 1 and self.worker_kind == "thread"
        if in_threads:
            options["stop"] = self._procs.stop
        # a process pool can draw for groups of this process only (not for spawn workers' groups)
        figures = self._side.get() if self.cpu_workers > 0 and (in_threads or self.workers <= 1) else None
        try:
            with torch_threads(self.threads):
                while book.pending or running or side:
                    stopped = book.stop_if_past(self.deadline)
                    ready = [] if stopped else book.runnable()
                    single = [t for t in ready if ctx is None or t.kind not in TRAIN_KINDS]
                    aside = [t for t in single if ctx is not None and t.kind not in SERIAL_KINDS]
                    for t in aside[: self.cpu_workers - len(side)]:  # on their own pool, one per free process
                        book.pending.remove(t)
                        side[self._side.get().submit(fn, t, book.deps(t))] = ([t], time.perf_counter())
                    if self.cpu_workers > 0:  # the rest wait for a free process; none is run here
                        ready = [t for t in ready if t not in aside]
                        single = [t for t in single if t not in aside]
                    trained_here = False
                    if single:  # data tasks (and plain fns) one at a time, here
                        t = single[0]
                        book.pending.remove(t)
                        with CUDA_LOCK if in_threads and running else contextlib.nullcontext():
                            book.finish(t, fn(t, book.deps(t)))
                        continue
                    while ready and (self.workers <= 1 or len(running) < self.workers):
                        group = self._next_group(ready, ctx.device, book.waiting)
                        for t in group:
                            book.pending.remove(t)
                            ready.remove(t)
                        if self.workers <= 1:
                            t0 = time.perf_counter()
                            finish(group, _with_options(self._train_group, options, group, book.outcomes, ctx,
                                                        figures), t0)
                            trained_here = True
                            break  # what became ready is grouped afresh
                        deps = {k: book.outcomes[k] for t in group for k in t.needs}
                        fut = self._procs.get().submit(_with_options, self._train_group, options, group, deps, ctx,
                                                       figures)
                        running[fut] = (group, time.perf_counter())
                    if not (running or side):
                        continue  # every ready task was blocked (e.g. by a failed MT-Net), or none was: look again
                    if trained_here:  # what the group made ready is looked at before anything is waited on
                        finished = [f for f in side if f.done()]
                    else:
                        finished, _ = cf.wait([*running, *side], return_when=cf.FIRST_COMPLETED)
                    for futures, pool in ((running, self._procs), (side, self._side)):
                        collect([f for f in finished if f in futures], futures, pool, done, failed)
        except BaseException:
            self._procs.kill()
            self._side.kill()
            raise
        return book.results

    @staticmethod
    def _train_group(group, outcomes, ctx, figures=None):
        try:
            tracker = tracker_for(ctx)
            ds = dataset_at(outcomes[group[0].needs[0]].info["dataset"])
            results = run_tasks_batched(
                [t.train_config(ctx.device) for t in group], ds, tracker, task_keys=[t.key for t in group],
                parent_run_id=ctx.parent_run_id,
                source_run_ids=[outcomes[t.needs[1]].run_id if t.kind == "transfer" else None for t in group],
                run_names=[t.label() for t in group], max_batch=None, tags=[run_tags(t, ctx) for t in group],
                figures=figures)
        except KeyboardInterrupt:
            raise
        except Exception as exc:  # noqa: BLE001 - recorded in every outcome of the group
            reason = failure_reason(exc)
            return [Outcome(t.key, Status.FAILED, None, reason) for t in group]
        return [training_outcome(t, res) for t, res in zip(group, results)]
