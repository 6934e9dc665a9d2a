"""Tasks: the benchmark's units of work, declared as data (benchopt style).

A ``Task`` is a frozen dataclass: what to compute, never how or where. Its
``key`` is a stable string, stored as the MLflow tag ``task_key`` on the run
that computes it, e.g.::

    data/robots=baxter+kuka+sawyer+wam/train=100000/eval=10000/h=0.02/seed=0/id=3fa2c1d0e9
    baseline/tgt=kuka/n=1000/ep=100/seed=0/data=3fa2c1d0e9
    mt/src=kuka+wam/sl=2/n=100000/ep=100/seed=0/data=3fa2c1d0e9
    transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=100000/ep=100/seed=0/data=3fa2c1d0e9

``data=`` is the first 10 hex digits of the dataset's generation key (robot files
and their sha256, sampling ranges, h, sizes, seed: ``sv.datasets.generate.plan``),
so the same task on another dataset (built-in vs CAD arms, another h) is another
task. Source robots are sorted, so ``kuka+wam`` and ``wam+kuka`` are one task.
A baseline with tuned hyperparameters (``sv-bench run --tuned``) has them in its key,
``baseline/tgt=kuka/n=100/ep=12/bs=8/lr=0.0312/ai=0.0047/seed=0/data=3fa2c1d0e9``
(``repr`` of the floats), and the tag ``sv_tuned_study``; untuned keys have neither.

Dependencies are explicit keys in ``needs``: every training task needs its dataset
task; a transfer also needs its MT-Net task (same sources, SL, seed, epochs and
dataset). Stage-2 tasks (reduced-data transfers) carry ``selection``: the name of
the selection step (``sv.grids``) that chose their triplet from stage-1 results.

``execute(task, ctx, deps)`` runs one task in the current process and returns an
``Outcome``; a registry maps each kind to its runner (``RUNNERS``), so any
executor (``sv.executor``) only ever ships (task, ctx, deps) to a worker.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from .errors import ConfigError

KINDS = ("data", "baseline", "mt", "transfer")
TRAIN_KINDS = ("baseline", "mt", "transfer")
STALE_REASON = "stale: invocation killed"

# Outcome statuses. ok: the task's result exists (``finished`` now, ``done`` earlier).
OK_STATUSES = ("finished", "done")


def _join(robots: Sequence[str]) -> str:
    return "+".join(robots)


@dataclass(frozen=True)
class Task:
    """One unit of work. ``sources``: MT-Net source robots (data task: the dataset's
    robots). ``datasize``: training rows (data task: n_train). ``data``: the
    DataConfig, for the data task only. ``needs``: keys of the tasks it depends on."""

    kind: str
    sources: tuple[str, ...] = ()
    sl: int | None = None
    hl: int | None = None
    target: str | None = None
    datasize: int | None = None
    seed: int = 0
    epochs: int | None = None
    batch_size: int | None = None  # None: sv.train's rule max(1, datasize // 100)
    data_id: str = ""
    needs: tuple[str, ...] = ()
    stage: int = 1
    selection: str | None = None
    data: object | None = field(default=None, compare=False)  # DataConfig of a data task
    # Tuned hyperparameters (``sv-bench run --tuned``): None = the paper's (lr 0.1, initial accumulator 0.1).
    # Set, they are part of the key (``/lr=../ai=..``), so a tuned task is never the untuned one.
    lr: float | None = None
    adagrad_init: float | None = None
    tuned_study: str | None = field(default=None, compare=False)  # the Optuna study they came from (a tag)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"task kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.kind in ("mt", "transfer"):
            object.__setattr__(self, "sources", tuple(sorted(self.sources)))
        else:
            object.__setattr__(self, "sources", tuple(self.sources))
        object.__setattr__(self, "needs", tuple(self.needs))
        if self.kind == "data" and self.data is None:
            raise ConfigError("a data task needs its DataConfig (data=...)")
        if self.kind in TRAIN_KINDS and (not self.epochs or not self.datasize):
            raise ConfigError(f"a {self.kind} task needs epochs and datasize")

    # ------------------------------------------------------------ identity
    @property
    def key(self) -> str:
        if self.kind == "data":
            d = self.data
            return (f"data/robots={_join(sorted(d.robots))}/train={d.n_train}/eval={d.n_eval}"
                    f"/h={d.h:g}/seed={d.seed}/id={self.data_id}")
        bs = f"/bs={self.batch_size}" if self.batch_size else ""
        bs += "".join(f"/{k}={float(v)!r}" for k, v in (("lr", self.lr), ("ai", self.adagrad_init)) if v is not None)
        tail = f"n={self.datasize}/ep={self.epochs}{bs}/seed={self.seed}/data={self.data_id}"
        if self.kind == "baseline":
            return f"baseline/tgt={self.target}/{tail}"
        if self.kind == "mt":
            return f"mt/src={_join(self.sources)}/sl={self.sl}/{tail}"
        return f"transfer/src={_join(self.sources)}/sl={self.sl}/hl={self.hl}/tgt={self.target}/{tail}"

    @property
    def n_src(self) -> int | None:
        return len(self.sources) if self.kind in ("mt", "transfer") else None

    @property
    def triplet(self) -> tuple[int, int, int] | None:
        """(number of source robots, SL, HL) of a transfer (paper Sec. V-B)."""
        return (len(self.sources), self.sl, self.hl) if self.kind == "transfer" else None

    def label(self) -> str:
        """Short run name, e.g. transfer-baxter-hl1-from-kuka+wam-sl1-n100-s0."""
        if self.kind == "data":
            return f"data-{self.data_id}"
        parts = {"baseline": [self.target], "mt": [_join(self.sources), f"sl{self.sl}"],
                 "transfer": [self.target, f"hl{self.hl}", "from", _join(self.sources), f"sl{self.sl}"]}
        return "-".join([self.kind, *parts[self.kind], f"n{self.datasize}", f"s{self.seed}",
                         *(["tuned"] if self.lr is not None or self.adagrad_init is not None else [])])

    def cost(self) -> float:
        """Rough relative run time (for the progress bar's ETA): optimiser steps x heads."""
        if self.kind == "data":
            d = self.data
            return 0.05 * len(d.robots) * (d.n_train + d.n_eval) * (0.05 / d.h) ** 2
        bs = self.batch_size or max(1, self.datasize // 100)
        steps = -(-self.datasize // bs) * self.epochs
        heads = 1.0 + 0.6 * len(self.sources) if self.kind == "mt" else 1.0
        return steps * heads * (1.0 + bs / 200.0) / 100.0

    def train_config(self, device: str = "auto"):
        from .train import TrainConfig

        if self.kind == "baseline":
            hp = {k: v for k, v in (("lr", self.lr), ("adagrad_init", self.adagrad_init)) if v is not None}
            return TrainConfig("baseline", target=self.target, datasize=self.datasize, epochs=self.epochs,
                               batch_size=self.batch_size, seed=self.seed, device=device, **hp)
        if self.kind == "mt":
            return TrainConfig("mt", robots=self.sources, sl=self.sl, datasize=self.datasize, epochs=self.epochs,
                               batch_size=self.batch_size, seed=self.seed, device=device)
        if self.kind == "transfer":
            return TrainConfig("transfer", robots=self.sources, sl=self.sl, hl=self.hl, target=self.target,
                               datasize=self.datasize, epochs=self.epochs, batch_size=self.batch_size,
                               seed=self.seed, device=device)
        raise ConfigError(f"a {self.kind} task is not a training task")

    def tags(self) -> dict[str, str]:
        """Extra MLflow tags for the run (the key itself goes in ``task_key``)."""
        out = {"sv_kind": self.kind, "sv_stage": str(self.stage)}
        if self.tuned_study:
            out["sv_tuned_study"] = self.tuned_study
        if self.selection:
            out["sv_selection"] = self.selection
        return out


def data_task(cfg, data_id: str) -> Task:
    return Task("data", sources=tuple(cfg.robots), datasize=cfg.n_train, data_id=data_id, data=cfg)


def baseline_task(target: str, datasize: int, *, epochs: int, seed: int, data: Task, batch_size: int | None = None,
                  stage: int = 1, selection: str | None = None, lr: float | None = None,
                  adagrad_init: float | None = None, tuned_study: str | None = None) -> Task:
    return Task("baseline", target=target, datasize=datasize, epochs=epochs, batch_size=batch_size, seed=seed,
                data_id=data.data_id, needs=(data.key,), stage=stage, selection=selection, lr=lr,
                adagrad_init=adagrad_init, tuned_study=tuned_study)


def mt_task(sources: Sequence[str], sl: int, datasize: int, *, epochs: int, seed: int, data: Task,
            batch_size: int | None = None) -> Task:
    return Task("mt", sources=tuple(sources), sl=sl, datasize=datasize, epochs=epochs, batch_size=batch_size,
                seed=seed, data_id=data.data_id, needs=(data.key,))


def transfer_task(mt: Task, hl: int, target: str, datasize: int, *, data: Task, batch_size: int | None = None,
                  stage: int = 1, selection: str | None = None) -> Task:
    if mt.kind != "mt":
        raise ConfigError(f"a transfer's source must be an MT-Net task, got {mt.key}")
    if not 1 <= hl <= mt.sl:
        raise ConfigError(f"hl={hl} is not a shared layer of {mt.key} (sl={mt.sl})")
    if target in mt.sources:
        raise ConfigError(f"target {target} is a source robot of {mt.key}; transfer targets must be unseen")
    return Task("transfer", sources=mt.sources, sl=mt.sl, hl=hl, target=target, datasize=datasize,
                epochs=mt.epochs, batch_size=batch_size, seed=mt.seed, data_id=data.data_id, needs=(data.key, mt.key), stage=stage,
                selection=selection)


def check_graph(tasks: Sequence[Task], external: Sequence[str] = ()) -> None:
    """Every dependency is in ``tasks`` or ``external``; keys are unique; no cycles."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ConfigError(f"duplicate task keys: {', '.join(dup[:3])}")
    known = set(keys) | set(external)
    for t in tasks:
        missing = [k for k in t.needs if k not in known]
        if missing:
            raise ConfigError(f"task {t.key} needs unknown task(s) {', '.join(missing)}")
    by_key = {t.key: t for t in tasks}
    state: dict[str, int] = {}

    def visit(k: str, path: tuple[str, ...]) -> None:
        if state.get(k) == 2 or k not in by_key:
            return
        if state.get(k) == 1:
            raise ConfigError(f"dependency cycle: {' -> '.join((*path, k))}")
        state[k] = 1
        for d in by_key[k].needs:
            visit(d, (*path, k))
        state[k] = 2

    for k in keys:
        visit(k, ())


# ---------------------------------------------------------------- outcomes
@dataclass(frozen=True)
class Outcome:
    """What became of one task in one invocation.

    status: finished (ran now) | done (a FINISHED run existed) | failed (ran and
    failed, or earlier attempts are used up) | blocked (a dependency is not ok) |
    busy (a live invocation elsewhere is running it)."""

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


# Per-process caches: a worker opens the tracking store and each dataset once.
_TRACKERS: dict[tuple[str, str], object] = {}
_DATASETS: dict[str, object] = {}


def tracker_for(ctx: Context):
    from .tracking import Tracker

    k = (ctx.tracking_uri, ctx.experiment)
    if k not in _TRACKERS:
        _TRACKERS[k] = Tracker(ctx.tracking_uri, ctx.experiment)
    return _TRACKERS[k]


def dataset_at(path: str):
    from .datasets import load

    if path not in _DATASETS:
        _DATASETS.clear()  # one dataset per grid: keep memory flat
        _DATASETS[path] = load(path)
    return _DATASETS[path]


def _run_data(task: Task, ctx: Context, deps: Mapping[str, Outcome]) -> Outcome:
    from .datasets.generate import generate, pinned
    from .datasets.store import read_meta

    tracker = tracker_for(ctx)
    cfg = task.data
    params = {"kind": "data", "robots": ",".join(cfg.robots), "n_train": cfg.n_train, "n_eval": cfg.n_eval,
              "h": repr(cfg.h), "seed": cfg.seed, "geometry": cfg.geometry, "ranges": cfg.ranges,
              "step_fraction": repr(cfg.step_fraction), "device": ctx.device}
    tags = {"task_key": task.key, "sv_grid": ctx.grid, **task.tags()}
    with tracker.start_run(params, tags=tags, parent_run_id=ctx.parent_run_id, run_name=task.label()) as run:
        device = None if ctx.device == "auto" else ctx.device
        if ctx.data_path:
            path = pinned(cfg, ctx.data_path)[0]
        else:
            path = generate(cfg, robots_dir=ctx.robots_dir, data_dir=ctx.data_dir, device=device, progress=ctx.progress)
        meta = read_meta(path)
        run.set_tags({"dataset_path": str(path.resolve()), "dataset_hash": meta["content_hash"],
                      "approximate_robots": ",".join(meta.get("approximate_robots", [])) or "none"})
        run_id = run.run_id
    return Outcome(task.key, "finished", run_id, info={"dataset": str(path.resolve())})


def _run_training(task: Task, ctx: Context, deps: Mapping[str, Outcome]) -> Outcome:
    from .train import run_task

    tracker = tracker_for(ctx)
    data_key = task.needs[0]
    ds = dataset_at(deps[data_key].info["dataset"])
    source = deps[task.needs[1]].run_id if task.kind == "transfer" else None
    cfg = task.train_config(ctx.device)  # a transfer's robots/sl are checked against the source net
    result = run_task(cfg, ds, tracker, task_key=task.key, parent_run_id=ctx.parent_run_id,
                      source_run_id=source, run_name=task.label())
    tracker.client.set_tag(result.run_id, "sv_grid", ctx.grid)
    for k, v in task.tags().items():
        tracker.client.set_tag(result.run_id, k, v)
    if result.ok:
        return Outcome(task.key, "finished", result.run_id)
    return Outcome(task.key, "failed", result.run_id, result.failure_reason)


RUNNERS: dict[str, Callable[[Task, Context, Mapping[str, Outcome]], Outcome]] = {
    "data": _run_data, "baseline": _run_training, "mt": _run_training, "transfer": _run_training,
}


def execute(task: Task, deps: Mapping[str, Outcome], ctx: Context) -> Outcome:
    """Run one task here (any process). Never raises for a task's own failure: an
    exception becomes a ``failed`` outcome (the run, if one started, ends FAILED)."""
    t0 = time.perf_counter()
    if ctx.threads:
        import torch

        torch.set_num_threads(ctx.threads)
    try:
        out = RUNNERS[task.kind](task, ctx, deps)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - recorded, not swallowed: the outcome carries it
        out = Outcome(task.key, "failed", None, f"{type(exc).__name__}: {exc}"[:2000])
    return Outcome(out.key, out.status, out.run_id, out.reason, time.perf_counter() - t0, out.info)


# ---------------------------------------------------------------- run states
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
    from .tracking import TrackedRun

    TrackedRun(tracker.client, run_id).end("failed", reason)
