import pytest
import torch

from sv.errors import ConfigError
from sv.models import HIDDEN, MTNet, SVNet, transfer_init

SHAPES = [(1024, 14), (512, 1024), (256, 512), (1, 256)]  # W^{i,i+1}, i = 0..3


def test_svnet_layers_and_output():
    net = SVNet()
    assert [tuple(layer.weight.shape) for layer in net.layers()] == SHAPES
    x = torch.randn(5, 14)
    assert net(x).shape == (5,)
    acts = net.activations(x)
    assert [a.shape[1] for a in acts] == list(HIDDEN)
    assert all((a >= 0).all() for a in acts)  # ReLU outputs
    # The output layer is linear: it can predict negative values.
    with torch.no_grad():
        net.out.bias.fill_(-1e6)
    assert (net(x) < 0).all()


@pytest.mark.parametrize("sl", [1, 2, 3])
def test_mtnet_shapes_per_sl(sl):
    robots = ("kuka", "wam", "baxter")
    net = MTNet(robots, sl)
    assert len(net.shared) == sl
    assert net.last_shared() is net.shared[-1]
    for head in net.heads:
        assert len(head.hidden) == 3 - sl  # SL=3: only the output layer is per robot
    for robot in robots:
        assert [tuple(layer.weight.shape) for layer in net.layers(robot)] == SHAPES
    # Heads own distinct parameters; the trunk is the same object on every path.
    assert net.layers("kuka")[sl - 1] is net.layers("wam")[sl - 1]
    if sl < 3:
        assert net.layers("kuka")[sl] is not net.layers("wam")[sl]
    assert net.layers("kuka")[3] is not net.layers("wam")[3]
    assert net(torch.randn(4, 14)).shape == (4, 3)
    n_params = sum(p.numel() for p in net.parameters())
    per_layer = [o * i + o for o, i in SHAPES]
    assert n_params == sum(per_layer[:sl]) + 3 * sum(per_layer[sl:])


def test_mtnet_column_j_is_robot_j():
    net = MTNet(("kuka", "wam"), 1)
    with torch.no_grad():
        net.heads[1].out.bias.add_(1000.0)
    out = net(torch.randn(3, 14))
    assert (out[:, 1] - out[:, 0] > 500).all()


@pytest.mark.parametrize("robots, sl", [(("kuka",), 1), (("kuka", "kuka"), 1), (("kuka", "wam"), 0), (("kuka", "wam"), 4)])
def test_mtnet_rejects_bad_config(robots, sl):
    with pytest.raises(ConfigError):
        MTNet(robots, sl)


@pytest.mark.parametrize("hl", [1, 2, 3])
def test_transfer_copies_exactly_layer_k(hl):
    torch.manual_seed(0)
    source = MTNet(("kuka", "wam"), 3)
    target = SVNet()
    before = {k: v.clone() for k, v in target.state_dict().items()}
    transfer_init(target, source, hl)
    after = target.state_dict()
    copied = {f"hidden.{hl - 1}.weight", f"hidden.{hl - 1}.bias"}
    assert torch.equal(after[f"hidden.{hl - 1}.weight"], source.shared[hl - 1].weight)
    assert torch.equal(after[f"hidden.{hl - 1}.bias"], source.shared[hl - 1].bias)
    for key in after:
        if key not in copied:
            assert torch.equal(after[key], before[key]), key
    # Other shared layers of the source were not copied.
    for k in range(3):
        if k != hl - 1:
            assert not torch.equal(target.hidden[k].weight, source.shared[k].weight)
    # A copy, not shared storage: training the target leaves the source alone.
    with torch.no_grad():
        target.hidden[hl - 1].weight.add_(1.0)
    assert not torch.equal(target.hidden[hl - 1].weight, source.shared[hl - 1].weight)


@pytest.mark.parametrize("sl, hl", [(1, 2), (2, 3), (3, 0), (3, 4)])
def test_transfer_rejects_unshared_or_missing_layer(sl, hl):
    with pytest.raises(ConfigError, match="hl"):
        transfer_init(SVNet(), MTNet(("kuka", "wam"), sl), hl)
