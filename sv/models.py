"""SV networks (paper Sec. III and IV): baseline net, multitask MT-Net, transfer init.

Layer numbering follows Eq. (3): layer i = 0 is the input x0 = (c1, c2), hidden
layers HL1..HL3 are i = 1, 2, 3 and the output is i = 4. ``layers()[i]`` is the
``nn.Linear`` holding W^{i,i+1} and b^{i,i+1}; ``activations(x)[k - 1]`` is the
output of HL k, Phi_k(...). Analysis code should read weights through these.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .errors import ConfigError

N_INPUT = 14  # (c1, c2) for a 7-DOF arm
HIDDEN = (1024, 512, 256)  # bottom-heavy, as in the paper
N_HIDDEN = len(HIDDEN)


class InputMap(nn.Module):
    """The strong-learner protocol's input layer without weights (``sv.protocols``): the pair (c1, c2) ->
    standardised (c1, c2, |c2 - c1|), 21 features for 7 joints. |c2 - c1| is how far each joint moves,
    which the SV grows with; ``mean`` / ``std`` are buffers (saved with the net), fitted by ``fit``."""

    def __init__(self, n_joints: int = N_INPUT // 2):
        super().__init__()
        self.register_buffer("mean", torch.zeros(3 * n_joints))
        self.register_buffer("std", torch.ones(3 * n_joints))

    @property
    def n_out(self) -> int:
        return len(self.mean)

    @staticmethod
    def raw(x: torch.Tensor) -> torch.Tensor:
        d = x.shape[-1] // 2
        return torch.cat([x, (x[..., d:] - x[..., :d]).abs()], dim=-1)

    @classmethod
    def fit(cls, x: torch.Tensor) -> InputMap:
        """Standardisation fitted on the rows ``x`` (n, 14); constant columns keep a scale of 1."""
        f = cls.raw(x.double())
        out = cls(x.shape[-1] // 2)
        std = f.std(dim=0)
        out.mean.copy_(f.mean(dim=0))
        out.std.copy_(torch.where(std > 1e-12, std, torch.ones_like(std)))
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (self.raw(x) - self.mean) / self.std


def _linears(widths: Sequence[int]) -> nn.ModuleList:
    return nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))


class SVNet(nn.Module):
    """Baseline and transfer net: 14 -> 1024 -> 512 -> 256 -> 1, ReLU hidden, identity output.

    ``input_map``: an ``InputMap`` in front of HL1 (the strong-learner protocol), else the raw pair."""

    def __init__(self, hidden: Sequence[int] = HIDDEN, n_input: int = N_INPUT, input_map: InputMap | None = None):
        super().__init__()
        self.input_map = input_map
        self.hidden = _linears([input_map.n_out if input_map is not None else n_input, *hidden])
        self.out = nn.Linear(hidden[-1], 1)

    def layers(self) -> list[nn.Linear]:
        """[W^{0,1}, W^{1,2}, W^{2,3}, W^{3,4}] as Linear modules."""
        return [*self.hidden, self.out]

    def activations(self, x: torch.Tensor) -> list[torch.Tensor]:
        acts = []
        if self.input_map is not None:
            x = self.input_map(x)
        for layer in self.hidden:
            x = torch.relu(layer(x))
            acts.append(x)
        return acts

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(n, 14) -> (n,) SV prediction (in normalised units when trained by sv.train)."""
        return self.out(self.activations(x)[-1]).squeeze(-1)


class _Head(nn.Module):
    """The task-specific part of an MT-Net: the unshared hidden layers and the output."""

    def __init__(self, widths: Sequence[int]):
        super().__init__()
        self.hidden = _linears(widths)  # may be empty (SL = 3)
        self.out = nn.Linear(widths[-1], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = torch.relu(layer(x))
        return self.out(x).squeeze(-1)


class MTNet(nn.Module):
    """Multitask net: the first ``sl`` hidden layers are shared, the rest is one head per robot.

    Heads are kept in a ModuleList in ``robots`` order (robot names may hold
    characters a ModuleDict key cannot), so ``heads[j]`` belongs to ``robots[j]``.
    """

    def __init__(self, robots: Sequence[str], sl: int, hidden: Sequence[int] = HIDDEN, n_input: int = N_INPUT,
                 input_map: InputMap | None = None):
        super().__init__()
        robots = tuple(robots)
        if len(robots) < 2 or len(set(robots)) != len(robots):
            raise ConfigError(f"an MT-Net needs at least 2 distinct robots, got robots={','.join(robots)!r}")
        if sl not in range(1, len(hidden) + 1):
            raise ConfigError(f"sl must be in 1..{len(hidden)}, got sl={sl}")
        self.robots = robots
        self.sl = sl
        self.input_map = input_map
        widths = [input_map.n_out if input_map is not None else n_input, *hidden]
        self.shared = _linears(widths[: sl + 1])  # shared[k - 1] is HL k, k <= sl
        self.heads = nn.ModuleList(_Head(widths[sl:]) for _ in robots)

    def last_shared(self) -> nn.Linear:
        """The layer whose weight gradients GradNorm balances."""
        return self.shared[-1]

    def layers(self, robot: str) -> list[nn.Linear]:
        """The four Linear layers on ``robot``'s path (shared ones first)."""
        head = self.heads[self.robots.index(robot)]
        return [*self.shared, *head.hidden, head.out]

    def trunk(self, x: torch.Tensor, tap=None) -> torch.Tensor:
        """The shared layers' output (n, width); with ``tap`` (``sv.gradnorm.SharedTap``) one copy per head
        (n_robots, n, width), split there for GradNorm."""
        if self.input_map is not None:
            x = self.input_map(x)
        for layer in self.shared:
            a, x = x, torch.relu(layer(x))
        return x if tap is None else tap.split(a, x, len(self.heads))

    def forward(self, x: torch.Tensor, tap=None) -> torch.Tensor:
        """(n, 14) -> (n, n_robots), column j is the prediction for ``robots[j]``."""
        z = self.trunk(x, tap)
        if tap is not None:
            return torch.stack([head(zj) for head, zj in zip(self.heads, z)], dim=-1)
        return torch.stack([head(z) for head in self.heads], dim=-1)


def transfer_init(target: SVNet, source: MTNet, hl: int) -> SVNet:
    """Copy HL ``hl`` (weight and bias) of the MT-Net's trunk into a freshly built ``target``.

    Every other parameter of ``target`` is left as initialised, so build it just
    before calling this (sv.train seeds the build, so a transfer and the baseline
    with the same seed differ only in the copied layer).
    """
    if hl not in range(1, N_HIDDEN + 1):
        raise ConfigError(f"hl must be in 1..{N_HIDDEN}, got hl={hl}")
    if hl > source.sl:
        raise ConfigError(f"hl={hl} is not a shared layer of the source MT-Net (sl={source.sl}); need hl <= sl")
    src, dst = source.shared[hl - 1], target.hidden[hl - 1]
    if src.weight.shape != dst.weight.shape:
        raise ConfigError(f"HL{hl} shapes differ: source {tuple(src.weight.shape)}, target {tuple(dst.weight.shape)}")
    with torch.no_grad():
        dst.weight.copy_(src.weight)
        dst.bias.copy_(src.bias)
    return target
