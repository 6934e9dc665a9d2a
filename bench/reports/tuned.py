"""The tuned-vs-untuned comparisons: one baseline/transfer (``compare``), two grid reports (``compare_grid``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from sv.errors import ConfigError
from sv.runs import load_mt_net

# IMPORTS
from sv.train import eval_acc_key
from sv.tuning import best_params, default_study_name, summary, tune

from .markdown import frame_table
from .markdown import table as md_table

# ---------------------------------------------------------------- tuned vs untuned
MODELS = ("baseline_paper", "baseline_tuned", "transfer_paper", "transfer_tuned")


def _grid_transfer(tracker, target: str, datasize: int, n_src: int):
    """The grid's FINISHED stage-2 transfer to ``target`` at ``datasize`` from ``n_src`` sources (newest)."""
    # sv_grid: `sv-bench train` runs carry sv_kind too, and are not the grid's
    runs = [r for r in tracker.find_runs({"sv_kind": "transfer"}) if "sv_grid" in r.tags and r.params.get("target") == target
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

    from sv.datasets.store import load
    from sv.tracking import Tracker
    from sv.train import TrainConfig, train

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
            net = load_mt_net(grid, source)
            bl = [r for r in grid.find_runs({"sv_kind": "baseline"}) if "sv_grid" in r.tags and r.params.get("target") == robot
                  and r.params.get("datasize") == str(datasize)]
            grid_rows.append({"robot": robot, "grid_baseline_seed0": bl[0].metrics.get(eval_acc_key(robot)) if bl else None,
                              "grid_transfer_seed0": tr.metrics.get(eval_acc_key(robot)),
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

Generated by `sv_bench.reports.tuned.compare` (code: `bench/reports/tuned.py`; the studies: `sv/tuning.py`); numbers are final eval accuracies (%), mean over
training seeds {setup['seeds']}.

Setup: smoke dataset (content hash `{setup['dataset']}`), data size n = {setup['datasize']}, {setup['epochs']} epochs,
the smoke grid's batch rule (b = {setup['batch_size']}). *paper*: Adagrad lr 0.1, initial accumulator 0.1, batch b.
*tuned*: the best trial of an Optuna study ({setup['trials']} trials, TPE seed 0, selecting on the final validation
accuracy with median pruning on the per-epoch validation accuracy; trial 0 is the paper's values) over lr (log
1e-3..1), batch size (b x 1/4..4) and the initial accumulator (log 1e-3..1), trained with seed 0. Transfers are the smoke grid's stage-2 runs from the {setup['n_src']}-source MT-Net (its selected SL/HL), the
source net loaded from the grid's MLflow store.

## Result

{verdict}

{frame_table(table)}

Columns `gain_*` are differences of the means in percentage points.

## The grid's own seed-0 runs against the retrained seeds

{seed0}

{frame_table(g.reset_index())}

The grid trains every task with seed 0; the comparison above retrains on other seeds, so the two gains
are two draws of the same quantity. (Before the fix in `sv.train.build_model`, which gives MT-Nets an
init stream of their own, a transfer's "fresh" layers started from its MT-Net's initial weights when
both had the same seed, and the seed-0 gains of HL >= 2 transfers were inflated by that coupling.)

The same question on the grid itself (`sv-bench run --grid smoke --tuned auto`: the grid's seed-0 transfers against tuned seed-0 baselines, Tables III and IV side by side) is answered in [`grid/`](grid/README.md).

## Best hyperparameters per study (on seed 0)

`best_value_seed0` is the study's best final **validation** accuracy (%), not an eval accuracy.

{frame_table(studies)}

## Caveats

* The studies select on the **validation split** (the last n_val rows of the training file, which their trials never
  train on); the comparison is reported on the eval split, which the studies never saw, and with other training
  seeds than the tuning seed. So neither the split nor the seed the hyperparameters were picked on is the one they
  are scored on. The validation split is small at this scale (n_val = clip(n_train // 10, 10, 2000) pairs), so the
  picked hyperparameters are a noisy choice; that costs the tuned baseline accuracy, it does not inflate it.
* Smoke scale (100 training rows, 12 epochs, built-in approximate arms): a pipeline check, not a reproduction.
* The optimiser is fixed to Adagrad: `sv.train.TrainConfig` has no optimiser field.

Raw rows: `comparison.csv` (robot, model, seed, hyperparameters, accuracy); `summary.csv`; `studies.csv`;
`grid_seed0.csv`. Regenerate (the studies resume from their storage; without it they are rerun):

```python
from sv_bench.reports.tuned import compare
compare(grid_tracking_uri="sqlite:///<smoke store>/mlflow.db", dataset="<smoke dataset folder>",
        robots={list(piv.index)!r}, datasize={setup['datasize']}, epochs={setup['epochs']},
        batch_size={setup['batch_size']}, storage="sqlite:///tune.db", tune_tracking_uri="sqlite:///tune-mlflow.db",
        trials={setup['trials']}, seeds={tuple(setup['seeds'])!r}, out="reports/tuned_vs_untuned")
```
"""
    (out / "README.md").write_text(text)


# ---------------------------------------------------------------- grids: untuned vs --tuned reports
def _report_spec(folder: Path) -> dict:
    """A report folder's spec.json (cheap: read first, so a wrong folder or size fails before any table)."""
    from ..tables import RAW_FILE, SPEC_FILE

    folder = Path(folder)
    if not (folder / RAW_FILE).is_file() or not (folder / SPEC_FILE).is_file():
        raise ConfigError(f"{folder}: not a report folder (no {RAW_FILE} / {SPEC_FILE}; write one with `sv-bench report`)")
    try:
        return json.loads((folder / SPEC_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{folder / SPEC_FILE}: not valid JSON ({exc})") from None


def _report_tables(folder: Path, spec: dict | None = None):
    from ..tables import RAW_FILE, compute_all, read_raw

    spec = _report_spec(folder) if spec is None else spec
    raw = read_raw(Path(folder) / RAW_FILE)
    return spec, raw, compute_all(raw, spec)


def _verdict(final_gain: float, asym_gain: float) -> str:
    """'survives' when the transfers beat the (tuned) baseline on both gain measures, else 'mixed' or 'no'."""
    usable = [g for g in (final_gain, asym_gain) if math.isfinite(g)]
    if not usable:
        return "not testable"
    pos = sum(g > 0 for g in usable)
    return "yes" if pos == len(usable) else ("no" if pos == 0 else "mixed")


def compare_grid(untuned, tuned, *, out="reports/tuned_vs_untuned/grid", datasizes=None) -> Path:
    """Tables III and IV of one grid run untuned and run with ``--tuned``, side by side (``sv-bench compare-tuned``).

    ``untuned``, ``tuned``: report folders (``sv-bench report``; the tuned one's spec.json lists its tuned
    baselines). Every number is recomputed from the two folders' raw_runs.csv and spec.json by
    ``sv_bench.tables.compute_all``. ``datasizes``: the sizes compared (default: every size with a tuned
    baseline). Writes ``out``/table3.csv, table4.csv, occurrences.csv, baselines.csv and README.md."""
    import pandas as pd

    from sv.settings import check_output_folder

    from ..tables import final_accuracy, format_table, to_csv_text

    check_output_folder(out, "--out")  # before any table is computed
    for size in datasizes or ():
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ConfigError(f"--datasize must be >= 1, got {size!r}")
    spec_u, spec_t = _report_spec(untuned), _report_spec(tuned)
    tuned_rows = spec_t.get("tuned") or []
    if not tuned_rows:
        raise ConfigError(f"{tuned}: its spec.json lists no tuned baselines (write it with `sv-bench report --tuned ...`)")
    if spec_u.get("tuned"):
        raise ConfigError(f"{untuned}: a report with tuned baselines; pass the untuned grid's report first")
    other = {k: v for k, v in spec_t.items() if k != "tuned"}
    for k in sorted(set(spec_u) | set(other)):
        if spec_u.get(k) != other.get(k):
            raise ConfigError(f"{untuned} and {tuned} are not reports of one grid: {k} is {spec_u.get(k)!r} vs "
                              f"{other.get(k)!r}")
    sizes = sorted({int(s) for s in datasizes} if datasizes else {int(r["datasize"]) for r in tuned_rows})
    known = sorted({int(spec_u["full_size"]), *map(int, spec_u["small_sizes"])})
    if unknown := [s for s in sizes if s not in known]:
        raise ConfigError(f"--datasize {', '.join(map(str, unknown))}: not a data size of the grid "
                          f"(its sizes: {', '.join(map(str, known))})")
    _, raw_u, tab_u = _report_tables(untuned, spec_u)
    _, raw_t, tab_t = _report_tables(tuned, spec_t)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sel_u, sel_t = tab_u["_selection"], tab_t["_selection"]

    def cell(tab, table, **eq):
        df = tab[table]
        for k, v in eq.items():
            df = df[df[k].astype(str) == str(v)]
        return (float(df["value"].iloc[0]), df.iloc[0]) if len(df) else (math.nan, None)

    t3 = []
    for measure in ("accuracy_transferability", "avg_accuracy_gain", "speedup_transferability", "avg_speedup"):
        for size in sizes:
            for n in spec_u["n_sources"]:
                u, ru = cell(tab_u, "table3", measure=measure, datasize=size, n_src=n)
                t, rt = cell(tab_t, "table3", measure=measure, datasize=size, n_src=n)
                if ru is None and rt is None:
                    continue
                t3.append({"measure": measure, "datasize": size, "n_src": n,
                           "triplet_untuned": f"SL{sel_u[n][0]} HL{sel_u[n][1]}" if n in sel_u else "",
                           "triplet_tuned": f"SL{sel_t[n][0]} HL{sel_t[n][1]}" if n in sel_t else "",
                           "untuned": u, "tuned": t, "change": t - u,
                           "n_occurrences": int(rt["n_occurrences"]) if rt is not None else 0,
                           "paper": float(ru["paper"]) if ru is not None else math.nan})
    t3 = pd.DataFrame(t3)
    t4 = []
    for size in sizes:
        bu, _ = cell(tab_u, "table4", model="baseline", datasize=size)
        bt, _ = cell(tab_t, "table4", model="baseline", datasize=size)
        t4.append({"datasize": size, "row": "baseline (all robots)", "n_src": "", "untuned": bu, "tuned": bt,
                   "change": bt - bu})
        for n in spec_u["n_sources"]:
            tu, _ = cell(tab_u, "table4", model="transfer", datasize=size, n_src=n)
            tt, _ = cell(tab_t, "table4", model="transfer", datasize=size, n_src=n)
            if not (math.isfinite(tu) or math.isfinite(tt)):
                continue
            t4.append({"datasize": size, "row": "transfer", "n_src": n, "untuned": tu, "tuned": tt, "change": tt - tu})
            t4.append({"datasize": size, "row": "transfer - baseline", "n_src": n, "untuned": tu - bu, "tuned": tt - bt,
                       "change": (tt - bt) - (tu - bu)})
    t4 = pd.DataFrame(t4)

    occ_u, occ_t = tab_u["occurrences"], tab_t["occurrences"]
    occ_u = occ_u[occ_u["datasize"].isin([str(s) for s in sizes])].set_index("task_key")
    occ_t = occ_t[occ_t["datasize"].isin([str(s) for s in sizes])].set_index("task_key")
    num = lambda v: float(v) if v not in ("", None) else math.nan  # noqa: E731
    occ = []
    for key, rt in occ_t.iterrows():
        ru = occ_u.loc[key] if key in occ_u.index else None
        get = lambda r, c: num(r[c]) if r is not None else math.nan  # noqa: E731
        occ.append({"transfer_task_key": key, "target": rt["target"], "datasize": int(rt["datasize"]),
                    "n_src": int(rt["n_src"]), "sources": rt["sources"], "sl": rt["sl"], "hl": rt["hl"],
                    "seed": rt["seed"], "same_transfer_run": ru is not None and ru["transfer_run_id"] == rt["transfer_run_id"],
                    "transfer_final": get(rt, "transfer_final"),
                    "baseline_final_untuned": get(ru, "baseline_final"), "baseline_final_tuned": get(rt, "baseline_final"),
                    "final_gain_untuned": get(ru, "transfer_final") - get(ru, "baseline_final"),
                    "final_gain_tuned": get(rt, "transfer_final") - get(rt, "baseline_final"),
                    "asymptote_gain_untuned": get(ru, "accuracy_gain"), "asymptote_gain_tuned": get(rt, "accuracy_gain"),
                    "speedup_positive_untuned": get(ru, "n_speedup_pos"), "speedup_positive_tuned": get(rt, "n_speedup_pos"),
                    "n_thresholds": int(rt["n_thresholds"])})
    occ = pd.DataFrame(occ)

    base = []
    hp = {(r["robot"], int(r["datasize"])): r for r in tuned_rows}
    for size in sizes:
        for robot in spec_u["robots"]:
            for seed in sorted(set(raw_t["seed"][raw_t["kind"] == "baseline"])):
                pick = lambda raw: raw[(raw["kind"] == "baseline") & (raw["target"] == robot)  # noqa: E731
                                       & (raw["datasize"] == str(size)) & (raw["seed"] == seed)]
                ru, rt = pick(raw_u), pick(raw_t)
                fin = lambda rows: final_accuracy(rows.iloc[0]) if len(rows) and rows.iloc[0]["status"] == "finished" \
                    else math.nan  # noqa: E731
                h = hp.get((robot, size))
                base.append({"robot": robot, "datasize": size, "seed": seed, "tuned": h is not None,
                             "study": h["study"] if h else "", "lr": h["lr"] if h else 0.1,
                             "batch_size": h["batch_size"] if h else "", "adagrad_init": h["adagrad_init"] if h else 0.1,
                             "study_best_value": h["best_value"] if h else math.nan,
                             "untuned_final": fin(ru), "tuned_final": fin(rt), "change": fin(rt) - fin(ru),
                             "untuned_task_key": ru.iloc[0]["task_key"] if len(ru) else "",
                             "tuned_task_key": rt.iloc[0]["task_key"] if len(rt) else ""})
    base = pd.DataFrame(base)
    for col in ("lr", "adagrad_init"):  # full precision: the values the tuned baselines were trained with
        base[col] = [repr(float(x)) for x in base[col]]
    for name, df in (("table3", t3), ("table4", t4), ("occurrences", occ), ("baselines", base)):
        (out / f"{name}.csv").write_text(to_csv_text(format_table(df)))
    _write_grid_readme(out, Path(untuned), Path(tuned), spec_u, sizes, t3, t4, occ, base, sel_u, sel_t, tuned_rows)
    return out


def _write_grid_readme(out, untuned, tuned, spec, sizes, t3, t4, occ, base, sel_u, sel_t, spec_t_tuned) -> None:
    def v(df, **eq):
        for k, val in eq.items():
            df = df[df[k].astype(str) == str(val)]
        return df.iloc[0] if len(df) else None

    def pp(x, nd=2):
        return "–" if x is None or not math.isfinite(float(x)) else f"{float(x):+.{nd}f}"

    def pct(x):
        return "–" if x is None or not math.isfinite(float(x)) else f"{float(x):.0f} %"

    verdicts, rows = [], []
    for size in sizes:
        for n in spec["n_sources"]:
            g4 = v(t4, datasize=size, row="transfer - baseline", n_src=n)
            a3 = v(t3, measure="avg_accuracy_gain", datasize=size, n_src=n)
            at = v(t3, measure="accuracy_transferability", datasize=size, n_src=n)
            st = v(t3, measure="speedup_transferability", datasize=size, n_src=n)
            sp = v(t3, measure="avg_speedup", datasize=size, n_src=n)
            if g4 is None or a3 is None:
                continue
            before = _verdict(float(g4["untuned"]), float(a3["untuned"]))
            after = _verdict(float(g4["tuned"]), float(a3["tuned"]))
            o = occ[(occ["datasize"] == size) & (occ["n_src"] == n)]
            wins_u, wins_t = int((o["final_gain_untuned"] > 0).sum()), int((o["final_gain_tuned"] > 0).sum())
            rows.append([str(size), str(n), a3["triplet_tuned"],
                         f"{pp(g4['untuned'])} → **{pp(g4['tuned'])}**", f"{pp(a3['untuned'])} → **{pp(a3['tuned'])}**",
                         f"{pct(at['untuned'])} → {pct(at['tuned'])}", f"{pct(st['untuned'])} → {pct(st['tuned'])}",
                         f"{pp(sp['untuned'])} → {pp(sp['tuned'])}", f"{wins_u}/{len(o)} → {wins_t}/{len(o)}",
                         f"{before} → **{after}**"])
            verdicts.append((size, n, before, after, float(g4["untuned"]), float(g4["tuned"]),
                             float(a3["untuned"]), float(a3["tuned"])))
    words = []
    for size, n, before, after, gu, gt, au, at_ in verdicts:
        if before == "no":
            s = (f"at n = {size} with {n} source robots there was no transfer gain to survive even against the "
                 f"paper-hyperparameter baseline (final {gu:+.2f} pp, asymptote {au:+.2f} pp)")
        elif after == "yes":
            s = (f"at n = {size} with {n} source robots the gain **survives** the tuned baseline: the transfers' mean "
                 f"final accuracy is {gt:+.2f} pp above it (was {gu:+.2f}) and their fitted asymptote {at_:+.2f} pp "
                 f"(was {au:+.2f})")
        elif after == "no":
            s = (f"at n = {size} with {n} source robots the gain **does not survive**: against the tuned baseline "
                 f"the final-accuracy gain is {gt:+.2f} pp (was {gu:+.2f}) and the asymptote gain {at_:+.2f} pp "
                 f"(was {au:+.2f})")
        else:
            s = (f"at n = {size} with {n} source robots the gain **partly survives**: final-accuracy gain {gt:+.2f} pp "
                 f"(was {gu:+.2f}), asymptote gain {at_:+.2f} pp (was {au:+.2f}); the two measures disagree")
        words.append(s)
    tb = base[base["tuned"].astype(str) == "True"]
    hp_rows = [[r["robot"], str(r["datasize"]), str(r["seed"]), f"`{r['study']}`", f"{float(r['lr']):.4g}",
                str(r["batch_size"]), f"{float(r['adagrad_init']):.4g}", f"{float(r['study_best_value']):.2f}",
                f"{float(r['untuned_final']):.2f}", f"{float(r['tuned_final']):.2f}", pp(r["change"])]
               for _, r in tb.iterrows()]
    seeds_tuned = {str(t.get("tuning_seed")) for t in spec_t_tuned}
    at_tuning_seed = tb[tb["seed"].astype(str).isin(seeds_tuned)]
    replay = bool(len(at_tuning_seed)) and bool(
        ((at_tuning_seed["tuned_final"].astype(float) - at_tuning_seed["study_best_value"].astype(float)).abs() < 1e-3).all())
    # A study made before tuning selected on the validation split records no select_on: it selected on the eval split.
    splits = {str(t.get("select_on") or "eval") for t in spec_t_tuned}
    on_val = splits == {"val"}
    split_words = "validation" if on_val else "eval" if splits == {"eval"} else "validation or eval"
    if on_val:
        bias = ("The grid's seed " + ", ".join(sorted(seeds_tuned)) + " is the studies' tuning seed, so each tuned "
                "baseline of that seed is its study's best trial trained again, picked on the validation split among "
                "the trials' nets of that seed: it keeps that net's luck, an optimistic bias, though smaller than a "
                "selection on the eval split would give."
                if len(at_tuning_seed) else "The grid's seeds are not the studies' tuning seed: only the "
                "hyperparameters carry over.")
        selected = ("**Tuned baselines at their tuning seed.** The studies select on the **validation split** (the "
                    "last n_val rows of the training file, which their trials never train on); the grid reports on "
                    "the eval split, which they never saw.")
    else:
        bias = ("Worse, the grid's seed " + ", ".join(sorted(seeds_tuned)) + " is the studies' tuning seed, so each "
                "tuned baseline of that seed is its study's best trial trained again"
                + (" (its final accuracy equals the study's best value, table above)" if replay else "")
                + ": the maximum over the study's trials on the very data and seed it is reported on."
                if len(at_tuning_seed) else "The grid's seeds are not the studies' tuning seed, which limits the bias.")
        selected = ("**Optimistic tuned baselines.** The studies select on the **eval split** (they were made before "
                    "`sv-bench tune` selected on the validation split), and the grid reports on the same split.")
    t3_rows = [[r["measure"], str(r["datasize"]), str(r["n_src"]), r["triplet_untuned"], r["triplet_tuned"],
                f"{float(r['untuned']):.2f}", f"{float(r['tuned']):.2f}", pp(r["change"])] for _, r in t3.iterrows()]
    t4_rows = [[str(r["datasize"]), r["row"] + (f", {r['n_src']} src" if str(r["n_src"]) else ""),
                f"{float(r['untuned']):.2f}", f"{float(r['tuned']):.2f}", pp(r["change"])] for _, r in t4.iterrows()]
    same = bool(occ["same_transfer_run"].astype(str).eq("True").all()) if len(occ) else False
    mean_change = float(tb["change"].astype(float).mean()) if len(tb) else math.nan
    tuned_list = ", ".join(sorted({f"{r['robot']} n={r['datasize']}" for _, r in tb.iterrows()}))
    g, steps = spec["grid"], spec.get("steps_per_epoch")
    studies = sorted({(t["study"], t["robot"], int(t["datasize"]), t["n_trials"], t["tuning_seed"]) for t in spec_t_tuned})
    auto = all(name == default_study_name("baseline", r, n) for name, r, n, _, _ in studies)
    opts = " --tuned auto" if auto else "".join(f" --tuned {name}" for name, *_ in studies)
    how = "\n".join([f"sv-bench run --grid {g}                      # untuned; makes the dataset sv-data/sv-<hash>",
                      *(f"sv-bench tune --kind baseline --robot {r} --datasize {n} --trials {k} --storage sqlite:///tune.db "
                        f"--dataset sv-data/sv-<hash> --epochs {spec['epochs']}"
                        + (f" --batch-size {max(1, n // steps)}" if steps else "") + f" --seed {seed}"
                        + ("" if auto else f" --study {name}")
                        for name, r, n, k, seed in studies),
                      f"sv-bench run --grid {g}{opts} --tune-storage sqlite:///tune.db",
                      f"sv-bench report --grid {g} --out {untuned}",
                      f"sv-bench report --grid {g}{opts} --tune-storage sqlite:///tune.db --out {tuned}",
                      f"sv-bench compare-tuned {untuned} {tuned} --out {out}"])
    table = md_table([
        "n", "# src", "triplet", "final-accuracy gain (Table IV, pp)", "asymptote gain (Table III, pp)",
        "accuracy transferability", "speedup transferability", "avg speedup (epochs)", "transfers above baseline",
        "gain survives?"], rows, compact=True)

    def md(header, body):
        return md_table(header, body, compact=True)

    sel_note = ("The selected triplets are the same in both runs." if sel_u == sel_t else
                f"The selection differs (untuned {sel_u}, tuned {sel_t}): a full-data baseline was tuned, so Table II "
                "and with it the stage-2 transfers changed.")
    text = f"""# Does the transfer gain survive a tuned baseline? (grid `{spec['grid']}`, `sv-bench run --tuned`)

Written by `sv-bench compare-tuned {untuned} {tuned} --out {out}` (`sv_bench.reports.tuned.compare_grid`). Every number is
recomputed by `sv_bench.tables` from the `raw_runs.csv` and `spec.json` of the two report folders: `{untuned.name}/`
(the grid with the paper's hyperparameters) and `{tuned.name}/` (the same grid and MLflow store run again with
`--tuned`: the baselines {tuned_list} trained with their Optuna study's best hyperparameters; every other
baseline, MT-Net and transfer unchanged{' (the very same runs)' if same else ''}). Compared here: n =
{', '.join(map(str, sizes))}. Each transfer is compared with the baseline of its own target, data size and seed, as in
the grid's Tables III and IV.

## Result

{'; '.join(words)[:1].upper() + '; '.join(words)[1:]}.

{table}

*Final-accuracy gain*: Table IV, mean final eval accuracy of the selected-triplet transfers minus that of the
baselines (all robots). *Asymptote gain*: Table III's average accuracy gain (fitted asymptote c of the transfer minus
the baseline's). *Gain survives?*: yes when both gains are positive, no when neither is, mixed otherwise; untuned →
tuned. *Transfers above baseline*: occurrences whose final accuracy beats their baseline's. {sel_note}

## Tuned baselines

Mean change of the tuned baselines' final accuracy: {pp(mean_change)} pp. Paper values: lr 0.1, initial accumulator
0.1, the grid's batch n // {spec.get('steps_per_epoch') or 100}. [`baselines.csv`](baselines.csv)

{md(["robot", "n", "seed", "study", "lr", "batch", "init. accumulator", f"study's best % ({split_words})",
      "untuned final %",
      "tuned final %", "change"], hp_rows)}

## Table III (reduced data, selected triplets): untuned vs tuned baselines

[`table3.csv`](table3.csv)

{md(["measure", "n", "# src", "triplet (untuned)", "triplet (tuned)", "untuned", "tuned", "change"], t3_rows)}

## Table IV (mean final accuracy, %): untuned vs tuned baselines

[`table4.csv`](table4.csv); per occurrence: [`occurrences.csv`](occurrences.csv).

{md(["n", "row", "untuned", "tuned", "change"], t4_rows)}

## How it was made

In a scratch folder (its own `mlflow.db`, `sv-data/` and `tune.db`; the `--out` folders are this repository's):

```bash
{how}
```

## Caveats

* {selected} {bias} The bias favours the baseline: a gain that survives is a conservative
  finding; one that vanishes may partly be this bias. `reports/tuned_vs_untuned/README.md` (`sv_bench.reports.tuned.compare`)
  retrains on seeds that were not tuned on.
* A tuned batch size changes the number of optimiser steps per epoch (the paper's rule keeps it fixed), so epochs,
  the speedup's unit, are not the same amount of work for a tuned baseline and a transfer.
* Smoke scale (built-in approximate arms, 400/100 pairs, 12 epochs, one seed): a pipeline check, not a reproduction;
  with one seed there are no confidence intervals.
"""
    (out / "README.md").write_text(text)
