"""``sv-bench report``: read a grid's runs back from MLflow and write reports/<grid>/.

Files written (``--out`` to choose the folder)::

    README.md          the report: setup, run counts, selection, Tables II-IV (ours next to
                       the paper's), claims, figures, failed/missing runs
    raw_runs.csv       one row per task: run id, task key, kind, robots, target, SL, HL,
                       data size, seed, status, final accuracy, per-epoch eval accuracy and
                       loss curves (JSON); every table cell is computed from these rows
    spec.json          the grid parameters the tables need (sizes, SLs, thresholds, ...)
    occurrences.csv    each transfer paired with its baseline: fits, per-threshold speedups
    table2.csv table3.csv table4.csv selection.csv claims.csv
    fig1_learning_curves.png fig3_accuracy_fit.png fig4_speedup_gain.png

The tables are computed by ``sv.tables`` from ``raw_runs.csv`` as written (read back
from disk), so ``sv.tables.recompute(folder)`` reproduces every table CSV exactly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from . import __version__
from .errors import ConfigError
from .tables import (RAW_FILE, SPEC_FILE, TABLE_FILES, compute_all, compute_table2, format_table, raw_frame, read_raw,
                     select_triplets, to_csv_text)
from .tasks import Task, scan

ROBOT_COLOURS = {"kuka": "tab:orange", "baxter": "tab:red", "wam": "tab:green", "sawyer": "tab:blue"}
FIG1, FIG3, FIG4 = "fig1_learning_curves.png", "fig3_accuracy_fit.png", "fig4_speedup_gain.png"


# ---------------------------------------------------------------- MLflow -> raw rows
def _train_robots(task: Task) -> tuple[str, ...]:
    if task.kind == "mt":
        return task.sources
    return (task.target,) if task.target else ()


def collect_runs(tracker, tasks: Sequence[Task]) -> pd.DataFrame:
    """The raw table for ``tasks``: per task its newest FINISHED run, else its newest
    failed one, else the run left behind (running/interrupted), else a 'missing' row."""
    states = scan(tracker, [t.key for t in tasks])
    rows = []
    for task in tasks:
        st = states[task.key]
        if st.finished:
            run, status = st.finished[0], "finished"
        elif st.failed:
            run, status = st.failed[0], "failed"
        elif st.running or st.stale:
            run, status = (st.running or st.stale)[0], "running"
        elif st.other:
            run, status = st.other[0], "interrupted"
        else:
            run, status = None, "missing"
        row = {"task_key": task.key, "kind": task.kind, "sources": "+".join(task.sources),
               "n_src": task.n_src or "", "target": task.target or "", "sl": task.sl or "", "hl": task.hl or "",
               "datasize": task.datasize or "", "seed": task.seed if task.kind != "data" else "",
               "epochs": task.epochs or "", "stage": task.stage, "selection": task.selection or "",
               "status": status, "attempts": len(st.failed)}
        if run is not None:
            row.update(run_id=run.run_id, failure_reason=run.tags.get("failure_reason", ""),
                       source_run_id=run.tags.get("source_run_id", ""), parent_run_id=run.parent_run_id or "",
                       dataset_hash=run.params.get("dataset_hash", run.tags.get("dataset_hash", "")))
            if task.kind == "data":
                row["approximate_robots"] = run.tags.get("approximate_robots", "")
            elif status in ("finished", "failed"):
                acc, loss, epochs = {}, {}, []
                for robot in _train_robots(task):
                    steps, values = tracker.metric_history(run.run_id, f"eval_acc_{robot}")
                    acc[robot] = values
                    loss[robot] = tracker.metric_history(run.run_id, f"eval_loss_{robot}")[1]
                    epochs = epochs if len(epochs) >= len(steps) else steps
                row.update(epochs_json=json.dumps(epochs), eval_acc_json=json.dumps(acc),
                           eval_loss_json=json.dumps(loss))
                if task.kind != "mt" and status == "finished" and acc.get(task.target):
                    row["final_accuracy"] = repr(float(acc[task.target][-1]))
        rows.append(row)
    return raw_frame(rows)


# ---------------------------------------------------------------- figures
def _colour(robot: str, i: int = 0) -> str:
    return ROBOT_COLOURS.get(robot, f"C{i % 10}")


def _rows(raw: pd.DataFrame, **eq) -> pd.DataFrame:
    sel = raw
    for k, v in eq.items():
        sel = sel[sel[k] == str(v)]
    return sel[sel["status"] == "finished"]


def _curves(row, what: str):
    epochs = json.loads(row["epochs_json"])
    values = json.loads(row[what])[row["target"]]
    return epochs[:len(values)], values


def _fig_robot(spec, preferred: str) -> str:
    return preferred if preferred in spec["robots"] else sorted(spec["robots"])[0]


def figure1(raw: pd.DataFrame, spec: dict, selection: dict, path: Path) -> str:
    """Fig. 1: eval loss vs epoch for Kuka: baselines at a small size and at full data, transfers at the small size."""
    from matplotlib.figure import Figure

    robot = _fig_robot(spec, "kuka")
    small = sorted(spec["small_sizes"])[-1] if spec["small_sizes"] else spec["full_size"]
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    drawn = 0
    for size, colour in ((small, "tab:blue"), (spec["full_size"], "tab:orange")):
        for _, r in _rows(raw, kind="baseline", target=robot, datasize=size, seed=0).iterrows():
            ax.plot(*_curves(r, "eval_loss_json"), color=colour, lw=2, label=f"baseline, n={size}")
            drawn += 1
    for n, colour in ((2, "tab:purple"), (3, "tab:green")):
        if n not in selection:
            continue
        sl, hl = selection[n]
        rows = _rows(raw, kind="transfer", target=robot, datasize=small, seed=0, n_src=n, sl=sl, hl=hl)
        for i, (_, r) in enumerate(rows.iterrows()):
            ax.plot(*_curves(r, "eval_loss_json"), color=colour, ls="--", lw=1.5,
                    label=f"transfer, n={small}, {n} src (SL{sl} HL{hl})" if i == 0 else None)
            drawn += 1
    ax.set(yscale="log", xlabel="epoch", ylabel="evaluation loss (litre$^2$)",
           title=f"Fig. 1: learning curves for {robot} (seed 0)")
    if drawn:
        ax.legend(fontsize="small")
    fig.savefig(path, dpi=110)
    return (f"{robot}: baselines at n={small} (blue) and n={spec['full_size']} (orange); transfers at n={small} "
            f"from the selected 2-source (dashed purple) and 3-source (dashed green) MT-Nets, one curve per source set")


def _first_pair(raw, occ, spec, selection, robot):
    n = 2 if 2 in selection else (min(selection) if selection else None)
    if n is None:
        return None
    sl, hl = selection[n]
    cand = occ[(occ["status"] == "ok") & (occ["datasize"] == str(spec["full_size"])) & (occ["n_src"] == str(n))
               & (occ["sl"] == str(sl)) & (occ["hl"] == str(hl)) & (occ["seed"].isin(["0"]))]
    pick = cand[cand["target"] == robot]
    if not len(pick):
        pick = cand
    if not len(pick):
        return None
    o = pick.iloc[0]
    t = raw[raw["run_id"] == o["transfer_run_id"]].iloc[0]
    b = raw[raw["run_id"] == o["baseline_run_id"]].iloc[0]
    return o, t, b


def figure3(raw, occ, spec, selection, path: Path) -> str:
    """Fig. 3: accuracy curves and their fits for one baseline/transfer pair, with the speedup and gain marked."""
    import numpy as np
    from matplotlib.figure import Figure

    from .gains import fit_curve

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    pair = _first_pair(raw, occ, spec, selection, _fig_robot(spec, "wam"))
    if pair is None:
        ax.text(0.5, 0.5, "no finished baseline/transfer pair", ha="center", transform=ax.transAxes)
        fig.savefig(path, dpi=110)
        return "no finished pair"
    o, t, b = pair
    robot = o["target"]
    colour = _colour(robot)
    be, ba = _curves(b, "eval_acc_json")
    te, ta = _curves(t, "eval_acc_json")
    fb, ft = fit_curve(be, ba), fit_curve(te, ta)
    ax.plot(be, ba, "o", color=colour, alpha=0.35, label="baseline")
    ax.plot(te, ta, "o", color=colour, label="transfer")
    xs = np.linspace(0, max(be[-1], te[-1]), 200)
    if fb.ok:
        ax.plot(xs, fb(xs), color="magenta", label=f"baseline fit (c = {fb.c:.1f} %)")
        ax.axhline(fb.c, color="magenta", ls=":", lw=1)
    if ft.ok:
        ax.plot(xs, ft(xs), color="tab:orange", label=f"transfer fit (c = {ft.c:.1f} %)")
        ax.axhline(ft.c, color="tab:orange", ls=":", lw=1)
    note = ""
    reached = [th for th in spec["thresholds"] if math.isfinite(fb.epochs_to(th)) and math.isfinite(ft.epochs_to(th))]
    if reached:
        th = max(reached)
        a_ep, b_ep = ft.epochs_to(th), fb.epochs_to(th)
        ax.axhline(th, color="grey", lw=0.8)
        ax.axvline(a_ep, color="tab:orange", ls="--", lw=1)
        ax.axvline(b_ep, color="magenta", ls="--", lw=1)
        note = f"; at {th:g} %: transfer {a_ep:.2f} epochs (A), baseline {b_ep:.2f} (B), speedup {b_ep - a_ep:+.2f}"
    lo = min(min(ba), min(ta))
    bottom = max(lo, min(ba[-1], ta[-1]) - 40)
    ax.set_ylim(bottom - 2, 100)
    if bottom > lo:
        note += f"; y axis cut at {bottom:.0f} % (early epochs go down to {lo:.0f} %)"
    ax.set(xlabel="epoch", ylabel="evaluation accuracy (%)",
           title=f"Fig. 3: {robot}, n={o['datasize']}, transfer HL{o['hl']} from {o['sources']} (SL{o['sl']})")
    ax.legend(fontsize="small", loc="lower right")
    fig.savefig(path, dpi=110)
    return (f"{robot} at n={o['datasize']}: baseline run {b['run_id'][:8]} and transfer run {t['run_id'][:8]} "
            f"(HL{o['hl']} of the {o['sources']} MT-Net, SL{o['sl']}); asymptotes C/D dotted{note}")


def figure4(occ, spec, selection, path: Path) -> str:
    """Fig. 4: speedup vs threshold (left) and transfer vs baseline asymptote (right), per target."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax_s, ax_a = fig.subplots(1, 2)
    n = 2 if 2 in selection else (min(selection) if selection else None)
    if n is None:
        fig.savefig(path, dpi=110)
        return "no selected triplet"
    sl, hl = selection[n]
    cand = occ[(occ["status"] == "ok") & (occ["datasize"] == str(spec["full_size"])) & (occ["n_src"] == str(n))
               & (occ["sl"] == str(sl)) & (occ["hl"] == str(hl))]
    thresholds = [float(x) for x in spec["thresholds"]]
    seen, unreached = set(), 0
    xs_all = []
    for i, (_, o) in enumerate(cand.iterrows()):
        robot = o["target"]
        label = robot if robot not in seen else None
        seen.add(robot)
        speeds = json.loads(o["speedups_json"])
        pts = [(th, s) for th, s in zip(thresholds, speeds) if s is not None]
        unreached += len(speeds) - len(pts)
        if pts:
            ax_s.plot([p[0] for p in pts], [p[1] for p in pts], "o", color=_colour(robot, i), alpha=0.8, label=label)
        bc, tc = float(o["baseline_c"] or "nan"), float(o["transfer_c"] or "nan")
        if math.isfinite(bc) and math.isfinite(tc):
            ax_a.plot(bc, tc, "o", color=_colour(robot, i), label=label)
            xs_all += [bc, tc]
    ax_s.axhline(0, color="black", lw=0.8)
    ax_s.set(xlabel="accuracy threshold (%)", ylabel="speedup (baseline - transfer epochs)",
             title=f"speedup ({unreached} threshold points not reached by both: not drawn)")
    if xs_all:
        lo, hi = min(xs_all), max(xs_all)
        pad = 0.05 * (hi - lo or 1)
        ax_a.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="black", lw=0.8)
    ax_a.set(xlabel="baseline asymptote c (%)", ylabel="transfer asymptote c (%)",
             title="accuracy gain (above the diagonal: positive)")
    for ax in (ax_s, ax_a):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small", title="target")
    fig.suptitle(f"Fig. 4: [{n} source robots, {sl} SL, HL{hl}] at n={spec['full_size']}, unseen targets")
    fig.savefig(path, dpi=110)
    return (f"triplet [{n} src, SL{sl}, HL{hl}], full data, {len(cand)} occurrences; "
            f"{unreached} (occurrence, threshold) points not reached by both curves")


# ---------------------------------------------------------------- Markdown
def _cell_md(value, ci="", nd=0) -> str:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return "–"
    if not math.isfinite(v):
        return "–"
    text = f"{v:.{nd}f}"
    try:
        c = float(ci)
        if math.isfinite(c):
            text += f" ± {c:.{nd}f}"
    except (TypeError, ValueError):
        pass
    return text


def _paper_md(v, nd=0) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return "–" if not math.isfinite(v) else f"{v:.{nd}f}"


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _md_table2(t2: pd.DataFrame, spec: dict) -> str:
    cols = [(hl, n) for hl in range(1, max(spec["sls"]) + 1) for n in spec["n_sources"]]
    header = ["measure", "SL"] + [f"HL{hl}, {n} src" for hl, n in cols]
    rows = []
    for measure, name in (("speedup", "Speedup (%)"), ("accuracy", "Accuracy gain (%)")):
        for sl in spec["sls"]:
            row = [name, str(sl)]
            for hl, n in cols:
                c = t2[(t2["measure"] == measure) & (t2["sl"] == sl) & (t2["hl"] == hl) & (t2["n_src"] == n)]
                if not len(c):
                    row.append("–")
                    continue
                c = c.iloc[0]
                fail = f" [{int(c['n_failed'])} failed]" if int(c["n_failed"]) else ""
                row.append(f"{_cell_md(c['value'], c['ci95'])} ({_paper_md(c['paper'])}) "
                           f"n={int(c['n_occurrences'])}{fail}")
            rows.append(row)
    return _md_table(header, rows)


def _md_table3(t3: pd.DataFrame, spec: dict) -> str:
    names = {"speedup_transferability": ("Transferability (%), speedup", 0),
             "accuracy_transferability": ("Transferability (%), accuracy", 0),
             "avg_speedup": ("Average speedup (epochs)", 2), "avg_accuracy_gain": ("Average accuracy gain (pp)", 2)}
    cols = sorted({(int(r["datasize"]), int(r["n_src"])) for _, r in t3.iterrows()})
    header = ["measure"] + [f"n={s} (paper {_paper_size_text(t3, s)}), {n} src" for s, n in cols]
    rows = []
    for measure, (name, nd) in names.items():
        row = [name]
        for s, n in cols:
            c = t3[(t3["measure"] == measure) & (t3["datasize"] == s) & (t3["n_src"] == n)].iloc[0]
            fail = f" [{int(c['n_failed'])} failed]" if int(c["n_failed"]) else ""
            row.append(f"{_cell_md(c['value'], c['ci95'], nd)} ({_paper_md(c['paper'], max(nd - 1, 0))}){fail}")
        rows.append(row)
    return _md_table(header, rows)


def _paper_size_text(df, size) -> str:
    ps = df[df["datasize"] == size]["paper_datasize"]
    v = ps.iloc[0] if len(ps) else None
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{int(v):,}"


def _md_table4(t4: pd.DataFrame, spec: dict) -> str:
    sizes = [*sorted(spec["small_sizes"]), spec["full_size"]]
    header = ["model"] + [f"n={s} (paper {_paper_size_text(t4, s)})" for s in sizes]
    rows = []
    row = ["Baseline (all robots)"]
    for s in sizes:
        c = t4[(t4["model"] == "baseline") & (t4["datasize"] == s)].iloc[0]
        fail = f" [{int(c['n_failed'])} failed]" if int(c["n_failed"]) else ""
        row.append(f"{_cell_md(c['value'], c['ci95'], 1)} ({_paper_md(c['paper'], 1)}) n={int(c['n_runs'])}{fail}")
    rows.append(row)
    for n in spec["n_sources"]:
        tr = t4[(t4["model"] == "transfer") & (t4["n_src"] == n)]
        if not len(tr):
            continue
        r0 = tr.iloc[0]
        row = [f"Transfer, {n} src (SL{r0['sl']} HL{r0['hl']}, unseen targets)"]
        for s in sizes:
            c = tr[tr["datasize"] == s].iloc[0]
            fail = f" [{int(c['n_failed'])} failed]" if int(c["n_failed"]) else ""
            row.append(f"{_cell_md(c['value'], c['ci95'], 1)} ({_paper_md(c['paper'], 1)}) n={int(c['n_runs'])}{fail}")
        rows.append(row)
    return _md_table(header, rows)


def _markdown(grid, seeds, tracker_uri, experiment, raw, tables, figs, data_row, tuned_rows=None,
              tuned_options=((), None)) -> str:
    spec = grid.spec(seeds)
    t2, t3, t4, claims, sel = (tables[k] for k in ("table2", "table3", "table4", "claims", "selection"))
    counts = raw["status"].value_counts().to_dict()
    approx = [r for r in (data_row.get("approximate_robots", "") or "").split(",") if r and r != "none"]
    from .tune import tuned_cli

    tuned_args = tuned_cli(tuned_options[0], tuned_options[1] if tuned_rows is not None else None)
    lines = [f"# sv-bench report: grid `{grid.name}`" + (" with tuned baselines" if tuned_rows is not None else ""), "",
             f"Written by `sv-bench report --grid {grid.name} --seeds {seeds}{tuned_args}` (sv-bench {__version__}) from the "
             f"MLflow runs at `{tracker_uri}` (experiment `{experiment}`). Every number below is computed by "
             f"`sv/tables.py` from [`{RAW_FILE}`]({RAW_FILE}) and [`{SPEC_FILE}`]({SPEC_FILE}); "
             "`sv.tables.recompute(<this folder>)` rebuilds the table CSVs exactly.", ""]
    if approx:
        lines += [f"> **The robots are built-in approximations** ({', '.join(approx)}): primitive shapes sized from "
                  "the arms' published kinematics (dataset metadata `approximate_robots`), not the paper's CAD "
                  "models. Swept volumes, and so every number here, differ from the paper's.", ""]
    elif not data_row:
        lines += ["> The dataset run was not found; whether the robots are approximations is unknown.", ""]
    for note in grid.notes:
        lines += [f"> Note: {note}.", ""]
    d = spec["data"]
    lines += ["## Setup", "", _md_table(["item", "value"], [
        ["grid", f"`{grid.name}`: {grid.description}"],
        ["dataset", f"robots {', '.join(spec['robots'])}; {d['n_train']} train / {d['n_eval']} eval pairs; "
                    f"h = {d['h']} m; data seed {d['seed']}; content hash `{str(data_row.get('dataset_hash', ''))[:16]}`"],
        ["training", f"{spec['epochs']} epochs; Adagrad lr 0.1, initial accumulator 0.1; batch max(1, n // {spec.get('steps_per_epoch') or 100})"
                     f"{'' if spec.get('steps_per_epoch') else ' (the paper)'}; seeds 0..{seeds - 1}"
                     f"{'' if tuned_rows is None else f'; except {len(tuned_rows)} tuned baseline(s), below'}"],
        ["MT-Nets", f"SL in {spec['sls']}; source sets of {spec['n_sources']} robots"],
        ["data sizes", f"full {spec['full_size']} (paper 100k); reduced {spec['small_sizes']} (paper 100, 1000)"],
        ["speedup thresholds", f"{spec['thresholds'][0]:g} .. {spec['thresholds'][-1]:g} % in steps of 1 "
                               f"({len(spec['thresholds'])}; paper 80 .. 100 %)"],
    ]), "", "## Runs", "",
        f"{len(raw)} tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + ". "
        "Failed runs are counted in the tables' `n_failed` and listed at the end; they are never averaged.", ""]
    lines += _md_tuned(tuned_rows, tuned_options)
    lines += ["## Selection of the best triplets", "",
              "Rule (`sv.tables.select_triplets`): for each number of source robots, the (SL, HL) cell of Table II with "
              "the highest speedup transferability + accuracy-gain transferability; ties go to the higher "
              "accuracy-gain transferability, then fewer shared layers, then the lower HL. The paper's Table II "
              "gives [2 src, 1 SL, 1st HL] and [3 src, 1 SL, 1st HL] by this rule.", ""]
    lines += [_md_table(["# src", "selected", "speedup %", "accuracy %", "paper's pick"],
                        [[str(r["n_src"]), f"SL{r['sl']} HL{r['hl']}", _cell_md(r["speedup"]),
                          _cell_md(r["accuracy"]), f"SL{r['paper_sl']} HL{r['paper_hl']}"] for _, r in sel.iterrows()])
              if len(sel) else "No triplet could be selected (no finished stage-1 occurrence).", ""]
    lines += ["## Table II: transferability (% positive occurrences) per triplet, full data", "",
              "Cells: ours (paper) and n = occurrences (source set x unseen target x seed). Speedup: positive "
              "(occurrence, threshold) pairs among all; a threshold neither fitted curve reaches counts as not "
              "positive, one only the transfer reaches counts as positive. Accuracy gain: transfer asymptote > "
              "baseline asymptote. [`table2.csv`](table2.csv)", "", _md_table2(t2, spec), ""]
    lines += ["## Table III: transfer with reduced data (selected triplets)", "",
              "Cells: ours (paper). Average speedup: mean over (occurrence, threshold) pairs both curves reach "
              "('–': none reached). Average accuracy gain in percentage points. [`table3.csv`](table3.csv)", "",
              _md_table3(t3, spec) if len(t3) else "No selected triplet.", ""]
    lines += ["## Table IV: average final prediction accuracy (%)", "",
              "Cells: ours (paper) and n = runs. Baselines: mean over all robots; transfers: mean over unseen "
              "targets and source sets of the selected triplet. [`table4.csv`](table4.csv)", "",
              _md_table4(t4, spec), ""]
    lines += ["## Claims", "", "Computed by `sv.tables.compute_claims` ([`claims.csv`](claims.csv)).", "",
              _md_table(["claim", "verdict", "our numbers", "rule", "paper"],
                        [[r["claim"], f"**{r['verdict']}**", r["evidence"], r["rule"], r["paper"]]
                         for _, r in claims.iterrows()]), ""]
    lines += ["## Figures", "",
              f"![Fig. 1]({FIG1})", "", f"Fig. 1 (eval loss, litre²): {figs['fig1']}.", "",
              f"![Fig. 3]({FIG3})", "", f"Fig. 3 (eval accuracy and fits): {figs['fig3']}.", "",
              f"![Fig. 4]({FIG4})", "", f"Fig. 4 (speedup and accuracy gain per unseen target): {figs['fig4']}.", ""]
    bad = raw[~raw["status"].isin(["finished"])]
    lines += ["## Failed and missing runs", ""]
    if len(bad):
        lines += [_md_table(["task", "status", "attempts", "run", "reason"],
                            [[f"`{r['task_key']}`", r["status"], r["attempts"], r["run_id"][:8],
                              (r["failure_reason"] or "")[:200]] for _, r in bad.iterrows()]), ""]
    else:
        lines += ["None: every task has a finished run.", ""]
    lines += ["## Files", "", _md_table(["file", "what"], [
        [f"[`{RAW_FILE}`]({RAW_FILE})", "one row per task: run id, key, kind, robots, SL, HL, size, seed, status, "
                                        "final accuracy, eval accuracy/loss curves (JSON)"],
        [f"[`{SPEC_FILE}`]({SPEC_FILE})", "grid parameters the tables need"],
        ["[`occurrences.csv`](occurrences.csv)", "each transfer with its baseline: fitted asymptotes, speedup per "
                                                 "threshold (null: not reached by both), counts per category"],
        ["`table2.csv`, `table3.csv`, `table4.csv`, `selection.csv`, `claims.csv`",
         "the tables above in long form: value, ci95 (seeds > 1), counts, the paper's value"],
    ]), ""]
    return "\n".join(lines)


# ---------------------------------------------------------------- entry point
def build_report(grid, *, seeds: int = 1, tracking_uri=None, experiment: str | None = None, robots_dir=None,
                 out=None, data=None, tuned=(), tune_storage: str | None = None) -> Path:
    """Read the grid's runs from MLflow and write the report folder; returns it.

    ``data``: the dataset folder the grid was run with ``--data`` (its key names the tasks).
    ``tuned``/``tune_storage``: the grid was run with ``--tuned`` (its tuned baselines are other
    tasks); the report (default folder reports/<grid>-tuned) lists them in README.md,
    ``tuned_baselines.csv`` and spec.json (``tuned``)."""
    from .grids import check_seeds
    from .tracking import DEFAULT_EXPERIMENT, Tracker
    from .tune import resolve_tuned

    check_seeds(seeds)
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT, create=False)
    data_id = grid.data_id(robots_dir, data)
    tuning = resolve_tuned(grid, tuned, tune_storage, tracker, data_id, robots_dir=grid.robots_source(robots_dir),
                           data=data)
    spec = grid.spec(seeds)
    if tuning:
        spec["tuned"] = [t.row() for _, t in sorted(tuning.items())]
    stage1 = grid.stage1(seeds, data_id, tuning)
    raw1 = collect_runs(tracker, stage1)
    if (raw1["status"] == "missing").all():  # a wrong URI, --data or --seeds, not a report of nothing
        raise ConfigError(f"grid {grid.name}: none of its {len(raw1)} stage-1 tasks has a run at {tracker.uri} "
                          f"(experiment {tracker.experiment!r}); run `sv-bench run --grid {grid.name}` first, "
                          f"or check --tracking-uri, --data and --tuned")
    selection = select_triplets(compute_table2(raw1, spec))
    raw = pd.concat([raw1, collect_runs(tracker, grid.stage2(selection, seeds, data_id))], ignore_index=True)
    folder = Path(out) if out else Path("reports") / (grid.name + ("-tuned" if tuning else ""))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / RAW_FILE).write_text(to_csv_text(raw))
    (folder / SPEC_FILE).write_text(json.dumps(spec, indent=2) + "\n")
    raw = read_raw(folder / RAW_FILE)  # tables from the file as written: recompute() sees the same bytes
    tables = compute_all(raw, spec)
    for name, file in TABLE_FILES.items():
        (folder / file).write_text(to_csv_text(format_table(tables[name])))
    selection = tables["_selection"]
    figs = {"fig1": figure1(raw, spec, selection, folder / FIG1),
            "fig3": figure3(raw, tables["occurrences"], spec, selection, folder / FIG3),
            "fig4": figure4(tables["occurrences"], spec, selection, folder / FIG4)}
    data_rows = raw[raw["kind"] == "data"]
    data_row = data_rows.iloc[0].to_dict() if len(data_rows) else {}
    tuned_rows = tuned_frame(tuning, raw, grid) if tuning else None
    if tuned_rows is not None:
        (folder / TUNED_FILE).write_text(to_csv_text(tuned_rows))  # full precision: the values trained with
    (folder / "README.md").write_text(_markdown(grid, seeds, tracker.uri, tracker.experiment, raw, tables, figs,
                                                data_row, tuned_rows, (tuned, tune_storage)) + "\n")
    return folder


TUNED_FILE = "tuned_baselines.csv"


def tuned_frame(tuning, raw: pd.DataFrame, grid) -> pd.DataFrame:
    """One row per tuned (robot, datasize): the study, its best hyperparameters next to the paper's, and the
    mean final accuracy of the grid's tuned baseline runs (over seeds)."""
    from .tables import final_accuracy
    from .train import default_batch_size

    rows = []
    for (robot, size), t in sorted(tuning.items()):
        runs = raw[(raw["kind"] == "baseline") & (raw["target"] == robot) & (raw["datasize"] == str(size))
                   & (raw["status"] == "finished")]
        acc = [final_accuracy(r) for _, r in runs.iterrows()]
        rows.append({**t.row(), "paper_lr": 0.1, "paper_batch_size": grid.batch_size(size) or default_batch_size(size),
                     "paper_adagrad_init": 0.1, "n_runs": len(acc),
                     "final_accuracy_mean": sum(acc) / len(acc) if acc else math.nan})
    return pd.DataFrame(rows)


def _md_tuned(tuned_rows, options) -> list[str]:
    if tuned_rows is None:
        return []
    rows = [[r["robot"], str(r["datasize"]), f"`{r['study']}`", f"{float(r['lr']):.4g} (0.1)",
             f"{r['batch_size']} ({r['paper_batch_size']})", f"{float(r['adagrad_init']):.4g} (0.1)",
             f"{_cell_md(r['best_value'], nd=2)} ({r['n_trials']} trials, seed {r['tuning_seed']})",
             f"{_cell_md(r['final_accuracy_mean'], nd=2)} (n={r['n_runs']})"] for _, r in tuned_rows.iterrows()]
    return ["## Tuned baselines", "",
            f"Run with `--tuned {' --tuned '.join(options[0])} --tune-storage {options[1]}`. These baselines (every "
            "seed) are trained with the best hyperparameters of an Optuna study (`sv-bench tune`); they are tasks of "
            "their own (keys with `lr=`/`ai=`, tag `sv_tuned_study`). Every other baseline, every MT-Net and every "
            "transfer keeps the paper's protocol, so Tables II-IV below compare the unchanged transfers with the "
            f"tuned baselines of their target, size and seed. [`{TUNED_FILE}`]({TUNED_FILE})", "",
            _md_table(["robot", "n", "study", "lr (paper)", "batch size (paper)", "initial accumulator (paper)",
                       "study's best eval accuracy", "final eval accuracy here"], rows), "",
            "> The studies select on the eval split, the split every table here is computed on: the tuned baselines "
            "are optimistically biased (at the tuning seed, a tuned baseline is the study's best trial trained again). "
            "A transfer gain that survives them is a conservative finding.", ""]


__all__ = ["build_report", "collect_runs"]
