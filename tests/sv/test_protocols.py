"""The strong-learner protocol (sv.protocols) and the validation split it selects on."""

import math

import numpy as np
import pytest
import torch

from sv.datasets import load
from sv.datasets.store import validation_size
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError, DatasetError
from sv.models import InputMap, SVNet
from sv.protocols import MODERN, PAPER, lr_factor
from sv.train import TrainConfig, evaluate, train
from sv.train_batched import lr_factor_tensor


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds")
    make_synthetic(folder, n_train=200, n_eval=50, seed=0)
    return load(folder)


def test_validation_split_is_the_tail_of_the_training_file(ds):
    assert [validation_size(n) for n in (20, 50, 200, 400, 100_000, 10**6)] == [10, 10, 20, 40, 2000, 2000]
    assert (ds.n_val, ds.n_fit) == (20, 180)
    np.testing.assert_array_equal(ds.inputs("val"), ds.inputs("train")[180:])
    np.testing.assert_array_equal(ds.labels("val", "kuka"), ds.labels("train", "kuka")[180:])
    # the first n rows (what a data size trains on) never reach it
    assert not set(map(tuple, ds.inputs("train", ds.n_fit))) & set(map(tuple, ds.inputs("val")))


def test_modern_refuses_training_rows_of_the_validation_split(ds):
    with pytest.raises(DatasetError, match="overlaps the validation split.*datasize <= 180"):
        TrainConfig("baseline", target="kuka", datasize=181, protocol="modern").resolve(ds)
    assert TrainConfig("baseline", target="kuka", protocol="modern").resolve(ds).datasize == 180  # default
    assert TrainConfig("baseline", target="kuka").resolve(ds).datasize == 200  # the paper: the whole file
    with pytest.raises(ConfigError, match="protocol must be one of paper, modern"):
        TrainConfig("baseline", target="kuka", protocol="keras")


def test_protocol_defaults():
    assert TrainConfig("baseline", target="kuka").lr == 0.1 == PAPER.lr
    assert TrainConfig("baseline", target="kuka", protocol="modern").lr == 1e-3 == MODERN.lr
    assert [MODERN.batch_size(n) for n in (5, 100, 1000, 98_000, 10**6)] == [5, 10, 10, 980, 1000]
    assert [PAPER.batch_size(n) for n in (5, 100, 1000, 100_000)] == [1, 1, 10, 1000]
    p = TrainConfig("baseline", target="kuka", protocol="modern").params()
    assert p["protocol"] == "modern" and p["optimiser"] == "adamw" and "adagrad_init" not in p


def test_lr_schedule_warms_up_then_follows_a_cosine_to_zero():
    total = 200
    f = [lr_factor(k, total, 0.05) for k in range(total)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)  # 10 warm-up steps
    assert max(f) == pytest.approx(1.0) and f[-1] < 1e-3
    assert all(a >= b for a, b in zip(f[9:], f[10:]))  # then non-increasing
    got = [float(lr_factor_tensor(torch.tensor(float(k)), torch.tensor([float(total)]), 0.05)[0]) for k in range(total)]
    np.testing.assert_allclose(got, f, rtol=1e-5, atol=1e-7)  # the device version is the same function


def test_input_map_standardises_c1_c2_and_the_joint_motion():
    x = torch.rand(500, 14, dtype=torch.float64) * 2 - 1
    m = InputMap.fit(x)
    f = m(x)
    assert f.shape == (500, 21)
    torch.testing.assert_close(f.mean(dim=0), torch.zeros(21, dtype=torch.float64), atol=1e-6, rtol=0)  # float32 buffers
    torch.testing.assert_close(f.std(dim=0), torch.ones(21, dtype=torch.float64), atol=1e-6, rtol=0)
    raw = InputMap.raw(x)
    torch.testing.assert_close(raw[:, 14:], (x[:, 7:] - x[:, :7]).abs())
    # saved with the net: a fresh map filled from the state dict gives the same predictions
    net = SVNet(input_map=InputMap.fit(x.float()))
    again = SVNet(input_map=InputMap())
    again.load_state_dict(net.state_dict())
    torch.testing.assert_close(again(x.float()), net(x.float()))


def test_early_stopping_keeps_the_best_validation_epoch(ds):
    cfg = TrainConfig("baseline", target="kuka", datasize=60, epochs=40, seed=0, device="cpu", protocol="modern")
    res = train(cfg, ds)
    assert res.ok and res.best_epoch is not None
    val = res.curves["val_acc_kuka"]
    assert res.best_epoch == 1 + int(np.argmax(val))  # the first epoch of the best validation accuracy
    assert res.final_accuracy["kuka"] == res.curves["eval_acc_kuka"][res.best_epoch - 1]
    n_run = len(res.epochs)
    assert n_run == 40 or n_run - res.best_epoch == MODERN.patience(40)  # stopped by patience or by the budget
    # the net returned is the best epoch's: its eval accuracy is the reported one
    x = torch.tensor(ds.inputs("eval"))
    y = torch.tensor(ds.labels("eval", "kuka"), dtype=torch.float32)[:, None]
    acc = evaluate(res.model, x, y, res.normaliser_litres)[1][0]
    assert acc == pytest.approx(res.final_accuracy["kuka"], abs=1e-3)
    assert math.isfinite(res.curves["train_loss"][-1]) and res.curves["train_loss"][-1] < 1.0  # relative error


def test_paper_protocol_does_not_validate_unless_asked(ds):
    cfg = TrainConfig("baseline", target="kuka", datasize=40, epochs=2, device="cpu")
    assert "val_acc_kuka" not in train(cfg, ds).curves
    res = train(cfg, ds, validate=True)
    assert len(res.curves["val_acc_kuka"]) == 2 and res.best_epoch is None  # validated, not early-stopped


def test_modern_outputs_start_at_the_best_constant_of_their_training_labels(ds):
    from sv.references import best_constant
    from sv.train import build_model, label_normaliser, output_bias

    _, scale = label_normaliser(ds)
    mt = TrainConfig("mt", robots=("kuka", "wam"), sl=1, datasize=100, protocol="modern").resolve(ds)
    bias = output_bias(mt, ds, scale)
    assert bias == pytest.approx([best_constant(ds.labels("train", r, 100)) / scale for r in ("kuka", "wam")])
    torch.manual_seed(0)
    net = build_model(mt, bias=bias)
    assert [float(h.out.bias.detach()) for h in net.heads] == pytest.approx(bias)
    torch.manual_seed(0)
    plain = build_model(mt)  # the bias is set after the draws: every other weight is the same
    assert all(torch.equal(a, b) for (k, a), (_, b) in zip(net.state_dict().items(), plain.state_dict().items())
               if not k.endswith("out.bias"))
    base = TrainConfig("baseline", target="kuka", datasize=100, protocol="modern").resolve(ds)
    assert float(build_model(base, bias=output_bias(base, ds, scale)).out.bias.detach()) == pytest.approx(bias[0])
    assert output_bias(TrainConfig("baseline", target="kuka").resolve(ds), ds, scale) is None  # paper: torch's init


def test_modern_trains_each_pair_and_its_reverse(ds):
    """Revision 2 of `modern`: row n + i is pair i reversed, (c2, c1), with pair i's label; an epoch passes over 2n
    rows at the batch size of n, and task keys name the revision (older stores' runs are not taken for these)."""
    from sv.train import train_tensors
    from sv.train_batched import _draw_perms, rows, steps_per_epoch

    x, y = train_tensors(ds, ("kuka", "wam"), 50, "cpu", reverse=True)
    raw = torch.tensor(ds.inputs("train", 50))
    assert x.shape == (100, 14) and torch.equal(x[:50], raw)
    assert torch.equal(x[50:, :7], raw[:, 7:]) and torch.equal(x[50:, 7:], raw[:, :7])
    assert torch.equal(y[50:], y[:50])
    assert train_tensors(ds, ("kuka",), 50, "cpu", reverse=False)[0].shape == (50, 14)  # the paper's: n rows
    cfg = TrainConfig("baseline", target="kuka", datasize=100, epochs=1, protocol="modern").resolve(ds)
    assert cfg.batch_size == 10 and rows(cfg) == 200 and steps_per_epoch(cfg) == 20
    assert PAPER.rows(100) == 100 and MODERN.key_name == "modern.2" and PAPER.key_name == "paper"

    # the stacked engine's shared rows hold the largest task's n pairs, then those reversed: a smaller task's
    # reversed row n + i is shared row 180 + i, and its draw is sv.train's permutation of its own 2n rows
    class T:
        def __init__(self, n):
            self.cfg = TrainConfig("baseline", target="kuka", datasize=n, epochs=1, protocol="modern").resolve(ds)
            self.order = torch.Generator().manual_seed(0)

    small = T(40)
    (p,) = _draw_perms([small], 80, pin=False, half=180)
    ref = torch.randperm(80, generator=torch.Generator().manual_seed(0))
    assert torch.equal(p, torch.where(ref >= 40, ref + 140, ref))
