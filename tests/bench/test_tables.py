"""sv.tables on hand-made raw tables: occurrence rules, Tables II-IV, CIs, selection, claims."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import t as student_t

from sv.gains import curve
from sv_bench.tables import PAPER_TABLE2, _f, compute_all, compute_table2, format_table, occurrences, raw_frame, read_raw, select_triplets, to_csv_text

EPOCHS = list(range(1, 41))
SPEC = {"grid": "unit", "robots": ["baxter", "kuka", "sawyer", "wam"], "full_size": 1000, "small_sizes": [10, 100],
        "sls": [1, 2], "n_sources": [2, 3], "thresholds": [float(t) for t in range(80, 101)], "epochs": 40, "seeds": 1,
        "data": {"n_train": 1000, "n_eval": 100, "h": 0.05, "seed": 0}}


def acc(a, b, c):
    return [float(v) for v in curve(EPOCHS, a, b, c)]


def row(kind, target="", datasize=1000, seed=0, sources="", sl="", hl="", status="finished", curve_=None, **kw):
    n_src = len(sources.split("+")) if sources else ""
    r = {"run_id": kw.pop("run_id", f"{kind}-{sources}-{target}-{datasize}-{seed}-{sl}{hl}"),
         "task_key": f"{kind}/{sources}/{sl}/{hl}/{target}/{datasize}/{seed}", "kind": kind, "sources": sources,
         "n_src": n_src, "target": target, "sl": sl, "hl": hl, "datasize": datasize, "seed": seed, "epochs": 40,
         "stage": 1, "status": status}
    if curve_ is not None:
        r.update(epochs_json=json.dumps(EPOCHS), eval_acc_json=json.dumps({target: curve_}),
                 eval_loss_json=json.dumps({target: [1.0] * len(EPOCHS)}), final_accuracy=repr(curve_[-1]))
    r.update(kw)
    return r


BASE = acc(-40, 0.1, 90)  # reaches 80..89, never 90+


def test_occurrence_counts_thresholds_as_documented():
    fast = acc(-40, 0.3, 95)  # faster, reaches 80..94
    slow = acc(-40, 0.05, 85)  # slower, reaches only 80..84
    raw = raw_frame([row("baseline", "kuka", curve_=BASE),
                     row("transfer", "kuka", sources="sawyer+wam", sl=1, hl=1, curve_=fast),
                     row("transfer", "kuka", sources="baxter+wam", sl=1, hl=1, curve_=slow)])
    occ = occurrences(raw, SPEC).set_index("sources")
    f = occ.loc["sawyer+wam"]
    # 80..89: both reach, transfer faster (10 positive); 90..94: only the transfer (5 positive); 95..100: neither.
    assert (f["n_both_reached"], f["n_transfer_only"], f["n_neither"], f["n_speedup_pos"]) == ("10", "5", "6", "15")
    assert float(f["accuracy_gain"]) == pytest.approx(5.0, abs=0.01) and f["accuracy_pos"] == "1"
    s = occ.loc["baxter+wam"]
    # 80..84 both, transfer slower; 85..89 only the baseline; 90..100 neither: nothing positive.
    assert (s["n_both_reached"], s["n_baseline_only"], s["n_neither"], s["n_speedup_pos"]) == ("5", "5", "11", "0")
    assert s["accuracy_pos"] == "0"
    speeds = json.loads(f["speedups_json"])
    assert all(v is not None and v > 0 for v in speeds[:10]) and all(v is None for v in speeds[10:])


def test_failed_runs_are_counted_never_averaged():
    good = acc(-40, 0.3, 95)
    garbage = [1e6] * len(EPOCHS)  # would dominate any mean
    raw = raw_frame([row("baseline", "kuka", curve_=BASE), row("baseline", "baxter", curve_=BASE),
                     row("transfer", "kuka", sources="sawyer+wam", sl=1, hl=1, curve_=good),
                     row("transfer", "baxter", sources="sawyer+wam", sl=1, hl=1, curve_=garbage, status="failed"),
                     row("transfer", "sawyer", sources="baxter+wam", sl=1, hl=1, curve_=good)])  # no baseline
    t2 = compute_table2(raw, SPEC)
    cell = t2[(t2["measure"] == "speedup") & (t2["sl"] == 1) & (t2["hl"] == 1) & (t2["n_src"] == 2)].iloc[0]
    assert (cell["n_occurrences"], cell["n_failed"]) == (1, 2)
    assert cell["value"] == pytest.approx(100 * 15 / 21)
    occ = occurrences(raw, SPEC).set_index("target")
    assert occ.loc["baxter", "reason"] == "transfer failed" and occ.loc["sawyer", "reason"] == "baseline missing"
    tables = compute_all(raw, SPEC)
    t4 = tables["table4"]
    tr = t4[(t4["model"] == "transfer") & (t4["datasize"] == 1000) & (t4["n_src"] == 2)].iloc[0]
    assert (tr["n_runs"], tr["n_failed"]) == (2, 1)
    assert tr["value"] == pytest.approx(good[-1])


def test_seeds_give_mean_and_student_t_interval():
    rows = []
    finals = []
    for seed, c in enumerate((85.0, 87.0, 92.0)):
        b = acc(-40, 0.1, c)
        finals.append(b[-1])
        rows.append(row("baseline", "kuka", seed=seed, curve_=b))
    t4 = compute_all(raw_frame(rows), {**SPEC, "seeds": 3})["table4"]
    cell = t4[(t4["model"] == "baseline") & (t4["datasize"] == 1000)].iloc[0]
    assert cell["n_seeds"] == 3 and cell["value"] == pytest.approx(np.mean(finals))
    half = student_t.ppf(0.975, 2) * np.std(finals, ddof=1) / math.sqrt(3)
    assert cell["ci95"] == pytest.approx(half)
    one = compute_all(raw_frame(rows[:1]), SPEC)["table4"]
    assert math.isnan(one[(one["model"] == "baseline") & (one["datasize"] == 1000)].iloc[0]["ci95"])


def _t2(values: dict) -> pd.DataFrame:
    rows = [dict(measure=m, sl=sl, hl=hl, n_src=n, value=v) for (m, sl, hl, n), v in values.items()]
    return pd.DataFrame(rows)


def test_selection_rule_reproduces_the_papers_pick():
    assert select_triplets(_t2(PAPER_TABLE2)) == {2: (1, 1), 3: (1, 1)}


def test_selection_tie_breaks_and_skips_empty_cells():
    t2 = _t2({("speedup", 1, 1, 2): 50, ("accuracy", 1, 1, 2): 50,  # score 100, acc 50
              ("speedup", 2, 1, 2): 40, ("accuracy", 2, 1, 2): 60,  # score 100, acc 60: wins the tie
              ("speedup", 2, 2, 2): 90, ("accuracy", 2, 2, 2): math.nan,  # no occurrences: not eligible
              ("speedup", 1, 1, 3): 30, ("accuracy", 1, 1, 3): 30,
              ("speedup", 2, 1, 3): 30, ("accuracy", 2, 1, 3): 30})  # full tie: fewer SL wins
    assert select_triplets(t2) == {2: (2, 1), 3: (1, 1)}


def _grid_rows(transfer_c: float, small_c: float, seed: int = 0, hl2_c: float = 86.0) -> list[dict]:
    """A 4-robot grid's worth of rows: every triplet of SPEC at full size and the reduced sizes."""
    from itertools import combinations

    robots = SPEC["robots"]
    rows = []
    for size in (10, 100, 1000):
        for r in robots:
            rows.append(row("baseline", r, datasize=size, seed=seed, curve_=acc(-40, 0.1, 88 if size == 1000 else 70)))
    for n in (2, 3):
        for src in combinations(robots, n):
            for sl in (1, 2):
                for hl in range(1, sl + 1):
                    for tgt in robots:
                        if tgt in src:
                            continue
                        c = transfer_c if hl == 1 else hl2_c
                        rows.append(row("transfer", tgt, datasize=1000, seed=seed, sources="+".join(src), sl=sl, hl=hl,
                                        curve_=acc(-40, 0.2, c)))
                        if (sl, hl) == (1, 1):
                            for size in (10, 100):
                                rows.append(row("transfer", tgt, datasize=size, seed=seed, sources="+".join(src), sl=1,
                                                hl=1, curve_=acc(-40, 0.2, small_c + (n - 2))))
    return rows


def test_claims_are_computed_from_the_tables():
    tables = compute_all(raw_frame(_grid_rows(transfer_c=93.0, small_c=75.0)), SPEC)
    assert tables["_selection"] == {2: (1, 1), 3: (1, 1)}
    claims = tables["claims"].set_index("id")["verdict"].to_dict()
    assert claims == {"transfer_beats_baseline_small": "held", "hl1_hl3_beat_hl2": "held",
                      "three_sources_beat_two_smallest": "held", "transfer_beats_baseline_full": "held",
                      "best_triplets_sl1_hl1": "held"}
    t3 = tables["table3"]
    gain = t3[(t3["measure"] == "avg_accuracy_gain") & (t3["datasize"] == 10) & (t3["n_src"] == 3)].iloc[0]
    assert gain["value"] == pytest.approx(6.0, abs=0.05) and gain["paper"] == 5.9
    # Transfers worse than the baselines everywhere: the claims flip.
    bad = compute_all(raw_frame(_grid_rows(transfer_c=87.0, small_c=60.0, hl2_c=84.0)), SPEC)
    assert bad["_selection"] == {2: (1, 1), 3: (1, 1)}
    bad = bad["claims"].set_index("id")
    assert bad.loc["transfer_beats_baseline_small", "verdict"] == "not held"
    assert bad.loc["transfer_beats_baseline_full", "verdict"] == "not held"


def test_csv_text_round_trips_exactly(tmp_path):
    raw = raw_frame(_grid_rows(transfer_c=93.0, small_c=75.0))
    path = tmp_path / "raw.csv"
    path.write_text(to_csv_text(raw))
    again = read_raw(path)
    pd.testing.assert_frame_equal(raw, again)
    a, b = compute_all(raw, SPEC), compute_all(again, SPEC)
    for name in ("table2", "table3", "table4", "occurrences", "claims", "selection"):
        assert to_csv_text(format_table(a[name])) == to_csv_text(format_table(b[name]))


def test_fixed_precision_text():
    assert (_f(-0.0), _f(-1e-9), _f(-0.5), _f(2.0), _f(math.nan), _f(None)) == ("0.0000", "0.0000", "-0.5000",
                                                                                  "2.0000", "", "")
