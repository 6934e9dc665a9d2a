"""Paper vs modern protocol (sv_bench.reports.protocols) on two hand-written report folders with known accuracies."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import t as student_t
from sv_bench.cli import main
from sv_bench.reports.protocols import CLAIMS_FILE, PROTOCOLS_FILE, Side, compare, compare_claims, compare_frame
from sv_bench.significance import FAILS, HOLDS, NOT_SIGNIFICANT, TEST_NAME
from sv_bench.tables import RAW_FILE, SPEC_FILE, compute_tested_claims, format_table, raw_frame, read_raw, \
    to_csv_text, write_csv

from sv.errors import ConfigError

ROBOTS = ("kuka", "sawyer", "wam")
SMALL, SEEDS, EPOCHS = 10, (0, 1, 2), 8
FULL = {"paper": 50, "modern": 40}
HASH = "ab" * 32


def paper_baseline(seed: int, t: int) -> float:
    return 60.0 + seed + t


def noise(seed: int, t: int) -> float:
    return 0.5 if (seed + t) % 2 else -0.5


def _curve(final: float) -> list[float]:
    return [final - 30.0 * math.exp(-0.7 * e) for e in range(1, EPOCHS + 1)]


def _row(kind: str, protocol: str, target: str, size: int, seed: int, acc: float, **kw) -> dict:
    row = dict(run_id=f"{kind}-{protocol}-{target}-{size}-{seed}-{kw.get('estimator', kw.get('sources', ''))}",
               task_key=f"{kind}/tgt={target}/n={size}/seed={seed}/{kw.get('estimator', kw.get('sources', ''))}",
               kind=kind, target=target, datasize=size, seed=seed, status="finished", dataset_hash=HASH,
               final_accuracy=f"{acc:.6f}", protocol=protocol if kind != "reference" else "", precision="fp32")
    if kind != "reference":
        row.update(epochs=EPOCHS, epochs_json=json.dumps(list(range(1, EPOCHS + 1))),
                   eval_acc_json=json.dumps({target: _curve(acc)}))
    row.update(kw)
    return row


def write_report(folder, protocol: str, *, baseline_shift: float = 10.0, old_format: bool = False,
                 spec_changes: dict | None = None, dataset_hash: str = HASH):
    """A report folder: baselines, 2-source SL1 HL1 transfers (stage 1 at full, stage 2 at SMALL) and two
    references. Paper baseline 60 + seed + target index (+ 5 at full); the modern one ``baseline_shift`` above
    it (+-0.5); transfers 5 above the paper baseline in both protocols; references 20 and 25 below it."""
    full = FULL[protocol]
    rows = [dict(run_id=f"data-{protocol}", task_key="data/x", kind="data", datasize=FULL["paper"],
                 status="finished", dataset_hash=dataset_hash)]
    for seed in SEEDS:
        for t, target in enumerate(ROBOTS):
            sources = "+".join(r for r in ROBOTS if r != target)
            for size, bump in ((SMALL, 0.0), (full, 5.0)):
                pb = paper_baseline(seed, t) + bump
                base = pb if protocol == "paper" else pb + baseline_shift + noise(seed, t)
                rows.append(_row("baseline", protocol, target, size, seed, base))
                rows.append(_row("transfer", protocol, target, size, seed, pb + 5.0, sources=sources, n_src=2,
                                 sl=1, hl=1, stage=1 if size == full else 2))
                for est, minus in (("ridge", 20.0), ("knn", 25.0)):
                    rows.append(_row("reference", protocol, target, size, seed, pb - minus, estimator=est))
    for row in rows:
        row["dataset_hash"] = dataset_hash
    raw = raw_frame(rows)
    spec = {"grid": "toy" if protocol == "paper" else "toy-modern", "robots": sorted(ROBOTS), "full_size": full,
            "small_sizes": [SMALL], "sls": [1], "n_sources": [2], "thresholds": [float(x) for x in range(30, 51)],
            "epochs": EPOCHS, "seeds": len(SEEDS), "steps_per_epoch": 10, "protocol": protocol, "precision": "fp32",
            "data": {"n_train": 50, "n_eval": 20, "h": 0.05, "seed": 0}}
    if old_format:  # a report written before the protocol columns and key existed
        raw = raw.drop(columns=["protocol", "precision"])
        del spec["protocol"], spec["precision"]
    spec.update(spec_changes or {})
    folder.mkdir(parents=True, exist_ok=True)
    write_csv(raw, folder / RAW_FILE)
    (folder / SPEC_FILE).write_text(json.dumps(spec, indent=1))
    return folder


@pytest.fixture
def reports(tmp_path):
    return write_report(tmp_path / "paper", "paper", old_format=True), write_report(tmp_path / "modern", "modern")


def _mean_ci(per_seed: list[float]) -> tuple[float, float]:
    return float(np.mean(per_seed)), float(student_t.ppf(0.975, len(per_seed) - 1) * np.std(per_seed, ddof=1)
                                           / math.sqrt(len(per_seed)))


def _csv(path) -> pd.DataFrame:
    return pd.read_csv(path, dtype=str, keep_default_na=False)


def _one(df, **eq) -> pd.Series:
    for k, v in eq.items():
        df = df[df[k] == str(v)]
    assert len(df) == 1, (eq, df)
    return df.iloc[0]


def test_values_rows_and_sizes(reports, tmp_path):
    out = compare(*reports, tmp_path / "out")
    df = _csv(out / PROTOCOLS_FILE)
    assert [(r["model"], r["n_src"], r["size"]) for _, r in df.iterrows()] == [
        ("baseline", "", "10"), ("baseline", "", "full"), ("transfer", "2", "10"), ("transfer", "2", "full"),
        ("best reference", "", "10"), ("best reference", "", "full")]
    for size, label, bump in ((SMALL, "10", 0.0), (FULL["modern"], "full", 5.0)):
        paper = [np.mean([paper_baseline(s, t) + bump for t in range(3)]) for s in SEEDS]
        modern = [np.mean([paper_baseline(s, t) + bump + 10 + noise(s, t) for t in range(3)]) for s in SEEDS]
        r = _one(df, model="baseline", size=label)
        assert (float(r["paper_mean"]), float(r["paper_ci95"])) == pytest.approx(_mean_ci(paper), abs=1e-4)
        assert (float(r["modern_mean"]), float(r["modern_ci95"])) == pytest.approx(_mean_ci(modern), abs=1e-4)
        assert float(r["modern_minus_paper"]) == pytest.approx(np.mean(modern) - np.mean(paper), abs=1e-4)
        assert r["paper_n_seeds"] == r["modern_n_seeds"] == "3"
        tr = _one(df, model="transfer", size=label)
        assert tr["paper_detail"] == tr["modern_detail"] == "SL1 HL1"
        assert float(tr["paper_mean"]) == float(tr["modern_mean"]) == pytest.approx(np.mean(paper) + 5, abs=1e-4)
        ref = _one(df, model="best reference", size=label)
        assert ref["paper_detail"] == ref["modern_detail"] == "ridge"
        assert float(ref["modern_mean"]) == pytest.approx(np.mean(paper) - 20, abs=1e-4)
    full = _one(df, model="baseline", size="full")
    assert (full["paper_datasize"], full["modern_datasize"]) == ("50", "40")  # each spec's own full size
    assert (_one(df, model="baseline", size="10")["paper_datasize"], _one(df, model="baseline", size="10")
            ["modern_datasize"]) == ("10", "10")


def test_verdicts(reports, tmp_path):
    claims = _csv(compare(*reports, tmp_path / "out") / CLAIMS_FILE)
    for label in ("10", "full"):
        b = _one(claims, id="modern_baseline_beats_paper_baseline", size=label)
        assert b["verdict"] == HOLDS and float(b["mean_diff"]) == pytest.approx(10 - 1 / 18, abs=1e-4)
        assert b["n_pairs"] == "9" and b["test"] == TEST_NAME and b["pairs"] == "(seed, target)"
        tr = _one(claims, id="modern_transfer_beats_paper_transfer", size=label)
        assert tr["verdict"] == NOT_SIGNIFICANT and float(tr["mean_diff"]) == 0.0 and tr["n_src"] == "2"
        assert _one(claims, id="modern_transfer_beats_modern_baseline", size=label)["verdict"] == FAILS
        ref = _one(claims, id="modern_baseline_beats_modern_best_reference", size=label)
        assert ref["verdict"] == HOLDS and ref["opponent"] == "modern reference:ridge"
    full = _one(claims, id="modern_baseline_beats_paper_baseline", size="full")
    assert (full["paper_datasize"], full["modern_datasize"]) == ("50", "40")
    assert "(n = 40 vs 50)" in full["claim"]


def test_equal_baselines_are_not_significant(tmp_path):
    paper = write_report(tmp_path / "p", "paper")
    modern = write_report(tmp_path / "m", "modern", baseline_shift=0.0)
    claims = _csv(compare(paper, modern, tmp_path / "out") / CLAIMS_FILE)
    b = claims[claims["id"] == "modern_baseline_beats_paper_baseline"]
    assert list(b["verdict"]) == [NOT_SIGNIFICANT, NOT_SIGNIFICANT]
    assert all(abs(float(x)) < 0.2 for x in b["mean_diff"])


def test_within_modern_claims_are_the_modern_reports_own(reports):
    modern = Side.of(read_raw(reports[1] / RAW_FILE), json.loads((reports[1] / SPEC_FILE).read_text()))
    paper = Side.of(read_raw(reports[0] / RAW_FILE), json.loads((reports[0] / SPEC_FILE).read_text()))
    ours = compare_claims(paper, modern)
    own = compute_tested_claims(modern.raw, modern.spec, modern.selection)
    for cid, mine in (("transfer_beats_baseline", "modern_transfer_beats_modern_baseline"),
                      ("baseline_beats_best_reference", "modern_baseline_beats_modern_best_reference")):
        a, b = ours[ours["id"] == mine], own[own["id"] == cid]
        assert list(a["mean_diff"]) == list(b["mean_diff"]) and list(a["verdict"]) == list(b["verdict"])


def test_recompute_from_the_raw_files_is_identical(reports, tmp_path):
    out = compare(*reports, tmp_path / "out")
    first = {p.name: p.read_bytes() for p in sorted(out.iterdir())}
    assert set(first) == {PROTOCOLS_FILE, CLAIMS_FILE, "README.md"}
    compare(*reports, out)  # again, over the same folder
    assert {p.name: p.read_bytes() for p in sorted(out.iterdir())} == first
    # ... and the pure functions on frames read back from the raw files give the same CSV text
    sides = [Side.of(read_raw(f / RAW_FILE), json.loads((f / SPEC_FILE).read_text())) for f in reports]
    assert to_csv_text(format_table(compare_frame(*sides))).encode() == first[PROTOCOLS_FILE]
    assert to_csv_text(format_table(compare_claims(*sides))).encode() == first[CLAIMS_FILE]


def test_readme_names_the_test_the_files_and_their_hashes(reports, tmp_path):
    text = (compare(*reports, tmp_path / "out") / "README.md").read_text()
    assert TEST_NAME in text and "computed, not typed" in text
    for folder in reports:
        assert str(folder / RAW_FILE) in text
        assert hashlib.sha256((folder / RAW_FILE).read_bytes()).hexdigest()[:16] in text
    assert "| model | n | triplet / estimator | paper | modern | modern - paper (pp) |" in text
    assert "| claim | verdict | mean diff (pp) | 95 % CI | p | pairs |" in text
    assert "full (50 / 40)" in text


@pytest.mark.parametrize("case,match", [
    ("no_raw", r"paper/raw_runs\.csv: no such file"),
    ("no_spec", r"modern/spec\.json: no such file"),
    ("swapped", r"paper/spec\.json: a report of the modern protocol"),
    ("other_grid", r"are not reports of one grid and dataset: small_sizes is \[10\] vs \[20\]"),
    ("other_name", r"are not reports of one grid and dataset: grid is 'toy' vs 'other'"),
    ("other_data", r"raw_runs\.csv .*are runs on different datasets"),
])
def test_bad_input_is_one_line_naming_the_file(tmp_path, case, match):
    paper = write_report(tmp_path / "paper", "modern" if case == "swapped" else "paper")
    changes = {"small_sizes": [20]} if case == "other_grid" else {"grid": "other-modern"} if case == "other_name" \
        else {}
    modern = write_report(tmp_path / "modern", "modern", spec_changes=changes,
                          dataset_hash="cd" * 32 if case == "other_data" else HASH)
    if case == "no_raw":
        (paper / RAW_FILE).unlink()
    if case == "no_spec":
        (modern / SPEC_FILE).unlink()
    with pytest.raises(ConfigError, match=match) as err:
        compare(paper, modern, tmp_path / "out")
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_cli(reports, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["compare-protocols", str(reports[0]), str(reports[1]), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out / "README.md")
    assert main(["compare-protocols", str(reports[1]), str(reports[0]), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sv-bench: error: ") and "spec.json" in err[0]
    assert not (tmp_path / "x").exists()
