"""What each task kind does: ``execute(task, deps, ctx)`` runs one task in this process.

A registry maps each kind to its runner (``RUNNERS``), so an executor only ever ships
(task, deps, ctx) to a worker."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

import torch
from threadpoolctl import threadpool_limits

from sv.datasets import Dataset, load
from sv.datasets.generate import generate, pinned
from sv.datasets.store import read_meta
from sv.errors import failure_reason
from sv.references import accuracy as reference_accuracy
from sv.references import fit as fit_reference
from sv.runs import data_inputs, run_task
from sv.tracking import Tracker
from sv.train import TrainResult, eval_acc_key

from .outcomes import Context, Outcome, Status
from .tasks import Task

# Per-process caches: a worker opens the tracking store and each dataset once.
_TRACKERS: dict[tuple[str, str], Tracker] = {}
_DATASETS: dict[str, Dataset] = {}


def tracker_for(ctx: Context) -> Tracker:
    k = (ctx.tracking_uri, ctx.experiment)
    if k not in _TRACKERS:
        _TRACKERS[k] = Tracker(ctx.tracking_uri, ctx.experiment)
    return _TRACKERS[k]


def dataset_at(path: str) -> Dataset:
    if path not in _DATASETS:
        _DATASETS.clear()  # one dataset per grid: keep memory flat
        _DATASETS[path] = load(path)
    return _DATASETS[path]


def run_tags(task: Task, ctx: Context) -> dict[str, str]:
    """The tags of a task's run besides ``task_key`` (one copy for the one-at-a-time and batched paths)."""
    return {"sv_grid": ctx.grid, **task.tags()}


def training_outcome(task: Task, result: TrainResult) -> Outcome:
    status = Status.FINISHED if result.ok else Status.FAILED
    return Outcome(task.key, status, result.run_id, None if result.ok else result.failure_reason)


def _run_data(task: Task, ctx: Context, deps: Mapping[str, Outcome]) -> Outcome:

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
            path = generate(cfg, robots_dir=ctx.robots_dir, data_dir=ctx.data_dir, device=device, progress=ctx.progress,
                            reuse=ctx.reuse)
        meta = read_meta(path)
        run.set_tags({"dataset_path": str(path.resolve()), "dataset_hash": meta["content_hash"],
                      "approximate_robots": ",".join(meta.get("approximate_robots", [])) or "none"})
        run_id = run.run_id
    return Outcome(task.key, Status.FINISHED, run_id, info={"dataset": str(path.resolve())})


def _run_training(task: Task, ctx: Context, deps: Mapping[str, Outcome]) -> Outcome:
    tracker = tracker_for(ctx)
    ds = dataset_at(deps[task.needs[0]].info["dataset"])
    source = deps[task.needs[1]].run_id if task.kind == "transfer" else None
    cfg = task.train_config(ctx.device)  # a transfer's robots/sl are checked against the source net
    result = run_task(cfg, ds, tracker, task_key=task.key, parent_run_id=ctx.parent_run_id,
                      source_run_id=source, run_name=task.label(), tags=run_tags(task, ctx))
    return training_outcome(task, result)


def _run_reference(task: Task, ctx: Context, deps: Mapping[str, Outcome]) -> Outcome:
    """Fit one reference estimator (sv.references) on the first n training pairs; score it on the eval split."""
    tracker = tracker_for(ctx)
    ds = dataset_at(deps[task.needs[0]].info["dataset"])
    params = {"kind": "reference", "estimator": task.estimator, "target": task.target, "datasize": task.datasize,
              "seed": task.seed, "dataset_hash": ds.content_hash}
    with tracker.start_run(params, tags={"task_key": task.key, **run_tags(task, ctx)}, parent_run_id=ctx.parent_run_id,
                           run_name=task.label()) as run:
        run.log_inputs(data_inputs(ds, task.datasize or ds.size("train")))
        t0 = time.perf_counter()
        with threadpool_limits(ctx.threads or None):  # as torch: results and speed must not depend on the cores
            predict = fit_reference(task.estimator, ds.inputs("train", task.datasize),
                                    ds.labels("train", task.target, task.datasize), task.seed)
            acc = reference_accuracy(predict(ds.inputs("eval")), ds.labels("eval", task.target))
        run.log_metrics(0, {eval_acc_key(task.target): acc, "fit_seconds": time.perf_counter() - t0})
        run_id = run.run_id
    return Outcome(task.key, Status.FINISHED, run_id)


RUNNERS: dict[str, Callable[[Task, Context, Mapping[str, Outcome]], Outcome]] = {
    "data": _run_data, "baseline": _run_training, "mt": _run_training, "transfer": _run_training,
    "reference": _run_reference,
}


def execute(task: Task, deps: Mapping[str, Outcome], ctx: Context) -> Outcome:
    """Run one task here (any process). Never raises for a task's own failure: an
    exception becomes a ``failed`` outcome (the run, if one started, ends FAILED)."""
    t0 = time.perf_counter()
    if ctx.threads:
        torch.set_num_threads(ctx.threads)
    try:
        out = RUNNERS[task.kind](task, ctx, deps)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - recorded, not swallowed: the outcome carries it
        out = Outcome(task.key, Status.FAILED, None, failure_reason(exc))
    return Outcome(out.key, out.status, out.run_id, out.reason, time.perf_counter() - t0, out.info)
