"""Training protocols: the paper's (the default, unchanged) and a strong learner's.

Both train the same nets (``sv.models``: 1024-512-256, ReLU; MT-Nets with GradNorm; a transfer
copies one hidden layer) on the same first n training rows; they differ in how:

================  ==================================  ===============================================
                  ``paper`` (Sec. V)                  ``modern``
================  ==================================  ===============================================
inputs            the raw pair (c1, c2), radians      ``sv.models.InputMap``: (c1, c2, |c2 - c1|),
                                                      standardised on the training rows (module
                                                      ``sv.train``: ``input_map``), saved in the net
loss              MSE of normalised labels            mean relative error |pred - SV| / SV: the loss
                                                      the accuracy measures
optimiser         Adagrad, lr 0.1, accumulator 0.1    AdamW, lr 1e-3, weight decay 1e-2, betas (0.9,
                                                      0.999); lr warms up linearly over the first 5 %
                                                      of the steps, then follows a cosine to 0
batch size        max(1, n // 100)                    clip(n // 100, 10, 1000): ~100 steps an epoch
                                                      for n >= 1,000, 10 rows a step below
output bias       PyTorch's default init              every output starts at its robot's best constant
                                                      (``sv.references.best_constant`` of the first n
                                                      normalised labels): the net starts where the
                                                      constant reference ends
epochs            the grid's (100)                    the grid's, as a budget: early stopping
early stopping    none: the last epoch is the result  on the validation split (``sv.datasets.store``:
                                                      the last rows of the training file): the net
                                                      of the epoch with the best mean validation
                                                      accuracy is kept; training stops after
                                                      ``patience`` epochs without a better one
full data size    the whole training file             the training file without the validation rows
training rows     the first n pairs                   the first n pairs and the same n reversed,
                                                      (c2, c1) with the same labels: the straight-line
                                                      motion swept backwards covers the same volume, so
                                                      an epoch passes over 2n rows (batch rule of n)
================  ==================================  ===============================================

The constants were chosen on the validation split of ``data/paper`` at n = 100 (21 features beat
the 49 of ``sv.references.features``; relative-error loss beat MSE; the output-bias start gained
0.6 points of mean validation accuracy over the four arms, 300 epochs instead of 100 only 0.2);
the eval split was not used. Reversed pairs (revision 2 of ``modern``, whose task keys read ``proto=modern.2``)
were chosen on the validation split at n = 1,000: +2.9 points on the Kuka (88.6 -> 91.5 %, one seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ConfigError


@dataclass(frozen=True)
class Protocol:
    name: str
    optimiser: str  # "adagrad" | "adamw"
    lr: float  # the default learning rate (a config may set its own)
    loss: str  # "mse" | "relative"
    input_map: bool  # standardised (c1, c2, |c2 - c1|) in front of the net
    early_stopping: bool  # select the epoch on the validation split
    min_batch: int = 1
    max_batch: int | None = None
    weight_decay: float = 0.0
    warmup: float = 0.0  # fraction of the steps with a linear warm-up (then cosine); 0 with "adagrad"
    output_bias: bool = False  # outputs start at the best constant of their robot's training labels
    reversed_pairs: bool = False  # train on each pair and its reverse (c2, c1), same label: SV is direction-free
    revision: int = 1  # bumped when the protocol's training changes; > 1 is part of task keys (a store's old runs stay apart)

    @property
    def key_name(self) -> str:
        """The protocol as task keys name it: ``modern`` (revision 1), ``modern.2``, ..."""
        return self.name if self.revision == 1 else f"{self.name}.{self.revision}"

    def rows(self, datasize: int) -> int:
        """Training rows an epoch passes over: n, or 2n with reversed pairs."""
        return 2 * datasize if self.reversed_pairs else datasize

    def batch_size(self, datasize: int, steps_per_epoch: int = 100) -> int:
        bs = max(self.min_batch, datasize // steps_per_epoch)
        bs = min(bs, self.max_batch) if self.max_batch else bs
        return max(1, min(bs, datasize))

    def summary(self, steps_per_epoch: int = 100) -> str:
        """One line for reports: optimiser, loss, inputs, batch rule, stopping."""
        if self.optimiser == "adagrad":
            opt = f"Adagrad lr {self.lr:g}, initial accumulator 0.1"
        else:
            opt = (f"AdamW lr {self.lr:g}, weight decay {self.weight_decay:g}, {self.warmup:.0%} warm-up then cosine")
        batch = f"max({self.min_batch}, n // {steps_per_epoch})"
        if self.max_batch:
            batch = f"clip(n // {steps_per_epoch}, {self.min_batch}, {self.max_batch})"
        parts = [opt, f"{'relative-error' if self.loss == 'relative' else 'MSE'} loss", f"batch {batch}"]
        if self.input_map:
            parts.insert(2, "standardised (c1, c2, abs(c2 - c1))")  # no pipes: it goes into Markdown tables
        if self.output_bias:
            parts.append("outputs start at the best constant")
        if self.reversed_pairs:
            parts.append("each pair also trained reversed")
        if self.early_stopping:
            parts.append("early stopping on the validation split (patience max(5, epochs // 5))")
        return f"protocol `{self.name}`: " + "; ".join(parts)

    def patience(self, epochs: int) -> int:
        """Epochs without a better validation accuracy before a run stops."""
        return max(5, epochs // 5)


PAPER = Protocol("paper", optimiser="adagrad", lr=0.1, loss="mse", input_map=False, early_stopping=False)
MODERN = Protocol("modern", optimiser="adamw", lr=1e-3, loss="relative", input_map=True, early_stopping=True,
                  min_batch=10, max_batch=1000, weight_decay=1e-2, warmup=0.05, output_bias=True, reversed_pairs=True,
                  revision=2)
PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (PAPER, MODERN)}
# The float precisions training and prediction take (TrainConfig.precision, sv.predict): "tf32" = TF32 matmuls on
# CUDA; "bf16" = the matmuls in bfloat16 (training: autocast over float32 weights; prediction: a bfloat16 copy of
# the net). Here, not in sv.train, so the CLI builds its parser without importing torch.
PRECISIONS = ("fp32", "tf32", "bf16")
ADAMW_BETAS = (0.9, 0.999)
ADAMW_EPS = 1e-8  # torch.optim.AdamW's default


def get(name: str) -> Protocol:
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ConfigError(f"protocol must be one of {', '.join(PROTOCOLS)}, got protocol={name!r}") from None


def lr_factor(step: int, total: int, warmup: float) -> float:
    """Learning-rate multiplier of optimiser step ``step`` (0-based) of ``total``: linear warm-up, then cosine.

    ``sv.train_batched`` computes the same on device tensors (``lr_factor_tensor``)."""
    warm = max(1, round(warmup * total))
    if step < warm:
        return (step + 1) / warm
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
