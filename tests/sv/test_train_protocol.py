"""The paper protocol as the README states it, checked against numbers computed here, not by sv.train.

README "Training": MSE loss; Adagrad, lr 0.1, initial accumulator 0.1 (torch's 0 makes the first step +-lr on
every weight, which erases a transferred layer); batch size max(1, n // 100); every robot's labels divided by
one normaliser, the largest Kuka SV of the whole training split; a transfer copies exactly hidden layer k.
tests/sv/test_train.py covers the configuration and the normaliser's choice; this file the numbers.
"""

import numpy as np
import pytest
import torch

from sv.datasets import load
from sv.datasets.store import write_dataset
from sv.datasets.synthetic import make_synthetic
from sv.models import MTNet, SVNet
from sv.train import TrainConfig, build_model, default_batch_size, train


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds")
    make_synthetic(folder, n_train=200, n_eval=50, seed=0)
    return load(folder)


def _adagrad_step_by_hand(params: list[np.ndarray], x: np.ndarray, y: np.ndarray, lr: float, init: float):
    """One full-batch step of the baseline net (ReLU MLP, MSE) in float64 numpy, Adagrad as torch documents it:
    sum = init + g^2, p -= lr * g / (sqrt(sum) + 1e-10)."""
    ws, bs = params[0::2], params[1::2]
    acts = [x]
    for w, b in zip(ws[:-1], bs[:-1]):
        acts.append(np.maximum(acts[-1] @ w.T + b, 0.0))
    pred = acts[-1] @ ws[-1].T + bs[-1]  # (n, 1)
    delta = 2.0 * (pred - y[:, None]) / len(y)  # d mean((pred - y)^2) / d pred
    grads = []
    for i in reversed(range(len(ws))):
        grads[:0] = [delta.T @ acts[i], delta.sum(axis=0)]
        if i:
            delta = (delta @ ws[i]) * (acts[i] > 0)
    return [p - lr * g / (np.sqrt(init + g * g) + 1e-10) for p, g in zip(params, grads)]


def test_first_step_is_adagrad_on_the_mse_of_normalised_labels(ds):
    # Full batch, one epoch: sv.train's net after training is the init after exactly one optimiser step.
    n = 8
    cfg = TrainConfig("baseline", target="wam", datasize=n, batch_size=n, epochs=1, seed=3, device="cpu")
    res = train(cfg, ds)
    torch.manual_seed(3)  # sv.train seeds torch with the run's seed just before building the net
    init = [p.detach().double().numpy() for p in SVNet().parameters()]
    scale = ds.labels("train", "kuka").max()  # Kuka's largest SV of the WHOLE split normalises wam too
    assert res.normaliser_litres == pytest.approx(scale) and scale > ds.labels("train", "kuka", n).max()
    x = ds.inputs("train", n).astype(np.float64)
    want = _adagrad_step_by_hand(init, x, ds.labels("train", "wam", n) / scale, lr=0.1, init=0.1)
    got = [p.detach().double().numpy() for p in res.model.parameters()]
    for g, w, p0 in zip(got, want, init):
        assert np.abs(w - p0).max() > 1e-4  # the step is visible at float32 precision
        np.testing.assert_allclose(g - p0, w - p0, rtol=1e-3, atol=2e-7)
    # Sanity of the oracle: torch's accumulator 0 would have given a different step.
    other = _adagrad_step_by_hand(init, x, ds.labels("train", "wam", n) / scale, lr=0.1, init=0.0)
    assert not np.allclose(other[2], want[2], atol=1e-4)


def test_accumulator_keeps_a_transferred_layer(ds):
    """The README's reason for 0.1: with torch's 0 the first step moves every weight that has a gradient by lr
    (0.1), comparable to HL1's weights themselves (|w| <= 1/sqrt(14) = 0.27): measured, 65 % of the copied
    layer's norm in one step, against 0.4 % with 0.1."""
    torch.manual_seed(0)
    mt = MTNet(("kuka", "wam"), 1)
    src = mt.shared[0].weight.detach().clone()
    change = {}
    for name, extra in (("default", {}), ("torch's 0", {"adagrad_init": 0.0})):
        cfg = TrainConfig("transfer", target="baxter", hl=1, datasize=20, batch_size=20, epochs=1, device="cpu",
                          **extra)
        w = train(cfg, ds, source=mt).model.hidden[0].weight.detach()
        change[name] = float((w - src).norm() / src.norm())  # relative change of the copied layer
    assert change["default"] < 0.1, change  # the default keeps the layer
    assert change["torch's 0"] > 0.3, change  # and the measure can fail: accumulator 0 does erase it


def test_batch_rule_is_max_one_n_over_100():
    sizes = [*range(1, 1001), 1099, 99_999, 100_000, 123_456]
    assert [default_batch_size(n) for n in sizes] == [max(1, n // 100) for n in sizes]


def test_an_epoch_takes_ceil_n_over_batch_steps(ds, monkeypatch):
    steps = []
    real = torch.optim.Adagrad.step
    monkeypatch.setattr(torch.optim.Adagrad, "step", lambda self, *a, **k: (steps.append(1), real(self, *a, **k))[1])
    for n, per_epoch in ((199, 199), (200, 100)):  # batch 1, then 2: ~100 steps or more, never fewer
        steps.clear()
        res = train(TrainConfig("baseline", target="kuka", datasize=n, epochs=2, device="cpu"), ds)
        assert res.config.batch_size == max(1, n // 100) and len(steps) == 2 * per_epoch


def _constant_input_dataset(folder, labels):
    """Every row the same pair: the net can only learn one number, the loss's optimum constant."""
    pairs = np.tile(np.linspace(-1, 1, 14), (len(labels), 1))
    lab = np.asarray(labels, np.float64)
    write_dataset(folder, {"train": (pairs, {"kuka": lab}), "eval": (pairs[:2], {"kuka": lab[:2]})},
                  {"synthetic": True, "config": {"test": "constant inputs"}, "robot_info": {}})
    return load(folder)


def test_mse_optimum_is_the_mean(tmp_path):
    # Labels 100, 100, 100, 400 L: MSE's optimum constant is their mean (175 L); an L1 or relative-error loss
    # would settle at 100 L. Full-batch Adagrad on a one-number problem converges to the optimum.
    data = _constant_input_dataset(tmp_path / "c", [100.0, 100.0, 100.0, 400.0] * 2)
    res = train(TrainConfig("baseline", target="kuka", batch_size=8, epochs=150, device="cpu"), data)
    assert res.normaliser_litres == 400.0
    with torch.no_grad():
        pred = float(res.model(torch.tensor(data.inputs("eval"))[:1])) * res.normaliser_litres
    assert pred == pytest.approx(175.0, abs=2.0)
    # train_loss is the MSE in litres^2: at the optimum, the labels' variance (3 * 75^2 + 225^2) / 4.
    assert res.curves["train_loss"][-1] == pytest.approx(16875.0, rel=0.02)


@pytest.mark.parametrize("hl", [1, 2, 3])
def test_transfer_copies_exactly_layer_k(ds, hl):
    torch.manual_seed(1)
    mt = MTNet(("kuka", "wam"), 3)
    cfg = TrainConfig("transfer", target="baxter", hl=hl, seed=4, device="cpu").resolve(ds, mt)
    torch.manual_seed(4)
    baseline = SVNet().state_dict()
    torch.manual_seed(4)
    net = build_model(cfg, mt).state_dict()
    copied = {f"hidden.{hl - 1}.weight": mt.shared[hl - 1].weight, f"hidden.{hl - 1}.bias": mt.shared[hl - 1].bias}
    assert set(net) == set(baseline)
    for name, value in net.items():
        want = copied.get(name, baseline[name])  # layer k from the MT-Net, everything else the baseline's init
        assert torch.equal(value, want), name
        if name in copied:
            assert not torch.equal(value, baseline[name])
