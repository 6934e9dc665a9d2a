"""Run a grid: tasks in dependency order, independent ones in parallel, resumable.

Executor interface (a Ray or Slurm executor plugs in here)::

    class Executor(Protocol):
        def run(self, tasks, fn, done=None, on_done=None) -> dict[str, Outcome]

``fn(task, deps)`` runs one task and returns its ``Outcome`` (``deps``: the
outcomes of ``task.needs``); it is a picklable ``functools.partial`` of
``sv.tasks.execute``, so an executor only ships (task, deps) to a worker. A task
runs once all its dependencies are ok; a task whose dependency failed is
``blocked`` without running. ``done`` holds outcomes of tasks outside ``tasks``
(earlier stages, tasks skipped as already done).

``LocalExecutor(workers=K)``: K = 1 runs tasks in this process; K > 1 uses a
``ProcessPoolExecutor`` with the spawn start method. Workers run with
``torch.set_num_threads(threads)`` (default 1, also for K = 1, so that results do
not depend on K) and die with the invocation (Linux ``PR_SET_PDEATHSIG``, and a
watchdog thread elsewhere), so a killed invocation leaves no worker that could
still finish a run behind its back.

``run_grid`` is the ``sv-bench run`` logic; resume rules:

* a task with a FINISHED run (tag ``task_key``) is skipped;
* a RUNNING run whose invocation is gone (same host, pid dead; or its parent run
  ended) is marked FAILED with reason ``stale: invocation killed`` and the task is
  rerun; a RUNNING run of a live invocation is left alone (the task is ``busy``);
  runs from another host are trusted to be alive unless ``reclaim=True``;
* failed runs (e.g. diverged) are kept. A task is attempted at most
  ``max_attempts`` times over all invocations (default 2: a rerun of the grid
  retries a failure once; training is deterministic, so the retry is for transient
  causes such as a killed worker or a locked database). Stale and killed (Ctrl-C)
  runs do not count as attempts.

So kill -9 at any point and rerun gives exactly one FINISHED run per task.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Protocol

from .errors import ConfigError
from .tasks import (Context, Outcome, Task, check_graph, execute, mark_failed, owner_alive, owner_tags, scan,
                    stale_invocations)

DEFAULT_MAX_ATTEMPTS = 2


class Executor(Protocol):
    def run(self, tasks: Sequence[Task], fn: Callable[[Task, Mapping[str, Outcome]], Outcome],
            done: Mapping[str, Outcome] | None = None,
            on_done: Callable[[Task, Outcome], None] | None = None) -> dict[str, Outcome]:
        ...


def _die_with_parent(parent_pid: int) -> None:
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(1.0)

    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=watch, daemon=True, name="sv-parent-watch").start()


def _worker_init(threads: int, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the invocation's to handle
    import torch

    torch.set_num_threads(threads)


def _deps(task: Task, outcomes: Mapping[str, Outcome]) -> dict[str, Outcome]:
    return {k: outcomes[k] for k in task.needs}


def _blocked(task: Task, outcomes: Mapping[str, Outcome]) -> Outcome | None:
    bad = [outcomes[k] for k in task.needs if not outcomes[k].ok]
    if not bad:
        return None
    return Outcome(task.key, "blocked", reason="; ".join(f"{o.key} is {o.status}" for o in bad)[:2000])


@dataclass
class LocalExecutor:
    """Run on this machine: in-process (workers=1) or in a spawn process pool.

    The pool is started on first use and kept across ``run`` calls (a grid's two
    stages share it: workers keep their open tracking store and dataset); ``close()``
    ends it."""

    workers: int = 1
    threads: int = 1
    _pool: cf.ProcessPoolExecutor | None = field(default=None, init=False, repr=False)

    def _get_pool(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                                initializer=_worker_init, initargs=(self.threads, os.getpid()))
        return self._pool

    def close(self, wait: bool = True) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=wait, cancel_futures=True)
            self._pool = None

    def kill(self) -> None:
        """Stop now (Ctrl-C): SIGTERM the workers; their open runs are marked stale by the next run."""
        if self._pool is not None:
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
            self.close(wait=False)

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close(wait=exc[0] is None)

    def run(self, tasks, fn, done=None, on_done=None) -> dict[str, Outcome]:
        outcomes: dict[str, Outcome] = dict(done or {})
        check_graph(tasks, external=list(outcomes))
        pending = list(tasks)  # priority = list order
        results: dict[str, Outcome] = {}

        def finish(task: Task, out: Outcome) -> None:
            outcomes[task.key] = results[task.key] = out
            if on_done is not None:
                on_done(task, out)

        def ready() -> list[Task]:
            return [t for t in pending if all(k in outcomes for k in t.needs)]

        if self.workers <= 1:
            import torch

            old = torch.get_num_threads()
            torch.set_num_threads(self.threads)
            try:
                while pending:
                    task = ready()[0]
                    pending.remove(task)
                    finish(task, _blocked(task, outcomes) or fn(task, _deps(task, outcomes)))
            finally:
                torch.set_num_threads(old)
            return results

        pool = self._get_pool()
        running: dict[cf.Future, Task] = {}
        try:
            while pending or running:
                for task in ready():
                    if len(running) >= self.workers:
                        break
                    pending.remove(task)
                    if (out := _blocked(task, outcomes)) is not None:
                        finish(task, out)
                        continue
                    running[pool.submit(fn, task, _deps(task, outcomes))] = task
                if not running:
                    continue
                finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                broken = False
                for fut in finished:
                    task = running.pop(fut)
                    try:
                        out = fut.result()
                    except BrokenProcessPool as exc:
                        broken = True
                        out = Outcome(task.key, "failed", reason=f"worker process died: {exc}")
                    except Exception as exc:  # noqa: BLE001 - e.g. an unpicklable result
                        out = Outcome(task.key, "failed", reason=f"{type(exc).__name__}: {exc}"[:2000])
                    finish(task, out)
                if broken:
                    for fut, task in list(running.items()):  # the pool is gone: its other tasks too
                        running.pop(fut)
                        finish(task, Outcome(task.key, "failed", reason="worker process died"))
                    self.close(wait=False)
                    pool = self._get_pool()
        except BaseException:
            self.kill()
            raise
        return results


EXECUTORS = ("local", "ray", "batched")


def make_executor(name: str = "local", *, workers: int | None = None, threads: int = 1, device: str = "auto",
                  address: str | None = None):
    """An executor by name: ``local`` (``LocalExecutor``), ``ray`` (``sv.ray_executor.RayExecutor``;
    ``address`` None starts a local Ray instance) or ``batched`` (``sv.batched.BatchedExecutor``: ready
    tasks of one shape trained together in this process, for a GPU). The caller closes it."""
    if name == "local":
        if address:
            raise ConfigError("--address is for --executor ray")
        return LocalExecutor(workers=workers or default_workers(device), threads=threads)
    if name == "ray":
        from .ray_executor import RayExecutor

        return RayExecutor(address=address, workers=workers, threads=threads,
                           gpus_per_task=1.0 if device.startswith("cuda") else 0.0)
    if name == "batched":
        if address:
            raise ConfigError("--address is for --executor ray")
        from .batched import BatchedExecutor

        return BatchedExecutor(threads=threads)
    raise ConfigError(f"unknown executor {name!r}; known: {', '.join(EXECUTORS)}")


# ---------------------------------------------------------------- grid runs
@dataclass
class GridRun:
    """The result of one ``run_grid`` invocation."""

    parent_run_id: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    selection: dict[int, tuple[int, int]] | None = None
    stale_marked: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def count(self, *statuses: str) -> int:
        return sum(o.status in statuses for o in self.outcomes.values())


def default_workers(device: str = "auto") -> int:
    if device.startswith("cuda"):
        return 1
    return max(1, min(os.cpu_count() or 1, 8))


def _dataset_path(tracker, task: Task, run, robots_dir, data_dir, device) -> str:
    """The dataset of a data task done earlier: its recorded folder if intact, else regenerate (cache)."""
    from .datasets.generate import generate
    from .datasets.store import verify
    from .errors import DatasetError

    recorded = run.tags.get("dataset_path") if run is not None else None
    if recorded:
        try:
            verify(recorded)
            return recorded
        except DatasetError:
            pass
    return str(generate(task.data, robots_dir=robots_dir, data_dir=data_dir,
                        device=None if device == "auto" else device, progress=False).resolve())


def _prepare(tracker, tasks: Sequence[Task], outcomes: dict[str, Outcome], *, max_attempts: int, reclaim: bool,
             robots_dir, data_dir, device, stale_marked: list[str]) -> list[Task]:
    """Sort tasks into skip (outcome now) and todo; mark stale runs FAILED."""
    states = scan(tracker, [t.key for t in tasks], reclaim=reclaim)
    todo = []
    for task in tasks:
        st = states[task.key]
        for r in st.stale:
            mark_failed(tracker, r.run_id)
            stale_marked.append(r.run_id)
        status = st.status(max_attempts)
        if status == "done":
            run = st.finished[0]
            info = {}
            if task.kind == "data":
                info["dataset"] = _dataset_path(tracker, task, run, robots_dir, data_dir, device)
            outcomes[task.key] = Outcome(task.key, "done", run.run_id, info=info)
        elif status == "running":
            outcomes[task.key] = Outcome(task.key, "busy", st.running[0].run_id,
                                         reason="a live invocation is running it")
        elif status == "failed":
            outcomes[task.key] = Outcome(task.key, "failed", st.failed[0].run_id,
                                         reason=f"{len(st.failed)} failed attempt(s), not retried: {st.reason}")
        else:
            todo.append(task)
    return todo


class _Progress:
    def __init__(self, tasks: Sequence[Task], enabled: bool, desc: str):
        self.n, self.total, self.failed = 0, len(tasks), 0
        self.bar = None
        if enabled and tasks:
            from tqdm import tqdm

            self.bar = tqdm(total=sum(self._cost(t) for t in tasks), desc=desc, unit="work", file=sys.stderr,
                            dynamic_ncols=True, bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} "
                                                           "[{elapsed}<{remaining}]")
            self._post()

    @staticmethod
    def _cost(task: Task) -> int:
        return max(1, round(10 * task.cost()))  # integer units: the bar's sum never overshoots its total

    def _post(self):
        self.bar.set_postfix_str(f"{self.n}/{self.total} tasks, {self.failed} failed")

    def __call__(self, task: Task, out: Outcome) -> None:
        self.n += 1
        self.failed += not out.ok
        if self.bar is not None:
            self.bar.update(self._cost(task))
            self._post()
            if not out.ok:
                self.bar.write(f"sv-bench: {out.status}: {task.key}: {out.reason}", file=sys.stderr)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_grid(grid, *, seeds: int = 1, workers: int | None = None, device: str = "auto", tracking_uri=None,
             experiment: str | None = None, robots_dir=None, data_dir=None, threads: int = 1,
             max_attempts: int = DEFAULT_MAX_ATTEMPTS, reclaim: bool = False, progress: bool = True,
             executor: Executor | None = None) -> GridRun:
    """Run both stages of ``grid`` (``sv.grids.Grid``); see the module docstring."""
    from .report import collect_runs
    from .tables import compute_table2, select_triplets
    from .tracking import DEFAULT_EXPERIMENT, Tracker
    from .train import pick_device

    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    if max_attempts < 1:
        raise ConfigError(f"--max-attempts must be >= 1, got {max_attempts}")
    pick_device(device)  # a bad device fails before anything is written
    workers = workers or default_workers(device)
    own = executor is None
    executor = executor or LocalExecutor(workers=workers, threads=threads)
    t0 = time.perf_counter()
    robots_dir = grid.robots_source(robots_dir)
    data_id = grid.data_id(robots_dir)
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT)
    stage1 = grid.stage1(seeds, data_id)
    result = GridRun(parent_run_id="")
    live = [r for r in tracker.find_runs({"sv_role": "invocation", "sv_grid": grid.name}, status="RUNNING")
            if not reclaim and owner_alive(r.tags) is not False]
    if live:
        r = live[0]
        raise ConfigError(f"grid {grid.name} is already being run by {r.tags.get('sv_host')} pid {r.tags.get('sv_pid')} "
                          f"(parent run {r.run_id}); wait for it, or pass --reclaim if that process is gone")
    for r in stale_invocations(tracker, grid.name, reclaim=reclaim):
        mark_failed(tracker, r.run_id)
        result.stale_marked.append(r.run_id)
    params = {"grid": grid.name, "seeds": seeds, "workers": workers, "device": device, "threads": threads,
              "max_attempts": max_attempts, "data_id": data_id}
    parent = tracker.start_run(params, tags={"sv_role": "invocation", "sv_grid": grid.name, **owner_tags()},
                               run_name=f"grid-{grid.name}")
    result.parent_run_id = parent.run_id
    ctx = Context(tracker.uri, tracker.experiment, grid.name, parent.run_id,
                  None if robots_dir is None else str(robots_dir), None if data_dir is None else str(data_dir),
                  device, threads, progress)
    fn = functools.partial(_call, ctx=ctx)
    outcomes: dict[str, Outcome] = {}

    def run_stage(tasks, label: str) -> None:
        todo = _prepare(tracker, tasks, outcomes, max_attempts=max_attempts, reclaim=reclaim, robots_dir=robots_dir,
                        data_dir=data_dir, device=device, stale_marked=result.stale_marked)
        bar = _Progress(todo, progress, f"{grid.name} {label}")
        try:
            outcomes.update(executor.run(todo, fn, done=outcomes, on_done=bar))
        finally:
            bar.close()

    try:
        run_stage(stage1, "stage 1")
        # Selection: from the stage-1 runs as recorded in MLflow (not from memory).
        rows = collect_runs(tracker, [t for t in stage1 if t.kind in ("baseline", "transfer")])
        table2 = compute_table2(rows, grid.spec(seeds))
        selection = select_triplets(table2)
        result.selection = selection
        parent.set_tags({"sv_selection": ";".join(f"{n}src:sl{sl}:hl{hl}" for n, (sl, hl) in sorted(selection.items()))
                         or "none"})
        stage2 = grid.stage2(selection, seeds, data_id)
        run_stage(stage2, "stage 2")
        result.outcomes = {t.key: outcomes[t.key] for t in (*stage1, *stage2)}
    except KeyboardInterrupt:
        parent.end("killed", "interrupted")
        raise
    except BaseException as exc:
        parent.end("failed", f"{type(exc).__name__}: {exc}"[:2000])
        raise
    finally:
        if own:
            executor.close()
    result.seconds = time.perf_counter() - t0
    counts = {s: result.count(s) for s in ("finished", "done", "failed", "blocked", "busy")}
    parent.log_metrics(0, {**{f"n_{k}": v for k, v in counts.items()}, "seconds": result.seconds})
    parent.end("finished")
    return result


def _call(task: Task, deps: Mapping[str, Outcome], ctx: Context) -> Outcome:
    return execute(task, deps, ctx)


# ---------------------------------------------------------------- listing
@dataclass
class TaskRow:
    task: Task
    status: str  # done | pending | retry | stale | running | failed | waiting
    run_id: str | None
    reason: str | None


def task_table(grid, *, seeds: int = 1, tracking_uri=None, experiment: str | None = None, robots_dir=None,
               max_attempts: int = DEFAULT_MAX_ATTEMPTS) -> tuple[list[TaskRow], dict | None, str]:
    """Every task of the grid with its status (``sv-bench tasks``); stage 2 once selectable.

    Returns (rows, selection or None, note about stage 2)."""
    from .report import collect_runs
    from .tables import compute_table2, select_triplets
    from .tracking import DEFAULT_EXPERIMENT, Tracker

    data_id = grid.data_id(robots_dir)
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT)
    stage1 = grid.stage1(seeds, data_id)
    rows = _rows(tracker, stage1, max_attempts)
    needed = [r for r in rows if r.task.kind in ("baseline", "transfer")]
    open_ = [r for r in needed if r.status not in ("done", "failed")]
    if open_:
        return rows, None, (f"stage 2 (reduced-data transfers of the selected triplets) is listed once the "
                            f"{len(needed)} stage-1 baselines and transfers are done or failed "
                            f"({len(open_)} still open)")
    table2 = compute_table2(collect_runs(tracker, [r.task for r in needed]), grid.spec(seeds))
    selection = select_triplets(table2)
    stage2 = grid.stage2(selection, seeds, data_id)
    return rows + _rows(tracker, stage2, max_attempts), selection, ""


def _rows(tracker, tasks: Sequence[Task], max_attempts: int) -> list[TaskRow]:
    states = scan(tracker, [t.key for t in tasks])
    out = []
    for t in tasks:
        st = states[t.key]
        status = st.status(max_attempts)
        run = (st.finished or st.running or st.failed or st.stale or [None])[0]
        out.append(TaskRow(t, status, run.run_id if run else None, st.reason if status in ("failed", "retry") else None))
    return out
