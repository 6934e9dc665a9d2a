"""bench/perf/engine_throughput.py: the rows it writes, on the CPU with the built-in arm."""

import importlib
import json


def test_rows_carry_the_rate_and_no_kernel_times_on_the_cpu(tmp_path, capsys):
    m = importlib.import_module("sv_bench.perf.engine_throughput")
    out = tmp_path / "rows.json"
    assert m.main(["--robots", "kuka", "--n", "3", "--h", "0.06", "--repeats", "1", "--estimator", "fraction",
                   "--kernel-times", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["robot"] == "kuka" and row["estimator"] == "fraction" and row["pairs"] == 3
    assert row["sv_per_s"] > 0 and row["median_s"] > 0 and row["mean_sv_l"] > 0
    assert row["kernel_ms"] is None  # Warp times CUDA activities only
    assert "| kuka | cpu |" in capsys.readouterr().out


def test_grid_bytes_sets_the_chunk_and_keeps_the_volumes(tmp_path):
    m = importlib.import_module("sv_bench.perf.engine_throughput")
    rows = {}
    for name, extra in (("whole", []), ("small", ["--grid-bytes", "1"])):  # 1 byte: one pair a chunk
        out = tmp_path / f"{name}.json"
        assert m.main(["--robots", "kuka", "--n", "3", "--h", "0.06", "--repeats", "1", "--estimator", "fraction",
                       *extra, "--json", str(out)]) == 0
        (rows[name],) = json.loads(out.read_text())
    assert rows["small"]["chunk"] == 1 and rows["whole"]["chunk"] >= 3
    assert rows["small"]["grid_bytes"] == 1 and rows["whole"]["grid_bytes"] == 256 << 20
    assert rows["small"]["mean_sv_l"] == rows["whole"]["mean_sv_l"]  # the chunking changes no volume
