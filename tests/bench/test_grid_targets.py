"""Targets-only robots (``Grid.targets``): a fifth arm is a transfer target, never a source.

Nothing here resolves a robot (grids and their tasks are data), so the package arm ``xarm7`` needs no
package installed.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
from sv_bench.cli import main
from sv_bench.grid_files import grid_toml, load_grid, parse_grid
from sv_bench.grids import get

from sv.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
FIVE = ("kuka", "baxter", "sawyer", "wam", "xarm7")


def _five(**kw):
    smoke = get("smoke")
    return replace(smoke, name="five", data=replace(smoke.data, robots=FIVE), **kw)


def test_a_targets_only_arm_is_in_no_source_set_and_a_target_of_every_mt_net():
    grid, smoke = _five(targets=("xarm7",)), get("smoke")
    for n in grid.n_sources:
        assert grid.source_sets(n) == smoke.source_sets(n)  # the paper's source sets, unchanged
    tasks = grid.stage1(1, "d" * 10)
    mts = [t for t in tasks if t.kind == "mt"]
    assert len(mts) == len([t for t in smoke.stage1(1, "d" * 10) if t.kind == "mt"])
    assert all("xarm7" not in t.sources for t in tasks if t.kind in ("mt", "transfer"))
    to_xarm = [t for t in tasks if t.kind == "transfer" and t.target == "xarm7"]
    assert len(to_xarm) == sum(mt.sl for mt in mts)  # every HL of every MT-Net
    assert {t.target for t in tasks if t.kind == "baseline"} == set(FIVE)  # its baselines, to compare with
    stage2 = grid.stage2({2: (1, 1), 3: (2, 1)}, 1, "d" * 10)
    assert any(t.target == "xarm7" for t in stage2) and all("xarm7" not in t.sources for t in stage2)
    assert grid.spec(1)["targets"] == ["xarm7"] and "targets" not in smoke.spec(1)


def test_without_targets_the_fifth_arm_is_also_a_source():
    grid = _five()
    assert any("xarm7" in s for s in grid.source_sets(2)) and len(grid.source_sets(3)) == 10


def test_targets_must_be_robots_of_the_grid_and_leave_enough_sources():
    with pytest.raises(ConfigError, match=r"targets: 'ur5' is not a robot of the grid's data"):
        _five(targets=("ur5",))
    with pytest.raises(ConfigError, match=r"3 source robots needs 3 robots that are not targets-only \(has 2: kuka, baxter\)"):
        _five(targets=("sawyer", "wam", "xarm7"))


def test_a_grid_file_with_targets_round_trips(tmp_path):
    grid = _five(targets=("xarm7",))
    text = grid_toml(grid)
    assert 'targets = ["xarm7"]' in text
    assert parse_grid(tomllib.loads(text), where="g.toml", folder=tmp_path, default_name="g") == grid
    assert "targets = []" in grid_toml(get("smoke"))  # written out for every grid, as references are


def test_a_bad_targets_key_is_one_line_naming_the_file(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text(grid_toml(_five(targets=("xarm7",))).replace('targets = ["xarm7"]', 'targets = ["xarm"]'))
    code = main(["tasks", "--grid", str(path), "--tracking-uri", f"sqlite:///{tmp_path}/none.db"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("sv-bench: error: "), err
    assert re.search(r"g\.toml: grid five: targets: 'xarm' is not a robot", err[0]), err


@pytest.mark.parametrize("folder", ["five-arms-smoke", "five-arms"])
def test_the_committed_five_arm_grids_add_the_xarm7_as_a_target_only(folder):
    grid = load_grid(ROOT / "reports" / folder / "grid.toml")
    assert grid.name == folder and grid.targets == ("xarm7",) and set(grid.robots) == set(FIVE)
    base = get("smoke" if folder.endswith("smoke") else "full")
    assert (grid.epochs, grid.sls, grid.n_sources, grid.small_sizes, grid.thresholds, grid.data.n_train,
            grid.data.h) == (base.epochs, base.sls, base.n_sources, base.small_sizes, base.thresholds,
                             base.data.n_train, base.data.h)
    assert grid.source_sets(3) == base.source_sets(3)
