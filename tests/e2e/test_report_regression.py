"""Regression on reproduced table values (design card: "pytest regression on reproduced table values").

(a) Every committed report under reports/*/ is recomputed from its own raw_runs.csv and
    spec.json (no MLflow) and must equal its committed table CSVs exactly; occurrences.csv (the
    curve fits) and Tables II-III (speedups from them) to FIT_TOL, since another machine's CPU and
    numpy/scipy moves ill-conditioned fits (reports/full was written on the GPU machine).
(b) The ``tiny`` grid runs end to end on the CPU with fixed seeds (data generation,
    training, MLflow, report; the run is the session's shared ``tiny_store`` of
    tests/conftest.py) and its values must match tests/data/expected_tiny.json
    within the tolerances stored there. On the machine that wrote the file they match
    exactly; the tolerances absorb floating-point differences of other CPUs/BLAS builds.
    The test also retrains one transfer in this process and checks that its curve is
    bit-identical to the one the worker logged (same seed -> identical numbers).

Regenerate the expected values (after an intended change of numbers)::

    SV_BENCH_UPDATE_EXPECTED=1 pytest tests/e2e/test_report_regression.py -k end_to_end

and commit tests/data/expected_tiny.json with the change that explains it.
"""

import json
import math
import os
import re
import time
from pathlib import Path

import pytest
import torch

from sv_bench.grids import get
from sv_bench.reports.grid import build_report
from sv_bench.tables import RAW_FILE, SPEC_FILE, TABLE_FILES, read_raw, recompute
from sv.runs import load_mt_net
from sv.tracking import Tracker

ROOT = Path(__file__).resolve().parents[2]
EXPECTED = Path(__file__).resolve().parents[1] / "data" / "expected_tiny.json"
UPDATE = os.environ.get("SV_BENCH_UPDATE_EXPECTED") == "1"
TOLERANCES = {"accuracy": 1.0, "transferability": 10.0, "gain": 2.0}  # absolute: pp, pp, epochs or pp
# Batch-1 runs (the tiny grid's n = 10) are chaotic: a 1e-7 change of a weight moves their final accuracy by
# points, and CPUs/BLAS builds differ by more (measured on two CPUs: table4 baseline/n=10 28.1 vs 36.2 %, one
# transfer's final accuracy 65.5 vs 47.7 %). A single such run is only checked for being a finite accuracy
# (<= 100); the table cells over them (Tables III and IV at those sizes, means over robots) within CHAOTIC_TOL
# of the pin: a broken pipeline is caught, rounding is not flagged.
CHAOTIC_TOL = 15.0
REPORTS = sorted(p.parent for p in ROOT.glob("reports/*/" + RAW_FILE))


# occurrences.csv holds the curve fits (scipy least squares): another numpy/scipy build (the GPU machine's)
# moves them in the 6th decimal. They must agree to FIT_TOL; every other table must be byte-identical.
# Fits differ across CPUs and numpy/scipy builds, most where a threshold lies near a curve's asymptote: the
# epoch at which the fit crosses it then moves a lot (measured on one CPU: an occurrence's sum_speedup 1.83468
# written, 1.76524 recomputed; smoke table3 avg_speedup 0.1576 written, 0.1573). Per occurrence the values agree
# to FIT_TOL, Tables II and III (means over occurrences) to TABLE_FIT_TOL; every other table exactly.
FIT_TOL = 5e-2
TABLE_FIT_TOL = 5e-3
FIT_DERIVED_TOL = {"table2.csv": TABLE_FIT_TOL, "table3.csv": TABLE_FIT_TOL}
_FLOAT = re.compile(r"-?\d+\.\d+(?:e[-+]?\d+)?")


def assert_recomputed(name: str, committed: str, recomputed: str, where: str) -> None:
    """A committed table CSV equals its recomputation: exactly, or within the fit tolerance of its kind."""
    tol = FIT_TOL if name == TABLE_FILES["occurrences"] else FIT_DERIVED_TOL.get(name)
    if tol is None:
        assert committed == recomputed, f"{where}/{name} differs from its recomputation"
    else:
        why = _same_up_to_fits(committed, recomputed, tol)
        assert why is None, f"{where}/{name}: {why}"


def _same_up_to_fits(committed: str, recomputed: str, tol: float = FIT_TOL) -> str | None:
    """None when the two CSV texts differ only in float values by <= tol (relative or absolute)."""
    a_lines, b_lines = committed.splitlines(), recomputed.splitlines()
    if len(a_lines) != len(b_lines):
        return f"{len(a_lines)} lines vs {len(b_lines)} recomputed"
    for i, (a, b) in enumerate(zip(a_lines, b_lines), start=1):
        if _FLOAT.sub("#", a) != _FLOAT.sub("#", b):
            return f"line {i} differs beyond float values"
        for x, y in zip(map(float, _FLOAT.findall(a)), map(float, _FLOAT.findall(b))):
            if abs(x - y) > tol * max(1.0, abs(x), abs(y)):
                return f"line {i}: {x} vs {y} recomputed"
    return None


@pytest.mark.parametrize("folder", REPORTS, ids=[p.name for p in REPORTS])
def test_committed_report_tables_recompute_exactly(folder):
    recomputed = recompute(folder)
    assert set(recomputed) == set(TABLE_FILES.values())
    for name, text in recomputed.items():
        assert_recomputed(name, (folder / name).read_text(), text, folder.name)
    for fig in ("fig1_learning_curves.png", "fig3_accuracy_fit.png", "fig4_speedup_gain.png", "README.md"):
        assert (folder / fig).is_file()


COMPARISONS = sorted(p.parent for p in ROOT.glob("reports/*/protocols.csv"))
_WRITTEN_BY = re.compile(r"sv-bench compare-protocols (\S+) (\S+) --out (\S+)`")


@pytest.mark.parametrize("folder", COMPARISONS, ids=[p.name for p in COMPARISONS])
def test_committed_protocol_comparisons_recompute_from_their_reports(folder):
    """reports/protocols* (`sv-bench compare-protocols`): the two CSVs equal a recomputation from the two report
    folders its README names, whose raw_runs.csv still has the hash it cites (a re-run report invalidates it)."""
    import hashlib

    from sv_bench.reports.protocols import CLAIMS_FILE, PROTOCOLS_FILE, Side, compare_claims, compare_frame
    from sv_bench.tables import format_table, to_csv_text

    readme = (folder / "README.md").read_text()
    paper_dir, modern_dir, out = _WRITTEN_BY.search(readme).groups()
    assert ROOT / out == folder
    sides = []
    for name in (paper_dir, modern_dir):
        raw_file = ROOT / name / RAW_FILE
        assert f"sha256 `{hashlib.sha256(raw_file.read_bytes()).hexdigest()[:16]}`" in readme, f"{name} changed"
        sides.append(Side.of(read_raw(raw_file), json.loads((ROOT / name / SPEC_FILE).read_text())))
    assert (folder / PROTOCOLS_FILE).read_text() == to_csv_text(format_table(compare_frame(*sides)))
    assert (folder / CLAIMS_FILE).read_text() == to_csv_text(format_table(compare_claims(*sides)))


def test_there_is_a_committed_report():
    if not REPORTS:
        pytest.skip("no reports/*/raw_runs.csv yet (run `sv-bench run --grid smoke && sv-bench report --grid smoke`)")
    assert any(p.name == "smoke" for p in REPORTS)


def _strip(key: str) -> str:
    return key.rsplit("/data=", 1)[0]


def _values(folder: Path) -> dict:
    """The numbers the regression pins: every table cell and every run's final accuracy."""
    import pandas as pd

    out = {"table2": {}, "table3": {}, "table4": {}, "final_accuracy": {}, "selection": {}}
    t2 = pd.read_csv(folder / "table2.csv", keep_default_na=False, dtype=str)
    for _, r in t2.iterrows():
        out["table2"][f"{r['measure']}/sl={r['sl']}/hl={r['hl']}/n_src={r['n_src']}"] = r["value"]
    t3 = pd.read_csv(folder / "table3.csv", keep_default_na=False, dtype=str)
    for _, r in t3.iterrows():
        out["table3"][f"{r['measure']}/n={r['datasize']}/n_src={r['n_src']}"] = r["value"]
    t4 = pd.read_csv(folder / "table4.csv", keep_default_na=False, dtype=str)
    for _, r in t4.iterrows():
        out["table4"][f"{r['model']}/n={r['datasize']}/n_src={r['n_src']}"] = r["value"]
    for _, r in read_raw(folder / RAW_FILE).iterrows():
        if r["final_accuracy"]:
            out["final_accuracy"][_strip(r["task_key"])] = f"{float(r['final_accuracy']):.4f}"
    sel = pd.read_csv(folder / "selection.csv", keep_default_na=False, dtype=str)
    out["selection"] = {r["n_src"]: f"sl={r['sl']},hl={r['hl']}" for _, r in sel.iterrows()}
    return out


def assert_matches_expected(values: dict) -> None:
    """The tiny grid's table values against tests/data/expected_tiny.json, within TOLERANCES."""
    expected = json.loads(EXPECTED.read_text())
    assert values["selection"] == expected["selection"]
    for section in ("table2", "table3", "table4", "final_accuracy"):
        assert set(values[section]) == set(expected[section]), section
        for key, want in expected[section].items():
            got = values[section][key]
            if want == "" or got == "":
                assert got == want, f"{section} {key}: {got!r} vs expected {want!r}"
                continue
            if section == "final_accuracy" and _chaotic(section, key):
                assert math.isfinite(float(got)) and float(got) <= 100.0, f"{section} {key}: {got}"
                continue
            tol = CHAOTIC_TOL if _chaotic(section, key) else _tolerance(section, key)
            assert abs(float(got) - float(want)) <= tol, f"{section} {key}: {got} vs expected {want} (tol {tol})"


def _chaotic(section: str, key: str) -> bool:
    """A value computed from batch-1 runs of the tiny grid."""
    if section == "final_accuracy":
        return "/bs=1/" in key
    grid = get("tiny")
    sizes = {s for s in grid.small_sizes if grid.batch_size(s) == 1}
    return section in ("table3", "table4") and any(f"/n={s}/" in key for s in sizes)


def _tolerance(section: str, key: str) -> float:
    if section == "table2" or "transferability" in key:
        return TOLERANCES["transferability"]
    if section == "table3":
        return TOLERANCES["gain"]
    return TOLERANCES["accuracy"]


@pytest.mark.timeout(180)
def test_tiny_grid_end_to_end_matches_expected_values(tiny_store, tmp_path):
    # The run is the session's one tiny grid (tests/conftest.py tiny_store: 2 workers); read only here.
    grid = get("tiny")
    assert tiny_store.grid == grid
    uri, res = tiny_store.uri, tiny_store.result
    t0 = time.perf_counter()
    n_tasks = len(grid.stage1(1, "x")) + len(grid.stage2({2: (1, 1)}, 1, "x"))
    assert res.count("finished") == n_tasks and res.selection == {2: (1, 1)}
    folder = build_report(grid, tracking_uri=uri, out=tmp_path / "report")
    seconds = tiny_store.seconds + time.perf_counter() - t0
    for name, text in recompute(folder).items():
        assert (folder / name).read_text() == text
    readme = (folder / "README.md").read_text()
    assert "built-in approximations" in readme and "## Claims" in readme

    # Determinism: retrain one transfer here (main process, 1 thread) from the logged MT-Net.
    from sv.datasets import load
    from sv.train import train

    raw = read_raw(folder / RAW_FILE)
    row = raw[(raw["kind"] == "transfer") & (raw["datasize"] == str(grid.full_size))].iloc[0]
    task = next(t for t in grid.stage1(1, grid.data_id(None)) if t.key == row["task_key"])
    tracker = Tracker(uri)
    data_run = raw[raw["kind"] == "data"].iloc[0]["run_id"]
    dataset = load(tracker.get_run(data_run).tags["dataset_path"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        again = train(task.train_config("cpu"), dataset, load_mt_net(tracker, row["source_run_id"]))
    finally:
        torch.set_num_threads(threads)
    assert again.curves[f"eval_acc_{task.target}"] == json.loads(row["eval_acc_json"])[task.target]

    values = _values(folder)
    if UPDATE:
        EXPECTED.parent.mkdir(parents=True, exist_ok=True)
        EXPECTED.write_text(json.dumps({"grid": grid.name, "tolerances": TOLERANCES, "seconds": round(seconds, 1),
                                        **values}, indent=1, sort_keys=True) + "\n")
        pytest.skip(f"wrote {EXPECTED}")
    assert_matches_expected(values)


@pytest.mark.parametrize("name,grid_name,precision,seeds", [
    ("full", "full", "fp32", 3), ("full-tf32", "full", "tf32", 5), ("full-modern", "full-modern", "tf32", 5)])
def test_committed_full_report_is_the_whole_paper_grid(name, grid_name, precision, seeds):
    """reports/full, reports/full-tf32 and reports/full-modern (GPU runs) hold one finished run for every task of
    their full grid (paper or modern protocol) at their precision (the task keys carry it), with at least their
    seeds, CAD arms."""
    import pandas as pd

    folder = ROOT / "reports" / name
    if not (folder / RAW_FILE).is_file():
        pytest.skip(f"no reports/{name} yet (a GPU run writes it)")
    grid, spec = get(grid_name).variant(precision=precision), json.loads((folder / SPEC_FILE).read_text())
    assert spec["grid"] == grid_name and spec["seeds"] >= seeds and spec.get("precision", "fp32") == precision
    assert spec.get("protocol", "paper") == grid.protocol
    assert (spec["data"]["n_train"], spec["full_size"], spec["epochs"]) == (100_000, grid.full_size, grid.epochs)
    raw = read_raw(folder / RAW_FILE)
    sel = pd.read_csv(folder / "selection.csv")
    selection = {int(r.n_src): (int(r.sl), int(r.hl)) for r in sel.itertuples()}
    data_id = grid.data_id(data=ROOT / "data" / "paper")
    tasks = grid.stage1(spec["seeds"], data_id) + grid.stage2(selection, spec["seeds"], data_id)
    assert sorted(raw["task_key"]) == sorted(t.key for t in tasks)
    assert set(raw["status"]) == {"finished"}
    assert set(raw["approximate_robots"]) <= {"", "none"}, "full report made with built-in robot approximations"


def test_committed_five_arm_report_is_its_whole_grid_with_the_xarm7_as_target():
    """reports/five-arms (a GPU run of reports/five-arms/grid.toml): one finished run for every task of its grid
    at its precision, CAD arms, and the xArm7, a targets-only arm, is a transfer target at every data size and in
    no MT-Net's sources."""
    import pandas as pd

    from sv_bench.grid_files import load_grid

    folder = ROOT / "reports" / "five-arms"
    spec = json.loads((folder / SPEC_FILE).read_text())
    grid = load_grid(folder / "grid.toml").variant(precision=spec["precision"])
    raw = read_raw(folder / RAW_FILE)
    # The dataset's identity needs the xArm7's meshes (example-robot-data); the report's data task names it.
    (data_key,) = raw.loc[raw["kind"] == "data", "task_key"]
    data_id = data_key.rsplit("=", 1)[1]
    sel = pd.read_csv(folder / "selection.csv")
    selection = {int(r.n_src): (int(r.sl), int(r.hl)) for r in sel.itertuples()}
    tasks = grid.stage1(spec["seeds"], data_id) + grid.stage2(selection, spec["seeds"], data_id)
    assert sorted(raw["task_key"]) == sorted(t.key for t in tasks)
    assert set(raw["status"]) == {"finished"}
    assert set(raw["approximate_robots"].fillna("")) <= {"", "none"}, "made with built-in robot approximations"
    transfers = raw[raw["kind"] == "transfer"]
    assert set(transfers.loc[transfers["target"] == "xarm7", "datasize"].astype(int)) == {100, 1000, 100_000}
    assert not raw.loc[raw["kind"].isin(["mt", "transfer"]), "sources"].str.contains("xarm7").any()
