import re

import pytest

from sv_bench.cli import main
from sv.datasets.synthetic import make_synthetic
from sv.tracking import Tracker

RUN_ID = re.compile(r"^run ([0-9a-f]{32})$", re.M)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    make_synthetic(root / "ds", n_train=200, n_eval=50)
    return dict(ds=str(root / "ds"), uri=f"sqlite:///{root}/mlflow.db", runs={})


def _train(env, *args):
    return main(["train", *args, "--dataset", env["ds"], "--tracking-uri", env["uri"], "--experiment", "cli"])


@pytest.fixture(scope="module")
def mt_run(env):
    """An MT-Net (kuka, wam; sl=1) trained through the CLI."""
    assert _train(env, "mt", "--robots", "kuka,wam", "--sl", "1", "--epochs", "2", "--batch-size", "20") == 0
    return Tracker(env["uri"], "cli").find_runs({}, status=None)[0]


def test_baseline_prints_run_id_and_accuracy(env, capsys):
    assert _train(env, "baseline", "--robot", "kuka", "--datasize", "100", "--epochs", "2") == 0
    out = capsys.readouterr().out
    run_id = RUN_ID.search(out).group(1)
    assert re.search(r"^accuracy kuka -?\d+\.\d\d %$", out, re.M)
    run = Tracker(env["uri"], "cli").get_run(run_id)
    assert run.status == "FINISHED"
    assert (run.params["kind"], run.params["datasize"], run.params["batch_size"]) == ("baseline", "100", "1")


def test_mt_then_transfer(env, mt_run, capsys):
    capsys.readouterr()
    assert mt_run.params["kind"] == "mt" and mt_run.status == "FINISHED"
    code = _train(env, "transfer", "--source", mt_run.run_id, "--hl", "1", "--target", "baxter",
                  "--datasize", "100", "--epochs", "2", "--batch-size", "10", "--seed", "7")
    assert code == 0
    out = capsys.readouterr().out
    run = Tracker(env["uri"], "cli").get_run(RUN_ID.search(out).group(1))
    assert "accuracy baxter" in out
    assert run.tags["source_run_id"] == mt_run.run_id
    assert (run.params["hl"], run.params["sl"], run.params["seed"]) == ("1", "1", "7")


def test_divergence_exits_1_with_reason(env, capsys):
    assert _train(env, "baseline", "--robot", "kuka", "--datasize", "100", "--epochs", "3", "--lr", "1e6") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "failed: diverged at epoch" in err[0]


BAD = {
    "unknown robot": ["baseline", "--robot", "ur5"],
    "datasize too large": ["baseline", "--robot", "kuka", "--datasize", "201"],
    "one MT robot": ["mt", "--robots", "kuka", "--sl", "1"],
    "sl 0": ["mt", "--robots", "kuka,wam", "--sl", "0"],
    "sl 4": ["mt", "--robots", "kuka,wam", "--sl", "4"],
    "MT robot not in dataset": ["mt", "--robots", "kuka,ur5", "--sl", "1"],
    "hl 4": ["transfer", "--source", "{mt}", "--hl", "4", "--target", "baxter"],
    "hl 0": ["transfer", "--source", "{mt}", "--hl", "0", "--target", "baxter"],
    "hl > sl": ["transfer", "--source", "{mt}", "--hl", "2", "--target", "baxter"],
    "target among sources": ["transfer", "--source", "{mt}", "--hl", "1", "--target", "wam"],
    "transfer target not in dataset": ["transfer", "--source", "{mt}", "--hl", "1", "--target", "ur5"],
    "source not an MT-Net": ["transfer", "--source", "{baseline}", "--hl", "1", "--target", "baxter"],
    "unknown source": ["transfer", "--source", "0" * 32, "--hl", "1", "--target", "baxter"],
}
EXPECT = {
    "unknown robot": "'ur5' is not in dataset", "datasize too large": "datasize=201",
    "one MT robot": "at least 2", "sl 0": "sl must be in 1..3", "sl 4": "sl must be in 1..3",
    "MT robot not in dataset": "'ur5' is not in dataset", "hl 4": "hl must be in 1..3",
    "hl 0": "hl must be in 1..3", "hl > sl": "hl=2 > sl=1", "target among sources": "unseen",
    "transfer target not in dataset": "'ur5' is not in dataset", "source not an MT-Net": "not an MT-Net",
    "unknown source": "no MLflow run",
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_arguments_are_one_line_exit_2(env, mt_run, case, capsys):
    baseline = Tracker(env["uri"], "cli").find_runs({}, status=None)
    baseline = next(r for r in baseline if r.params.get("kind") == "baseline")
    args = [a.format(mt=mt_run.run_id, baseline=baseline.run_id) for a in BAD[case]]
    capsys.readouterr()
    assert _train(env, *args, "--epochs", "1") == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("sv-bench: error: ") and EXPECT[case] in lines[0]
    assert "Traceback" not in captured.err and captured.out == ""


def test_missing_dataset_is_one_line(env, tmp_path, capsys):
    code = main(["train", "baseline", "--robot", "kuka", "--dataset", str(tmp_path / "nope"),
                 "--tracking-uri", env["uri"]])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not exist" in err[0]
