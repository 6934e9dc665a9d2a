"""bench/perf/thin_parts.py: its variants are checked up front, and its plate is the closed-form test's plate."""

import importlib
import json

import pytest


def _module():
    return importlib.import_module("sv_bench.perf.thin_parts")


@pytest.mark.parametrize("text, match", [("8", r"--variants must be N:F"), ("8:x", r"--variants must be N:F"),
                                         ("0:0.5", r"link_division must be a positive integer, got 0"),
                                         ("4:1.5", r"step_fraction must be in \(0, 1\], got 1\.5")])
def test_bad_variants_are_one_line_errors(text, match):
    from sv.errors import ConfigError

    with pytest.raises((SystemExit, ConfigError), match=match):
        _module().parse_variants(text)


def test_a_plate_a_voxel_thick_within_one_percent_and_the_json(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("SV_BENCH_ROBOTS_DIR", raising=False)  # the closed form only
    m = _module()
    out = tmp_path / "thin.json"
    monkeypatch.setattr("sys.argv", ["thin_parts", "--variants", "4:0.5", "--thicknesses", "1", "--json", str(out)])
    assert m.main() == 0
    got = json.loads(out.read_text())
    assert got["variants"] == [[4, 0.5]] and "cad" not in got
    (row,) = got["plates"]
    assert row["t_over_h"] == 1.0 and abs(row["mean_signed"]) < 0.01, row  # -0.70 % measured (revision 5)
    assert "| 1 h | h/4 | 0.5 |" in capsys.readouterr().out
