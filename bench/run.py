"""``sv-bench run``: a grid's two stages through an executor, resumable, one live invocation per grid.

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

import functools
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

from tqdm import tqdm

from sv import settings
from sv.datasets.generate import generate, pinned
from sv.datasets.store import verify
from sv.errors import ConfigError, DatasetError, failure_reason
from sv.train import pick_device

from . import selection
from .collect import collect_runs
from .executors.base import Executor, check_workers, default_workers
from .executors.local import LocalExecutor
from .grids import check_seeds
from .outcomes import GRID_STATUSES, Context, Outcome, Status
from .runners import execute
from .session import GridSession
from .state import mark_failed, owner_alive, owner_tags, scan, stale_invocations
from .tasks import KINDS, Task
from .tuned import tuned_tag

DEFAULT_MAX_ATTEMPTS = 2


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


def _dataset_path(tracker, task: Task, run, robots_dir, data_dir, device, data=None) -> str:
    """The dataset of a data task done earlier: the pinned (--data) folder, else its recorded folder if
    intact, else regenerate (cache)."""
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
            outcomes[task.key] = Outcome(task.key, Status.DONE, run.run_id, info=info)
        elif status == "running":
            outcomes[task.key] = Outcome(task.key, Status.BUSY, st.running[0].run_id,
                                         reason="a live invocation is running it")
        elif status == "failed":
            outcomes[task.key] = Outcome(task.key, Status.FAILED, st.failed[0].run_id,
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
        self.failed += not out.ok and out.status != Status.STOPPED
        if self.bar is not None:
            self.bar.update(self._cost(task))
            self._post()
            if not out.ok and out.status != Status.STOPPED:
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
        parent.end("failed", failure_reason(exc))
        raise


def run_grid(grid, *, seeds: int = 1, workers: int | None = None, device: str = "auto", tracking_uri=None,
             experiment: str | None = None, robots_dir=None, data_dir=None, threads: int = 1,
             max_attempts: int = DEFAULT_MAX_ATTEMPTS, reclaim: bool = False, progress: bool = True,
             executor: Executor | None = None, data=None, tuned=(), tune_storage: str | None = None,
             kinds: Sequence[str] | None = None, reuse: Sequence = ()) -> GridRun:
    """Run both stages of ``grid`` (``grids.Grid``); see the module docstring.

    ``tuned``/``tune_storage``: Optuna baseline studies (names, or ``auto``) and their storage
    (``sv-bench run --tuned``): the baselines they tune use the studies' best hyperparameters, as
    tasks of their own (``tuned.tuned_baselines``); a study made for another config is refused
    before anything is written.

    ``data``: a finished dataset folder to train on (``--data``, e.g. data/paper) instead of
    generating; it must have been made with the grid's data config (``sv.datasets.generate.pinned``).

    ``reuse``: finished dataset folders whose labels of the same robots, pairs and engine the data task takes as
    they are (``sv-bench run --reuse``, as ``sv-bench data --reuse``); checked before anything is written.

    ``kinds``: run only the tasks of these kinds (and the dataset), e.g. ``("reference",)`` on a CPU for a
    grid whose nets were trained elsewhere; every task run must have its dependencies among them. Stage 2
    (the selected transfers) runs only when ``transfer`` is among them.
    """
    check_seeds(seeds)
    if kinds is not None:
        only_kinds(grid.stage1(seeds, "check"), kinds)  # a bad --kinds fails before any store is opened
    if max_attempts < 1:
        raise ConfigError(f"--max-attempts must be >= 1, got {max_attempts}")
    check_workers(workers, threads)
    pick_device(device)  # a bad device fails before anything is written
    if data is None:  # where a generated dataset goes: a path through a file or a read-only folder fails now
        settings.check_output_folder(settings.data_dir(data_dir), "--data-dir")
    reuse = tuple(str(r) for r in reuse)
    if reuse:
        check_reuse(grid, reuse, robots_dir, data)
    workers = workers or default_workers(device)
    own = executor is None
    executor = executor or LocalExecutor(workers=workers, threads=threads)
    workers = getattr(executor, "workers", None) or workers  # as logged: what this executor runs with
    t0 = time.perf_counter()
    session = GridSession.open(grid, seeds=seeds, tracking_uri=tracking_uri, experiment=experiment,
                               robots_dir=robots_dir, data_dir=data_dir, data=data, tuned=tuned,
                               tune_storage=tune_storage)
    tracker, robots_dir = session.tracker, session.robots_dir
    stage1 = only_kinds(session.stage1(), kinds)
    result = GridRun(parent_run_id="")
    live = [r for r in tracker.find_runs({"sv_role": "invocation", "sv_grid": grid.name}, status="RUNNING")
            if not reclaim and owner_alive(r.tags) is not False]
    if live:  # the common case, refused before anything is written; the atomic claim is _claim below
        raise _already_running(grid.name, live[0])
    for r in stale_invocations(tracker, grid.name, reclaim=reclaim):
        mark_failed(tracker, r.run_id)
        result.stale_marked.append(r.run_id)
    params = {"grid": grid.name, "seeds": seeds, "workers": workers, "device": device, "threads": threads,
              "max_attempts": max_attempts, "data_id": session.data_id}
    parent = tracker.start_run(params, tags={"sv_role": "invocation", "sv_grid": grid.name, **owner_tags()},
                               run_name=f"grid-{grid.name}")
    result.parent_run_id = parent.run_id
    _claim(tracker, parent, grid.name)  # two invocations started at once: one goes on, the other raises
    if session.tuning:
        parent.set_tags({"sv_tuned": tuned_tag(session.tuning)})
    ctx = Context(tracker.uri, tracker.experiment, grid.name, parent.run_id,
                  None if robots_dir is None else str(robots_dir), None if data_dir is None else str(data_dir),
                  device, threads, progress, session.data, reuse)
    fn = functools.partial(execute, ctx=ctx)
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
        if any(outcomes[t.key].status == Status.STOPPED for t in stage1):
            # --time-limit: the selection needs every stage-1 run; stage 2 waits for the next invocation.
            result.outcomes = {t.key: outcomes[t.key] for t in stage1}
            return _end_grid(parent, result, t0, stopped=True)
        if kinds is not None and "transfer" not in kinds:
            result.outcomes = {t.key: outcomes[t.key] for t in stage1}
            return _end_grid(parent, result, t0)
        # Selection: from the stage-1 runs as recorded in MLflow (not from memory).
        result.selection, stage2 = selection.stage2(session, collect_runs(tracker, selection.inputs(stage1)))
        parent.set_tags({"sv_selection": selection.tag(result.selection)})
        run_stage(stage2, "stage 2")
        result.outcomes = {t.key: outcomes[t.key] for t in (*stage1, *stage2)}
    except KeyboardInterrupt:
        parent.end("killed", "interrupted")
        raise
    except BaseException as exc:
        parent.end("failed", failure_reason(exc))
        raise
    finally:
        if own:
            executor.close()
    return _end_grid(parent, result, t0)


def check_reuse(grid, reuse: Sequence[str], robots_dir, data) -> None:
    """``--reuse`` refused in one line before anything is written: beside ``--data``, or a source whose labels
    are not the ones this grid's dataset would get (``sv.datasets.generate.plan_reuse``)."""
    from sv.datasets.generate import plan, plan_reuse

    if data is not None:
        raise ConfigError("--reuse is for a grid that makes its dataset; --data trains on a finished one as it is")
    plan_reuse(plan(grid.data, grid.robots_source(robots_dir)), reuse)


def only_kinds(tasks: Sequence[Task], kinds: Sequence[str] | None) -> list[Task]:
    """The tasks of ``kinds`` (and the dataset); refused in one line when one needs a task left out."""
    if kinds is None:
        return list(tasks)
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown:
        raise ConfigError(f"--kinds: unknown task kind(s) {', '.join(unknown)}; known: {', '.join(KINDS)}")
    keep = [t for t in tasks if t.kind in kinds or t.kind == "data"]
    kept = {t.key for t in keep}
    by_key = {t.key: t for t in tasks}
    for t in keep:
        lacking = sorted({by_key[k].kind for k in t.needs if k not in kept and k in by_key})
        if lacking:
            raise ConfigError(f"--kinds {','.join(kinds)}: {t.kind} tasks need {', '.join(lacking)} tasks; add them")
    return keep


def _end_grid(parent, result: GridRun, t0: float, stopped: bool = False) -> GridRun:
    """Log the invocation's counts and end its parent run (KILLED when stopped by --time-limit)."""
    result.seconds = time.perf_counter() - t0
    counts = {str(s): result.count(s) for s in GRID_STATUSES}
    parent.log_metrics(0, {**{f"n_{k}": v for k, v in counts.items()}, "seconds": result.seconds})
    if stopped:
        parent.end("killed", f"--time-limit reached: {counts['stopped']} task(s) not started")
    else:
        parent.end("finished")
    return result
