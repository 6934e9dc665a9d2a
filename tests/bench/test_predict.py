"""Trained nets as products (sv.predict): MLflow Models of training runs, `sv-bench predict`, `sv-bench sv`,
the Model Registry and a real `mlflow models serve` process."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import mlflow.pyfunc
import numpy as np
import pandas as pd
import pytest
import torch
from sv_bench.cli import main

from sv import predict
from sv.datasets import load
from sv.datasets.generate import DataConfig, generate
from sv.datasets.store import INPUT_COLS
from sv.datasets.synthetic import make_synthetic
from sv.errors import DatasetError
from sv.models import SVNet
from sv.tracking import Tracker
from tests.conftest import refused


def cli(argv) -> int:
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A synthetic dataset and one run of each kind (a modern-protocol baseline too: its input map)."""
    root = tmp_path_factory.mktemp("predict")
    make_synthetic(root / "ds", n_train=60, n_eval=20)
    store = f"sqlite:///{root}/mlflow.db"
    common = ["--dataset", str(root / "ds"), "--device", "cpu", "--quiet", "--tracking-uri", store]
    runs = {}

    def train(name, *argv):
        assert cli(["train", *argv, *common]) == 0
        runs[name] = Tracker(store).find_runs({}, status=None)[0].run_id  # newest first

    train("baseline", "baseline", "--robot", "kuka", "--epochs", "2", "--register", "kuka-net")
    train("mt", "mt", "--robots", "kuka,wam", "--sl", "2", "--epochs", "2")
    train("transfer", "transfer", "--source", runs["mt"], "--hl", "1", "--target", "baxter", "--epochs", "2")
    train("modern", "baseline", "--robot", "wam", "--epochs", "3", "--protocol", "modern")
    return {"root": root, "ds": root / "ds", "store": store, "runs": runs}


# ------------------------------------------------------------------ predict reproduces the runs
@pytest.mark.parametrize("name", ["baseline", "mt", "transfer", "modern"])
def test_predict_reproduces_the_runs_eval_accuracy(trained, tmp_path, capsys, name):
    rid = trained["runs"][name]
    run = Tracker(trained["store"]).get_run(rid)
    out = tmp_path / "pred.csv"
    eval_file = trained["ds"] / "eval.parquet"
    assert cli(["predict", "--model", f"runs:/{rid}/model", "--pairs", eval_file, "--out", out,
                 "--tracking-uri", trained["store"]]) == 0
    pred, truth = pd.read_csv(out), pd.read_parquet(eval_file)
    np.testing.assert_array_equal(pred[list(INPUT_COLS)].to_numpy(), truth[list(INPUT_COLS)].to_numpy())
    robots = run.params["robots"].split(",") if name == "mt" else [run.params["target"]]
    assert [c for c in pred.columns if c.startswith("sv_")] == [f"sv_{r}" for r in robots]
    stderr = capsys.readouterr().err
    for r in robots:
        acc = 100.0 * (1.0 - np.mean(np.abs(pred[f"sv_{r}"] - truth[f"sv_{r}"]) / truth[f"sv_{r}"]))
        logged = run.metrics.get(f"final_acc_{r}", run.metrics[f"eval_acc_{r}"])  # modern: the best epoch's
        assert abs(acc - logged) <= 1e-4, (r, acc, logged)
        printed = float(re.search(rf"accuracy {r} (\S+) % \(against the sv_{r} column", stderr).group(1))
        assert abs(printed - logged) <= 1e-4 + 5e-5  # printed to 4 decimals


def test_python_load_is_a_callable_in_litres(trained):
    ds = load(trained["ds"])
    x = ds.inputs("eval").astype(np.float64)
    mt = predict.load(f"runs:/{trained['runs']['mt']}/model", tracking_uri=trained["store"])
    assert mt.robots == ("kuka", "wam")
    y = mt(x)
    assert y.shape == (len(x), 2) and np.isfinite(y).all()
    np.testing.assert_array_equal(mt(x, "wam"), y[:, 1])
    # the same model through MLflow's own loader, as a frame with the signature's columns
    model = mlflow.pyfunc.load_model(predict.local_model(f"runs:/{trained['runs']['mt']}/model", trained["store"],
                                                         str(Path(trained["root"]) / "dl")))
    assert model.metadata.get_input_schema().input_names() == list(INPUT_COLS)
    assert model.metadata.get_output_schema().input_names() == ["sv_kuka", "sv_wam"]
    assert model.metadata.saved_input_example_info is not None
    frame = model.predict(pd.DataFrame(x, columns=list(INPUT_COLS)))
    np.testing.assert_allclose(frame.to_numpy(), y, rtol=1e-6)
    with pytest.raises(DatasetError, match=r"shape \(20, 13\)"):
        mt(x[:, :13])
    bad = x.copy()
    bad[3, 9] = np.nan
    with pytest.raises(DatasetError, match=r"c2_2 of row 3 is nan"):
        mt(bad)
    with pytest.raises(DatasetError, match=r"c1_0 of row 0 is 90, beyond 2\*pi: looks like degrees"):
        mt(np.where(np.arange(14) == 0, 90.0, x[:1]))


@pytest.mark.parametrize("name", ["baseline", "modern"])
def test_bf16_and_tf32_predict_the_same_svs_within_their_rounding(trained, tmp_path, capsys, name):
    """--precision: tf32 is fp32 on a CPU; bf16 (a bfloat16 copy of the net, input map included) moves each
    SV by about bfloat16's 8-bit mantissa over the layers and the accuracy by a small fraction of a point."""
    uri = f"runs:/{trained['runs'][name]}/model"
    x = load(trained["ds"]).inputs("eval").astype(np.float64)
    fp32 = predict.load(uri, tracking_uri=trained["store"])
    bf16 = predict.load(uri, tracking_uri=trained["store"], precision="bf16")
    assert fp32.dtype is torch.float32 and bf16.dtype is torch.bfloat16
    assert all(p.dtype == torch.bfloat16 for p in bf16.net.parameters())
    a, b = fp32(x), bf16(x)
    rel = np.abs(b - a) / np.abs(a)
    assert b.dtype == np.float64 and 0 < rel.max() < 0.05, rel.max()  # rounded, not another function
    np.testing.assert_array_equal(predict.load(uri, tracking_uri=trained["store"], precision="tf32")(x), a)
    out = tmp_path / "bf16.csv"
    assert cli(["predict", "--model", uri, "--pairs", trained["ds"] / "eval.parquet", "--out", out,
                "--precision", "bf16", "--tracking-uri", trained["store"]]) == 0
    np.testing.assert_array_equal(pd.read_csv(out).filter(like="sv_").to_numpy(), b)
    with pytest.raises(predict.ConfigError, match="--precision 'fp16': not one of fp32, tf32, bf16"):
        predict.load(uri, tracking_uri=trained["store"], precision="fp16")


def test_at_precision_copies_for_bf16_and_keeps_the_net_otherwise():
    net = SVNet()
    copy, dtype = predict.at_precision(net, "bf16")
    assert dtype is torch.bfloat16 and copy is not net
    assert all(p.dtype == torch.bfloat16 for p in copy.parameters())
    assert all(p.dtype == torch.float32 for p in net.parameters())  # the fp32 net is untouched
    assert predict.at_precision(net, "tf32") == (net, torch.float32) == predict.at_precision(net, "fp32")


def test_registered_model_predicts_like_its_run(trained, tmp_path):
    x = load(trained["ds"]).inputs("eval").astype(np.float64)
    by_run = predict.load(f"runs:/{trained['runs']['baseline']}/model", tracking_uri=trained["store"])
    by_name = predict.load("models:/kuka-net/1", tracking_uri=trained["store"])
    np.testing.assert_array_equal(by_name(x), by_run(x))
    version = predict.register(trained["store"], trained["runs"]["modern"], "kuka-net")
    assert version == 2  # a second registration is a new version of the same name


# ------------------------------------------------------------------ bad input: one line, nothing written
def _pair_file(tmp_path, trained, name, change):
    df = pd.read_parquet(trained["ds"] / "eval.parquet")
    df = change(df)
    path = tmp_path / name
    df.to_csv(path, index=False) if path.suffix == ".csv" else path.write_text("x")
    return path


def _set(df, row, col, value):
    df = df.astype({col: object}) if isinstance(value, str) else df.copy()
    df.loc[row, col] = value
    return df


BAD_PAIRS = [
    ("cols.csv", lambda d: d.drop(columns=["c2_6"]), r"cols.csv: missing column(s) c2_6"),
    ("renamed.csv", lambda d: d.rename(columns={"c1_3": "q1_3"}), r"missing column(s) c1_3"),
    ("extra.csv", lambda d: d.assign(speed=1.0), r"extra.csv: unknown column(s) speed"),
    ("nan.csv", lambda d: _set(d, 4, "c1_2", np.nan), r"nan.csv: c1_2 of row 4 is nan"),
    ("deg.csv", lambda d: _set(d, 2, "c2_1", 45.0), r"deg.csv: c2_1 of row 2 is 45, beyond 2*pi: looks like degrees"),
    ("text.csv", lambda d: _set(d, 1, "c1_0", "abc"), r"text.csv: column c1_0 is not numeric"),
    ("empty.csv", lambda d: d.iloc[:0], r"empty.csv: no pairs (0 rows)"),
    ("pairs.txt", lambda d: d, r"pairs.txt: unknown file type '.txt'"),
]


@pytest.mark.parametrize("command", ["predict", "sv"])
@pytest.mark.parametrize("name,change,match", BAD_PAIRS, ids=[b[0] for b in BAD_PAIRS])
def test_bad_pair_files_are_one_line_errors(trained, tmp_path, capsys, command, name, change, match):
    path = _pair_file(tmp_path, trained, name, change)
    out = tmp_path / "out.csv"
    argv = (["predict", "--model", f"runs:/{trained['runs']['baseline']}/model", "--tracking-uri", trained["store"]]
            if command == "predict" else ["sv", "--robot", "kuka", "--h", "0.2", "--device", "cpu"])
    refused(capsys, [*argv, "--pairs", path, "--out", out], re.escape(match), alone=True)
    assert not out.exists() and not list(tmp_path.glob(".out.csv*"))


def test_predict_refuses_a_robot_the_net_does_not_predict(trained, tmp_path, capsys):
    out = tmp_path / "out.csv"
    refused(capsys, ["predict", "--model", f"runs:/{trained['runs']['mt']}/model", "--tracking-uri",
                                 trained["store"], "--pairs", trained["ds"] / "eval.parquet", "--robot", "baxter",
                                 "--out", out],
                        re.escape("robot 'baxter' is not an output of this mt net (it predicts kuka, wam)"), alone=True)
    assert not out.exists()


# ------------------------------------------------------------------ sv-bench sv reproduces a dataset's labels
def test_sv_reproduces_dataset_labels_exactly(tmp_path, capsys):
    cfg = DataConfig(robots=("kuka", "wam"), n_train=6, n_eval=4, h=0.1)
    folder = generate(cfg, robots_dir="builtin", data_dir=tmp_path / "data", device="cpu", progress=False)
    capsys.readouterr()
    ds = load(folder)
    for robot, split, suffix in (("kuka", "eval", ".parquet"), ("wam", "train", ".csv")):
        out = tmp_path / f"{robot}{suffix}"
        assert cli(["sv", "--robot", robot, "--pairs", folder / f"{split}.parquet", "--h", "0.1", "--device", "cpu",
                     "--robots-dir", "builtin", "--quiet", "--out", out]) == 0
        got = pd.read_parquet(out) if suffix == ".parquet" else pd.read_csv(out)
        assert list(got.columns) == [*INPUT_COLS, f"sv_{robot}"]
        np.testing.assert_array_equal(got[f"sv_{robot}"].to_numpy(), ds.labels(split, robot))  # exactly
        np.testing.assert_array_equal(got[list(INPUT_COLS)].to_numpy(), ds.split(split)[list(INPUT_COLS)].to_numpy())
    same = predict.exact_sv("kuka", ds.eval[list(INPUT_COLS)].to_numpy(), h=0.1, device="cpu", robots_dir="builtin")
    np.testing.assert_array_equal(same, ds.labels("eval", "kuka"))  # the library function, too


def test_sv_estimator_fraction_reproduces_a_fraction_dataset(tmp_path, capsys):
    cfg = DataConfig(robots=("wam",), n_train=4, n_eval=3, h=0.1, estimator="fraction")
    folder = generate(cfg, robots_dir="builtin", data_dir=tmp_path / "data", device="cpu", progress=False)
    capsys.readouterr()
    out = tmp_path / "wam.csv"
    argv = ["sv", "--robot", "wam", "--pairs", folder / "eval.parquet", "--h", "0.1", "--device", "cpu",
            "--robots-dir", "builtin", "--quiet", "--out", out]
    assert cli([*argv, "--estimator", "fraction"]) == 0
    want = load(folder).labels("eval", "wam")
    np.testing.assert_array_equal(pd.read_csv(out)["sv_wam"].to_numpy(), want)
    assert cli(argv) == 0  # the default estimator (count) gives other numbers for the same pairs
    assert not np.array_equal(pd.read_csv(out)["sv_wam"].to_numpy(), want)


def test_step_fraction_and_link_division_are_data_options_and_sv_reproduces_them(tmp_path, capsys):
    """`sv-bench data --step-fraction --link-division` go into the dataset's config and key; `sv-bench sv` with the
    same options reproduces its labels exactly, and leaving either out gives other numbers for the same pairs."""
    base = ["data", "--robots", "wam", "--train", "3", "--eval", "3", "--h", "0.1", "--device", "cpu",
            "--robots-dir", "builtin", "--quiet", "--data-dir", tmp_path / "data"]
    options = ["--step-fraction", "0.25", "--link-division", "3"]
    assert cli([*base, *options]) == 0
    folder = Path(capsys.readouterr().out.strip().splitlines()[-1])
    config = load(folder).meta["config"]
    assert config["step_fraction"] == 0.25 and config["link_division"] == 3
    assert cli(base) == 0
    default = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert default != folder and "link_division" not in load(default).meta["config"]  # another key; old keys kept
    out = tmp_path / "wam.csv"
    argv = ["sv", "--robot", "wam", "--pairs", folder / "eval.parquet", "--h", "0.1", "--device", "cpu",
            "--robots-dir", "builtin", "--quiet", "--out", out]
    want = load(folder).labels("eval", "wam")
    assert cli([*argv, *options]) == 0
    np.testing.assert_array_equal(pd.read_csv(out)["sv_wam"].to_numpy(), want)
    for partial in (options[:2], options[2:]):
        assert cli([*argv, *partial]) == 0
        assert not np.array_equal(pd.read_csv(out)["sv_wam"].to_numpy(), want), partial


# ------------------------------------------------------------------ a real model server
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ~16 s (the server's start) on a 2-core machine: under the ~30 s that would make it a slow test
def test_served_model_answers_like_sv_bench_predict(trained, tmp_path, capsys):
    rows = pd.read_parquet(trained["ds"] / "eval.parquet").iloc[:7]
    pairs = tmp_path / "pairs.csv"
    rows[list(INPUT_COLS)].to_csv(pairs, index=False)
    assert cli(["predict", "--model", "models:/kuka-net/1", "--pairs", pairs, "--out", tmp_path / "p.csv",
                 "--tracking-uri", trained["store"]]) == 0
    expected = pd.read_csv(tmp_path / "p.csv")["sv_kuka"].to_numpy()
    port = _free_port()
    venv_bin = str(Path(sys.executable).parent)  # mlflow runs uvicorn by name: it must be on PATH
    env = {**os.environ, "MLFLOW_TRACKING_URI": trained["store"], "PATH": venv_bin + os.pathsep + os.environ["PATH"]}
    log = open(tmp_path / "serve.log", "wb")
    server = subprocess.Popen([str(Path(venv_bin) / "mlflow"), "models", "serve", "-m", "models:/kuka-net/1",
                               "--env-manager", "local", "-p", str(port), "-w", "1"],
                              env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert server.poll() is None, (tmp_path / "serve.log").read_text()[-2000:]
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2):
                    break
            except OSError:
                assert time.monotonic() < deadline, "the model server did not come up in 120 s"
                time.sleep(0.5)
        body = json.dumps({"dataframe_split": rows[list(INPUT_COLS)].to_dict(orient="split", index=False)}).encode()
        request = urllib.request.Request(f"http://127.0.0.1:{port}/invocations", data=body,
                                         headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(request, timeout=60) as reply:
            answer = json.loads(reply.read())
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # the group this test started: mlflow and its uvicorn child
        server.wait(timeout=30)
        log.close()
    served = np.array([row["sv_kuka"] for row in answer["predictions"]])
    np.testing.assert_allclose(served, expected, rtol=1e-6)
