"""Grid files (``sv_bench.grid_files``): ``sv-bench grids --show`` round-trips, a bad file is a one-line error."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from sv_bench.cli import main
from sv_bench.grid_files import grid_toml, load_grid, parse_grid
from sv_bench.grids import GRIDS, get

from sv.errors import ConfigError
from sv.robots.catalogue import BUILTIN_DIR
from tests.conftest import refused

ROOT = Path(__file__).resolve().parents[2]
BUILTIN = ("full", "smoke", "tiny", "full-modern", "smoke-modern")


def _cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _tiny_file(tmp_path: Path, edit=lambda text: text, name: str = "grid.toml") -> Path:
    """The tiny grid as a grid file, edited by ``edit`` (a str -> str)."""
    path = tmp_path / name
    path.write_text(edit(grid_toml(get("tiny"))))
    return path


def test_every_builtin_grid_is_listed_here():
    assert set(BUILTIN) == set(GRIDS)  # a new built-in grid gets a round-trip test too


@pytest.mark.parametrize("name", BUILTIN)
def test_show_round_trips_to_the_same_grid_and_tasks(name, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, shown, _ = _cli(capsys, "grids", "--show", name)
    assert code == 0 and shown.startswith("# sv-bench grid")
    code, out, _ = _cli(capsys, "grids", "--show", name, "--out", "sub/g.toml")
    assert code == 0 and out.strip() == "sub/g.toml"
    assert (tmp_path / "sub" / "g.toml").read_text() == shown  # --out writes what stdout shows
    assert load_grid(tmp_path / "sub" / "g.toml") == get(name)
    uri = f"sqlite:///{tmp_path}/none.db"  # no store: every task pending, nothing read or written
    by_name = _cli(capsys, "tasks", "--grid", name, "--tracking-uri", uri)
    by_file = _cli(capsys, "tasks", "--grid", "sub/g.toml", "--tracking-uri", uri)
    assert by_name[0] == by_file[0] == 0
    assert by_file[1] == by_name[1] and "pending  data/robots=" in by_file[1]
    assert not (tmp_path / "none.db").exists()


def test_a_file_grid_under_another_protocol_is_itself_not_the_registered_variant(tmp_path):
    mine = load_grid(_tiny_file(tmp_path, lambda t: t.replace('name = "tiny"', 'name = "mine"')
                                .replace("epochs = 8", "epochs = 9"), "mine.toml"))
    modern = mine.variant(protocol="modern")
    assert (modern.name, modern.protocol, modern.epochs) == ("mine-modern", "modern", 9)
    # The unedited smoke file is the smoke grid, so its modern variant is the registered one (30 epochs).
    smoke = load_grid(_write(tmp_path / "smoke.toml", grid_toml(get("smoke"))))
    assert smoke.variant(protocol="modern") is GRIDS["smoke-modern"]


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_relative_paths_are_the_grid_files_not_the_cwds(tmp_path, monkeypatch):
    folder = tmp_path / "grids"
    _write(folder / "ranges.toml", "J3 = [0, 90]\n")
    shutil.copy(BUILTIN_DIR / "kuka.urdf", _write(tmp_path / "arms" / "k2.urdf", ""))
    text = (grid_toml(get("tiny")).replace('name = "tiny"', 'name = "mine"')
            .replace('ranges = "common"', 'ranges = "ranges.toml"')
            .replace('"wam"]', '"k2=../arms/k2.urdf:iiwa_link_0:iiwa_link_ee"]'))
    path = _write(folder / "mine.toml", text)
    monkeypatch.chdir(tmp_path / "arms")  # neither ranges.toml nor ../arms/k2.urdf is here
    grid = load_grid(path)
    assert grid.data.ranges == "file" and grid.data.joint_ranges_deg == ((3, 0.0, 90.0),)
    assert grid.data.robots[-1] == f"k2={tmp_path / 'arms' / 'k2.urdf'}:iiwa_link_0:iiwa_link_ee"
    assert grid.robots == ("kuka", "sawyer", "k2")  # tasks name a URDF robot by its name (its dataset column)
    # Written back, the ranges are inline (the file stands alone) and read back the same.
    again = parse_grid(__import__("tomllib").loads(grid_toml(grid)), where="x.toml", folder=tmp_path,
                       default_name="x")
    assert "ranges = {J3 = [0.0, 90.0]}" in grid_toml(grid) and again == grid


CASES = [  # (edit of the tiny grid file, the one-line error it must give)
    (lambda t: t.replace("epochs = 8", "epoch = 8"), r"grid\.toml: unknown key 'epoch' \(did you mean 'epochs'\?\)"),
    (lambda t: t.replace('name = "tiny"', 'name = "mine"').replace('"wam"]', '"optimus"]'),
     r"grid\.toml: data\.robots: unknown robot 'optimus'; use one of kuka, baxter, sawyer, wam"),
    (lambda t: t.replace('name = "tiny"', 'name = "mine"').replace('"wam"]', '"ur5=arms/ur5.urdf:base:tool0"]'),
     r"grid\.toml: data\.robots: 'ur5=arms/ur5\.urdf:base:tool0': no URDF file .*/arms/ur5\.urdf"),
    (lambda t: t.replace("epochs = 8", 'epochs = "8"'), r"grid\.toml: epochs must be an integer, got '8'"),
    (lambda t: t.replace("sls = [1]", "sls = []"), r"grid\.toml: sls must not be empty"),
    (lambda t: t.replace("small_sizes = [10]", "small_sizes = [10, 10]"), r"grid\.toml: small_sizes has 10 twice"),
    (lambda t: t.replace("sls = [1]", "sls = [4]"), r"grid\.toml: sls must be shared-layer counts in 1\.\.3, got 4"),
    (lambda t: t.replace("h = 0.05", "hh = 0.05"), r"grid\.toml: unknown key 'data\.hh' \(did you mean 'data\.h'\?\)"),
    (lambda t: t.replace("step_fraction = 0.5", "step_fraction = 2.0"),
     r"grid\.toml: data\.step_fraction must be in \(0, 1\], got 2\.0"),
    (lambda t: t.replace("step_fraction = 0.5", "step_fraction = 0.5\nlink_division = 0"),
     r"grid\.toml: data\.link_division must be >= 1 \(link grids at h / link_division\), got 0"),
    (lambda t: t.replace("step_fraction = 0.5", "step_fraction = 0.5\nlink_division = 2.5"),
     r"grid\.toml: data\.link_division must be an integer, got 2\.5"),
    (lambda t: t.replace('ranges = "common"', 'ranges = "common"\nepochs = 8').replace("epochs = 8\n", "", 1),
     r"grid\.toml: unknown key 'data\.epochs' \('epochs' is a top-level key: put it above \[data\]\)"),
    (lambda t: t.replace('ranges = "common"', 'ranges = "wide"'),
     r"grid\.toml: data\.ranges must be common, strict, urdf, a ranges file FILE\.toml or a table"),
    (lambda t: t.replace('ranges = "common"', 'ranges = "nowhere.toml"'),
     r"grid\.toml: data\.ranges: ranges file .*nowhere\.toml: no such file"),
    (lambda t: t.replace("[data]", "[dataset]"), r"grid\.toml: unknown key 'dataset' \(did you mean 'data'\?\)"),
    (lambda t: t.replace('"wam"]', '"wam"]\nrobots = ["kuka"]'), r"grid\.toml: not valid TOML"),
    (lambda t: t.replace("epochs = 8", "epochs = 12"),
     r"grid\.toml: name 'tiny' is a built-in grid's, and this grid differs from it \(in epochs\)"),
    (lambda t: t.replace('name = "tiny"', 'name = "mine"').replace("n_sources = [2]", "n_sources = [2, 3]"),
     r"grid\.toml: grid mine: 3 source robots needs at least 4 robots \(has 3\)"),
    (lambda t: t.replace('name = "tiny"', 'name = "my grid"'), r"grid\.toml: name 'my grid' must be letters"),
    (lambda t: t.replace("epochs = 8\n", ""), r"grid\.toml: missing key 'epochs'"),
    (lambda t: t.split("[data]")[0], r"grid\.toml: missing table \[data\]"),
    (lambda t: t + "]", r"grid\.toml: not valid TOML"),
]


@pytest.mark.parametrize("edit,match", CASES, ids=[m.split(": ", 1)[1][:40] for _, m in CASES])
def test_a_bad_grid_file_is_a_one_line_error_naming_the_file_and_key(edit, match, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _tiny_file(tmp_path, edit)
    for command in ("tasks", "run", "report", "analyze"):  # every command taking --grid checks the file first
        refused(capsys, [command, "--grid", "grid.toml", "--tracking-uri", f"sqlite:///{tmp_path}/new.db"],
                            match, alone=True)
    with pytest.raises(ConfigError, match=match):
        load_grid("grid.toml")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.toml"]  # no store, no data, no report


def test_grids_show_refuses_in_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    refused(capsys, ["grids", "--out", "g.toml"], r"--out goes with --show GRID", alone=True)
    refused(capsys, ["grids", "--show", "tiny", "--out", "g.txt"], r"--out g\.txt: a grid file ends in \.toml", alone=True)
    refused(capsys, ["grids", "--show", "everything"],
                        r"unknown grid 'everything'; .* or give a grid file FILE\.toml", alone=True)
    refused(capsys, ["grids", "--show", "none.toml"], r"none\.toml: no such grid file", alone=True)
    assert list(tmp_path.iterdir()) == []


def test_keys_left_out_take_the_dataclass_defaults(tmp_path):
    """Keys left out take the dataclasses' defaults; ``name`` the file's stem."""
    path = _write(tmp_path / "short.toml", 'epochs = 8\nsls = [1]\nn_sources = [2]\nsmall_sizes = [10]\n'
                                           '[data]\nrobots = ["kuka", "sawyer", "wam"]\nn_train = 50\nn_eval = 20\n')
    grid = load_grid(path)
    assert grid.name == "short" and grid.thresholds == GRIDS["full"].thresholds
    assert (grid.data.h, grid.data.ranges, grid.protocol, grid.steps_per_epoch) == (0.02, "common", "paper", None)


# ---------------------------------------------------------------- reports of a grid file: `report --rebuild`
def test_a_grid_files_report_keeps_the_grid_and_rebuilds_from_its_folder_alone(tiny_store, tmp_path, capsys):
    import json

    from sv_bench.tables import recompute

    path = _tiny_file(tmp_path, lambda t: t.replace('name = "tiny"', 'name = "mine"'), "mine.toml")
    out = tmp_path / "rep"
    code, _, err = _cli(capsys, "report", "--grid", path, "--tracking-uri", tiny_store.uri, "--out", out)
    assert code == 0, err
    spec = json.loads((out / "spec.json").read_text())
    assert spec["grid"] == "mine" and load_grid(path) == parse_grid(
        __import__("tomllib").loads(spec["grid_file"]), where="s", folder=tmp_path, default_name="x")
    moved = tmp_path / "elsewhere" / "rep"
    shutil.copytree(out, moved)
    path.unlink()  # the rebuild needs no file but the report's own
    (moved / "table2.csv").write_text("stale")
    code, _, err = _cli(capsys, "report", "--rebuild", moved)
    assert code == 0, err
    assert all((moved / name).read_text() == text for name, text in recompute(moved).items())
    # A built-in grid's report names it only (the committed reports' spec.json stay as they are).
    assert "grid_file" not in json.loads((ROOT / "reports" / "smoke" / "spec.json").read_text())


def test_rebuild_finds_a_grid_file_beside_an_older_report_and_needs_no_urdf(tmp_path, capsys):
    from sv_bench.reports.grid import report_grid
    from sv_bench.tables import recompute

    folder = tmp_path / "five"
    shutil.copytree(ROOT / "reports" / "five-arms-smoke", folder)  # its spec.json predates grid_file
    (folder / "table3.csv").write_text("stale")
    code, _, err = _cli(capsys, "report", "--rebuild", folder)
    assert code == 0, err
    assert all((folder / name).read_text() == text for name, text in recompute(folder).items())
    # A grid with a URDF arm, read back where the URDF is gone.
    shutil.copy(BUILTIN_DIR / "kuka.urdf", _write(tmp_path / "arms" / "k2.urdf", ""))
    grid = load_grid(_tiny_file(tmp_path, lambda t: t.replace('name = "tiny"', 'name = "mine"').replace(
        '"wam"]', f'"k2={tmp_path}/arms/k2.urdf:iiwa_link_0:iiwa_link_ee"]'), "mine.toml"))
    (tmp_path / "arms" / "k2.urdf").unlink()
    assert report_grid({"grid": "mine", "grid_file": grid_toml(grid)}, tmp_path) == grid
    (folder / "grid.toml").unlink()
    refused(capsys, ["report", "--rebuild", folder],
                        r"grid 'five-arms-smoke' is not built in and neither spec\.json", alone=True)
