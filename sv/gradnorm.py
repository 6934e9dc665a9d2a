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
"""

from __future__ import annotations

import torch
from torch import nn

MIN_WEIGHT = 1e-4  # keeps w_i > 0 so no task is switched off for good


class GradNorm:
    """Usage per batch: ``gn.backward(losses)``, then ``model_opt.step()`` and ``gn.step()``.

    The weight optimiser is Adam with lr 0.025 (the GradNorm paper does not fix
    it; this is the common choice in public implementations).
    """

    def __init__(self, n_tasks: int, shared_weight: nn.Parameter, alpha: float = 1.0, lr: float = 0.025):
        if n_tasks < 1:
            raise ValueError(f"n_tasks must be >= 1, got {n_tasks}")
        self.n_tasks = n_tasks
        self.shared_weight = shared_weight
        self.alpha = alpha
        self.weights = nn.Parameter(torch.ones(n_tasks, device=shared_weight.device))
        self.optimizer = torch.optim.Adam([self.weights], lr=lr)
        self.initial_losses: torch.Tensor | None = None

    def backward(self, losses: torch.Tensor) -> torch.Tensor:
        """Fill model gradients with grad(sum w_i L_i) and ``weights.grad`` with grad L_grad.

        ``losses`` is the (n_tasks,) vector of task losses (with graph). Returns the
        weighted total loss (detached). Model gradients are accumulated, so zero
        them before calling, as with ``loss.backward()``.
        """
        if losses.shape != (self.n_tasks,):
            raise ValueError(f"expected {self.n_tasks} task losses, got shape {tuple(losses.shape)}")
        if self.initial_losses is None:
            self.initial_losses = losses.detach().clone().clamp_min(torch.finfo(losses.dtype).tiny)
        # ||grad_W L_i||, no graph: G_i = w_i * this is linear in w_i, so no second-order terms.
        norms = torch.stack([
            torch.autograd.grad(losses[i], self.shared_weight, retain_graph=True)[0].norm()
            for i in range(self.n_tasks)
        ])
        w = self.weights.detach()
        total = (w * losses).sum()
        total.backward()

        g = self.weights * norms
        ratio = losses.detach() / self.initial_losses
        r = ratio / ratio.mean()
        target = (g.mean() * r**self.alpha).detach()
        # Divided by G_avg (a constant): same minimiser, but a scale-free gradient, so
        # Adam's moments are not ruled for good by the huge losses of the first steps.
        grad_loss = (g - target).abs().sum() / target.mean().clamp_min(torch.finfo(g.dtype).tiny)
        self.optimizer.zero_grad(set_to_none=True)
        grad_loss.backward()
        return total.detach()

    @torch.no_grad()
    def step(self) -> None:
        self.optimizer.step()
        self.weights.clamp_(min=MIN_WEIGHT)
        self.weights.mul_(self.n_tasks / self.weights.sum())
