"""Hyperparameter tuning of one model with Optuna (``sv-bench tune``).

The paper fixes the training protocol (Adagrad, lr 0.1, batch size n // 100); a
transfer gain measured against a baseline with those fixed values might only be a
gain over a badly tuned baseline. ``tune`` searches what ``sv.train.TrainConfig``
exposes for one baseline or transfer configuration:

* ``lr``: log-uniform in [1e-3, 1];
* ``batch_size``: categorical, the default rule's value b = max(1, n // 100) (or
  ``--batch-size``) times 1/4, 1/2, 1, 2, 4 (within 1..n);
* ``adagrad_init``: log-uniform in [1e-3, 1] (the initial Adagrad accumulator).

The optimiser itself (Adagrad) is not tuned: TrainConfig has no optimiser field.
Epochs are fixed (``--epochs``): they are the budget the speedup is measured in.

Objective: the final epoch's **validation** accuracy (maximised), ``val_acc_<robot>`` of
``sv.train.train(..., validate=True)``. The validation split is the last ``n_val`` rows of the training
file (``sv.datasets.store``: n_val = clip(n_train // 10, 10, 2000)); the data size is at most
``dataset.n_fit`` = n_train - n_val (a larger one is refused before any trial runs), so a trial never
trains on it and every trial, robot and data size of one dataset is judged on the same pairs. The eval
split is never used to select: trials still log their eval metrics to MLflow (``eval_acc_<robot>``),
and the tables are computed on it. After every epoch a trial reports its validation accuracy
(``trial.report(acc, epoch)``) and a ``MedianPruner`` stops it when it is below the median of earlier
trials at that epoch (``optuna.TrialPruned``); a diverged run is pruned too. The sampler is
``TPESampler`` seeded by ``seed`` (and, on resume, the number of trials so far).

The study lives in RDB storage (``--storage sqlite:///tune.db``), so it is
resumable: rerunning the same command continues the same study until ``trials``
trials are COMPLETE or PRUNED. Trials of a killed tuner (RUNNING without a heartbeat)
are failed by Optuna's heartbeat and not counted; their MLflow runs are marked
FAILED. The study records its configuration (``user_attrs["sv_config"]``, with
``select_on: "val"``, the split it selects on) and refuses a rerun with another one; a study made before
tuning selected on the validation split records no ``select_on`` (it selected on the eval split:
``selects_on``) and is not continued.

Every trial is one MLflow run in experiment ``sv-bench-tune/<study>`` (tags
``optuna_study``, ``optuna_trial``, ``optuna_state``; the usual params and per-epoch
metrics). ``best_params(study)`` gives the best trial's values as TrainConfig
keywords.

Grids use these studies through the harness (``sv_bench.tuned``: ``sv-bench run --tuned``;
``sv_bench.reports.tuned``: the tuned-vs-untuned comparisons).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from .errors import ConfigError
from .runs import data_inputs, load_mt_net
from .train import val_acc_key

TUNE_EXPERIMENT_PREFIX = "sv-bench-tune/"
BATCH_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)
LR_RANGE = (1e-3, 1.0)
ADAGRAD_INIT_RANGE = (1e-3, 1.0)
HEARTBEAT_S = 10
GRACE_S = 30
SELECT_ON = "val"  # the split the studies select on (sv_config["select_on"])
LEGACY_SELECT_ON = "eval"  # what a study without select_on selected on (made before the validation split)


def _optuna():
    import warnings

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # Heartbeats (how a killed tuner's trials are failed) are marked experimental.
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


def default_study_name(kind: str, robot: str, datasize: int, source: str | None = None, hl: int | None = None) -> str:
    name = f"{kind}-{robot}-n{datasize}"
    return name + (f"-hl{hl}-from-{source[:8]}" if kind == "transfer" else "")


def batch_choices(datasize: int, base: int | None = None) -> list[int]:
    from .train import default_batch_size

    base = base or default_batch_size(datasize)
    return sorted({min(datasize, max(1, round(base * f))) for f in BATCH_FACTORS})


ACCEPTED_STORAGES = "use sqlite:///path/to/tune.db (or a plain file path), or a SQLAlchemy URL such as " \
                    "postgresql://user@host/db with its driver installed"


def check_storage(url: str | None, *, create: bool = True, what: str = "--storage") -> str:
    """The Optuna storage URL (a plain path becomes ``sqlite:///<absolute path>``) if it can work,
    else a one-line ``ConfigError`` naming ``what``. Creates nothing, so call it before any work.

    A local SQLite file: ``create`` (``sv-bench tune``) needs its folder creatable and writable (and
    the file writable if there); ``create=False`` (``--tune-storage`` of the grid commands) needs the
    file to exist. Other URLs need a SQLAlchemy dialect and its driver (``foo://x`` is refused here,
    not by SQLAlchemy's ``NoSuchModuleError``)."""
    import os

    from .settings import folder_problem
    from .tracking import sqlite_file

    if not url or not str(url).strip():
        raise ConfigError(f"{what} must not be empty; {ACCEPTED_STORAGES}")
    url = str(url)
    if "://" not in url:
        if url.startswith(("sqlite:", "file:")):
            raise ConfigError(f"{what} {url}: not a database URL; {ACCEPTED_STORAGES}")
        url = f"sqlite:///{Path(url).expanduser().resolve()}"
    db = sqlite_file(url)
    if db is not None:
        if db.is_dir():
            raise ConfigError(f"{what} {url}: {db} is a folder, not a database file")
        if not create:
            if not db.is_file():
                raise ConfigError(f"{what} {url}: no such file (the storage `sv-bench tune --storage` wrote)")
            return url
        problem = folder_problem(db.parent)
        if problem is not None:
            raise ConfigError(f"{what} {url}: {problem}")
        if db.exists() and not os.access(db, os.W_OK):
            raise ConfigError(f"{what} {url}: {db} is not writable")
        return url
    if url.startswith("sqlite:") and url != "sqlite:///:memory:":
        raise ConfigError(f"{what} {url}: a SQLite URL is sqlite:/// followed by the file's path")
    try:
        import sqlalchemy

        sqlalchemy.engine.make_url(url).get_dialect().import_dbapi()
    except Exception as exc:  # noqa: BLE001 - unknown scheme, malformed URL, missing driver: one line
        reason = str(exc).splitlines()[0][:150] if str(exc) else type(exc).__name__
        raise ConfigError(f"{what} {url}: not a database sv-bench can open ({type(exc).__name__}: {reason}); "
                          f"{ACCEPTED_STORAGES}") from None
    return url


def storage_for(url: str, create: bool = True, what: str = "--storage"):
    """RDB storage with a heartbeat (so a killed tuner's RUNNING trials become FAIL); ``url`` is checked
    first (``check_storage``; ``create=False``: a local file must exist, it is only read)."""
    optuna = _optuna()
    url = check_storage(url, create=create, what=what)
    from .tracking import create_sqlite_atomically, sqlite_file

    db = sqlite_file(url)
    if db is not None and create:  # two tuners creating one new file at once: one builds it, the other opens it

        def init(tmp_url):
            optuna.storages.RDBStorage(tmp_url).engine.dispose()

        try:
            create_sqlite_atomically(db, init)
        except OSError as exc:
            raise ConfigError(f"--storage {url}: cannot create the database ({exc.strerror or exc})") from None
    return optuna.storages.RDBStorage(url, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S,
                                      engine_kwargs={"connect_args": {"timeout": 60}} if db is not None else {})


def load_study(name: str, storage):
    optuna = _optuna()
    if isinstance(storage, str):
        storage = storage_for(storage)
    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        raise ConfigError(f"no Optuna study {name!r} in {storage.url if hasattr(storage, 'url') else storage}") from None


def best_params(study, storage=None) -> dict:
    """TrainConfig keywords of the best trial (lr, batch_size, adagrad_init). ``study``: a Study or its name."""
    if isinstance(study, str):
        if storage is None:
            raise ConfigError("best_params(name) needs the storage URL")
        study = load_study(study, storage)
    try:
        params = dict(study.best_trial.params)
    except ValueError:
        raise ConfigError(f"study {study.study_name} has no completed trial yet") from None
    return {"lr": float(params["lr"]), "batch_size": int(params["batch_size"]),
            "adagrad_init": float(params["adagrad_init"])}


def selects_on(study) -> str:
    """The split ``study`` selected its trials on: ``"val"`` (recorded in its sv_config), or ``"eval"`` for a
    study made before tuning selected on the validation split (it records no ``select_on``)."""
    cfg = study.user_attrs.get("sv_config")
    return cfg.get("select_on", LEGACY_SELECT_ON) if isinstance(cfg, dict) else LEGACY_SELECT_ON


def check_datasize(datasize: int, dataset) -> None:
    """Refuse (one-line ConfigError) a tuning data size whose training rows overlap the validation split."""
    if datasize > dataset.n_fit:
        raise ConfigError(f"--datasize {datasize} overlaps the validation split tuning selects on: it is the last "
                          f"{dataset.n_val} of the {len(dataset.train)} training rows of {dataset.path} "
                          f"(n_val = clip(n_train // 10, 10, 2000), at most half), so a study trains on at most "
                          f"n_fit = {dataset.n_fit} rows; pass --datasize <= {dataset.n_fit}")


def _counted(study) -> int:
    optuna = _optuna()
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return len(study.get_trials(deepcopy=False, states=states))


def tune(kind: str, robot: str, datasize: int, trials: int, storage: str, *, study_name: str | None = None,
         dataset: str | None = None, source: str | None = None, hl: int | None = None, epochs: int = 100,
         seed: int = 0, batch_size: int | None = None, device: str = "cpu", tracking_uri: str | None = None,
         source_tracking_uri: str | None = None, threads: int | None = None, progress: bool = False):
    """Run (or continue) a study until ``trials`` trials are COMPLETE or PRUNED; returns the Study."""
    import torch

    from .datasets.store import load
    from .settings import tracking_uri as resolve_uri
    from .tracking import Tracker, check_uri
    from .train import (
        TrainConfig,
        default_batch_size,
        label_normaliser,
        pick_device,
        train,
    )

    optuna = _optuna()
    # Everything is checked before anything is written: no storage, store or MLflow run for a bad request.
    if kind not in ("baseline", "transfer"):
        raise ConfigError(f"--kind must be baseline or transfer, got {kind!r}")
    if trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {trials}")
    if kind == "transfer" and (not source or hl is None):
        raise ConfigError("a transfer study needs --source RUN_ID (an MT-Net run) and --hl K")
    if kind == "baseline" and (source or hl is not None):
        raise ConfigError("a baseline study takes no --source or --hl")
    if kind == "baseline" and source_tracking_uri:
        raise ConfigError("--source-tracking-uri is for --kind transfer (the store holding --source)")
    if study_name is not None and not study_name.strip():
        raise ConfigError("--study must not be empty")
    if dataset is None:
        raise ConfigError("--dataset is required (a folder made by `sv-bench data` or a grid's data task)")
    storage = check_storage(storage)
    check_uri(resolve_uri(tracking_uri), create=True)
    pick_device(device)
    ds = load(dataset)
    base = TrainConfig(kind, target=robot, hl=hl, datasize=datasize, epochs=epochs, seed=seed, device=device,
                       batch_size=batch_size)
    check_datasize(base.datasize, ds)  # before any trial, study or run: the validation rows are never trained on
    study_name = study_name or default_study_name(kind, robot, datasize, source, hl)
    net = None
    if kind == "transfer":  # a reader: a wrong store or run id creates nothing
        net = load_mt_net(Tracker(source_tracking_uri or tracking_uri, create=False, need_experiment=False), source)
    base.resolve(ds, net)  # bad robot / size / source fail before the study is touched
    tracker = Tracker(tracking_uri, TUNE_EXPERIMENT_PREFIX + study_name)
    choices = batch_choices(datasize, batch_size)
    config = {"kind": kind, "robot": robot, "datasize": datasize, "epochs": epochs, "seed": seed,
              "dataset_hash": ds.content_hash, "source": source or "", "hl": hl, "batch_choices": choices,
              "select_on": SELECT_ON}
    rdb = storage_for(storage)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=max(1, epochs // 4))
    study = optuna.create_study(study_name=study_name, storage=rdb, direction="maximize", pruner=pruner,
                                load_if_exists=True)
    # Seeded by (seed, trials so far): a resumed study does not redraw the random startup points it already tried.
    study.sampler = optuna.samplers.TPESampler(seed=seed + 1000 * len(study.trials), n_startup_trials=min(5, trials))
    recorded = study.user_attrs.get("sv_config")
    if recorded is None:
        study.set_user_attr("sv_config", config)
        # The paper's values are trial 0: the tuned result is never worse than them on the tuning seed.
        paper = {"lr": 0.1, "batch_size": batch_size or default_batch_size(datasize), "adagrad_init": 0.1}
        if paper["batch_size"] in choices:
            study.enqueue_trial(paper)
    elif isinstance(recorded, dict) and "select_on" not in recorded:
        raise ConfigError(f"study {study_name} selected on the eval split (it was made before `sv-bench tune` "
                          f"selected on the validation split) and is not continued; pass another --study")
    elif json.loads(json.dumps(recorded)) != json.loads(json.dumps(config)):
        raise ConfigError(f"study {study_name} was made for {recorded}, not {config}; pass another --study")
    study.set_user_attr("mlflow_experiment", tracker.experiment)
    study.set_user_attr("mlflow_tracking_uri", tracker.uri)
    _close_orphans(study, tracker)
    norm_robot, scale = label_normaliser(ds)

    def objective(trial):
        cfg = replace(base, lr=trial.suggest_float("lr", *LR_RANGE, log=True),
                      batch_size=trial.suggest_categorical("batch_size", choices),
                      adagrad_init=trial.suggest_float("adagrad_init", *ADAGRAD_INIT_RANGE, log=True))
        cfg = cfg.resolve(ds, net)
        params = {**cfg.params(), "dataset_hash": ds.content_hash, "normaliser_robot": norm_robot,
                  "normaliser_litres": repr(scale)}
        tags = {"optuna_study": study_name, "optuna_trial": str(trial.number), "source_run_id": source,
                "sv_kind": f"tune-{kind}"}
        with tracker.start_run(params, tags=tags, run_name=f"{study_name}-t{trial.number}") as run:
            trial.set_user_attr("mlflow_run_id", run.run_id)
            run.log_inputs(data_inputs(ds, cfg.datasize, validate=True))  # a trial reads the validation split
            key = val_acc_key(robot)  # select on the validation split, never on the eval split

            def on_epoch(epoch, metrics):
                run.log_metrics(epoch, metrics)
                acc = metrics[key]
                if math.isfinite(acc):
                    trial.report(acc, epoch)
                    if trial.should_prune():
                        raise optuna.TrialPruned(f"pruned at epoch {epoch} (validation accuracy {acc:.2f} %)")

            try:
                result = train(cfg, ds, net, on_epoch=on_epoch, validate=True)
            except optuna.TrialPruned as exc:
                run.set_tags({"optuna_state": "PRUNED"})
                run.end("killed", str(exc))
                raise
            if not result.ok:
                run.set_tags({"optuna_state": "PRUNED"})
                run.end("failed", result.failure_reason)
                raise optuna.TrialPruned(result.failure_reason)
            for fit in result.fits.values():
                run.log_fit(fit)
            run.set_tags({"optuna_state": "COMPLETE"})
            # The final epoch's validation accuracy (the epoch of the net kept, had the protocol early-stopped).
            last = result.epochs.index(result.best_epoch) if result.best_epoch is not None else -1
            return result.curves[key][last]

    left = trials - _counted(study)
    old = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        while left > 0:
            study.optimize(objective, n_trials=left, catch=(), show_progress_bar=progress, gc_after_trial=False)
            left = trials - _counted(study)  # a failed trial (exception) would raise; pruned ones count
    finally:
        torch.set_num_threads(old)
    return study


def _close_orphans(study, tracker) -> None:
    """Fail RUNNING trials whose heartbeat stopped, and their MLflow runs."""
    optuna = _optuna()
    optuna.storages.fail_stale_trials(study)
    states = {t.number: t.state for t in study.get_trials(deepcopy=False)}

    for r in tracker.find_runs({"optuna_study": study.study_name}, status="RUNNING"):
        n = int(r.tags.get("optuna_trial", -1))
        if states.get(n) != optuna.trial.TrialState.RUNNING:
            tracker.end_run(r.run_id, "failed", "stale: tuner killed")


def summary(study) -> dict:
    optuna = _optuna()
    count = {s.name: len(study.get_trials(deepcopy=False, states=(s,))) for s in optuna.trial.TrialState}
    out = {"study": study.study_name, "trials": {k: v for k, v in count.items() if v}, "select_on": selects_on(study)}
    try:
        out["best_value"] = study.best_value
        out["best_params"] = best_params(study)
        out["best_trial"] = study.best_trial.number
        out["best_run_id"] = study.best_trial.user_attrs.get("mlflow_run_id")
    except (ValueError, ConfigError):
        pass
    return out
