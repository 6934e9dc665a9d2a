"""bench/perf/engine_compare.py: two engine_throughput JSONs matched arm by arm."""

import json

from sv_bench.perf import engine_compare


def _row(robot, rate, mean, kernel_ms=None, h=0.02):
    return {"robot": robot, "device": "cuda", "h": h, "estimator": "fraction", "sv_per_s": rate, "mean_sv_l": mean,
            "kernel_ms": kernel_ms}


def test_rows_match_by_arm_and_say_whether_the_numbers_moved(tmp_path, capsys):
    new, old = tmp_path / "new.json", tmp_path / "old.json"
    new.write_text(json.dumps([_row("kuka", 200.0, 91.5, {"min_distance_sweep": 120.0, "fraction_volume": 4.0}),
                               _row("wam", 90.0, 78.0), _row("sawyer", 5.0, 1.0, h=0.03)]))
    old.write_text(json.dumps([_row("wam", 100.0, 78.25), _row("kuka", 100.0, 91.5)]))
    out = tmp_path / "cmp.json"
    assert engine_compare.main([str(new), str(old), "--json", str(out)]) == 0
    rows = {r["robot"]: r for r in json.loads(out.read_text())}
    assert set(rows) == {"kuka", "wam"}  # sawyer at h = 0.03 has no partner
    assert rows["kuka"]["ratio"] == 2.0 and rows["kuka"]["same_mean_sv"] is True
    assert rows["wam"]["ratio"] == 0.9 and rows["wam"]["same_mean_sv"] is False
    assert rows["kuka"]["new_top"] == "min_distance_sweep 120.0 ms, fraction_volume 4.0 ms"
    printed = capsys.readouterr().out
    assert "| kuka | cuda | 0.02 | fraction | 200.0 | 100.0 | 2.000 | yes |" in printed and "| NO |" in printed


def test_a_file_that_is_not_rows_is_named_in_one_line(tmp_path, capsys):
    bad, good = tmp_path / "bad.json", tmp_path / "good.json"
    bad.write_text(json.dumps({"rows": []}))
    good.write_text(json.dumps([_row("kuka", 1.0, 1.0)]))
    assert engine_compare.main([str(bad), str(good)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"engine_compare: {bad}: not an engine_throughput JSON") and "\n" not in err
    (tmp_path / "other.json").write_text(json.dumps([_row("wam", 1.0, 1.0)]))
    assert engine_compare.main([str(good), str(tmp_path / "other.json")]) == 2
    assert "share no (robot, device, h, estimator)" in capsys.readouterr().err
