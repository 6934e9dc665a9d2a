"""Run one training task and log it: MLflow params, per-epoch metrics, fits, weights, curves.

``run_task`` (one net, ``sv.train.train``) and ``run_tasks_batched`` (many, ``sv.train_batched``) log
the same things; ``load_mt_net`` / ``load_baseline_net`` rebuild trained nets from their runs."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
from collections.abc import Callable, Sequence
from pathlib import Path

from .datasets.store import Dataset
from .errors import ConfigError
from .figures import curves_png, curves_pngs
from .models import InputMap, MTNet, SVNet
from .tracking import DataInput, Tracker
from .protocols import get as get_protocol
from .train import TrainConfig, TrainResult, final_acc_key, label_normaliser, train
from .train_batched import _resolve_all, group_configs, train_batched

CURVES_ARTIFACT = "curves.png"


def run_tags(cfg: TrainConfig, task_key: str | None, source_run_id: str | None,
             extra: dict[str, str] | None = None) -> dict:
    """Every training run's tags: its key and kind (``sv_kind``, ``sv_protocol``, as a grid's), so runs of
    ``sv-bench train`` and of grids are found by the same filters; ``extra`` adds or overrides."""
    return {"task_key": task_key, "source_run_id": source_run_id, "sv_kind": cfg.kind, "sv_protocol": cfg.protocol,
            **(extra or {})}


def run_task(cfg: TrainConfig, dataset: Dataset, tracker, *, task_key: str | None = None,
             parent_run_id: str | None = None, source_run_id: str | None = None,
             run_name: str | None = None, tags: dict[str, str] | None = None,
             on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train with MLflow tracking: one run (a child of ``parent_run_id`` if given; ``tags``: more tags).

    ``tracker`` is a ``sv.tracking.Tracker``. A transfer loads its MT-Net from
    ``source_run_id``. ``on_epoch(epoch, metrics)``: called after each epoch's metrics are logged
    (e.g. a progress bar). Returns the result with ``run_id`` set. An exception while
    training ends the run FAILED (with the reason) and propagates; Ctrl-C ends it KILLED.
    """
    source = None
    if cfg.kind == "transfer":
        if not source_run_id:
            raise ConfigError("a transfer run needs source_run_id (an MT-Net run)")
        source = load_mt_net(tracker, source_run_id)
    cfg = cfg.resolve(dataset, source)
    with tracker.start_run(run_params(cfg, dataset), tags=run_tags(cfg, task_key, source_run_id, tags), parent_run_id=parent_run_id,
                           run_name=run_name or cfg.label()) as run:
        run.log_inputs(config_inputs(cfg, dataset))

        def log(epoch: int, metrics: dict[str, float]) -> None:
            run.log_metrics(epoch, metrics)
            if on_epoch is not None:
                on_epoch(epoch, metrics)

        result = train(cfg, dataset, source, on_epoch=log)
        log_result(run, result)
    return result


def run_params(cfg: TrainConfig, dataset: Dataset) -> dict[str, str]:
    """MLflow params of a resolved config on ``dataset`` (both training paths)."""
    norm_robot, scale = label_normaliser(dataset)
    return {**cfg.params(), "dataset_hash": dataset.content_hash,
            "normaliser_robot": norm_robot, "normaliser_litres": repr(scale)}


def data_inputs(dataset: Dataset, datasize: int, validate: bool = False) -> list[DataInput]:
    """The MLflow dataset inputs of a run that fits the first ``datasize`` training rows, reads the
    validation split if ``validate`` and is scored on the eval split. Digest: the content hash; the
    rows are in the name, as MLflow keeps one record per name and digest."""
    folder = Path(dataset.path).resolve()
    columns = _column_types(dataset)
    splits = [("train", f"train[:{datasize}]", datasize), *([("val", "val", dataset.n_val)] if validate else []),
              ("eval", "eval", dataset.size("eval"))]
    return [DataInput(f"{folder.name}/{name}", dataset.content_hash, str(folder), context, rows, columns)
            for context, name, rows in splits]


def config_inputs(cfg: TrainConfig, dataset: Dataset) -> list[DataInput]:
    """``data_inputs`` of a resolved config (the validation split when its protocol early-stops, as ``sv.train``)."""
    return data_inputs(dataset, cfg.datasize, get_protocol(cfg.protocol).early_stopping)


def _column_types(dataset: Dataset) -> dict[str, str]:
    """MLflow type names of the training file's columns (the schema of every input of it)."""
    names = {"f8": "double", "f4": "float", "i8": "long", "i4": "integer"}
    return {str(c): names.get(f"{t.kind}{t.itemsize}", "string") for c, t in dataset.train.dtypes.items()}


def log_result(run, result: TrainResult, png: Callable[[], bytes] | None = None) -> None:
    """Everything logged after training: fits, model.pt and the MLflow Model model/ (if finished), curves.png, end status.
    ``png``: the curves figure's PNG when called (``sv.figures.curves_pngs``); None: drawn here."""
    result.run_id = run.run_id
    single = result.config.kind != "mt"
    for robot, fit in result.fits.items():
        run.log_fit(fit, suffix="" if single else f"_{robot}")
    if result.ok and result.best_epoch is not None:  # early stopping: the result is the best epoch's, not the last
        run.log_metrics(result.epochs[-1], {"best_epoch": result.best_epoch,
                                            **{final_acc_key(r): a for r, a in result.final_accuracy.items()}})
    if result.ok:
        run.log_state_dict(result.model.state_dict())
        from .predict import log_model  # here: mlflow.pyfunc costs its import only where a model is logged

        log_model(run, result)  # model/: the net as an MLflow Model (sv.predict)
    run.log_bytes(png() if png is not None else curves_png(result.epochs, result.curves), CURVES_ARTIFACT)
    run.end(result.status, result.failure_reason)


def run_tasks_batched(cfgs: Sequence[TrainConfig], dataset: Dataset, tracker, task_keys: Sequence[str | None] | None = None,
                      parent_run_id: str | None = None, source_run_ids: Sequence[str | None] | None = None,
                      run_names: Sequence[str | None] | None = None, max_batch: int | None = 16,
                      tags: Sequence[dict[str, str] | None] | None = None,
                      figures: cf.Executor | None = None) -> list[TrainResult]:
    """``run_task`` for many configs: grouped, trained batched (``sv.train_batched``), one MLflow run per config.

    Every run is started (RUNNING, params and tags logged) before training, gets its
    per-epoch metrics as they come, and is ended like run_task's. An exception while
    training a group ends that group's still-open runs FAILED with the reason and propagates.
    Returns the results in ``cfgs`` order, each with ``run_id`` set. ``figures``: a process pool that
    draws a group's curves.png files while its runs' other artifacts are logged here (None: one by one, here).
    """
    n = len(cfgs)
    task_keys = list(task_keys) if task_keys is not None else [None] * n
    source_run_ids = list(source_run_ids) if source_run_ids is not None else [None] * n
    run_names = list(run_names) if run_names is not None else [None] * n
    tags = list(tags) if tags is not None else [None] * n
    if not len(task_keys) == len(source_run_ids) == len(run_names) == len(tags) == n:
        raise ConfigError("task_keys, source_run_ids, run_names and tags must have one entry per config")
    loaded: dict[str, MTNet] = {}
    sources = []
    for cfg, sid in zip(cfgs, source_run_ids):
        if cfg.kind == "transfer":
            if not sid:
                raise ConfigError("a transfer run needs source_run_id (an MT-Net run)")
            if sid not in loaded:
                loaded[sid] = load_mt_net(tracker, sid)
            sources.append(loaded[sid])
        else:
            sources.append(None)
    resolved, _ = _resolve_all(cfgs, dataset, sources)
    out: list[TrainResult | None] = [None] * n
    for group in group_configs(resolved, dataset, sources, max_batch):
        with contextlib.ExitStack() as stack:
            runs = {}
            for i in group:
                runs[i] = stack.enter_context(tracker.start_run(run_params(resolved[i], dataset),
                                                                tags=run_tags(resolved[i], task_keys[i], source_run_ids[i], tags[i]),
                                                                parent_run_id=parent_run_id,
                                                                run_name=run_names[i] or resolved[i].label()))
                runs[i].log_inputs(config_inputs(resolved[i], dataset))
            results = train_batched([resolved[i] for i in group], dataset, [sources[i] for i in group],
                                    on_epoch=lambda k, epoch, metrics, g=group: runs[g[k]].log_metrics(epoch, metrics))
            pngs = curves_pngs([(res.epochs, res.curves) for res in results], figures)
            for i, res, png in zip(group, results, pngs):
                log_result(runs[i], res, png)
                out[i] = res
    return out


def load_baseline_net(tracker: Tracker, run_id: str) -> SVNet:
    """Rebuild a trained baseline SVNet from its run's model.pt (CPU)."""
    run = tracker.get_run(run_id)
    if run.params.get("kind") != "baseline":
        raise ConfigError(f"run {run_id} is not a baseline run (kind={run.params.get('kind')})")
    if run.status != "FINISHED":
        raise ConfigError(f"baseline run {run_id} did not finish (status {run.status})")
    net = SVNet(input_map=_input_map(run))
    net.load_state_dict(tracker.load_state_dict(run_id))
    net.eval()
    return net


def load_mt_net(tracker: Tracker, run_id: str) -> MTNet:
    """Rebuild a trained MT-Net (robots and sl from the run's params) on the CPU."""
    run = tracker.get_run(run_id)
    kind = run.params.get("kind")
    if kind != "mt":
        raise ConfigError(f"source run {run_id} is not an MT-Net run (kind={kind})")
    if run.status != "FINISHED":
        reason = run.tags.get("failure_reason", "")
        raise ConfigError(f"source run {run_id} did not finish (status {run.status}{': ' + reason if reason else ''})")
    net = MTNet(run.params["robots"].split(","), int(run.params["sl"]), input_map=_input_map(run))
    net.load_state_dict(tracker.load_state_dict(run_id))
    return net


def _input_map(run) -> InputMap | None:
    """An empty InputMap for a run of a protocol that has one (its state dict fills it), else None."""
    return InputMap() if get_protocol(run.params.get("protocol", "paper")).input_map else None
