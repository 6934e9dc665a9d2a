import pytest
import torch
from torch import nn

from sv.gradnorm import GradNorm


class _Tiny(nn.Module):
    """A shared layer and one linear head per task."""

    def __init__(self, n_tasks):
        super().__init__()
        self.shared = nn.Linear(6, 16)
        self.heads = nn.ModuleList(nn.Linear(16, 1) for _ in range(n_tasks))

    def forward(self, x):
        z = torch.relu(self.shared(x))
        return torch.cat([h(z) for h in self.heads], dim=1)


def _run(scales, steps=60, lr=0.05, seed=0, model_lr=1e-3, same_heads=False):
    """Same regression target for every task; task i's loss is multiplied by scales[i]."""
    torch.manual_seed(seed)
    n = len(scales)
    model = _Tiny(n)
    if same_heads:  # fully symmetric tasks
        for head in model.heads[1:]:
            head.load_state_dict(model.heads[0].state_dict())
    opt = torch.optim.SGD(model.parameters(), lr=model_lr)
    gn = GradNorm(n, model.shared.weight, lr=lr)
    x = torch.randn(64, 6)
    y = (x @ torch.randn(6, 1)).repeat(1, n)
    scale = torch.tensor(scales)
    history, g_ratio = [], []
    for _ in range(steps):
        losses = scale * ((model(x) - y) ** 2).mean(dim=0)
        norms = [torch.autograd.grad(losses[i], model.shared.weight, retain_graph=True)[0].norm() for i in range(n)]
        g = gn.weights.detach() * torch.stack(norms)  # G_i before this step
        g_ratio.append(float(g.max() / g.min()))
        opt.zero_grad()
        gn.backward(losses)
        opt.step()
        gn.step()
        history.append(gn.weights.detach().clone())
    return gn, history, g_ratio


def test_scaled_task_weight_goes_down():
    gn, history, g_ratio = _run([10.0, 1.0])
    w = history[-1]
    assert w[0] < 0.5 < 1.5 < w[1]  # rebalanced, clearly
    assert history[5][0] > w[0]  # and it kept moving the same way
    assert g_ratio[-1] < 0.5 * g_ratio[0]  # the weighted gradient norms got closer (from ~10)


def test_weights_positive_and_sum_to_n():
    # A large weight learning rate would push the scaled task's weight below 0 without the clamp.
    gn, history, _ = _run([1.0, 30.0, 300.0], steps=40, lr=0.5, model_lr=1e-5)
    for w in history:
        assert (w > 0).all()
        assert torch.isclose(w.sum(), torch.tensor(3.0), atol=1e-5)
    assert min(float(w.min()) for w in history) < 0.05  # the clamp was exercised


def test_balanced_tasks_keep_equal_weights():
    gn, history, _ = _run([1.0, 1.0, 1.0], steps=20, same_heads=True)
    assert torch.allclose(history[-1], torch.ones(3), atol=1e-4)


def test_model_gradient_is_weighted_sum():
    torch.manual_seed(0)
    model = _Tiny(2)
    gn = GradNorm(2, model.shared.weight)
    with torch.no_grad():
        gn.weights.copy_(torch.tensor([0.5, 1.5]))
    x, y = torch.randn(8, 6), torch.randn(8, 2)
    losses = ((model(x) - y) ** 2).mean(dim=0)
    gn.backward(losses)
    got = model.shared.weight.grad.clone()
    model.zero_grad()
    ((model(x) - y) ** 2).mean(dim=0).mul(torch.tensor([0.5, 1.5])).sum().backward()
    assert torch.allclose(got, model.shared.weight.grad)
    assert gn.weights.grad is not None and gn.initial_losses is not None


def test_weight_gradient_follows_l1_to_detached_targets():
    torch.manual_seed(1)
    model = _Tiny(3)
    gn = GradNorm(3, model.shared.weight)
    x, y = torch.randn(16, 6), torch.randn(16, 3)
    first = ((model(x) - y) ** 2).mean(dim=0)
    gn.backward(first)  # records L_i(0)
    gn.step()
    with torch.no_grad():
        model.heads[0].bias.add_(1.0)  # task 0 now trains worse: r_0 > 1
    losses = ((model(x) - y) ** 2).mean(dim=0)
    norms = torch.stack([torch.autograd.grad(losses[i], model.shared.weight, retain_graph=True)[0].norm()
                         for i in range(3)])
    w = gn.weights.detach().clone()
    gn.backward(losses)
    g = w * norms
    ratio = losses.detach() / gn.initial_losses
    target = g.mean() * ratio / ratio.mean()  # alpha = 1
    # d/dw_i sum_j |G_j - target_j| with targets held constant, scaled by 1 / G_avg.
    expected = torch.sign(g - target) * norms / target.mean()
    assert torch.allclose(gn.weights.grad, expected, rtol=1e-4)


# ---------------------------------------------------------------- stacked models (n_models)
SCALES = [[10.0, 1.0, 1.0], [1.0, 30.0, 1.0], [1.0, 1.0, 5.0], [3.0, 1.0, 0.2]]  # per model: imbalanced tasks


def _problem(t, n_tasks=3):
    """Model t's toy problem: its own initial weights and data (seed t)."""
    torch.manual_seed(100 + t)
    model = _Tiny(n_tasks)
    x = torch.randn(64, 6)
    y = (x @ torch.randn(6, 1)).repeat(1, n_tasks)
    return model, x, y, torch.tensor(SCALES[t][:n_tasks])


class _Stacked:
    """_Tiny models as stacked tensors, as sv.train_batched stacks its nets: shared weight (T, 6, 16)."""

    def __init__(self, models):
        with torch.no_grad():
            self.params = [torch.stack([m.shared.weight.T for m in models]),
                           torch.stack([m.shared.bias[None] for m in models]),
                           torch.stack([torch.cat([h.weight for h in m.heads]) for m in models]),  # (T, tasks, 16)
                           torch.stack([torch.cat([h.bias for h in m.heads]) for m in models])]  # (T, tasks)
        self.params = [p.clone().requires_grad_(True) for p in self.params]

    def __call__(self, x):  # x (T, rows, 6) -> (T, rows, tasks)
        w, b, hw, hb = self.params
        z = torch.relu(torch.baddbmm(b, x, w))
        return torch.bmm(z, hw.transpose(1, 2)) + hb[:, None, :]

    def keep(self, rows):
        self.params = [p.detach()[rows].clone().requires_grad_(True) for p in self.params]


def _steps(forward, params, gn, x, y, scale, steps, loss_dim):
    """``steps`` SGD + GradNorm steps; the weights after each."""
    opt = torch.optim.SGD(params, lr=1e-3)
    history = []
    for _ in range(steps):
        losses = scale * ((forward(x) - y) ** 2).mean(dim=loss_dim)
        opt.zero_grad()
        gn.backward(losses)
        opt.step()
        gn.step()
        history.append(gn.weights.detach().clone())
    return history


def _stacked_run(models, steps, alpha=1.0, drop_after=None, keep=None):
    """GradNorm over the stacked ``models``; with ``drop_after``, keeps only rows ``keep`` after that many steps."""
    problems = [_problem(t) for t in models]
    stack = _Stacked([p[0] for p in problems])
    x, y, scale = (torch.stack([p[k] for p in problems]) for k in (1, 2, 3))
    gn = GradNorm(3, stack.params[0], alpha=alpha, lr=0.05, n_models=len(models))
    first = drop_after if drop_after is not None else steps
    history = _steps(stack, stack.params, gn, x, y, scale, first, loss_dim=1)
    if drop_after is not None:
        rows = torch.tensor(keep)
        stack.keep(rows)
        gn.keep_models(rows, stack.params[0])
        history += _steps(stack, stack.params, gn, x[rows], y[rows], scale[rows], steps - first, loss_dim=1)
    return history


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_stacked_models_match_separate_instances(alpha):
    steps = 25
    stacked = _stacked_run(range(4), steps, alpha=alpha)
    for t in range(4):
        model, x, y, scale = _problem(t)
        gn = GradNorm(3, model.shared.weight, alpha=alpha, lr=0.05)
        alone = _steps(model, model.parameters(), gn, x, y, scale, steps, loss_dim=0)
        for step, (w_stacked, w_alone) in enumerate(zip(stacked, alone)):
            torch.testing.assert_close(w_stacked[t], w_alone, rtol=1e-5, atol=1e-5, msg=f"model {t}, step {step}")
    w = stacked[-1]
    assert torch.allclose(w.sum(dim=1), torch.full((4,), 3.0), atol=1e-5)
    # Each row rebalanced its own problem: the up-scaled task's weight went down.
    assert [int(row.argmin()) for row in w] == [0, 1, 2, 0]


def test_keep_models_continues_as_if_dropped_never_existed():
    steps, drop_after = 20, 8
    dropped = _stacked_run([0, 1, 2], steps, drop_after=drop_after, keep=[2, 0])  # drop model 1, reorder
    never = _stacked_run([2, 0], steps)
    for step in range(drop_after):
        torch.testing.assert_close(dropped[step][[2, 0]], never[step], rtol=1e-5, atol=1e-6)
    for step in range(drop_after, steps):
        assert dropped[step].shape == (2, 3)
        torch.testing.assert_close(dropped[step], never[step], rtol=1e-5, atol=1e-6, msg=f"step {step}")


def test_stacked_shapes_are_checked():
    stack = _Stacked([_problem(t)[0] for t in range(2)])
    with pytest.raises(ValueError, match="n_models"):
        GradNorm(3, stack.params[0], n_models=3)
    gn = GradNorm(3, stack.params[0], n_models=2)
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        gn.backward(torch.ones(3, requires_grad=True))
    with pytest.raises(ValueError, match="stacked"):
        GradNorm(3, _problem(0)[0].shared.weight).keep_models(torch.tensor([0]), stack.params[0])


# ---------------------------------------------------------------- SharedTap: the norms from the one backward
def _tap_case(sl, n_robots, stacked, dtype=torch.float32):
    """An MT-Net (stacked: two of them, as sv.train_batched stacks them) with its losses, made twice: plain, and
    through a SharedTap. Returns (autograd.grad norms, tapped norms, the two runs' gradients of the last shared
    weight), GradNorm weights random."""
    import sv.train_batched as tb
    from sv.gradnorm import SharedTap
    from sv.models import MTNet

    torch.manual_seed(10 * sl + n_robots)
    robots = ("kuka", "wam", "sawyer")[:n_robots]
    nets = [MTNet(robots, sl).to(dtype) for _ in range(2 if stacked else 1)]
    if stacked:
        stack = tb._Stack(nets)
        params, shared = stack.params, stack.last_shared_weight()
        x, y = torch.randn(2, 40, 14, dtype=dtype), torch.rand(2, 40, n_robots, dtype=dtype)

        def forward(tap=None):
            return tb.stacked_forward(params, stack.n_trunk, stack.n_head, n_robots, x, tap)
    else:
        net, shared = nets[0], nets[0].last_shared().weight
        x, y = torch.randn(40, 14, dtype=dtype), torch.rand(40, n_robots, dtype=dtype)

        def forward(tap=None):
            return net(x) if tap is None else net(x, tap)
    dim = 1 if stacked else 0
    gn = GradNorm(n_robots, shared, n_models=2 if stacked else None)
    with torch.no_grad():
        gn.weights.copy_(torch.rand(gn.weights.shape) + 0.5)
    w = gn.weights.detach().to(dtype)
    losses = ((forward() - y) ** 2).mean(dim=dim)
    plain = gn._norms(losses)
    (w * losses).sum().backward()
    grad_plain, shared.grad = shared.grad.clone(), None
    tap = SharedTap()
    losses = ((forward(tap) - y) ** 2).mean(dim=dim)
    (w * losses).sum().backward()
    return plain, tap.weight_grad_norms() / w.float(), grad_plain, shared.grad


@pytest.mark.parametrize("stacked", [False, True])
@pytest.mark.parametrize("sl, n_robots", [(1, 2), (2, 3), (3, 2)])
def test_tapped_norms_are_autograds(sl, n_robots, stacked):
    plain, tapped, grad_plain, grad_tapped = _tap_case(sl, n_robots, stacked)
    assert tapped.shape == plain.shape == ((2, n_robots) if stacked else (n_robots,))
    torch.testing.assert_close(tapped, plain, rtol=3e-5, atol=0)
    torch.testing.assert_close(grad_tapped, grad_plain)  # the split changes nothing else of the backward
    # in float64, both are the same norms to 1e-12: the float32 difference above is rounding
    plain64, tapped64, *_ = _tap_case(sl, n_robots, stacked, torch.float64)
    torch.testing.assert_close(tapped64.double(), plain64, rtol=1e-6, atol=0)  # tapped64 was summed in float32


def test_backward_with_tap_fills_the_same_gradients():
    """GradNorm.backward(losses, tap): the model's and the task weights' gradients as without the tap."""
    from sv.gradnorm import SharedTap
    from sv.models import MTNet

    torch.manual_seed(3)
    net = MTNet(("kuka", "wam", "sawyer"), 1)
    x, y = torch.randn(32, 14), torch.rand(32, 3)
    got = []
    for tap in (None, SharedTap()):
        gn = GradNorm(3, net.last_shared().weight)
        net.zero_grad(set_to_none=True)
        gn.backward(((net(x, tap) if tap else net(x)) - y).pow(2).mean(dim=0), tap)
        got.append([gn.weights.grad.clone(), *(p.grad.clone() for p in net.parameters())])
    for a, b in zip(*got):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-8)
    with pytest.raises(RuntimeError, match="no gradient recorded"):
        SharedTap().weight_grad_norms()
