"""sv_bench.perf.precision_accuracy pairs two runs of one grid task by task, from reports or accuracies CSVs."""

import pandas as pd
import pytest

from sv_bench.perf.precision_accuracy import compare, main

COLS = ["task", "robot", "kind", "datasize", "final_acc"]


def _csv(path, rows):
    pd.DataFrame(rows, columns=COLS).to_csv(path, index=False)
    return path


def test_accuracies_csvs_pair_by_task_with_mt_nets_averaged_over_their_robots(tmp_path, capsys):
    a = _csv(tmp_path / "a_accuracies.csv", [
        ("baseline/tgt=kuka/n=100/ep=100/seed=0/data=x", "kuka", "baseline", 100, 60.0),
        ("baseline/tgt=wam/n=100/ep=100/seed=0/data=x", "wam", "baseline", 100, 70.0),
        ("mt/src=kuka+wam/sl=1/n=100000/ep=100/seed=0/data=x", "kuka", "mt", 100000, 90.0),
        ("mt/src=kuka+wam/sl=1/n=100000/ep=100/seed=0/data=x", "wam", "mt", 100000, 92.0),
        ("baseline/tgt=sawyer/n=100/ep=100/seed=0/data=x", "sawyer", "baseline", 100, 50.0),  # not in B
    ])
    b = _csv(tmp_path / "b_accuracies.csv", [
        ("baseline/tgt=kuka/n=100/ep=100/prec=bf16/seed=0/data=x", "kuka", "baseline", 100, 61.0),
        ("baseline/tgt=wam/n=100/ep=100/prec=bf16/seed=0/data=x", "wam", "baseline", 100, 73.0),
        ("mt/src=kuka+wam/sl=1/n=100000/ep=100/prec=bf16/seed=0/data=x", "kuka", "mt", 100000, 91.0),
        ("mt/src=kuka+wam/sl=1/n=100000/ep=100/prec=bf16/seed=0/data=x", "wam", "mt", 100000, 92.0),
    ])
    rows = {(r["kind"], r["datasize"]): r for r in compare(a, b)}
    assert rows[("baseline", 100)]["pairs"] == 2 and rows[("baseline", 100)]["mean_diff_pp"] == pytest.approx(2.0)
    assert rows[("baseline", 100)]["max_abs_diff_pp"] == pytest.approx(3.0)
    assert rows[("mt", 100000)]["pairs"] == 1 and rows[("mt", 100000)]["mean_diff_pp"] == pytest.approx(0.5)
    assert main([str(a), str(tmp_path / "none.csv")]) == 2
    assert "none.csv: no such file" in capsys.readouterr().err
