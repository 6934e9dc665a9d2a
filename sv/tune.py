"""Hyperparameter tuning with Optuna (``sv-bench tune``) and the tuned-vs-untuned comparison.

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

Objective: the final eval accuracy (maximised). After every epoch a trial reports
its eval accuracy (``trial.report(acc, epoch)``) and a ``MedianPruner`` stops it
when it is below the median of earlier trials at that epoch (``optuna.TrialPruned``);
a diverged run is pruned too. The sampler is ``TPESampler`` seeded by ``seed`` (and, on
resume, the number of trials so far).

The study lives in RDB storage (``--storage sqlite:///tune.db``), so it is
resumable: rerunning the same command continues the same study until ``trials``
trials are COMPLETE or PRUNED. Trials of a killed tuner (RUNNING without a heartbeat)
are failed by Optuna's heartbeat and not counted; their MLflow runs are marked
FAILED. The study records its configuration (``user_attrs``) and refuses a rerun
with another one.

Every trial is one MLflow run in experiment ``sv-bench-tune/<study>`` (tags
``optuna_study``, ``optuna_trial``, ``optuna_state``; the usual params and per-epoch
metrics). ``best_params(study)`` gives the best trial's values as TrainConfig
keywords.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from .errors import ConfigError

TUNE_EXPERIMENT_PREFIX = "sv-bench-tune/"
BATCH_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)
LR_RANGE = (1e-3, 1.0)
ADAGRAD_INIT_RANGE = (1e-3, 1.0)
HEARTBEAT_S = 10
GRACE_S = 30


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


def storage_for(url: str):
    """RDB storage with a heartbeat (so a killed tuner's RUNNING trials become FAIL)."""
    optuna = _optuna()
    if "://" not in url:
        url = f"sqlite:///{Path(url).expanduser().resolve()}"
    return optuna.storages.RDBStorage(url, heartbeat_interval=HEARTBEAT_S, grace_period=GRACE_S,
                                      engine_kwargs={"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {})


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

    from .datasets import load
    from .tracking import Tracker
    from .train import TrainConfig, default_batch_size, label_normaliser, train

    optuna = _optuna()
    if kind not in ("baseline", "transfer"):
        raise ConfigError(f"--kind must be baseline or transfer, got {kind!r}")
    if trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {trials}")
    if kind == "transfer" and (not source or hl is None):
        raise ConfigError("a transfer study needs --source RUN_ID (an MT-Net run) and --hl K")
    if kind == "baseline" and (source or hl is not None):
        raise ConfigError("a baseline study takes no --source or --hl")
    if dataset is None:
        raise ConfigError("--dataset is required (a folder made by `sv-bench data` or a grid's data task)")
    ds = load(dataset)
    study_name = study_name or default_study_name(kind, robot, datasize, source, hl)
    tracker = Tracker(tracking_uri, TUNE_EXPERIMENT_PREFIX + study_name)
    net = None
    if kind == "transfer":
        net = Tracker(source_tracking_uri or tracking_uri).load_mt_net(source)
    base = TrainConfig(kind, target=robot, hl=hl, datasize=datasize, epochs=epochs, seed=seed, device=device,
                       batch_size=batch_size)
    base.resolve(ds, net)  # bad robot / size / source fail before the study is touched
    choices = batch_choices(datasize, batch_size)
    config = {"kind": kind, "robot": robot, "datasize": datasize, "epochs": epochs, "seed": seed,
              "dataset_hash": ds.content_hash, "source": source or "", "hl": hl, "batch_choices": choices}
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
            key = f"eval_acc_{robot}"

            def on_epoch(epoch, metrics):
                run.log_metrics(epoch, metrics)
                acc = metrics[key]
                if math.isfinite(acc):
                    trial.report(acc, epoch)
                    if trial.should_prune():
                        raise optuna.TrialPruned(f"pruned at epoch {epoch} (eval accuracy {acc:.2f} %)")

            try:
                result = train(cfg, ds, net, on_epoch=on_epoch)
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
            return result.accuracy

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
    from .tasks import mark_failed

    for r in tracker.find_runs({"optuna_study": study.study_name}, status="RUNNING"):
        n = int(r.tags.get("optuna_trial", -1))
        if states.get(n) != optuna.trial.TrialState.RUNNING:
            mark_failed(tracker, r.run_id, "stale: tuner killed")


def summary(study) -> dict:
    optuna = _optuna()
    count = {s.name: len(study.get_trials(deepcopy=False, states=(s,))) for s in optuna.trial.TrialState}
    out = {"study": study.study_name, "trials": {k: v for k, v in count.items() if v}}
    try:
        out["best_value"] = study.best_value
        out["best_params"] = best_params(study)
        out["best_trial"] = study.best_trial.number
        out["best_run_id"] = study.best_trial.user_attrs.get("mlflow_run_id")
    except (ValueError, ConfigError):
        pass
    return out


# ---------------------------------------------------------------- tuned vs untuned
MODELS = ("baseline_paper", "baseline_tuned", "transfer_paper", "transfer_tuned")


def _grid_transfer(tracker, target: str, datasize: int, n_src: int):
    """The grid's FINISHED stage-2 transfer to ``target`` at ``datasize`` from ``n_src`` sources (newest)."""
    runs = [r for r in tracker.find_runs({"sv_kind": "transfer"}) if r.params.get("target") == target
            and r.params.get("datasize") == str(datasize) and len(r.params.get("robots", "").split(",")) == n_src]
    if not runs:
        raise ConfigError(f"no finished {n_src}-source transfer to {target} at n={datasize} in {tracker.uri}")
    return runs[0]


def compare(*, grid_tracking_uri: str, dataset: str, robots, datasize: int, epochs: int, batch_size: int,
            storage: str, tune_tracking_uri: str, trials: int = 12, seeds=(1, 2, 3), n_src: int = 3,
            out: str | Path = "reports/tuned_vs_untuned") -> Path:
    """Baseline (paper hyperparameters) vs baseline (tuned) vs transfer (paper and tuned), on one data size.

    Transfers are the grid's stage-2 runs (their MT-Net source and HL); studies tune on
    seed 0; the comparison retrains every model on ``seeds`` (not the tuning seed) and
    writes ``out``/comparison.csv (one row per robot, model and seed), summary.csv and
    README.md."""
    import pandas as pd
    import torch

    from .datasets import load
    from .tracking import Tracker
    from .train import TrainConfig, train

    ds = load(dataset)
    grid = Tracker(grid_tracking_uri)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, studies, grid_rows = [], [], []
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for robot in robots:
            tr = _grid_transfer(grid, robot, datasize, n_src)
            source, hl = tr.tags["source_run_id"], int(tr.params["hl"])
            net = grid.load_mt_net(source)
            bl = [r for r in grid.find_runs({"sv_kind": "baseline"}) if r.params.get("target") == robot
                  and r.params.get("datasize") == str(datasize)]
            grid_rows.append({"robot": robot, "grid_baseline_seed0": bl[0].metrics.get(f"eval_acc_{robot}") if bl else None,
                              "grid_transfer_seed0": tr.metrics.get(f"eval_acc_{robot}"),
                              "transfer_seed": tr.params.get("seed"), "mt_net_seed": grid.get_run(source).params.get("seed"),
                              "sl": tr.params.get("sl"), "hl": hl, "mt_sources": grid.get_run(source).params.get("robots")})
            common = dict(storage=storage, dataset=dataset, epochs=epochs, seed=0, batch_size=batch_size,
                          tracking_uri=tune_tracking_uri, threads=1)
            sb = tune("baseline", robot, datasize, trials, **common)
            st = tune("transfer", robot, datasize, trials, source=source, hl=hl, source_tracking_uri=grid_tracking_uri,
                      **common)
            for model, study in (("baseline", sb), ("transfer", st)):
                s = summary(study)
                studies.append({"robot": robot, "model": model, "study": study.study_name,
                                "best_value_seed0": s.get("best_value"), **s.get("best_params", {}),
                                "complete": s["trials"].get("COMPLETE", 0), "pruned": s["trials"].get("PRUNED", 0)})
            paper = {"lr": 0.1, "batch_size": batch_size, "adagrad_init": 0.1}
            for model, kind, hp in (("baseline_paper", "baseline", paper), ("baseline_tuned", "baseline", best_params(sb)),
                                    ("transfer_paper", "transfer", paper), ("transfer_tuned", "transfer", best_params(st))):
                for seed in seeds:
                    cfg = TrainConfig(kind, target=robot, hl=hl if kind == "transfer" else None, datasize=datasize,
                                      epochs=epochs, seed=seed, device="cpu", **hp)
                    res = train(cfg, ds, net if kind == "transfer" else None)
                    rows.append({"robot": robot, "model": model, "seed": seed, **hp,
                                 "source_run_id": source if kind == "transfer" else "",
                                 "hl": hl if kind == "transfer" else "", "status": res.status,
                                 "final_accuracy": round(res.final_accuracy[robot], 4)})
    finally:
        torch.set_num_threads(old)
    df = pd.DataFrame(rows)
    df.to_csv(out / "comparison.csv", index=False)
    pd.DataFrame(studies).to_csv(out / "studies.csv", index=False)
    piv = df.pivot_table(index="robot", columns="model", values="final_accuracy", aggfunc="mean")[list(MODELS)]
    piv["gain_vs_paper_baseline"] = piv["transfer_paper"] - piv["baseline_paper"]
    piv["gain_vs_tuned_baseline"] = piv["transfer_paper"] - piv["baseline_tuned"]
    piv["gain_tuned_vs_tuned"] = piv["transfer_tuned"] - piv["baseline_tuned"]
    wide = df.pivot_table(index=["robot", "seed"], columns="model", values="final_accuracy")
    wins = (wide["transfer_paper"] > wide["baseline_tuned"]).groupby(level="robot").sum()
    piv["seeds_transfer_beats_tuned_baseline"] = wins.astype(int).astype(str) + f"/{len(seeds)}"
    piv["baseline_tuned_seed_std"] = wide["baseline_tuned"].groupby(level="robot").std()
    piv = piv.round(2)
    piv.to_csv(out / "summary.csv")
    g = pd.DataFrame(grid_rows).set_index("robot")
    g["grid_gain_seed0"] = g["grid_transfer_seed0"] - g["grid_baseline_seed0"]
    g["gain_other_seeds"] = piv["gain_vs_paper_baseline"]
    g = g.round(2)
    g.to_csv(out / "grid_seed0.csv")
    _write_readme(out, piv, pd.DataFrame(studies), g, dict(datasize=datasize, epochs=epochs, batch_size=batch_size,
                                                            trials=trials, seeds=list(seeds), n_src=n_src,
                                                            dataset=ds.content_hash))
    return out


def _md(df) -> str:
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values) + " |")
    return "\n".join(lines)


def _write_readme(out: Path, piv, studies, g, setup: dict) -> None:
    survives = piv["gain_vs_tuned_baseline"]
    n_pos = int((survives > 0).sum())
    tt = piv["gain_tuned_vs_tuned"]
    verdict = (f"The transfer (paper hyperparameters) beats the **tuned** baseline on {n_pos} of {len(piv)} robots "
               f"(mean gain {survives.mean():+.2f} pp, vs {piv['gain_vs_paper_baseline'].mean():+.2f} pp over the "
               f"paper-hyperparameter baseline); tuned transfer vs tuned baseline: {int((tt > 0).sum())} of {len(piv)} "
               f"robots, mean {tt.mean():+.2f} pp. ")
    verdict += (f"Per seed, the transfer beats the tuned baseline in "
                f"{', '.join(f'{r}: {v}' for r, v in piv['seeds_transfer_beats_tuned_baseline'].items())} runs. ")
    verdict += ("So the transfer gain survives a tuned baseline here." if n_pos == len(piv) and survives.mean() > 0 else
                "So the transfer gain does not fully survive a tuned baseline here." if n_pos < len(piv) else "")
    seed0 = (f"On the grid's own runs (seed 0, the MT-Nets' seed too) the same transfers gain "
             f"{g['grid_gain_seed0'].mean():+.2f} pp on average over the seed-0 baseline "
             f"({', '.join(f'{r}: {v:+.2f}' for r, v in g['grid_gain_seed0'].items())}); retrained with seeds "
             f"{setup['seeds']} they gain {g['gain_other_seeds'].mean():+.2f} pp.")
    table = piv.reset_index()
    text = f"""# Tuned vs untuned baseline, and the transfer (smoke dataset)

Generated by `sv.tune.compare` (code: `sv/tune.py`); numbers are final eval accuracies (%), mean over
training seeds {setup['seeds']}.

Setup: smoke dataset (content hash `{setup['dataset']}`), data size n = {setup['datasize']}, {setup['epochs']} epochs,
the smoke grid's batch rule (b = {setup['batch_size']}). *paper*: Adagrad lr 0.1, initial accumulator 0.1, batch b.
*tuned*: the best trial of an Optuna study ({setup['trials']} trials, TPE seed 0, median pruning on the per-epoch eval
accuracy; trial 0 is the paper's values) over lr (log 1e-3..1), batch size (b x 1/4..4) and the initial accumulator
(log 1e-3..1), trained with seed 0. Transfers are the smoke grid's stage-2 runs from the {setup['n_src']}-source MT-Net (its selected SL/HL), the
source net loaded from the grid's MLflow store.

## Result

{verdict}

{_md(table)}

Columns `gain_*` are differences of the means in percentage points.

## The grid's own seed-0 runs against the retrained seeds

{seed0}

{_md(g.reset_index())}

The grid trains every task with seed 0; the comparison above retrains on other seeds, so the two gains
are two draws of the same quantity. (Before the fix in `sv.train.build_model`, which gives MT-Nets an
init stream of their own, a transfer's "fresh" layers started from its MT-Net's initial weights when
both had the same seed, and the seed-0 gains of HL >= 2 transfers were inflated by that coupling.)

## Best hyperparameters per study (on seed 0)

{_md(studies)}

## Caveats

* The studies select on the **eval split** (the only held-out split a dataset has), and the comparison is reported
  on the same split with other training seeds: the tuned numbers are optimistically biased. The bias favours the
  tuned baseline, so a transfer gain that survives it is a conservative finding; one that vanishes may be partly an
  artefact of that bias.
* Smoke scale (100 training rows, 12 epochs, built-in approximate arms): a pipeline check, not a reproduction.
* The optimiser is fixed to Adagrad: `sv.train.TrainConfig` has no optimiser field.

Raw rows: `comparison.csv` (robot, model, seed, hyperparameters, accuracy); `summary.csv`; `studies.csv`;
`grid_seed0.csv`. Regenerate (the studies resume from their storage; without it they are rerun):

```python
from sv.tune import compare
compare(grid_tracking_uri="sqlite:///<smoke store>/mlflow.db", dataset="<smoke dataset folder>",
        robots={list(piv.index)!r}, datasize={setup['datasize']}, epochs={setup['epochs']},
        batch_size={setup['batch_size']}, storage="sqlite:///tune.db", tune_tracking_uri="sqlite:///tune-mlflow.db",
        trials={setup['trials']}, seeds={tuple(setup['seeds'])!r}, out="reports/tuned_vs_untuned")
```
"""
    (out / "README.md").write_text(text)
