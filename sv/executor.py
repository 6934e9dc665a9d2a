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

One live invocation per grid and store, claimed atomically with any MLflow store
(sqlite file or tracking server, any number of hosts; ``_claim``): an invocation
creates its parent run first, then lists the grid's RUNNING invocation runs whose
owner is not known dead. If one is ordered before its own (start_time, then
run_id), or a later one has not withdrawn within ``CLAIM_WAIT_S`` (it listed before
ours was stored and went ahead), it ends its parent run KILLED ("another invocation
claimed grid X first: run ID") and raises the one-line "grid X is already being
run by ..." error. Task runs are not claimed one by one: within a grid the grid
claim makes them exclusive, a task that another grid's live invocation is running
is ``busy``, and ``reclaim=True`` is a forced take-over, for a dead invocation only.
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


GRID_STATUSES = ("finished", "done", "failed", "blocked", "busy", "stopped")
STOPPED_REASON = "not started: the --time-limit was reached (rerun to resume)"


class Ledger:
    """The bookkeeping of one ``Executor.run``: outcomes known so far (``done`` plus this run's),
    the tasks still pending (priority = list order), and ``finish`` to record one and tell ``on_done``."""

    def __init__(self, tasks: Sequence[Task], done: Mapping[str, Outcome] | None, on_done=None):
        self.outcomes: dict[str, Outcome] = dict(done or {})
        check_graph(tasks, external=list(self.outcomes))
        self.pending = list(tasks)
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
            self.finish(task, Outcome(task.key, "stopped", reason=STOPPED_REASON))
        return True


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op threads set to ``n`` for the block (results must not depend on the machine's cores)."""
    import torch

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
    return Outcome(task.key, "blocked", reason="; ".join(f"{o.key} is {o.status}" for o in bad)[:2000])


@dataclass
class LocalExecutor:
    """Run on this machine: in-process (workers=1) or in a spawn process pool.

    The pool is started on first use and kept across ``run`` calls (a grid's two
    stages share it: workers keep their open tracking store and dataset); ``close()``
    ends it."""

    workers: int = 1
    threads: int = 1
    deadline: float | None = None  # time.monotonic() after which no task is started (--time-limit)
    _pool: cf.ProcessPoolExecutor | None = field(default=None, init=False, repr=False)

    def pool(self) -> cf.ProcessPoolExecutor:
        """The spawn pool (started on first use; the batched executor submits its groups here too)."""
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
        book = Ledger(tasks, done, on_done)
        if self.workers <= 1:
            with torch_threads(self.threads):
                while book.pending and not book.stop_if_past(self.deadline):
                    for task in book.runnable()[:1]:
                        book.pending.remove(task)
                        book.finish(task, fn(task, book.deps(task)))
            return book.results

        pool = self.pool()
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
                    book.finish(task, out)
                if broken:
                    for fut, task in list(running.items()):  # the pool is gone: its other tasks too
                        running.pop(fut)
                        book.finish(task, Outcome(task.key, "failed", reason="worker process died"))
                    self.close(wait=False)
                    pool = self.pool()
        except BaseException:
            self.kill()
            raise
        return book.results


EXECUTORS = ("local", "ray", "batched")


def check_workers(workers: int | None, threads: int) -> None:
    """None workers means the default; 0 or less is a typo, not "the default" (it used to run as such)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")


def make_executor(name: str = "local", *, workers: int | None = None, threads: int = 1, device: str = "auto",
                  address: str | None = None, max_batch: int | None = None, time_limit: float | None = None):
    """An executor by name: ``local`` (``LocalExecutor``), ``ray`` (``sv.ray_executor.RayExecutor``;
    ``address`` None starts a local Ray instance) or ``batched`` (``sv.batched.BatchedExecutor``: ready
    tasks of one shape trained together, for a GPU; at most ``max_batch`` at once; ``workers`` groups at
    once, each in a worker process, where ``workers`` > 1; default 1: in this process).
    ``time_limit`` (seconds from now; local and batched): no task or group is started after it, the
    rest get status ``stopped`` and run on the next invocation. The caller closes it."""
    if time_limit is not None and not time_limit > 0:
        raise ConfigError(f"--time-limit must be > 0 seconds, got {time_limit}")
    check_workers(workers, threads)
    if max_batch is not None and max_batch < 1:
        raise ConfigError(f"--max-batch must be >= 1, got {max_batch}")
    if max_batch is not None and name != "batched":
        raise ConfigError("--max-batch is for --executor batched")
    deadline = None if time_limit is None else time.monotonic() + time_limit
    if name == "local":
        if address:
            raise ConfigError("--address is for --executor ray")
        return LocalExecutor(workers=workers or default_workers(device), threads=threads, deadline=deadline)
    if name == "ray":
        if time_limit is not None:
            raise ConfigError("--time-limit is for --executor local or batched (a Ray job has its own limits)")
        from .ray_executor import RayExecutor

        return RayExecutor(address=address, workers=workers, threads=threads,
                           gpus_per_task=1.0 if device.startswith("cuda") else 0.0)
    if name == "batched":
        if address:
            raise ConfigError("--address is for --executor ray")
        from .batched import BatchedExecutor

        return BatchedExecutor(max_batch=max_batch or 16, threads=threads, deadline=deadline, workers=workers or 1)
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


def _dataset_path(tracker, task: Task, run, robots_dir, data_dir, device, data=None) -> str:
    """The dataset of a data task done earlier: the pinned (--data) folder, else its recorded folder if
    intact, else regenerate (cache)."""
    from .datasets.generate import generate, pinned
    from .datasets.store import verify
    from .errors import DatasetError

    if data:
        return str(pinned(task.data, data)[0])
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
             robots_dir, data_dir, device, stale_marked: list[str], data=None) -> list[Task]:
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
                info["dataset"] = _dataset_path(tracker, task, run, robots_dir, data_dir, device, data)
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
    def __init__(self, tasks: Sequence[Task], enabled: bool, desc: str, pinned_data: bool = False):
        self.n, self.total, self.failed = 0, len(tasks), 0
        self.pinned_data = pinned_data  # a --data folder is only verified, not generated: weigh it as one unit
        self.bar = None
        if enabled and tasks:
            from tqdm import tqdm

            self.bar = tqdm(total=sum(self._cost(t) for t in tasks), desc=desc, unit="work", file=sys.stderr,
                            dynamic_ncols=True, bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix} "
                                                           "[{elapsed}<{remaining}]")
            self._post()

    def _cost(self, task: Task) -> int:
        if self.pinned_data and task.kind == "data":
            return 1
        return max(1, round(10 * task.cost()))  # integer units: the bar's sum never overshoots its total

    def _post(self):
        self.bar.set_postfix_str(f"{self.n}/{self.total} tasks, {self.failed} failed")

    def __call__(self, task: Task, out: Outcome) -> None:
        self.n += 1
        self.failed += not out.ok and out.status != "stopped"
        if self.bar is not None:
            self.bar.update(self._cost(task))
            self._post()
            if not out.ok and out.status != "stopped":
                self.bar.write(f"sv-bench: {out.status}: {task.key}: {out.reason}", file=sys.stderr)

    def close(self):
        if self.bar is not None:
            self.bar.close()


CLAIM_WAIT_S = 30.0  # how long the first claimant waits for a later one to withdraw (see _claim)


def _already_running(grid_name: str, r) -> ConfigError:
    return ConfigError(f"grid {grid_name} is already being run by {r.tags.get('sv_host')} pid {r.tags.get('sv_pid')} "
                       f"(parent run {r.run_id}); wait for it, or pass --reclaim if that process is gone")


def _claim(tracker, parent, grid_name: str, wait_s: float | None = None, poll_s: float = 0.2) -> None:
    """Make ``parent`` (a RUNNING invocation run, just created) the only live invocation of the grid,
    or end it KILLED and raise the one-line ``ConfigError``.

    Create-then-check, with nothing but run creation and search (so any MLflow store, any number of
    hosts): list the grid's RUNNING invocation runs whose owner is not known dead. Alone: go. A run
    ordered before ours by (start_time, run_id): withdraw. Only later ones: wait (``wait_s``, default
    ``CLAIM_WAIT_S``) for them to withdraw, as they do when they see ours; one still live after that
    listed before ours was stored and went ahead (a start_time is taken by the client before the run
    is stored, so the order can disagree with the store's), so withdraw. Safe on any store whose
    searches see every run already created: an invocation goes ahead only on a listing with no other
    live claim, and of two claims, the listing made after the later one was stored sees both."""
    order = lambda r: (r.start_time or 0, r.run_id)  # noqa: E731
    deadline = time.monotonic() + (CLAIM_WAIT_S if wait_s is None else wait_s)
    try:
        while True:
            runs = tracker.find_runs({"sv_role": "invocation", "sv_grid": grid_name}, status="RUNNING")
            mine = next((r for r in runs if r.run_id == parent.run_id), None)
            others = [r for r in runs if r.run_id != parent.run_id and owner_alive(r.tags) is not False]
            if mine is None:  # ours was ended behind our back (another invocation's --reclaim)
                if others:
                    raise _already_running(grid_name, min(others, key=order))
                raise ConfigError(f"grid {grid_name}: this invocation's parent run {parent.run_id} was ended by "
                                  f"another invocation (--reclaim?); check `sv-bench tasks --grid {grid_name}`")
            if not others:
                return
            earlier = [r for r in others if order(r) < order(mine)]
            if earlier or time.monotonic() >= deadline:
                first = min(earlier or others, key=order)
                parent.end("killed", f"another invocation claimed grid {grid_name} first: run {first.run_id}")
                raise _already_running(grid_name, first)
            time.sleep(poll_s)
    except KeyboardInterrupt:
        parent.end("killed", "interrupted")
        raise
    except ConfigError:
        raise
    except Exception as exc:  # e.g. the store went away: end ours rather than leave it for the stale rule
        parent.end("failed", f"{type(exc).__name__}: {exc}"[:2000])
        raise


def run_grid(grid, *, seeds: int = 1, workers: int | None = None, device: str = "auto", tracking_uri=None,
             experiment: str | None = None, robots_dir=None, data_dir=None, threads: int = 1,
             max_attempts: int = DEFAULT_MAX_ATTEMPTS, reclaim: bool = False, progress: bool = True,
             executor: Executor | None = None, data=None, tuned=(), tune_storage: str | None = None) -> GridRun:
    """Run both stages of ``grid`` (``sv.grids.Grid``); see the module docstring.

    ``tuned``/``tune_storage``: Optuna baseline studies (names, or ``auto``) and their storage
    (``sv-bench run --tuned``): the baselines they tune use the studies' best hyperparameters, as
    tasks of their own (``sv.tune.tuned_baselines``); a study made for another config is refused
    before anything is written.

    ``data``: a finished dataset folder to train on (``--data``, e.g. data/paper) instead of
    generating; it must have been made with the grid's data config (``sv.datasets.generate.pinned``).
    """
    from .grids import check_seeds
    from .report import collect_runs
    from .tables import compute_table2, select_triplets
    from .tracking import DEFAULT_EXPERIMENT, Tracker
    from .train import pick_device

    check_seeds(seeds)
    if max_attempts < 1:
        raise ConfigError(f"--max-attempts must be >= 1, got {max_attempts}")
    check_workers(workers, threads)
    pick_device(device)  # a bad device fails before anything is written
    workers = workers or default_workers(device)
    own = executor is None
    executor = executor or LocalExecutor(workers=workers, threads=threads)
    workers = getattr(executor, "workers", None) or workers  # as logged: what this executor runs with
    t0 = time.perf_counter()
    robots_dir = grid.robots_source(robots_dir)
    data_id = grid.data_id(robots_dir, data)
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT)
    from .tune import resolve_tuned, tuned_tag

    tuning = resolve_tuned(grid, tuned, tune_storage, tracker, data_id, robots_dir=robots_dir, data_dir=data_dir,
                           data=data)
    stage1 = grid.stage1(seeds, data_id, tuning)
    result = GridRun(parent_run_id="")
    live = [r for r in tracker.find_runs({"sv_role": "invocation", "sv_grid": grid.name}, status="RUNNING")
            if not reclaim and owner_alive(r.tags) is not False]
    if live:  # the common case, refused before anything is written; the atomic claim is _claim below
        raise _already_running(grid.name, live[0])
    for r in stale_invocations(tracker, grid.name, reclaim=reclaim):
        mark_failed(tracker, r.run_id)
        result.stale_marked.append(r.run_id)
    params = {"grid": grid.name, "seeds": seeds, "workers": workers, "device": device, "threads": threads,
              "max_attempts": max_attempts, "data_id": data_id}
    parent = tracker.start_run(params, tags={"sv_role": "invocation", "sv_grid": grid.name, **owner_tags()},
                               run_name=f"grid-{grid.name}")
    result.parent_run_id = parent.run_id
    _claim(tracker, parent, grid.name)  # two invocations started at once: one goes on, the other raises
    if tuning:
        parent.set_tags({"sv_tuned": tuned_tag(tuning)})
    ctx = Context(tracker.uri, tracker.experiment, grid.name, parent.run_id,
                  None if robots_dir is None else str(robots_dir), None if data_dir is None else str(data_dir),
                  device, threads, progress, None if data is None else str(data))
    fn = functools.partial(_call, ctx=ctx)
    outcomes: dict[str, Outcome] = {}

    def run_stage(tasks, label: str) -> None:
        todo = _prepare(tracker, tasks, outcomes, max_attempts=max_attempts, reclaim=reclaim, robots_dir=robots_dir,
                        data_dir=data_dir, device=device, stale_marked=result.stale_marked, data=data)
        bar = _Progress(todo, progress, f"{grid.name} {label}", pinned_data=data is not None)
        try:
            outcomes.update(executor.run(todo, fn, done=outcomes, on_done=bar))
        finally:
            bar.close()

    try:
        run_stage(stage1, "stage 1")
        if any(outcomes[t.key].status == "stopped" for t in stage1):
            # --time-limit: the selection needs every stage-1 run; stage 2 waits for the next invocation.
            result.outcomes = {t.key: outcomes[t.key] for t in stage1}
            return _end_grid(parent, result, t0, stopped=True)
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
    return _end_grid(parent, result, t0)


def _end_grid(parent, result: GridRun, t0: float, stopped: bool = False) -> GridRun:
    """Log the invocation's counts and end its parent run (KILLED when stopped by --time-limit)."""
    result.seconds = time.perf_counter() - t0
    counts = {s: result.count(s) for s in GRID_STATUSES}
    parent.log_metrics(0, {**{f"n_{k}": v for k, v in counts.items()}, "seconds": result.seconds})
    if stopped:
        parent.end("killed", f"--time-limit reached: {counts['stopped']} task(s) not started")
    else:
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
               max_attempts: int = DEFAULT_MAX_ATTEMPTS, data=None, tuned=(),
               tune_storage: str | None = None) -> tuple[list[TaskRow], dict | None, str]:
    """Every task of the grid with its status (``sv-bench tasks``); stage 2 once selectable.

    Returns (rows, selection or None, note about stage 2)."""
    from .report import collect_runs
    from .tables import compute_table2, select_triplets
    from .tracking import DEFAULT_EXPERIMENT, Tracker

    data_id = grid.data_id(grid.robots_source(robots_dir), data)
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT)
    from .tune import resolve_tuned

    stage1 = grid.stage1(seeds, data_id, resolve_tuned(grid, tuned, tune_storage, tracker, data_id,
                                                       robots_dir=grid.robots_source(robots_dir), data=data))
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
