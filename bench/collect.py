"""The runs of a grid's tasks, read back from the tracking store, as the raw frame the tables read."""

from __future__ import annotations

import json
from collections.abc import Sequence

import pandas as pd

# IMPORTS
from sv.train import eval_acc_key, eval_loss_key, final_acc_key

from .state import scan
from .tables import raw_frame
from .tasks import TRAIN_KINDS, Task


def _train_robots(task: Task) -> tuple[str, ...]:
    if task.kind == "mt":
        return task.sources
    return (task.target,) if task.target else ()


def collect_runs(tracker, tasks: Sequence[Task]) -> pd.DataFrame:
    """The raw table for ``tasks``: per task its newest FINISHED run, else its newest
    failed one, else the run left behind (running/interrupted), else a 'missing' row."""
    states = scan(tracker, [t.key for t in tasks])
    chosen = [(task, *_chosen(states[task.key])) for task in tasks]
    curves = _curves(tracker, chosen)
    rows = []
    for task, run, status in chosen:
        st = states[task.key]
        row = {"task_key": task.key, "kind": task.kind, "sources": "+".join(task.sources),
               "n_src": task.n_src or "", "target": task.target or "", "sl": task.sl or "", "hl": task.hl or "",
               "datasize": task.datasize or "", "seed": task.seed if task.kind != "data" else "",
               "epochs": task.epochs or "", "stage": task.stage, "selection": task.selection or "",
               "status": status, "attempts": len(st.failed), "estimator": task.estimator or "",
               "protocol": task.protocol if task.kind in TRAIN_KINDS else "",
               "precision": task.precision if task.kind in TRAIN_KINDS else ""}
        if run is not None:
            row.update(run_id=run.run_id, failure_reason=run.tags.get("failure_reason", ""),
                       source_run_id=run.tags.get("source_run_id", ""), parent_run_id=run.parent_run_id or "",
                       dataset_hash=run.params.get("dataset_hash", run.tags.get("dataset_hash", "")))
            if task.kind == "data":
                row["approximate_robots"] = run.tags.get("approximate_robots", "")
            elif status in ("finished", "failed"):
                acc, loss, epochs = {}, {}, []
                for robot in _train_robots(task):
                    steps, values = curves[eval_acc_key(robot)][run.run_id]
                    acc[robot] = values
                    loss[robot] = curves[eval_loss_key(robot)][run.run_id][1]
                    epochs = epochs if len(epochs) >= len(steps) else steps
                row.update(epochs_json=json.dumps(epochs), eval_acc_json=json.dumps(acc),
                           eval_loss_json=json.dumps(loss))
                if task.kind != "mt" and status == "finished" and acc.get(task.target):
                    final = acc[task.target][-1]
                    if task.protocol != "paper":  # early stopping logs the accuracy of its best epoch
                        final = (curves[final_acc_key(task.target)][run.run_id][1] or [final])[-1]
                    row["final_accuracy"] = repr(float(final))
        rows.append(row)
    return raw_frame(rows)


def _chosen(st) -> tuple:
    """(run, status) that stands for a task: its newest finished run, else failed, running, interrupted."""
    if st.finished:
        return st.finished[0], "finished"
    if st.failed:
        return st.failed[0], "failed"
    if st.running or st.stale:
        return (st.running or st.stale)[0], "running"
    if st.other:
        return st.other[0], "interrupted"
    return None, "missing"


def _curves(tracker, chosen) -> dict[str, dict[str, tuple[list[int], list[float]]]]:
    """{metric key: {run id: (steps, values)}} of the curves the rows read, fetched per key for all runs at once."""
    wanted: dict[str, list[str]] = {}
    for task, run, status in chosen:
        if run is None or task.kind == "data" or status not in ("finished", "failed"):
            continue
        for robot in _train_robots(task):
            wanted.setdefault(eval_acc_key(robot), []).append(run.run_id)
            wanted.setdefault(eval_loss_key(robot), []).append(run.run_id)
        if task.kind != "mt" and status == "finished" and task.protocol != "paper" and task.target:
            wanted.setdefault(final_acc_key(task.target), []).append(run.run_id)
    return {key: tracker.metric_histories(ids, key) for key, ids in wanted.items()}
