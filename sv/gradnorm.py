"""GradNorm (Chen et al., ICML 2018): learn task weights that balance gradient norms.

Per training step, with task losses L_i and weights w_i:

* G_i = ||grad_W (w_i L_i)|| on W, the last shared layer's weight matrix;
* r_i = (L_i / L_i(0)) / mean_j(L_j / L_j(0)), the relative inverse training rate;
* target_i = mean_j(G_j) * r_i ** alpha, held constant (detached);
* L_grad = sum_i |G_i - target_i| updates only the w_i, with its own optimiser
  (divided by the constant G_avg, see ``backward``);
* the network itself gets grad of sum_i w_i L_i (w_i treated as constants);
* after the step the w_i are clamped positive and renormalised to sum to n tasks.

The paper sets alpha = 1. L_i(0) is the loss of the first step.

The one implementation for both training paths: ``sv.train.train`` (one model) and
``sv.train_batched`` (``n_models`` = T independent models stacked along a leading
dimension, weights (T, n_tasks)). Every formula above is applied row by row; Adam is
elementwise, so one Adam over the (T, n_tasks) weights is T independent Adams.

The G_i: without help, one more backward per task (``torch.autograd.grad`` of L_i on W, through the
heads: with the heads stacked in one batched matmul, each such call goes back through all of them).
With a ``SharedTap`` the forward pass hands each head its own copy of the shared output, so the one
backward the network needs anyway leaves every task's gradient there, and
grad_W (w_i L_i) = a^T (g_i * relu'(z)) is one batched matmul over the tasks (a the layer's input).
"""

from __future__ import annotations

import torch
from torch import nn

MIN_WEIGHT = 1e-4  # keeps w_i > 0 so no task is switched off for good


class SharedTap:
    """What a forward pass records for GradNorm at the last shared layer (h = relu(a W + b)).

    ``split(a, h, n_tasks)`` returns h repeated per task, shape (..., n_tasks, B, out), whose slice i must
    feed task i's head and nothing else; after the backward its gradient holds each task's part
    (``GradNorm.backward(losses, tap)``). Leading dims: none for one model, T for stacked models."""

    def __init__(self):
        self.a = self.h = self.grad = None

    def split(self, a: torch.Tensor, h: torch.Tensor, n_tasks: int) -> torch.Tensor:
        self.a, self.h, self.grad = a.detach(), h.detach(), None
        copies = h.unsqueeze(-3).expand(*h.shape[:-2], n_tasks, *h.shape[-2:]).contiguous()
        if copies.requires_grad:
            copies.register_hook(self._keep)
        return copies

    def _keep(self, grad: torch.Tensor) -> None:
        self.grad = grad

    def weight_grad_norms(self) -> torch.Tensor:
        """||a^T (g_i * relu'(z))|| per task: (n_tasks,), or (T, n_tasks) stacked; the matmul in the
        gradients' dtype (bfloat16 under autocast, as autograd's own weight gradient there)."""
        if self.grad is None:
            raise RuntimeError("SharedTap: no gradient recorded (was the backward run through split's output?)")
        g = self.grad * (self.h > 0).unsqueeze(-3).to(self.grad.dtype)  # (..., R, B, out)
        one = g.dim() == 3  # one model: no leading dim
        a = self.a[None] if one else self.a
        g = g[None] if one else g
        m, r, b, out = g.shape
        grads = torch.bmm(a.to(g.dtype).mT, g.permute(0, 2, 1, 3).reshape(m, b, r * out))  # (m, in, R * out)
        # the sum of squares, not vector_norm over dims (1, 3): on the CPU (torch 2.13) that reduction of
        # non-adjacent dims is 2e-4 off in float32
        norms = grads.float().reshape(m, -1, r, out).square().sum(dim=(1, 3)).sqrt()  # (m, R)
        self.a = self.h = self.grad = None
        return norms[0] if one else norms


class GradNorm:
    """Usage per batch: ``gn.backward(losses)``, then ``model_opt.step()`` and ``gn.step()``.

    The weight optimiser is Adam with lr 0.025 (the GradNorm paper does not fix
    it; this is the common choice in public implementations).

    ``n_models`` None: one model, ``shared_weight`` its last shared layer's weight,
    ``weights`` and losses of shape (n_tasks,). ``n_models`` T: T models stacked,
    ``shared_weight`` the stacked (T, in, out) tensor whose slice t is model t's,
    ``weights`` and losses of shape (T, n_tasks); ``keep_models`` drops models.
    """

    def __init__(self, n_tasks: int, shared_weight: torch.Tensor, alpha: float = 1.0, lr: float = 0.025,
                 n_models: int | None = None):
        if n_tasks < 1:
            raise ValueError(f"n_tasks must be >= 1, got {n_tasks}")
        if n_models is not None and (n_models < 1 or shared_weight.shape[0] != n_models):
            raise ValueError(f"n_models={n_models} must be >= 1 and match the shared weight's leading dimension "
                             f"(shape {tuple(shared_weight.shape)})")
        self.n_tasks = n_tasks
        self.n_models = n_models
        self.shared_weight = shared_weight
        self.alpha = alpha
        self.lr = lr
        shape = (n_tasks,) if n_models is None else (n_models, n_tasks)
        self.weights = nn.Parameter(torch.ones(shape, device=shared_weight.device))
        self.optimizer = torch.optim.Adam([self.weights], lr=lr)
        self.initial_losses: torch.Tensor | None = None

    def _norms(self, losses: torch.Tensor) -> torch.Tensor:
        """||grad_W L_i|| per task (per model and task when stacked), no graph."""
        w = self.shared_weight
        if self.n_models is None:
            return torch.stack([torch.autograd.grad(losses[i], w, retain_graph=True)[0].norm()
                                for i in range(self.n_tasks)])
        # d(sum_t L_ti)/dW is, in slice t, d L_ti / dW_t: one grad call per task gives every model's norm.
        return torch.stack([
            torch.autograd.grad(losses[:, i].sum(), w, retain_graph=True)[0].reshape(self.n_models, -1).norm(dim=1)
            for i in range(self.n_tasks)
        ], dim=1)

    def backward(self, losses: torch.Tensor, tap: SharedTap | None = None) -> torch.Tensor:
        """Fill model gradients with grad(sum w_i L_i) and ``weights.grad`` with grad L_grad.

        ``losses`` is the (n_tasks,) vector of task losses, (n_models, n_tasks) when
        stacked (with graph). Returns the weighted total loss (detached; summed over
        models). Model gradients are accumulated, so zero them before calling, as
        with ``loss.backward()``. ``tap``: the ``SharedTap`` the forward pass split the
        shared output with (the norms then come from this one backward); None: one
        ``autograd.grad`` per task.
        """
        if losses.shape != self.weights.shape:
            raise ValueError(f"expected task losses of shape {tuple(self.weights.shape)}, got {tuple(losses.shape)}")
        tiny = torch.finfo(losses.dtype).tiny
        if self.initial_losses is None:
            self.initial_losses = losses.detach().clone().clamp_min(tiny)
        # G_i = w_i * norm_i is linear in w_i, so no second-order terms.
        w = self.weights.detach()
        norms = self._norms(losses) if tap is None else None
        total = (w * losses).sum()
        total.backward()
        if tap is not None:  # the tapped gradients are of w_i L_i; w_i >= MIN_WEIGHT (renormalised after each step)
            norms = tap.weight_grad_norms() / w

        g = self.weights * norms
        ratio = losses.detach() / self.initial_losses
        r = ratio / ratio.mean(dim=-1, keepdim=True)
        target = (g.mean(dim=-1, keepdim=True) * r**self.alpha).detach()
        # Divided by G_avg (a constant): same minimiser, but a scale-free gradient, so
        # Adam's moments are not ruled for good by the huge losses of the first steps.
        # Summed over stacked models: each row's weights get only their own row's gradient.
        grad_loss = ((g - target).abs().sum(dim=-1) / target.mean(dim=-1).clamp_min(tiny)).sum()
        self.optimizer.zero_grad(set_to_none=True)
        grad_loss.backward()
        return total.detach()

    @torch.no_grad()
    def step(self) -> None:
        self.optimizer.step()
        self.weights.clamp_(min=MIN_WEIGHT)
        self.weights.mul_(self.n_tasks / self.weights.sum(dim=-1, keepdim=True))

    def keep_models(self, models: torch.Tensor, shared_weight: torch.Tensor) -> None:
        """Keep only the stacked models ``models`` (row indices, in their new order).

        ``shared_weight`` is the new stacked shared weight (its rows: those models).
        Their weights, initial losses and Adam state (step, moments) carry over, so
        each kept model goes on exactly as if the others had never been there.
        """
        if self.n_models is None:
            raise ValueError("keep_models needs stacked models (n_models)")
        rows = torch.as_tensor(models, dtype=torch.long, device=self.weights.device)
        if len(rows) < 1 or shared_weight.shape[0] != len(rows):
            raise ValueError(f"keeping {len(rows)} models, but the shared weight has shape "
                             f"{tuple(shared_weight.shape)}")
        state = self.optimizer.state[self.weights]
        weights = nn.Parameter(self.weights.detach()[rows].clone())
        self.optimizer = torch.optim.Adam([weights], lr=self.lr)
        if state:  # no state before the first step
            self.optimizer.state[weights] = {"step": state["step"].clone(), "exp_avg": state["exp_avg"][rows].clone(),
                                             "exp_avg_sq": state["exp_avg_sq"][rows].clone()}
        self.weights = weights
        self.shared_weight = shared_weight
        self.n_models = len(rows)
        if self.initial_losses is not None:
            self.initial_losses = self.initial_losses[rows].clone()
