import math

import numpy as np
import pytest
import torch
from torch import nn

from sv.datasets import load
from sv.datasets.synthetic import make_synthetic
from sv.errors import ConfigError, DatasetError, SVBenchError
from sv.models import MTNet, SVNet
from sv.train import TrainConfig, build_model, default_batch_size, evaluate, label_normaliser, train

FAST = dict(epochs=3, batch_size=20, device="cpu")  # 10 steps per epoch on 200 rows


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds")
    make_synthetic(folder, n_train=200, n_eval=50, seed=0)
    return load(folder)


def test_default_batch_size_keeps_steps_per_epoch():
    assert [default_batch_size(n) for n in (50, 100, 1000, 100_000)] == [1, 1, 10, 1000]


@pytest.mark.parametrize("kwargs, match", [
    (dict(kind="bogus", target="kuka"), "kind"),
    (dict(kind="baseline"), "target"),
    (dict(kind="mt", robots=("kuka",), sl=1), "at least 2"),
    (dict(kind="mt", robots=("kuka", "kuka"), sl=1), "at least 2"),
    (dict(kind="mt", robots=("kuka", "wam"), sl=0), "sl"),
    (dict(kind="mt", robots=("kuka", "wam"), sl=4), "sl"),
    (dict(kind="transfer", target="baxter", hl=0), "hl"),
    (dict(kind="transfer", target="baxter", hl=4), "hl"),
    (dict(kind="transfer", target="baxter", hl=2, robots=("kuka", "wam"), sl=1), "hl=2 > sl=1"),
    (dict(kind="transfer", target="kuka", hl=1, robots=("kuka", "wam"), sl=1), "source robots"),
    (dict(kind="baseline", target="kuka", epochs=0), "epochs"),
    (dict(kind="baseline", target="kuka", lr=0.0), "lr"),
    (dict(kind="baseline", target="kuka", batch_size=0), "batch_size"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        TrainConfig(**kwargs)


def test_resolve_checks_dataset_and_fills_defaults(ds):
    cfg = TrainConfig("baseline", target="kuka", device="cpu").resolve(ds)
    assert (cfg.datasize, cfg.batch_size) == (200, 2)
    assert TrainConfig("baseline", target="kuka", datasize=100).resolve(ds).batch_size == 1
    with pytest.raises(ConfigError, match="'ur5' is not in dataset"):
        TrainConfig("baseline", target="ur5").resolve(ds)
    with pytest.raises(DatasetError, match="datasize=201"):
        TrainConfig("baseline", target="kuka", datasize=201).resolve(ds)
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig("baseline", target="kuka", datasize=10, batch_size=20).resolve(ds)
    with pytest.raises(SVBenchError, match="source"):
        TrainConfig("transfer", target="baxter", hl=1).resolve(ds)
    mt = MTNet(("kuka", "wam"), 1)
    with pytest.raises(ConfigError, match="hl=2 > sl=1"):
        TrainConfig("transfer", target="baxter", hl=2).resolve(ds, mt)
    with pytest.raises(ConfigError, match="unseen"):
        TrainConfig("transfer", target="wam", hl=1).resolve(ds, mt)


def test_accuracy_definition():
    class PlusFive(nn.Module):  # predicts the truth (stored in column 0, normalised) + 5 litres
        def forward(self, x):
            return x[:, 0] + 5.0 / 50.0

    truth = torch.tensor([[10.0], [20.0], [40.0]])
    x = torch.cat([truth / 50.0, torch.zeros(3, 13)], dim=1)
    mse, acc = evaluate(PlusFive(), x, truth, scale=50.0)
    # 100 * (1 - mean |pred - true| / true): relative errors 0.5, 0.25, 0.125
    assert acc == [pytest.approx(100.0 * (1.0 - (0.5 + 0.25 + 0.125) / 3), rel=1e-5)]
    assert mse == [pytest.approx(25.0, rel=1e-5)]  # litres^2


def test_one_normaliser_for_all_robots(ds, tmp_path):
    assert label_normaliser(ds) == ("kuka", pytest.approx(ds.labels("train", "kuka").max()))
    make_synthetic(tmp_path, robots=("wam", "baxter"), n_train=20, n_eval=5)
    no_kuka = load(tmp_path)
    assert label_normaliser(no_kuka) == ("baxter", pytest.approx(no_kuka.labels("train", "baxter").max()))


def test_baseline_trains_and_reports(ds):
    res = train(TrainConfig("baseline", target="wam", **FAST), ds)
    assert res.ok and res.status == "finished" and res.failure_reason is None
    assert res.epochs == [1, 2, 3]
    assert set(res.curves) == {"train_loss", "eval_loss_wam", "eval_acc_wam"}
    assert all(len(v) == 3 for v in res.curves.values())
    assert res.accuracy == res.final_accuracy["wam"] == res.curves["eval_acc_wam"][-1]
    assert math.isfinite(res.accuracy)
    assert res.normaliser_robot == "kuka"  # kuka normalises wam's labels too
    assert isinstance(res.model, SVNet)
    # The returned model reproduces the reported accuracy.
    x = torch.tensor(ds.inputs("eval"))
    y = torch.tensor(ds.labels("eval", "wam"), dtype=torch.float32)[:, None]
    assert evaluate(res.model, x, y, res.normaliser_litres)[1][0] == pytest.approx(res.accuracy, abs=1e-4)


def test_same_seed_same_numbers_different_seed_different(ds):
    a = train(TrainConfig("baseline", target="kuka", seed=3, **FAST), ds)
    b = train(TrainConfig("baseline", target="kuka", seed=3, **FAST), ds)
    c = train(TrainConfig("baseline", target="kuka", seed=4, **FAST), ds)
    assert a.curves == b.curves
    for key in a.model.state_dict():
        assert torch.equal(a.model.state_dict()[key], b.model.state_dict()[key])
    assert a.curves["train_loss"] != c.curves["train_loss"]
    assert a.curves["eval_acc_kuka"] != c.curves["eval_acc_kuka"]


def test_seed_sets_data_order(ds, monkeypatch):
    import sv.train

    def fixed_init(cfg, source=None, inputs=None, bias=None):  # the same initial weights whatever the seed
        torch.manual_seed(0)
        return SVNet()

    monkeypatch.setattr(sv.train, "build_model", fixed_init)
    a = train(TrainConfig("baseline", target="kuka", seed=1, **FAST), ds)
    b = train(TrainConfig("baseline", target="kuka", seed=2, **FAST), ds)
    assert a.curves["train_loss"] != b.curves["train_loss"]  # only the batch order differs


def test_divergence_marks_run_failed(ds):
    res = train(TrainConfig("baseline", target="kuka", lr=1e6, datasize=100, epochs=5, device="cpu"), ds)
    assert res.status == "failed" and not res.ok
    assert res.failure_reason.startswith("diverged at epoch")
    assert len(res.epochs) < 5  # stopped early
    assert res.fits == {}  # no curve fit for a failed run


def test_mt_with_gradnorm(ds):
    robots = ("kuka", "wam", "sawyer")
    cfg = TrainConfig("mt", robots=robots, sl=2, **FAST)
    res = train(cfg, ds)
    assert res.ok and isinstance(res.model, MTNet) and res.model.sl == 2
    assert set(res.final_accuracy) == set(robots)
    weights = np.array([res.curves[f"gradnorm_w_{r}"] for r in robots])
    assert np.allclose(weights.sum(axis=0), 3.0, atol=1e-4) and (weights > 0).all()
    assert not np.allclose(weights, 1.0)  # GradNorm did move them
    again = train(cfg, ds)
    assert again.curves == res.curves  # deterministic with GradNorm too


def test_transfer_starts_from_source_layer(ds):
    mt = MTNet(("kuka", "wam"), 2)
    cfg = TrainConfig("transfer", target="baxter", hl=2, seed=5, **FAST).resolve(ds, mt)
    assert cfg.robots == ("kuka", "wam") and cfg.sl == 2
    torch.manual_seed(5)
    baseline_init = SVNet()
    torch.manual_seed(5)
    net = build_model(cfg, mt)
    assert torch.equal(net.hidden[1].weight, mt.shared[1].weight)
    # Same seed as the baseline: only the copied layer differs at the start.
    assert torch.equal(net.hidden[0].weight, baseline_init.hidden[0].weight)
    assert torch.equal(net.out.weight, baseline_init.out.weight)
    res = train(cfg, ds, source=mt)
    assert res.ok and set(res.final_accuracy) == {"baxter"}
    assert not torch.equal(res.model.hidden[1].weight, mt.shared[1].weight)  # fine-tuned, not frozen


def test_mt_net_init_is_independent_of_the_baseline_init(ds):
    # Same seed: a baseline and a transfer share fresh weights; an MT-Net must not (seed coupling).
    from sv.train import _deterministic

    with _deterministic(0):
        base = build_model(TrainConfig("baseline", target="kuka"))
    with _deterministic(0):
        mt = build_model(TrainConfig("mt", robots=("kuka", "wam"), sl=1))
    with _deterministic(0):
        again = build_model(TrainConfig("mt", robots=("kuka", "wam"), sl=1))
    w_base, w_mt = base.layers()[0].weight, mt.last_shared().weight
    assert w_base.shape == w_mt.shape and not torch.allclose(w_base, w_mt)
    assert torch.equal(w_mt, again.last_shared().weight)  # still deterministic


def test_divergence_reasons():
    from sv.train import divergence

    assert divergence(1.0, [2.0, 3.0], True) is None
    assert divergence(float("nan"), [2.0], True) == "train loss is nan"
    assert divergence(1.0, [2.0, float("inf")], True) == "eval loss is [2.0, inf]"
    assert divergence(1.0, [2.0], False) == "non-finite network weights"
    assert divergence(float("inf"), [float("nan")], False) == "train loss is inf"  # the first reason wins


def test_metric_keys():
    from sv.train import eval_acc_key, eval_loss_key, gradnorm_key

    assert (eval_acc_key("kuka"), eval_loss_key("kuka"), gradnorm_key("kuka")) == (
        "eval_acc_kuka", "eval_loss_kuka", "gradnorm_w_kuka")
