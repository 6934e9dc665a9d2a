"""bench/perf/curve_reads.py: both ways of reading the curves back agree, on a small store."""

import importlib
import json


def test_per_run_and_per_metric_reads_agree(tmp_path):
    m = importlib.import_module("sv_bench.perf.curve_reads")
    out = tmp_path / "row.json"
    assert m.main(["--runs", "3", "--epochs", "4", "--robots", "1", "--repeats", "1", "--json", str(out)]) == 0
    row = json.loads(out.read_text())
    assert row["same_curves"] is True and row["runs"] == 3 and row["metric_rows"] == 3 * 4 * 3
    assert row["per_run_s"] > 0 and row["per_metric_s"] > 0
