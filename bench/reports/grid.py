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

The tables are computed by ``sv_bench.tables`` from ``raw_runs.csv`` as written (read back
from disk), so ``sv_bench.tables.recompute(folder)`` reproduces every table CSV exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import sys
from pathlib import Path

import pandas as pd

from sv import __version__
from sv.errors import ConfigError
from sv.protocols import get as get_protocol
from sv.settings import check_output_folder

from .. import selection as select_step
from ..collect import collect_runs
from ..grid_files import grid_toml, is_registered, load_grid, parse_grid_text
from ..grids import GRIDS, get
from ..session import GridSession
from ..tables import (
    RAW_FILE,
    SPEC_FILE,
    TABLE_FILES,
    _match,
    compute_all,
    format_table,
    read_raw,
    to_csv_text,
)
from ..tuned import tuned_cli
from .figures import figure1, figure3, figure4
from .markdown import number, table

FIG1, FIG3, FIG4 = "fig1_learning_curves.png", "fig3_accuracy_fit.png", "fig4_speedup_gain.png"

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


NO_RESULT = ("missing", "running", "interrupted")  # raw statuses with neither a finished nor a failed run


def _bad(n_failed: int, n_missing: int) -> str:
    """' [k failed, j missing]' for a cell: the CSVs' ``n_failed`` counts both; missing is not failed."""
    parts = [f"{n} {what}" for n, what in ((n_failed, "failed"), (n_missing, "missing")) if n]
    return f" [{', '.join(parts)}]" if parts else ""


def _occ_bad(occ: pd.DataFrame | None, n_unusable: int, **eq) -> str:
    """The cell's unusable occurrences split: failed (a run failed) or missing (no run yet, or blocked)."""
    if occ is None or not n_unusable:
        return _bad(n_unusable, 0)
    cell = _match(occ, **eq)
    bad = cell[cell["status"] != "ok"]
    n_missing = int(sum("failed" not in str(r) for r in bad["reason"]))
    return _bad(len(bad) - n_missing, n_missing)


def _raw_bad(raw: pd.DataFrame | None, n_unusable: int, **eq) -> str:
    if raw is None or not n_unusable:
        return _bad(n_unusable, 0)
    rows = _match(raw, **eq)
    n_missing = int(rows["status"].isin(NO_RESULT).sum())
    return _bad(int((rows["status"] == "failed").sum()), n_missing)


def _md_table2(t2: pd.DataFrame, spec: dict, occ: pd.DataFrame | None = None) -> str:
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
                fail = _occ_bad(occ, int(c["n_failed"]), datasize=spec["full_size"], n_src=n, sl=sl, hl=hl)
                row.append(f"{_cell_md(c['value'], c['ci95'])} ({number(c['paper'])}) "
                           f"n={int(c['n_occurrences'])}{fail}")
            rows.append(row)
    return table(header, rows)


def _md_table3(t3: pd.DataFrame, spec: dict, occ: pd.DataFrame | None = None) -> str:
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
            fail = _occ_bad(occ, int(c["n_failed"]), datasize=s, n_src=n, sl=c["sl"], hl=c["hl"])
            row.append(f"{_cell_md(c['value'], c['ci95'], nd)} ({number(c['paper'], max(nd - 1, 0))}){fail}")
        rows.append(row)
    return table(header, rows)


def _paper_size_text(df, size) -> str:
    ps = df[df["datasize"] == size]["paper_datasize"]
    v = ps.iloc[0] if len(ps) else None
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{int(v):,}"


def _md_table4(t4: pd.DataFrame, spec: dict, raw: pd.DataFrame | None = None) -> str:
    sizes = [*sorted(spec["small_sizes"]), spec["full_size"]]
    header = ["model"] + [f"n={s} (paper {_paper_size_text(t4, s)})" for s in sizes]
    rows = []
    row = ["Baseline (all robots)"]
    for s in sizes:
        c = t4[(t4["model"] == "baseline") & (t4["datasize"] == s)].iloc[0]
        fail = _raw_bad(raw, int(c["n_failed"]), kind="baseline", datasize=s)
        row.append(f"{_cell_md(c['value'], c['ci95'], 1)} ({number(c['paper'], 1)}) n={int(c['n_runs'])}{fail}")
    rows.append(row)
    for n in spec["n_sources"]:
        tr = t4[(t4["model"] == "transfer") & (t4["n_src"] == n)]
        if not len(tr):
            continue
        r0 = tr.iloc[0]
        row = [f"Transfer, {n} src (SL{r0['sl']} HL{r0['hl']}, unseen targets)"]
        for s in sizes:
            c = tr[tr["datasize"] == s].iloc[0]
            fail = _raw_bad(raw, int(c["n_failed"]), kind="transfer", datasize=s, n_src=n, sl=c["sl"], hl=c["hl"])
            row.append(f"{_cell_md(c['value'], c['ci95'], 1)} ({number(c['paper'], 1)}) n={int(c['n_runs'])}{fail}")
        rows.append(row)
    refs = t4[t4["model"].astype(str).str.startswith("reference:")]
    if len(refs):
        row = ["Best reference (all robots; `references.csv`)"]
        for s in sizes:
            c = refs[refs["datasize"] == s]
            row.append("–" if not len(c) else f"{_cell_md(c.iloc[0]['value'], c.iloc[0]['ci95'], 1)} "
                                               f"`{str(c.iloc[0]['model']).split(':', 1)[1]}` n={int(c.iloc[0]['n_runs'])}")
        rows.append(row)
    return table(header, rows)


def _md_references(refs: pd.DataFrame, spec: dict) -> list[str]:
    head = ["## References: what a learned model has to beat", ""]
    if not len(refs):
        return head + ["No reference runs in this report (its grid ran none, or it predates them): "
                       "`sv-bench run` on a grid with `references` adds them (`sv/references.py`).", ""]
    sizes = [*sorted(spec["small_sizes"]), spec["full_size"]]
    ests = list(dict.fromkeys(refs["estimator"]))
    rows = []
    for est in ests:
        row = [f"`{est}`"]
        for s in sizes:
            c = refs[(refs["estimator"] == est) & (refs["datasize"] == s)]
            row.append("–" if not len(c) else _cell_md(c.iloc[0]["value"], c.iloc[0]["ci95"], 1)
                       + (" **best**" if int(c.iloc[0]["best"]) else ""))
        rows.append(row)
    base = ["baseline (the net, this grid's protocol)"]
    for s in sizes:
        c = refs[refs["datasize"] == s]
        base.append("–" if not len(c) else _cell_md(c.iloc[0]["baseline"], c.iloc[0]["baseline_ci95"], 1))
    rows.append(base)
    return head + [
        "Each reference is fitted on the same first n training pairs as the baseline, every robot and seed, and scored "
        "on the same eval split with the same accuracy (`sv/references.py`: the relative-error-optimal constant; the "
        "weighted joint-space metric of the paper's ref. [9], weights fitted by NNLS; ridge on log SV; k-NN; "
        "gradient-boosted trees). Cells: mean over robots, then over seeds, with the 95 % CI over seeds. "
        "[`references.csv`](references.csv)", "",
        table(["estimator"] + [f"n={s}" for s in sizes], rows), ""]


def _md_tested(tested: pd.DataFrame) -> list[str]:
    if not len(tested):
        return []
    rows = [[r["claim"], f"**{r['verdict']}**", f"{float(r['mean_diff']):+.2f} [{_ci_text(r)}]",
             _p_text(r["p_value"]), str(r["n_pairs"])] for _, r in tested.iterrows()]
    test = tested.iloc[0]["test"]
    return ["## Claims with a statistical test", "",
            f"Each claim is judged on the paired differences in final accuracy (percentage points) over (seed, target) "
            f"units ({test}, alpha 0.05; several transfers of one unit are averaged first): **holds** when the mean "
            "difference is positive and significant, **fails** when negative and significant, else **not "
            "significant**. The best reference is the one with the highest mean accuracy at that size. "
            "[`claims_tested.csv`](claims_tested.csv)", "",
            table(["claim", "verdict", "mean difference [95 % CI]", "p", "pairs"], rows), ""]


def _ci_text(r) -> str:
    lo, hi = float(r["ci_low"]), float(r["ci_high"])
    return "–" if not (math.isfinite(lo) and math.isfinite(hi)) else f"{lo:+.2f}, {hi:+.2f}"


def _p_text(p) -> str:
    p = float(p)
    return "–" if not math.isfinite(p) else (f"{p:.3f}" if p >= 0.001 else f"{p:.0e}")


def _markdown(grid, seeds, tracker_uri, experiment, raw, tables, figs, data_row, tuned_rows=None,
              tuned_options=((), None)) -> str:
    spec = grid.spec(seeds)
    t2, t3, t4, claims, sel = (tables[k] for k in ("table2", "table3", "table4", "claims", "selection"))
    counts = raw["status"].value_counts().to_dict()
    approx = [r for r in (data_row.get("approximate_robots", "") or "").split(",") if r and r != "none"]
    tuned_args = tuned_cli(tuned_options[0], tuned_options[1] if tuned_rows is not None else None)
    precision_arg = "" if grid.precision == "fp32" else f" --precision {grid.precision}"
    lines = [f"# sv-bench report: grid `{grid.name}`" + (" with tuned baselines" if tuned_rows is not None else ""), "",
             f"Written by `sv-bench report --grid {grid.name}{precision_arg} --seeds {seeds}{tuned_args}` (sv-bench "
             f"{__version__}) from the "
             f"MLflow runs at `{tracker_uri}` (experiment `{experiment}`). Every number below is computed by "
             f"`bench/tables.py` from [`{RAW_FILE}`]({RAW_FILE}) and [`{SPEC_FILE}`]({SPEC_FILE}); "
             "`sv_bench.tables.recompute(<this folder>)` rebuilds the table CSVs exactly.", ""]
    if approx:
        lines += [f"> **The robots are built-in approximations** ({', '.join(approx)}): primitive shapes sized from "
                  "the arms' published kinematics (dataset metadata `approximate_robots`), not the paper's CAD "
                  "models. Swept volumes, and so every number here, differ from the paper's.", ""]
    elif not data_row:
        lines += ["> The dataset run was not found; whether the robots are approximations is unknown.", ""]
    for note in grid.notes:
        lines += [f"> Note: {note}.", ""]
    d = spec["data"]
    lines += ["## Setup", "", table(["item", "value"], [
        ["grid", f"`{grid.name}`: {grid.description}"],
        ["dataset", f"robots {', '.join(spec['robots'])}; {d['n_train']} train / {d['n_eval']} eval pairs; "
                    f"h = {d['h']} m; data seed {d['seed']}; content hash `{str(data_row.get('dataset_hash', ''))[:16]}`"],
        ["training", f"{spec['epochs']} epochs; {get_protocol(grid.protocol).summary(spec.get('steps_per_epoch') or 100)}"
                     f"{'' if spec.get('steps_per_epoch') or grid.protocol != 'paper' else ' (the paper)'}; "
                     f"seeds 0..{seeds - 1}"
                     f"{'' if grid.precision == 'fp32' else f'; matmuls at {grid.precision} on CUDA'}"
                     f"{'' if tuned_rows is None else f'; except {len(tuned_rows)} tuned baseline(s), below'}"],
        ["MT-Nets", f"SL in {spec['sls']}; source sets of {spec['n_sources']} robots"],
        ["data sizes", f"full {spec['full_size']} (paper 100k); reduced {spec['small_sizes']} (paper 100, 1000)"],
        ["speedup thresholds", f"{spec['thresholds'][0]:g} .. {spec['thresholds'][-1]:g} % in steps of 1 "
                               f"({len(spec['thresholds'])}; paper 80 .. 100 %)"],
    ]), "", "## Runs", "",
        f"{len(raw)} tasks: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + ". "
        "Failed runs and missing ones (no finished or failed run: not run yet, interrupted, or blocked by a "
        "failed dependency) are listed at the end and never averaged. Missing is not failed: the cells below "
        "count them apart (`[k failed, j missing]`); the CSVs' `n_failed` column counts every unusable "
        "occurrence or run, failed or missing.", ""]
    lines += _md_tuned(tuned_rows, tuned_options)
    lines += ["## Selection of the best triplets", "",
              "Rule (`sv_bench.tables.select_triplets`): for each number of source robots, the (SL, HL) cell of Table II with "
              "the highest speedup transferability + accuracy-gain transferability; ties go to the higher "
              "accuracy-gain transferability, then fewer shared layers, then the lower HL. The paper's Table II "
              "gives [2 src, 1 SL, 1st HL] and [3 src, 1 SL, 1st HL] by this rule.", ""]
    lines += [table(["# src", "selected", "speedup %", "accuracy %", "paper's pick"],
                        [[str(r["n_src"]), f"SL{r['sl']} HL{r['hl']}", _cell_md(r["speedup"]),
                          _cell_md(r["accuracy"]), f"SL{r['paper_sl']} HL{r['paper_hl']}"] for _, r in sel.iterrows()])
              if len(sel) else "No triplet could be selected (no finished stage-1 occurrence).", ""]
    lines += ["## Table II: transferability (% positive occurrences) per triplet, full data", "",
              "Cells: ours (paper) and n = occurrences (source set x unseen target x seed). Speedup: positive "
              "(occurrence, threshold) pairs among all; a threshold neither fitted curve reaches counts as not "
              "positive, one only the transfer reaches counts as positive. Accuracy gain: transfer asymptote > "
              "baseline asymptote. [`table2.csv`](table2.csv)", "", _md_table2(t2, spec, tables["occurrences"]), ""]
    lines += ["## Table III: transfer with reduced data (selected triplets)", "",
              "Cells: ours (paper). Average speedup: mean over (occurrence, threshold) pairs both curves reach "
              "('–': none reached). Average accuracy gain in percentage points. [`table3.csv`](table3.csv)", "",
              _md_table3(t3, spec, tables["occurrences"]) if len(t3) else "No selected triplet.", ""]
    lines += ["## Table IV: average final prediction accuracy (%)", "",
              "Cells: ours (paper) and n = runs. Baselines: mean over all robots; transfers: mean over unseen "
              "targets and source sets of the selected triplet. [`table4.csv`](table4.csv)", "",
              _md_table4(t4, spec, raw), ""]
    lines += _md_references(tables["references"], spec)
    lines += ["## Claims", "", "Computed by `sv_bench.tables.compute_claims` ([`claims.csv`](claims.csv)): "
              "comparisons of means, as the paper makes them; the next section tests them.", "",
              table(["claim", "verdict", "our numbers", "rule", "paper"],
                        [[r["claim"], f"**{r['verdict']}**", r["evidence"], r["rule"], r["paper"]]
                         for _, r in claims.iterrows()]), ""]
    lines += _md_tested(tables["claims_tested"])
    lines += ["## Figures", "",
              f"![Fig. 1]({FIG1})", "", f"Fig. 1 (eval loss, litre²): {figs['fig1']}.", "",
              f"![Fig. 3]({FIG3})", "", f"Fig. 3 (eval accuracy and fits): {figs['fig3']}.", "",
              f"![Fig. 4]({FIG4})", "", f"Fig. 4 (speedup and accuracy gain per unseen target): {figs['fig4']}.", ""]
    bad = raw[~raw["status"].isin(["finished"])]
    lines += ["## Failed and missing runs", ""]
    if len(bad):
        lines += [table(["task", "status", "attempts", "run", "reason"],
                            [[f"`{r['task_key']}`", r["status"], r["attempts"], r["run_id"][:8],
                              (r["failure_reason"] or "")[:200]] for _, r in bad.iterrows()]), ""]
    else:
        lines += ["None: every task has a finished run.", ""]
    lines += ["## Files", "", table(["file", "what"], [
        [f"[`{RAW_FILE}`]({RAW_FILE})", "one row per task: run id, key, kind, robots, SL, HL, size, seed, status, "
                                        "final accuracy, eval accuracy/loss curves (JSON)"],
        [f"[`{SPEC_FILE}`]({SPEC_FILE})", "grid parameters the tables need"],
        ["[`occurrences.csv`](occurrences.csv)", "each transfer with its baseline: fitted asymptotes, speedup per "
                                                 "threshold (null: not reached by both), counts per category"],
        ["`table2.csv`, `table3.csv`, `table4.csv`, `selection.csv`, `claims.csv`",
         "the tables above in long form: value, ci95 (seeds > 1), counts, the paper's value"],
        ["`references.csv`, `claims_tested.csv`", "the reference estimators per size; each claim's paired test"],
    ]), ""]
    return "\n".join(lines)


# ---------------------------------------------------------------- entry point
def build_report(grid, *, seeds: int = 1, tracking_uri=None, experiment: str | None = None, robots_dir=None,
                 out=None, data=None, tuned=(), tune_storage: str | None = None, raw_from=None) -> Path:
    """Read the grid's runs from MLflow and write the report folder; returns it.

    ``data``: the dataset folder the grid was run with ``--data`` (its key names the tasks).
    ``tuned``/``tune_storage``: the grid was run with ``--tuned`` (its tuned baselines are other
    tasks); the report (default folder reports/<grid>-tuned) lists them in README.md,
    ``tuned_baselines.csv`` and spec.json (``tuned``).
    ``raw_from``: a raw_runs.csv of another store (e.g. a grid trained on a GPU machine whose store stayed
    there): tasks with no run in this store take their row from it, matched by task key; README says how many."""
    folder = report_folder(grid, out, tuned)
    check_output_folder(folder, "--out" if out else "report folder")  # before the store is even opened
    if raw_from is not None and not Path(raw_from).is_file():
        raise ConfigError(f"--raw-from {raw_from}: no such file (a raw_runs.csv that `sv-bench report` wrote)")
    session = GridSession.open(grid, seeds=seeds, tracking_uri=tracking_uri, experiment=experiment,
                               robots_dir=robots_dir, data=data, tuned=tuned, tune_storage=tune_storage, create=False)
    tracker, tuning, spec = session.tracker, session.tuning, session.spec()
    if not is_registered(grid):  # a grid file's grid: kept whole, so --rebuild needs no file but the report's
        spec[GRID_FILE_KEY] = grid_toml(grid)
    other = None if raw_from is None else read_raw(raw_from)
    raw1, n_taken = _fill_from(collect_runs(tracker, session.stage1()), other)
    if (raw1["status"] == "missing").all():  # a wrong URI, --data or --seeds, not a report of nothing
        raise ConfigError(f"grid {grid.name}: none of its {len(raw1)} stage-1 tasks has a run at {tracker.uri} "
                          f"(experiment {tracker.experiment!r}); run `sv-bench run --grid {grid.name}` first, "
                          f"or check --tracking-uri, --data and --tuned")
    check_seeds_ran(grid, seeds, raw1, tracker, tuned_cli(tuned, tune_storage))
    _, stage2 = select_step.stage2(session, raw1)
    raw2, n_taken2 = _fill_from(collect_runs(tracker, stage2), other)
    raw = pd.concat([raw1, raw2], ignore_index=True)
    n_taken += n_taken2
    preface = None
    if raw_from is not None:
        if not n_taken:
            raise ConfigError(f"--raw-from {raw_from}: none of its rows is a task of this report that lacks a run")
        digest = hashlib.sha256(Path(raw_from).read_bytes()).hexdigest()[:16]
        preface = (f"> {n_taken} of the {len(raw)} tasks below have no run in this store: their rows come from "
                   f"`{raw_from}` (sha256 `{digest}`; `sv-bench report --raw-from`), matched by task key, as that "
                   "store's runs were exported; the other rows were read from this store.")
    missing = raw[raw["status"].isin(NO_RESULT)]
    if len(missing):
        print(f"sv-bench: warning: grid {grid.name}: {len(missing)} of {len(raw)} tasks have no finished or failed "
              f"run (missing: not run yet, interrupted or blocked by a failed run); they are not counted as failed "
              f"in README.md, but the CSVs' n_failed counts them; `sv-bench run --grid {grid.name} --seeds {seeds}"
              f"{tuned_cli(tuned, tune_storage)}` completes the grid", file=sys.stderr)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / RAW_FILE).write_text(to_csv_text(raw))
    (folder / SPEC_FILE).write_text(json.dumps(spec, indent=2) + "\n")
    tuned_rows = tuned_frame(tuning, read_raw(folder / RAW_FILE), grid) if tuning else None
    if tuned_rows is not None:
        (folder / TUNED_FILE).write_text(to_csv_text(tuned_rows))  # full precision: the values trained with
    write_tables(folder, grid, seeds, tracker.uri, tracker.experiment, tuned_rows, (tuned, tune_storage),
                 preface=preface)
    return folder


def _fill_from(raw: pd.DataFrame, other: pd.DataFrame | None) -> tuple[pd.DataFrame, int]:
    """``raw`` with its missing rows replaced by the rows of the same task key in ``other`` (a raw frame)."""
    if other is None:
        return raw, 0
    other = other.set_index("task_key")
    rows, taken = [], 0
    for _, r in raw.iterrows():
        if r["status"] in NO_RESULT and r["task_key"] in other.index:
            o = other.loc[r["task_key"]]
            if isinstance(o, pd.DataFrame):
                raise ConfigError(f"--raw-from: task {r['task_key']} has several rows")
            r = pd.Series({**o.to_dict(), "task_key": r["task_key"]})[list(raw.columns)]
            taken += 1
        rows.append(r)
    return pd.DataFrame(rows, columns=raw.columns).reset_index(drop=True), taken


def write_tables(folder: Path, grid, seeds: int, tracker_uri: str, experiment: str, tuned_rows=None,
                 tuned_options=((), None), rebuilt: bool = False, preface: str | None = None) -> None:
    """Tables, figures and README.md of a report folder from its raw_runs.csv and spec.json as written."""
    spec = json.loads((folder / SPEC_FILE).read_text())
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
    text = _markdown(grid, seeds, tracker_uri, experiment, raw, tables, figs, data_row, tuned_rows, tuned_options)
    if rebuilt:
        preface = ((preface + "\n\n") if preface else "") + (
            f"> Rebuilt by `sv-bench report --rebuild {folder}` (sv-bench {__version__}) from this folder's "
            f"`{RAW_FILE}` and `{SPEC_FILE}` alone; the runs were read from the store named below when the report "
            "was first written.")
    if preface:
        head, rest = text.split("\n\n", 1)
        text = f"{head}\n\n{preface}\n\n{rest}"
    (folder / "README.md").write_text(text + "\n")


_ORIGIN = re.compile(r"from the MLflow runs at `(?P<uri>[^`]*)` \(experiment `(?P<exp>[^`]*)`\)")


GRID_FILE_KEY = "grid_file"  # spec.json: the grid file's text of a grid that is not built in
BESIDE = "grid.toml"  # a report folder of a grid file written before spec.json kept it (reports/five-arms-smoke)


def report_grid(spec: dict, folder: Path):
    """The grid a report's spec.json was written for: its kept grid file, a built-in grid (at the spec's
    precision), or the grid file beside it of the same name; robots' URDF files need not exist here."""
    if GRID_FILE_KEY in spec:
        return parse_grid_text(spec[GRID_FILE_KEY], where=f"{folder / SPEC_FILE}: {GRID_FILE_KEY}", folder=folder,
                               default_name=spec["grid"], check_files=False)
    if spec["grid"] in GRIDS:
        return get(spec["grid"]).variant(precision=spec.get("precision"))
    if (folder / BESIDE).is_file():
        grid = load_grid(folder / BESIDE, check_files=False)
        if grid.name == spec["grid"]:
            return grid
    raise ConfigError(f"--rebuild {folder}: grid {spec['grid']!r} is not built in and neither {SPEC_FILE} "
                      f"({GRID_FILE_KEY}) nor a {BESIDE} of that name beside it holds it; put its grid file there as {BESIDE}")


def rebuild_report(folder) -> Path:
    """``sv-bench report --rebuild FOLDER``: the tables, figures and README of a report rewritten from its
    raw_runs.csv and spec.json alone, by this version's table code (e.g. after tables were added), without
    the MLflow store. The store it was read from is kept from its README."""
    folder = Path(folder)
    for name in (RAW_FILE, SPEC_FILE):
        if not (folder / name).is_file():
            raise ConfigError(f"--rebuild {folder}: no {name} (a folder `sv-bench report` wrote)")
    spec = json.loads((folder / SPEC_FILE).read_text())
    if spec.get("tuned"):
        raise ConfigError(f"--rebuild {folder}: a --tuned report; rebuild it from its store with `sv-bench report`")
    grid = report_grid(spec, folder)
    old = (folder / "README.md").read_text() if (folder / "README.md").is_file() else ""
    m = _ORIGIN.search(old)
    check_output_folder(folder, "--rebuild")
    write_tables(folder, grid, int(spec["seeds"]), m["uri"] if m else "(unknown)", m["exp"] if m else "(unknown)",
                 rebuilt=True)
    return folder


TUNED_FILE = "tuned_baselines.csv"


def report_folder(grid, out=None, tuned=()) -> Path:
    """``--out``, else reports/<grid> (reports/<grid>-tuned with ``--tuned``)."""
    return Path(out) if out else Path("reports") / (grid.name + ("-tuned" if tuned else ""))


def _seed_list(seeds: list[int]) -> str:
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))


def check_seeds_ran(grid, seeds: int, raw1: pd.DataFrame, tracker, tuned_args: str = "", command: str = "report") -> None:
    """Refuse, in one line, a ``--seeds N`` with a seed none of whose stage-1 tasks has a run: its tasks
    are missing, not failed, and a report over them would count them as lost occurrences."""
    train = raw1[raw1["kind"] != "data"]
    empty = [s for s in range(seeds) if len(rows := train[train["seed"] == str(s)]) and rows["status"].isin(NO_RESULT).all()]
    if not empty:
        return
    hint = f"run `sv-bench run --grid {grid.name} --seeds {seeds}{tuned_args}` first"
    if empty == list(range(empty[0], seeds)) and empty[0] >= 1:
        hint += f", or {command} with --seeds {empty[0]}"
    raise ConfigError(f"grid {grid.name}: {_seed_list(empty)} of --seeds {seeds} {'has' if len(empty) == 1 else 'have'} "
                      f"no runs at {tracker.uri} (experiment {tracker.experiment!r}); {hint}")


def tuned_frame(tuning, raw: pd.DataFrame, grid) -> pd.DataFrame:
    """One row per tuned (robot, datasize): the study, its best hyperparameters next to the paper's, and the
    mean final accuracy of the grid's tuned baseline runs (over seeds)."""
    from sv.train import default_batch_size

    from ..tables import final_accuracy

    rows = []
    for (robot, size), t in sorted(tuning.items()):
        runs = raw[(raw["kind"] == "baseline") & (raw["target"] == robot) & (raw["datasize"] == str(size))
                   & (raw["status"] == "finished")]
        acc = [final_accuracy(r) for _, r in runs.iterrows()]
        rows.append({**t.row(), "paper_lr": 0.1, "paper_batch_size": grid.batch_size(size) or default_batch_size(size),
                     "paper_adagrad_init": 0.1, "n_runs": len(acc),
                     "final_accuracy_mean": sum(acc) / len(acc) if acc else math.nan})
    return pd.DataFrame(rows)


SPLIT_WORDS = {"val": "validation", "eval": "eval"}


def _md_tuned(tuned_rows, options) -> list[str]:
    if tuned_rows is None:
        return []
    # A study made before tuning selected on the validation split has no select_on: it selected on the eval split.
    splits = [str(r.get("select_on") or "eval") for _, r in tuned_rows.iterrows()]
    rows = [[r["robot"], str(r["datasize"]), f"`{r['study']}`", f"{float(r['lr']):.4g} (0.1)",
             f"{r['batch_size']} ({r['paper_batch_size']})", f"{float(r['adagrad_init']):.4g} (0.1)",
             f"{_cell_md(r['best_value'], nd=2)} ({SPLIT_WORDS.get(split, split)}; {r['n_trials']} trials, "
             f"seed {r['tuning_seed']})",
             f"{_cell_md(r['final_accuracy_mean'], nd=2)} (n={r['n_runs']})"]
            for split, (_, r) in zip(splits, tuned_rows.iterrows())]
    if set(splits) == {"val"}:
        note = ("> The studies select on the validation split (the last n_val rows of the training file, which their "
                "trials never train on), never on the eval split every table here is computed on. At the tuning seed "
                "a tuned baseline is still its study's best trial trained again, picked among the trials' nets of "
                "that seed, so it keeps that net's luck: it is optimistically biased there (less than a selection on "
                "the eval split would make it), and on other seeds only the hyperparameters carry over. A transfer "
                "gain that survives them is a conservative finding.")
    else:
        legacy = sorted({f"`{r['study']}`" for split, (_, r) in zip(splits, tuned_rows.iterrows()) if split != "val"})
        which = f"study {legacy[0]} selects" if len(legacy) == 1 else f"studies {', '.join(legacy)} select"
        note = (f"> The {which} on the eval split (made before `sv-bench tune` "
                "selected on the validation split), the split every table here is computed on: those tuned "
                "baselines are optimistically biased (at the tuning seed, a tuned baseline is the study's best trial "
                "trained again). A transfer gain that survives them is a conservative finding.")
    return ["## Tuned baselines", "",
            f"Run with `--tuned {' --tuned '.join(options[0])} --tune-storage {options[1]}`. These baselines (every "
            "seed) are trained with the best hyperparameters of an Optuna study (`sv-bench tune`); they are tasks of "
            "their own (keys with `lr=`/`ai=`, tag `sv_tuned_study`). Every other baseline, every MT-Net and every "
            "transfer keeps the paper's protocol, so Tables II-IV below compare the unchanged transfers with the "
            f"tuned baselines of their target, size and seed. [`{TUNED_FILE}`]({TUNED_FILE})", "",
            table(["robot", "n", "study", "lr (paper)", "batch size (paper)", "initial accumulator (paper)",
                   "study's best accuracy (split it selected on)", "final eval accuracy here"], rows), "",
            note, ""]


__all__ = ["build_report", "collect_runs"]
