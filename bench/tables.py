"""The paper's Tables II, III and IV, recomputed from a raw per-run table.

Input: the raw table (``raw_runs.csv`` of a report; one row per task, all values as
text, curves as JSON) and the grid's spec (``spec.json``: robots, sizes, SLs,
thresholds). No MLflow: ``recompute(report_dir)`` rebuilds every table CSV of a
report from those two files alone (the regression tests do exactly that).

**Occurrence** (``occurrences.csv``): one transfer run paired with the baseline of
the same target, data size and seed. Both eval-accuracy curves are fitted with
``a exp(-b epoch) + c`` (``sv.gains``). At each threshold T (the grid's
thresholds; the paper: 80, 81, ..., 100 %) the occurrence is

* *positive* if both fitted curves reach T and the transfer gets there in fewer
  epochs (speedup = baseline epochs - transfer epochs > 0), or if only the transfer
  ever reaches T (the baseline never does: transfer strictly faster);
* *not positive* otherwise: slower or equal; only the baseline reaches T; **neither
  curve reaches T** (such thresholds stay in the denominator and count as not
  positive); or a fit failed.

Its accuracy gain is transfer c - baseline c (percentage points), positive if > 0;
a failed fit counts as not positive and is left out of average gains.
An occurrence whose transfer or baseline run failed or is missing is *failed*:
counted and listed (``n_failed``), never averaged.

* **Table II** (full data, per triplet = #source robots x SL x HL): speedup
  transferability = 100 x positive (occurrence, threshold) pairs / all pairs;
  accuracy transferability = 100 x positive occurrences / occurrences; pooled over
  source sets and unseen targets.
* **Table III** (the selected triplets at each reduced size): the two
  transferabilities as above; average speedup = mean of the speedups of all
  (occurrence, threshold) pairs both curves reach (epochs); average accuracy gain =
  mean over occurrences (percentage points).
* **Table IV**: mean final eval accuracy (last epoch); baselines over all robots,
  transfers (selected triplets) over their unseen targets, per data size.

With several seeds each cell is computed per seed, then ``value`` is the mean over
seeds and ``ci95`` the half-width of the Student-t 95 % interval of that mean.
``paper`` holds the paper's number for the cell; a grid's reduced sizes map in
order to the paper's 100 and 1000, its full size to 100k.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from sv.gains import transfer_gain

RAW_COLUMNS = (
    "run_id", "task_key", "kind", "sources", "n_src", "target", "sl", "hl", "datasize", "seed", "epochs", "stage",
    "selection", "status", "failure_reason", "attempts", "source_run_id", "parent_run_id", "dataset_hash",
    "approximate_robots", "final_accuracy", "epochs_json", "eval_acc_json", "eval_loss_json", "estimator",
    "protocol", "precision",
)
TABLE_FILES = {"table2": "table2.csv", "table3": "table3.csv", "table4": "table4.csv",
               "occurrences": "occurrences.csv", "selection": "selection.csv", "claims": "claims.csv",
               "references": "references.csv", "claims_tested": "claims_tested.csv"}
RAW_FILE = "raw_runs.csv"
SPEC_FILE = "spec.json"

# ---------------------------------------------------------------- the paper's numbers
PAPER_FULL, PAPER_SMALL = 100_000, (100, 1000)
# Table II: (measure, sl, hl, n_src) -> %
PAPER_TABLE2 = {
    **{("speedup", sl, hl, n): v for (sl, hl, n), v in {
        (1, 1, 2): 74, (1, 1, 3): 87, (2, 1, 2): 63, (2, 1, 3): 66, (2, 2, 2): 23, (2, 2, 3): 38,
        (3, 1, 2): 71, (3, 1, 3): 75, (3, 2, 2): 17, (3, 2, 3): 33, (3, 3, 2): 47, (3, 3, 3): 33}.items()},
    **{("accuracy", sl, hl, n): v for (sl, hl, n), v in {
        (1, 1, 2): 83, (1, 1, 3): 75, (2, 1, 2): 58, (2, 1, 3): 23, (2, 2, 2): 23, (2, 2, 3): 23,
        (3, 1, 2): 60, (3, 1, 3): 23, (3, 2, 2): 20, (3, 2, 3): 23, (3, 3, 2): 75, (3, 3, 3): 50}.items()},
}
# Table III: (measure, paper datasize, n_src) -> value
PAPER_TABLE3 = {
    ("speedup_transferability", 100, 2): 100, ("speedup_transferability", 100, 3): 100,
    ("speedup_transferability", 1000, 2): 94, ("speedup_transferability", 1000, 3): 100,
    ("accuracy_transferability", 100, 2): 83, ("accuracy_transferability", 100, 3): 100,
    ("accuracy_transferability", 1000, 2): 92, ("accuracy_transferability", 1000, 3): 100,
    ("avg_speedup", 100, 2): 2.2, ("avg_speedup", 100, 3): 3.5, ("avg_speedup", 1000, 2): 1.0,
    ("avg_speedup", 1000, 3): 1.2, ("avg_accuracy_gain", 100, 2): 4.8, ("avg_accuracy_gain", 100, 3): 5.9,
    ("avg_accuracy_gain", 1000, 2): 1.5, ("avg_accuracy_gain", 1000, 3): 1.5,
}
# Table IV: (model, n_src or 0 for baseline, paper datasize) -> %
PAPER_TABLE4 = {
    ("baseline", 0, 100): 73.8, ("baseline", 0, 1000): 88.1, ("baseline", 0, 100_000): 92.7,
    ("transfer", 2, 100): 77.6, ("transfer", 3, 100): 78.8, ("transfer", 2, 1000): 89.7,
    ("transfer", 3, 1000): 89.7, ("transfer", 2, 100_000): 97.8, ("transfer", 3, 100_000): 97.8,
}
PAPER_SELECTION = {2: (1, 1), 3: (1, 1)}
T2_MEASURES = ("speedup", "accuracy")
T3_MEASURES = ("speedup_transferability", "accuracy_transferability", "avg_speedup", "avg_accuracy_gain")


def paper_size(size: int, spec: Mapping) -> int | None:
    if size == spec["full_size"]:
        return PAPER_FULL
    small = sorted(spec["small_sizes"])
    return PAPER_SMALL[small.index(size)] if size in small and small.index(size) < len(PAPER_SMALL) else None


# ---------------------------------------------------------------- raw table
def raw_frame(rows) -> pd.DataFrame:
    """Rows (dicts) -> the raw table: every column text, '' for missing, in RAW_COLUMNS order."""
    text = [{c: "" if r.get(c) is None else str(r[c]) for c in RAW_COLUMNS} for r in rows]
    return pd.DataFrame(text, columns=list(RAW_COLUMNS), dtype=str)


def read_raw(path) -> pd.DataFrame:
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    for col in RAW_COLUMNS:  # raw files written before a column existed (e.g. ``estimator``) read as ''
        if col not in df.columns:
            df[col] = ""
    return df[list(RAW_COLUMNS)]


def write_csv(df: pd.DataFrame, path) -> None:
    Path(path).write_text(to_csv_text(df))


def to_csv_text(df: pd.DataFrame) -> str:
    return df.to_csv(index=False, lineterminator="\n")


def _int(v) -> int | None:
    return int(v) if v not in ("", None) else None


def _curve(row, robot: str, what: str = "eval_acc_json") -> tuple[list[int], list[float]]:
    epochs = json.loads(row["epochs_json"] or "[]")
    values = json.loads(row[what] or "{}").get(robot, [])
    return epochs[:len(values)], values


def final_accuracy(row) -> float:
    """The run's result: ``final_accuracy`` when collected (early stopping: its best epoch's), else the last epoch's."""
    value = row.get("final_accuracy", "")
    if isinstance(value, str) and value.strip():
        return float(value)
    if isinstance(value, float) and math.isfinite(value):
        return value
    _, acc = _curve(row, row["target"])
    return float(acc[-1]) if acc else math.nan


# ---------------------------------------------------------------- formatting
def _f(x, nd: int = 4) -> str:
    """Fixed-precision text for a float cell ('' for NaN/None), so CSVs compare exactly."""
    if x is None or not math.isfinite(float(x)):
        return ""
    text = f"{float(x):.{nd}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text  # no "-0.0000"


def mean_ci(values) -> tuple[float, float]:
    """Mean of the finite values and the half-width of its Student-t 95 % interval (NaN below two values)."""
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return math.nan, math.nan
    mean = float(np.mean(vals))
    if len(vals) < 2:
        return mean, math.nan
    from scipy.stats import t

    return mean, float(t.ppf(0.975, len(vals) - 1) * np.std(vals, ddof=1) / math.sqrt(len(vals)))


# ---------------------------------------------------------------- occurrences
OCC_COLUMNS = (
    "transfer_run_id", "baseline_run_id", "task_key", "n_src", "sources", "sl", "hl", "target", "datasize", "seed",
    "status", "reason", "n_thresholds", "n_speedup_pos", "n_both_reached", "n_transfer_only", "n_baseline_only",
    "n_neither", "sum_speedup", "mean_speedup", "accuracy_gain", "accuracy_pos", "baseline_c", "transfer_c",
    "fit_ok", "transfer_final", "baseline_final", "speedups_json",
)


def occurrences(raw: pd.DataFrame, spec: Mapping) -> pd.DataFrame:
    """One row per transfer task: its comparison with the matching baseline (module docstring)."""
    thresholds = [float(t) for t in spec["thresholds"]]
    base = {(r["target"], r["datasize"], r["seed"]): r for _, r in raw[raw["kind"] == "baseline"].iterrows()}
    out = []
    for _, t in raw[raw["kind"] == "transfer"].iterrows():
        b = base.get((t["target"], t["datasize"], t["seed"]))
        row = {c: "" for c in OCC_COLUMNS}
        row.update(transfer_run_id=t["run_id"], baseline_run_id="" if b is None else b["run_id"],
                   task_key=t["task_key"], n_src=t["n_src"], sources=t["sources"], sl=t["sl"], hl=t["hl"],
                   target=t["target"], datasize=t["datasize"], seed=t["seed"], n_thresholds=str(len(thresholds)))
        problems = []
        if t["status"] != "finished":
            problems.append(f"transfer {t['status'] or 'missing'}")
        if b is None or b["status"] != "finished":
            problems.append(f"baseline {'missing' if b is None else b['status'] or 'missing'}")
        if problems:
            row.update(status="failed", reason="; ".join(problems))
            out.append(row)
            continue
        be, ba = _curve(b, t["target"])
        te, ta = _curve(t, t["target"])
        g = transfer_gain(be, ba, te, ta, thresholds)
        pos = both = t_only = b_only = neither = 0
        speeds, total = [], 0.0
        for s in g.speedups:
            rb, rt = math.isfinite(s.baseline_epochs), math.isfinite(s.transfer_epochs)
            if rb and rt:
                both += 1
                pos += s.speedup > 0
                total += s.speedup
                speeds.append(round(s.speedup, 6))
            else:
                speeds.append(None)
                if rt:
                    t_only += 1
                    pos += 1
                elif rb:
                    b_only += 1
                else:
                    neither += 1
        gain = g.accuracy_gain
        row.update(status="ok", reason="" if g.ok else "fit failed: " + "; ".join(
                       f.reason for f in (g.baseline, g.transfer) if not f.ok),
                   n_speedup_pos=str(pos), n_both_reached=str(both), n_transfer_only=str(t_only),
                   n_baseline_only=str(b_only), n_neither=str(neither), sum_speedup=_f(total, 6),
                   mean_speedup=_f(total / both if both else math.nan, 6), accuracy_gain=_f(gain, 6),
                   accuracy_pos=str(int(math.isfinite(gain) and gain > 0)), baseline_c=_f(g.baseline.c, 6),
                   transfer_c=_f(g.transfer.c, 6), fit_ok=str(int(g.ok)), transfer_final=_f(final_accuracy(t), 6),
                   baseline_final=_f(final_accuracy(b), 6), speedups_json=json.dumps(speeds))
        out.append(row)
    return pd.DataFrame(out, columns=list(OCC_COLUMNS)).astype(str)


def _num(df: pd.DataFrame, col: str) -> np.ndarray:
    return pd.to_numeric(df[col].replace("", np.nan), errors="coerce").to_numpy(dtype=float)


def _cell(occ: pd.DataFrame, measure: str) -> tuple[dict, int, int]:
    """Per-seed values of one measure over the occurrences of a cell; (values, n_ok, n_failed)."""
    ok = occ[occ["status"] == "ok"]
    per_seed = {}
    for seed, g in ok.groupby("seed", sort=True):
        if measure in ("speedup", "speedup_transferability"):
            v = 100.0 * _num(g, "n_speedup_pos").sum() / _num(g, "n_thresholds").sum()
        elif measure in ("accuracy", "accuracy_transferability"):
            v = 100.0 * _num(g, "accuracy_pos").mean()
        elif measure == "avg_speedup":
            n = _num(g, "n_both_reached").sum()
            v = _num(g, "sum_speedup").sum() / n if n else math.nan
        elif measure == "avg_accuracy_gain":
            gains = _num(g, "accuracy_gain")
            gains = gains[np.isfinite(gains)]
            v = float(gains.mean()) if gains.size else math.nan
        else:
            raise ValueError(measure)
        per_seed[seed] = float(v)
    return per_seed, len(ok), int((occ["status"] != "ok").sum())


def _match(occ: pd.DataFrame, **eq) -> pd.DataFrame:
    mask = np.ones(len(occ), dtype=bool)
    for k, v in eq.items():
        mask &= (occ[k] == str(v)).to_numpy()
    return occ[mask]


# ---------------------------------------------------------------- Table II
T2_COLUMNS = ("measure", "sl", "hl", "n_src", "value", "ci95", "n_seeds", "n_occurrences", "n_failed", "paper")


def compute_table2(raw: pd.DataFrame, spec: Mapping, occ: pd.DataFrame | None = None) -> pd.DataFrame:
    """Transferability (%) per triplet at full data; numeric columns are floats."""
    occ = occurrences(raw, spec) if occ is None else occ
    full = _match(occ, datasize=spec["full_size"])
    rows = []
    for measure in T2_MEASURES:
        for sl in spec["sls"]:
            for hl in range(1, sl + 1):
                for n in spec["n_sources"]:
                    cell = _match(full, sl=sl, hl=hl, n_src=n)
                    per_seed, n_ok, n_failed = _cell(cell, measure)
                    mean, ci = mean_ci(list(per_seed.values()))
                    rows.append(dict(measure=measure, sl=sl, hl=hl, n_src=n, value=mean, ci95=ci,
                                     n_seeds=len(per_seed), n_occurrences=n_ok, n_failed=n_failed,
                                     paper=PAPER_TABLE2.get((measure, sl, hl, n), math.nan)))
    return pd.DataFrame(rows, columns=list(T2_COLUMNS))


def select_triplets(table2: pd.DataFrame) -> dict[int, tuple[int, int]]:
    """The best (SL, HL) per number of source robots (rule: ``sv_bench.grids`` docstring)."""
    out = {}
    for n, g in table2.groupby("n_src"):
        cells = {}
        for _, r in g.iterrows():
            cells.setdefault((int(r["sl"]), int(r["hl"])), {})[r["measure"]] = r["value"]
        ranked = sorted(((v["speedup"] + v["accuracy"], v["accuracy"], sl, hl)
                         for (sl, hl), v in cells.items()
                         if math.isfinite(v.get("speedup", math.nan)) and math.isfinite(v.get("accuracy", math.nan))),
                        key=lambda x: (-x[0], -x[1], x[2], x[3]))
        if ranked:
            out[int(n)] = (ranked[0][2], ranked[0][3])
    return out


def selection_frame(table2: pd.DataFrame, selection: Mapping[int, tuple[int, int]]) -> pd.DataFrame:
    rows = []
    for n, (sl, hl) in sorted(selection.items()):
        cell = table2[(table2["n_src"] == n) & (table2["sl"] == sl) & (table2["hl"] == hl)]
        v = {r["measure"]: r["value"] for _, r in cell.iterrows()}
        rows.append(dict(n_src=n, sl=sl, hl=hl, speedup=v.get("speedup"), accuracy=v.get("accuracy"),
                         score=v.get("speedup", math.nan) + v.get("accuracy", math.nan),
                         paper_sl=PAPER_SELECTION.get(n, (None, None))[0],
                         paper_hl=PAPER_SELECTION.get(n, (None, None))[1]))
    return pd.DataFrame(rows, columns=["n_src", "sl", "hl", "speedup", "accuracy", "score", "paper_sl", "paper_hl"],
                        dtype=object)


# ---------------------------------------------------------------- Table III
T3_COLUMNS = ("measure", "datasize", "n_src", "sl", "hl", "value", "ci95", "n_seeds", "n_occurrences", "n_failed",
              "paper_datasize", "paper")


def compute_table3(occ: pd.DataFrame, spec: Mapping, selection: Mapping[int, tuple[int, int]]) -> pd.DataFrame:
    rows = []
    for measure in T3_MEASURES:
        for size in sorted(spec["small_sizes"]):
            for n in spec["n_sources"]:
                if n not in selection:
                    continue
                sl, hl = selection[n]
                cell = _match(occ, datasize=size, n_src=n, sl=sl, hl=hl)
                per_seed, n_ok, n_failed = _cell(cell, measure)
                mean, ci = mean_ci(list(per_seed.values()))
                ps = paper_size(size, spec)
                rows.append(dict(measure=measure, datasize=size, n_src=n, sl=sl, hl=hl, value=mean, ci95=ci,
                                 n_seeds=len(per_seed), n_occurrences=n_ok, n_failed=n_failed, paper_datasize=ps,
                                 paper=PAPER_TABLE3.get((measure, ps, n), math.nan)))
    return pd.DataFrame(rows, columns=list(T3_COLUMNS))


# ---------------------------------------------------------------- Table IV
T4_COLUMNS = ("model", "n_src", "datasize", "sl", "hl", "value", "ci95", "n_seeds", "n_runs", "n_failed",
              "paper_datasize", "paper")


def _acc_cell(rows: pd.DataFrame) -> tuple[dict, int, int]:
    ok = rows[rows["status"] == "finished"]
    per_seed = {seed: float(np.mean([final_accuracy(r) for _, r in g.iterrows()]))
                for seed, g in ok.groupby("seed", sort=True)}
    return per_seed, len(ok), len(rows) - len(ok)


def compute_table4(raw: pd.DataFrame, spec: Mapping, selection: Mapping[int, tuple[int, int]]) -> pd.DataFrame:
    rows = []
    sizes = [*sorted(spec["small_sizes"]), spec["full_size"]]
    for size in sizes:
        ps = paper_size(size, spec)
        b = _match(raw, kind="baseline", datasize=size)
        per_seed, n_ok, n_failed = _acc_cell(b)
        mean, ci = mean_ci(list(per_seed.values()))
        rows.append(dict(model="baseline", n_src="", datasize=size, sl="", hl="", value=mean, ci95=ci,
                         n_seeds=len(per_seed), n_runs=n_ok, n_failed=n_failed, paper_datasize=ps,
                         paper=PAPER_TABLE4.get(("baseline", 0, ps), math.nan)))
        best = best_reference(raw, size)
        if best is not None:  # only where the grid ran references: older reports keep their Table IV
            per_seed, n_ok, n_failed = _reference_cell(raw, best, size)
            mean, ci = mean_ci(list(per_seed.values()))
            rows.append(dict(model=f"reference:{best}", n_src="", datasize=size, sl="", hl="", value=mean, ci95=ci,
                             n_seeds=len(per_seed), n_runs=n_ok, n_failed=n_failed, paper_datasize=ps,
                             paper=math.nan))
        for n in spec["n_sources"]:
            if n not in selection:
                continue
            sl, hl = selection[n]
            t = _match(raw, kind="transfer", datasize=size, n_src=n, sl=sl, hl=hl)
            per_seed, n_ok, n_failed = _acc_cell(t)
            mean, ci = mean_ci(list(per_seed.values()))
            rows.append(dict(model="transfer", n_src=n, datasize=size, sl=sl, hl=hl, value=mean, ci95=ci,
                             n_seeds=len(per_seed), n_runs=n_ok, n_failed=n_failed, paper_datasize=ps,
                             paper=PAPER_TABLE4.get(("transfer", n, ps), math.nan)))
    return pd.DataFrame(rows, columns=list(T4_COLUMNS))


# ---------------------------------------------------------------- claims
def _v(df: pd.DataFrame, **eq) -> float:
    sel = df
    for k, v in eq.items():
        sel = sel[sel[k].astype(str) == str(v)]
    return float(sel["value"].iloc[0]) if len(sel) else math.nan


def compute_claims(t2: pd.DataFrame, t3: pd.DataFrame, t4: pd.DataFrame, spec: Mapping,
                   selection: Mapping[int, tuple[int, int]]) -> pd.DataFrame:
    """Which of the paper's claims hold on these runs, with the numbers that decide it."""
    rows = []

    def add(cid, claim, paper, checks: list[tuple[str, float, float]], how: str, missing: str = ""):
        """checks: (label, ours_left, ours_right): the claim needs left > right for each.
        ``missing``: why the grid cannot test the claim at all (then ``checks`` is empty)."""
        usable = [(lab, a, b) for lab, a, b in checks if math.isfinite(a) and math.isfinite(b)]
        if not usable:
            verdict = "not testable"
            evidence = missing or "no finished runs for the cells this claim needs"
        else:
            n_ok = sum(a > b for _, a, b in usable)
            verdict = "held" if n_ok == len(usable) else ("partly held" if n_ok else "not held")
            evidence = "; ".join(f"{lab}: {a:.1f} {'>' if a > b else '<='} {b:.1f}" for lab, a, b in usable)
            if len(usable) < len(checks):
                evidence += f" ({len(checks) - len(usable)} comparison(s) without data)"
        rows.append(dict(id=cid, claim=claim, verdict=verdict, evidence=evidence, rule=how, paper=paper))

    small, nsrc = sorted(spec["small_sizes"]), list(spec["n_sources"])
    add("transfer_beats_baseline_small",
        "Transfer beats the baseline at small data sizes (Table IV)",
        "100: 77.6/78.8 vs 73.8; 1000: 89.7/89.7 vs 88.1",
        [(f"n={s}, {n} src", _v(t4, model="transfer", datasize=s, n_src=n), _v(t4, model="baseline", datasize=s))
         for s in small for n in nsrc if n in selection],
        "mean final accuracy of the selected-triplet transfers > baseline mean, for every reduced size and #src")
    hls = sorted(set(int(h) for h in t2["hl"]))

    def hl_score(h):
        cells = t2[(t2["hl"] == h)]
        vals = cells["value"].to_numpy(dtype=float)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if vals.size else math.nan

    checks = [] if 2 not in hls else [(f"HL{h} vs HL2", hl_score(h), hl_score(2)) for h in (1, 3) if h in hls]
    add("hl1_hl3_beat_hl2",
        "The 1st and 3rd HL transfer better than the 2nd (Table II)",
        "HL1 and HL3 columns above HL2 columns",
        checks,
        "mean Table II transferability (speedup and accuracy, all SL rows and #src) of the HL column > HL2's"
        + ("" if 3 in hls else "; this grid has no HL3 (SL <= 2), so only HL1 vs HL2 is compared"),
        "" if 2 in hls else "this grid has no SL >= 2, so no HL2 transfers")
    s0 = small[0] if small else None
    add("three_sources_beat_two_smallest",
        "Three source robots beat two at the smallest data size (Table III)",
        "accuracy gain at 100: 5.9 (3 src) vs 4.8 (2 src)",
        [(f"avg accuracy gain at n={s0}", _v(t3, measure="avg_accuracy_gain", datasize=s0, n_src=3),
          _v(t3, measure="avg_accuracy_gain", datasize=s0, n_src=2))] if s0 is not None and {2, 3} <= set(nsrc)
        else [],
        "average accuracy gain of 3-source transfers > 2-source at the smallest reduced size",
        "" if {2, 3} <= set(nsrc) else "this grid does not have both 2- and 3-source MT-Nets")
    add("transfer_beats_baseline_full",
        "Transfer with the full data beats the full-data baseline (Table IV)",
        "100k: 97.8/97.8 vs 92.7",
        [(f"n={spec['full_size']}, {n} src", _v(t4, model="transfer", datasize=spec["full_size"], n_src=n),
          _v(t4, model="baseline", datasize=spec["full_size"])) for n in nsrc if n in selection],
        "mean final accuracy of the selected-triplet full-data transfers > full-data baseline mean")
    sel_checks = [(f"{n} src picks SL{selection[n][0]} HL{selection[n][1]}",
                   float(selection[n] == (1, 1)), 0.5) for n in nsrc if n in selection]
    add("best_triplets_sl1_hl1",
        "The best triplets are [2 src, 1 SL, 1st HL] and [3 src, 1 SL, 1st HL] (Table II)",
        "selected by the paper",
        sel_checks if max(spec["sls"]) > 1 else [],
        "the selection rule picks SL 1, HL 1 for every #src (1 = yes); needs a grid with SL > 1",
        "" if max(spec["sls"]) > 1 else "this grid has only SL 1, so SL 1 HL 1 is the only candidate")
    for r in rows:
        if r["id"] == "best_triplets_sl1_hl1" and r["verdict"] != "not testable":
            r["evidence"] = "; ".join(f"{n} src: SL{sl} HL{hl}" for n, (sl, hl) in sorted(selection.items()))
    return pd.DataFrame(rows, columns=["id", "claim", "verdict", "evidence", "rule", "paper"])

# ---------------------------------------------------------------- references (sv.references)
REF_COLUMNS = ("estimator", "datasize", "value", "ci95", "n_seeds", "n_runs", "n_failed", "best", "baseline",
               "baseline_ci95")


def _reference_rows(raw: pd.DataFrame, estimator: str | None = None, size: int | None = None) -> pd.DataFrame:
    rows = raw[raw["kind"] == "reference"]
    if estimator is not None:
        rows = rows[rows["estimator"] == estimator]
    return rows if size is None else rows[rows["datasize"] == str(size)]


def _reference_cell(raw: pd.DataFrame, estimator: str, size: int) -> tuple[dict, int, int]:
    """Per seed, the mean over robots of one reference's accuracy at one size (as Table IV's baseline cell)."""
    return _acc_cell(_reference_rows(raw, estimator, size))


def best_reference(raw: pd.DataFrame, size: int) -> str | None:
    """The reference with the highest mean accuracy at ``size`` (over robots and seeds); None without any.
    Chosen on the eval split the tables report: the strongest opponent a learned model could face."""
    scores = {}
    for est in sorted(set(_reference_rows(raw, size=size)["estimator"])):
        ok = _reference_rows(raw, est, size)
        ok = ok[ok["status"] == "finished"]
        if len(ok):
            scores[est] = float(np.mean([final_accuracy(r) for _, r in ok.iterrows()]))
    return max(scores, key=lambda e: (scores[e], e)) if scores else None


def compute_references(raw: pd.DataFrame, spec: Mapping) -> pd.DataFrame:
    """Every reference estimator's accuracy per data size (mean over robots per seed, then over seeds)."""
    rows = []
    sizes = [*sorted(spec["small_sizes"]), spec["full_size"]]
    for size in sizes:
        best = best_reference(raw, size)
        b_mean, b_ci = mean_ci(list(_acc_cell(_match(raw, kind="baseline", datasize=size))[0].values()))
        for est in sorted(set(_reference_rows(raw, size=size)["estimator"])):
            per_seed, n_ok, n_failed = _reference_cell(raw, est, size)
            mean, ci = mean_ci(list(per_seed.values()))
            rows.append(dict(estimator=est, datasize=size, value=mean, ci95=ci, n_seeds=len(per_seed), n_runs=n_ok,
                             n_failed=n_failed, best=int(est == best), baseline=b_mean, baseline_ci95=b_ci))
    return pd.DataFrame(rows, columns=list(REF_COLUMNS))


# ---------------------------------------------------------------- claims with a test (sv_bench.significance)
TESTED_COLUMNS = ("id", "claim", "datasize", "n_src", "opponent", "verdict", "mean_diff", "ci_low", "ci_high",
                  "p_value", "n_pairs", "test", "pairs")


def _by_seed_target(rows: pd.DataFrame) -> dict[tuple[str, str], float]:
    """{(seed, target): final accuracy} of finished runs; several runs of one pair (transfers from several
    source sets) are averaged first, so every (seed, target) is one unit of the paired test."""
    acc: dict[tuple[str, str], list[float]] = {}
    for _, r in rows[rows["status"] == "finished"].iterrows():
        acc.setdefault((r["seed"], r["target"]), []).append(final_accuracy(r))
    return {k: float(np.mean(v)) for k, v in acc.items()}


def compute_tested_claims(raw: pd.DataFrame, spec: Mapping, selection: Mapping[int, tuple[int, int]]) -> pd.DataFrame:
    """Transfer vs baseline, and each of them vs the best reference, at every data size: a verdict from
    the paired test over (seed, target), with the 95 % CI of the mean difference in accuracy points."""
    from .significance import paired_verdict

    rows = []

    def add(cid, claim, size, n_src, opponent, ours, theirs):
        keys = sorted(set(ours) & set(theirs))
        v = paired_verdict([ours[k] - theirs[k] for k in keys])
        rows.append(dict(id=cid, claim=claim, datasize=size, n_src=n_src, opponent=opponent, **{
            k: val for k, val in v.row().items() if k != "n_pairs"}, n_pairs=v.n, pairs="(seed, target)"))

    for size in [*sorted(spec["small_sizes"]), spec["full_size"]]:
        base = _by_seed_target(_match(raw, kind="baseline", datasize=size))
        best = best_reference(raw, size)
        ref = _by_seed_target(_reference_rows(raw, best, size)) if best else {}
        if best:
            add("baseline_beats_best_reference", f"The baseline beats the best reference at n = {size}", size, "",
                f"reference:{best}", base, ref)
        for n in spec["n_sources"]:
            if n not in selection:
                continue
            sl, hl = selection[n]
            trf = _by_seed_target(_match(raw, kind="transfer", datasize=size, n_src=n, sl=sl, hl=hl))
            add("transfer_beats_baseline", f"Transfer ({n} src, SL{sl} HL{hl}) beats the baseline at n = {size}",
                size, n, "baseline", trf, base)
            if best:
                add("transfer_beats_best_reference",
                    f"Transfer ({n} src, SL{sl} HL{hl}) beats the best reference at n = {size}", size, n,
                    f"reference:{best}", trf, ref)
    return pd.DataFrame(rows, columns=list(TESTED_COLUMNS))


# ---------------------------------------------------------------- all together
def compute_all(raw: pd.DataFrame, spec: Mapping) -> dict[str, pd.DataFrame]:
    """Every table, numeric (floats); ``format_tables`` turns them into the CSV text form."""
    occ = occurrences(raw, spec)
    t2 = compute_table2(raw, spec, occ)
    selection = select_triplets(t2)
    t3 = compute_table3(occ, spec, selection)
    t4 = compute_table4(raw, spec, selection)
    return {"table2": t2, "table3": t3, "table4": t4, "occurrences": occ,
            "selection": selection_frame(t2, selection), "claims": compute_claims(t2, t3, t4, spec, selection),
            "references": compute_references(raw, spec),
            "claims_tested": compute_tested_claims(raw, spec, selection), "_selection": selection}


def format_table(df: pd.DataFrame) -> pd.DataFrame:
    """Floats to fixed 4-decimal text, ints as ints, '' for missing: the exact CSV form."""
    out = df.copy()
    for col in out.columns:
        out[col] = [_cell_text(v) for v in out[col]]
    return out.astype(str)


def _cell_text(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return _f(float(v))
    return str(v)


def recompute(report_dir) -> dict[str, str]:
    """CSV text of every table of a report, recomputed from its raw_runs.csv and spec.json alone."""
    report_dir = Path(report_dir)
    spec = json.loads((report_dir / SPEC_FILE).read_text())
    tables = compute_all(read_raw(report_dir / RAW_FILE), spec)
    return {TABLE_FILES[name]: to_csv_text(format_table(df)) for name, df in tables.items() if name in TABLE_FILES}
