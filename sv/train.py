"""Train one network: a baseline, an MT-Net (with GradNorm) or a transfer net.

Definitions used everywhere in sv-bench:

* **Accuracy** (percent, per robot, on the eval split, in litres)::

      accuracy = 100 * (1 - mean(|pred - true| / true))

  100 is perfect; a poor predictor can score below 0.
* **Label normalisation**: every robot's labels are divided by ONE number, the
  largest Kuka SV of the dataset's whole training split (the paper: "normalized
  to Kuka's maximum volume of 311.17 litres"). A dataset without Kuka uses the
  largest SV of its first robot (``dataset.robots[0]``, alphabetical) instead;
  the robot and value are logged as params ``normaliser_robot``/``normaliser_litres``.
  Using the whole split (not the first ``datasize`` rows) keeps the scale the same
  for every data size, so transferred weights see the labels they were trained on.
* **Losses**: training minimises MSE on normalised labels (Adagrad, lr 0.1,
  initial accumulator 0.1 as in Keras/TensorFlow);
  reported losses (``train_loss``, ``eval_loss_<robot>``) are MSE in litres^2.
  ``train_loss`` is the mean over the epoch's batches (and over robots for an MT-Net).
* **Batch size** default: ``max(1, datasize // 100)``, so an epoch is always ~100
  steps (paper: batch 1, 10, 1000 for 100, 1000, 100k samples).
* **Divergence**: a non-finite loss or weight stops the run with status
  ``failed`` and a reason; failed runs carry no curve fit and must not be averaged.
* **Protocol** (``TrainConfig.protocol``): ``paper`` (the default; everything above) or ``modern``
  (``sv.protocols``: standardised input features, AdamW with warm-up and cosine, relative-error loss,
  early stopping on the validation split). Under ``modern``, ``train_loss`` is the mean relative error
  (no unit), the full data size is the training file less its validation rows, and the final accuracy
  is the eval accuracy of the epoch with the best validation accuracy (``TrainResult.best_epoch``).
* **Precision** (``TrainConfig.precision``): ``fp32`` (the default) is IEEE float32 throughout;
  ``tf32`` lets CUDA matmuls use TF32 tensor cores (inputs rounded to a 10-bit mantissa, float32
  accumulation; ``precision_mode``; on the CPU it is float32); ``bf16`` runs the forward pass under
  bfloat16 autocast (``autocast``: matmuls on bfloat16 copies of the float32 weights, float32
  accumulation, activations in bfloat16, on CUDA and on the CPU); losses, gradients' master copies,
  the optimiser and the accuracy stay float32 (predictions are cast to float32 before the loss).
"""

from __future__ import annotations

import contextlib
import copy
import numbers
import os
import random
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from .datasets.store import Dataset
from .errors import ConfigError, DatasetError
from .gains import CurveFit, fit_curve
from .gradnorm import GradNorm, SharedTap
from .models import N_HIDDEN, InputMap, MTNet, SVNet, transfer_init
from .protocols import ADAMW_BETAS, ADAMW_EPS, PRECISIONS, PROTOCOLS, lr_factor
from .protocols import get as get_protocol
from .references import best_constant

KINDS = ("baseline", "mt", "transfer")
STEPS_PER_EPOCH = 100
NORMALISER_ROBOT = "kuka"


def default_batch_size(datasize: int, protocol: str = "paper") -> int:
    """The batch rule of a protocol (paper: max(1, n // 100))."""
    return get_protocol(protocol).batch_size(datasize, STEPS_PER_EPOCH)


def pick_device(name: str = "auto") -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device={name!r} requested but no CUDA device is available (use cpu or auto)")
    try:
        torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device={name!r} is not a torch device; use auto, cpu, cuda or cuda:N") from None
    return name


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``robots``: MT source robots (for a transfer: the source's,
    filled in from the source net). ``target``: the robot a baseline/transfer learns.
    ``sl``: shared layers of the MT-Net (transfer: the source's). ``hl``: hidden layer
    copied by a transfer. ``datasize``/``batch_size`` None: whole split / default rule."""

    kind: str
    robots: tuple[str, ...] = ()
    target: str | None = None
    sl: int | None = None
    hl: int | None = None
    datasize: int | None = None
    epochs: int = 100
    lr: float | None = None  # None: the protocol's (paper 0.1, modern 1e-3)
    batch_size: int | None = None
    seed: int = 0
    device: str = "auto"
    gradnorm_lr: float = 0.025
    # Adagrad's starting accumulator. torch defaults to 0, which makes the first step
    # +-lr on every weight (0.1 here: it erases a transferred layer). Keras/TensorFlow,
    # the likely framework of the paper, start at 0.1; so do we.
    adagrad_init: float = 0.1
    precision: str = "fp32"  # one of PRECISIONS: "tf32" = TF32 matmuls on CUDA (precision_mode)
    protocol: str = "paper"  # sv.protocols.PROTOCOLS

    def __post_init__(self):
        object.__setattr__(self, "robots", tuple(self.robots))
        proto = get_protocol(self.protocol)  # an unknown protocol is refused here
        if self.lr is None:
            object.__setattr__(self, "lr", proto.lr)
        if self.kind not in KINDS:
            raise ConfigError(f"kind must be one of {', '.join(KINDS)}, got kind={self.kind!r}")
        for name in (*self.robots, *([self.target] if self.target else [])):
            if not name or "," in name:
                raise ConfigError(f"robot names must be non-empty and contain no comma, got {name!r}")
        layers = f"1..{N_HIDDEN}"
        if self.kind == "mt":
            if len(self.robots) < 2 or len(set(self.robots)) != len(self.robots):
                raise ConfigError(f"an MT-Net needs at least 2 distinct robots, got robots={','.join(self.robots)!r}")
            if self.sl not in range(1, N_HIDDEN + 1):
                raise ConfigError(f"sl must be in {layers}, got sl={self.sl}")
            if self.target is not None or self.hl is not None:
                raise ConfigError("an MT-Net takes no target or hl")
        else:
            if not self.target:
                raise ConfigError(f"a {self.kind} run needs a target robot")
        if self.kind == "baseline" and (self.robots or self.sl is not None or self.hl is not None):
            raise ConfigError("a baseline takes only a target robot (no robots, sl or hl)")
        if self.kind == "transfer":
            if self.hl not in range(1, N_HIDDEN + 1):
                raise ConfigError(f"hl must be in {layers}, got hl={self.hl}")
            if self.sl is not None and self.hl > self.sl:
                raise ConfigError(f"hl={self.hl} > sl={self.sl}: only shared layers of the MT-Net can be transferred")
            if self.target in self.robots:
                raise ConfigError(f"target={self.target!r} is one of the source robots ({','.join(self.robots)}); "
                                  "transfer targets must be unseen")
        for name in ("epochs", "datasize", "batch_size", "seed", "sl", "hl"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ConfigError(f"{name} must be an integer, got {name}={value!r}")
            object.__setattr__(self, name, int(value))  # numpy ints from a grid become plain ints
            if name in ("epochs", "datasize", "batch_size") and value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {name}={value!r}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got precision={self.precision!r}")
        if not self.adagrad_init >= 0:
            raise ConfigError(f"adagrad_init must be >= 0, got adagrad_init={self.adagrad_init!r}")
        for name in ("lr", "gradnorm_lr"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {name}={getattr(self, name)!r}")

    @property
    def train_robots(self) -> tuple[str, ...]:
        """The robots whose labels this network fits (its outputs, in order)."""
        return self.robots if self.kind == "mt" else (self.target,)

    def resolve(self, dataset: Dataset, source: MTNet | None = None) -> TrainConfig:
        """Check against the dataset (and transfer source); fill datasize, batch_size, device."""
        cfg = self
        if self.kind == "transfer":
            if source is None:
                raise ConfigError("a transfer run needs a source MT-Net")
            if self.robots and (self.robots, self.sl) != (source.robots, source.sl):
                raise ConfigError(f"config robots/sl ({','.join(self.robots)}, sl={self.sl}) disagree with the "
                                  f"source MT-Net ({','.join(source.robots)}, sl={source.sl})")
            cfg = replace(self, robots=source.robots, sl=source.sl)  # re-validates hl <= sl, unseen target
        for robot in cfg.train_robots:
            if robot not in dataset.robots:
                raise ConfigError(f"robot {robot!r} is not in dataset {dataset.path} (has {', '.join(dataset.robots)})")
        n_train = dataset.size("train")
        if PROTOCOLS[cfg.protocol].early_stopping:  # the validation rows are not trained on
            datasize = cfg.datasize or dataset.n_fit
            if datasize > dataset.n_fit:
                raise DatasetError(f"datasize={datasize} overlaps the validation split of {dataset.path} (its last "
                                   f"{dataset.n_val} of {n_train} training rows); protocol {cfg.protocol} needs "
                                   f"datasize <= {dataset.n_fit}")
        else:
            datasize = cfg.datasize or n_train
        if datasize > n_train:
            raise DatasetError(f"datasize={datasize} is larger than the training split of {dataset.path} ({n_train} rows)")
        batch_size = cfg.batch_size or default_batch_size(datasize, cfg.protocol)
        if batch_size > datasize:
            raise ConfigError(f"batch_size={batch_size} is larger than datasize={datasize}")
        return replace(cfg, datasize=datasize, batch_size=batch_size, device=pick_device(cfg.device))

    def label(self) -> str:
        """Short human name, e.g. transfer-baxter-hl1-from-kuka,wam-sl1-n100-s0 (MLflow run name)."""
        parts = {"baseline": [self.target], "mt": [",".join(self.robots), f"sl{self.sl}"],
                 "transfer": [self.target, f"hl{self.hl}", "from", ",".join(self.robots), f"sl{self.sl}"]}
        tail = [] if self.protocol == "paper" else [self.protocol]
        return "-".join([self.kind, *parts[self.kind], f"n{self.datasize}", f"s{self.seed}", *tail])

    def params(self) -> dict[str, str]:
        """MLflow params (strings; 'none' for unset). Call on a resolved config."""
        keys = ("kind", "robots", "target", "sl", "hl", "datasize", "seed", "lr", "adagrad_init", "batch_size", "epochs",
                "device", "precision", "protocol")
        out = {k: getattr(self, k) for k in keys}
        proto = PROTOCOLS[self.protocol]
        if proto.optimiser != "adagrad":
            del out["adagrad_init"]
            out.update(optimiser=proto.optimiser, weight_decay=proto.weight_decay, loss=proto.loss)
        out["robots"] = ",".join(self.robots)
        if self.kind == "mt":
            out["gradnorm_lr"] = self.gradnorm_lr
        return {k: "none" if v is None or v == "" else str(v) for k, v in out.items()}


def eval_acc_key(robot: str) -> str:
    """Metric/curve name of a robot's eval accuracy."""
    return f"eval_acc_{robot}"


def eval_loss_key(robot: str) -> str:
    """Metric/curve name of a robot's eval MSE (litres^2)."""
    return f"eval_loss_{robot}"


def val_acc_key(robot: str) -> str:
    """Metric/curve name of a robot's validation accuracy (runs that validate: ``sv.protocols``, tuning)."""
    return f"val_acc_{robot}"


def final_acc_key(robot: str) -> str:
    """Metric name of the accuracy a run reports as its result when it differs from the last epoch's
    (early stopping: the eval accuracy of the best validation epoch)."""
    return f"final_acc_{robot}"


def gradnorm_key(robot: str) -> str:
    """Metric/curve name of a robot's GradNorm task weight (MT-Nets only)."""
    return f"gradnorm_w_{robot}"


@dataclass
class TrainResult:
    """Curves are keyed like the MLflow metrics: train_loss, eval_loss_<robot>,
    eval_acc_<robot>, gradnorm_w_<robot> (MT only); ``epochs`` is their x axis.
    ``fits``: sv.gains fit of each robot's eval accuracy curve (empty for a failed run)."""

    config: TrainConfig
    status: str  # "finished" | "failed"
    failure_reason: str | None
    epochs: list[int]
    curves: dict[str, list[float]]
    final_accuracy: dict[str, float]
    fits: dict[str, CurveFit]
    normaliser_robot: str
    normaliser_litres: float
    model: nn.Module
    run_id: str | None = None
    best_epoch: int | None = None  # early stopping: the epoch whose net is kept (its eval accuracy is final)

    @property
    def ok(self) -> bool:
        return self.status == "finished"

    @property
    def accuracy(self) -> float:
        """Final eval accuracy of a single-robot run (baseline/transfer)."""
        if len(self.final_accuracy) != 1:
            raise ValueError("accuracy is per robot for an MT-Net; use final_accuracy")
        return next(iter(self.final_accuracy.values()))


def label_normaliser(dataset: Dataset) -> tuple[str, float]:
    robot = NORMALISER_ROBOT if NORMALISER_ROBOT in dataset.robots else dataset.robots[0]
    return robot, float(dataset.labels("train", robot).max())


def input_map(cfg: TrainConfig, dataset: Dataset) -> InputMap | None:
    """The protocol's input standardisation: fitted on the inputs of every training row outside the validation
    split (inputs only, the same pairs for every robot), so it is the same for every data size and robot and
    a transferred HL1 sees the inputs it was trained on."""
    if not PROTOCOLS[cfg.protocol].input_map:
        return None
    return InputMap.fit(torch.tensor(dataset.inputs("train", dataset.n_fit)))


def output_bias(cfg: TrainConfig, dataset: Dataset, scale: float) -> list[float] | None:
    """The protocol's starting output bias per trained robot (normalised units): the best constant of the run's
    own training labels, so a net starts as good as the constant reference. None: PyTorch's default."""
    if not PROTOCOLS[cfg.protocol].output_bias:
        return None
    return [best_constant(dataset.labels("train", r, cfg.datasize)) / scale for r in cfg.train_robots]


def losses_of(pred: torch.Tensor, y: torch.Tensor, protocol: str, dim: int = 0) -> torch.Tensor:
    """Per-robot training loss of normalised predictions over ``dim`` (the rows): MSE or mean relative error."""
    if PROTOCOLS[protocol].loss == "relative":
        return ((pred - y).abs() / y).mean(dim=dim)
    return ((pred - y) ** 2).mean(dim=dim)


MT_INIT_STREAM = 0x4D54  # "MT": MT-Nets draw their initial weights from their own stream


def build_model(cfg: TrainConfig, source: MTNet | None = None, inputs: InputMap | None = None,
                bias: list[float] | None = None) -> nn.Module:
    """Fresh weights from the torch seed; an MT-Net's from a stream of its own.

    A baseline and a transfer of the same seed start from the same weights, so a transfer differs
    from its baseline only in the copied layer. An MT-Net of that seed must not share them: a
    transfer of its layer 2 would otherwise also get (in its "fresh" layer 1) the MT-Net's initial
    layer 1, which its layer 2 was trained on top of (a seed coupling that inflated transfer gains).
    """
    if cfg.kind == "mt":
        mt_seed = int(np.random.SeedSequence([cfg.seed, MT_INIT_STREAM]).generate_state(1)[0])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(mt_seed)
            net = MTNet(cfg.robots, cfg.sl, input_map=copy.deepcopy(inputs))
        outs = [head.out for head in net.heads]
    else:
        net = SVNet(input_map=copy.deepcopy(inputs))
        net = transfer_init(net, source, cfg.hl) if cfg.kind == "transfer" else net
        outs = [net.out]
    if bias is not None:  # set after the draws: the other weights are the same with or without it
        with torch.no_grad():
            for out, b in zip(outs, bias, strict=True):
                out.bias.fill_(b)
    return net


@torch.no_grad()
def evaluate(model: nn.Module, x: torch.Tensor, y_litres: torch.Tensor, scale: float,
             precision: str = "fp32") -> tuple[list[float], list[float]]:
    """Per-robot eval MSE (litres^2) and accuracy (percent, module docstring); the forward pass at ``precision``."""
    model.eval()
    with autocast(precision, x.device):
        pred = model(x).reshape(len(x), -1).float() * scale
    mse = ((pred - y_litres) ** 2).mean(dim=0)
    acc = 100.0 * (1.0 - ((pred - y_litres).abs() / y_litres).mean(dim=0))
    return mse.tolist(), acc.tolist()


def _tensors(dataset: Dataset, split: str, robots, n, device) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.tensor(dataset.inputs(split, n), device=device)  # copies: the frame's arrays are read-only
    y = np.stack([dataset.labels(split, r, n) for r in robots], axis=1)
    return x, torch.tensor(y, dtype=torch.float32, device=device)


def reversed_pairs(x: torch.Tensor) -> torch.Tensor:
    """(c1, c2) -> (c2, c1) for each row of raw pairs."""
    d = x.shape[1] // 2
    return torch.cat([x[:, d:], x[:, :d]], dim=1)


def train_tensors(dataset: Dataset, robots, n: int, device, reverse: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The first n training pairs and labels (litres); with ``reverse`` followed by the same n reversed, same labels
    (both training engines use this layout: row n + i is row i reversed)."""
    x, y = _tensors(dataset, "train", robots, n, device)
    return (torch.cat([x, reversed_pairs(x)]), torch.cat([y, y])) if reverse else (x, y)


class _ProcessFlag:
    """A process-wide torch flag set for a block, by one thread or by several at once (the batched
    executor's thread workers train groups concurrently in one process): the first block in saves the
    flag and sets it, the last one out restores it, so one thread's exit cannot switch it off under
    another. Blocks that overlap must want the same value (a ConfigError names both)."""

    def __init__(self, name: str, get: Callable[[], object], put: Callable[[object], None],
                 show: Callable[[object], str] = str):
        self.name, self._get, self._put, self._show = name, get, put, show
        self._lock = threading.Lock()
        self._count, self._value, self._saved = 0, None, None

    @contextlib.contextmanager
    def held(self, value):
        with self._lock:
            if self._count and value != self._value:
                raise ConfigError(f"{self.name} {self._show(value)} asked for while a block running at the same time "
                                  f"holds {self._show(self._value)} (blocks at once in one process share it)")
            if not self._count:
                self._saved = self._get()
                self._put(value)
                self._value = value
            self._count += 1
        try:
            yield
        finally:
            with self._lock:
                self._count -= 1
                if not self._count:
                    self._put(self._saved)


def _put_tf32(pair) -> None:
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = pair


# (enabled, warn_only) of torch's deterministic algorithms; (matmul, cuDNN) TF32
_DETERMINISTIC = _ProcessFlag(
    "deterministic", lambda: (torch.are_deterministic_algorithms_enabled(),
                              torch.is_deterministic_algorithms_warn_only_enabled()),
    lambda pair: torch.use_deterministic_algorithms(pair[0], warn_only=pair[1]))
_TF32 = _ProcessFlag("precision", lambda: (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32),
                     _put_tf32, show=lambda pair: "tf32" if pair[0] else "fp32")


@contextlib.contextmanager
def deterministic_kernels():
    """Deterministic kernels for the block (thread-safe: ``_ProcessFlag``); cuBLAS needs its workspace setting."""
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    with _DETERMINISTIC.held((True, True)):
        yield


@contextlib.contextmanager
def _deterministic(seed: int):
    """Seed everything and switch on deterministic kernels, restoring the global flag after. Seeding is
    process-wide: threads that build nets at the same time hold ``sv.train_batched``'s lock around it."""
    with deterministic_kernels():
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        yield


def autocast(precision: str, device) -> contextlib.AbstractContextManager:
    """The forward pass's block at ``precision``: bfloat16 autocast for "bf16" (without its cast cache, which a
    CUDA graph must not hold across replays), else nothing (fp32 and tf32 are float32 tensors)."""
    if precision != "bf16":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, cache_enabled=False)


@contextlib.contextmanager
def precision_mode(precision: str):
    """Matmul precision for a block: "tf32" switches TF32 on for CUDA matmuls (and cuDNN), "fp32" and "bf16"
    off (bf16's matmuls are bfloat16 under ``autocast``; what it leaves in float32 stays IEEE float32);
    the global flags are restored after (thread-safe: ``_ProcessFlag``). CPU kernels ignore both flags."""
    if precision not in PRECISIONS:
        raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    with _TF32.held((precision == "tf32",) * 2):
        yield


def divergence(train_loss: float, eval_loss: list[float], weights_finite: bool) -> str | None:
    """Why a run diverged after an epoch (the text after "diverged at epoch N: "), or None.

    The one check of ``train`` and ``sv.train_batched`` (there per stacked task).
    """
    if not np.isfinite(train_loss):
        return f"train loss is {train_loss}"
    if not np.isfinite(eval_loss).all():
        return f"eval loss is {eval_loss}"
    if not weights_finite:
        return "non-finite network weights"
    return None


def _optimiser(cfg: TrainConfig, model: nn.Module) -> torch.optim.Optimizer:
    proto = PROTOCOLS[cfg.protocol]
    if proto.optimiser == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=ADAMW_BETAS, eps=ADAMW_EPS,
                                 weight_decay=proto.weight_decay)
    # An SVNet on a CPU: torch's fused kernel, one pass over the weights instead of several (about twice the
    # speed of a small-batch run). Its accumulator update is a fused multiply-add, an ulp from the unfused one.
    return torch.optim.Adagrad(model.parameters(), lr=cfg.lr, initial_accumulator_value=cfg.adagrad_init,
                               fused=fused_adagrad(next(model.parameters()).device, cfg.kind))


def fused_adagrad(device: torch.device, kind: str) -> bool:
    """Whether Adagrad runs torch's fused kernel (sv.train and sv.train_batched alike): SVNets on the CPU.
    CUDA has no fused Adagrad. MT-Nets keep the unfused update: GradNorm turns ulp differences into
    different runs within two epochs (seen here: 1.8 % of the loss), so the fused kernel would part the
    stacked and the one-at-a-time MT-Net, which agree with the unfused one."""
    return device.type == "cpu" and kind != "mt"


@dataclass
class _Best:
    """Early stopping's record: the best mean validation accuracy, its epoch, weights and eval accuracies."""

    score: float
    epoch: int
    state: dict
    eval_acc: list[float]


def train(cfg: TrainConfig, dataset: Dataset, source: MTNet | None = None,
          on_epoch: Callable[[int, dict[str, float]], None] | None = None,
          validate: bool | None = None) -> TrainResult:
    """Train one network; ``on_epoch(epoch, metrics)`` is called after every epoch.

    ``validate``: also compute the validation accuracy every epoch (``val_acc_<robot>``; None: when the
    protocol early-stops). Tuning validates paper-protocol runs this way."""
    cfg = cfg.resolve(dataset, source)
    proto = PROTOCOLS[cfg.protocol]
    validate = proto.early_stopping if validate is None else validate
    robots, bs = cfg.train_robots, cfg.batch_size
    norm_robot, scale = label_normaliser(dataset)
    x, y = train_tensors(dataset, robots, cfg.datasize, cfg.device, proto.reversed_pairs)
    y = y / scale
    n = len(x)  # rows an epoch passes over (2 x datasize with reversed pairs)
    x_eval, y_eval = _tensors(dataset, "eval", robots, None, cfg.device)
    x_val, y_val = _tensors(dataset, "val", robots, None, cfg.device) if validate else (None, None)
    inputs = input_map(cfg, dataset)
    curves: dict[str, list[float]] = {}
    epochs: list[int] = []
    status, reason, best = "finished", None, None
    steps = -(-n // bs)
    with _deterministic(cfg.seed), precision_mode(cfg.precision):
        model = build_model(cfg, source, inputs, output_bias(cfg, dataset, scale)).to(cfg.device)
        opt = _optimiser(cfg, model)
        gn = GradNorm(len(robots), model.last_shared().weight, lr=cfg.gradnorm_lr) if cfg.kind == "mt" else None
        order = torch.Generator().manual_seed(cfg.seed)  # data order, independent of init
        for epoch in range(1, cfg.epochs + 1):
            model.train()
            perm = torch.randperm(n, generator=order).to(cfg.device)
            loss_sum = torch.zeros((), device=cfg.device)  # summed on device: no sync per step
            for k, start in enumerate(range(0, n, bs)):
                idx = perm[start:start + bs]
                tap = None if gn is None else SharedTap()  # GradNorm's norms from the one backward
                with autocast(cfg.precision, x.device):
                    pred = (model(x[idx]) if tap is None else model(x[idx], tap)).reshape(len(idx), -1)
                losses = losses_of(pred.float(), y[idx], cfg.protocol)  # per robot, in float32
                opt.zero_grad(set_to_none=True)
                if gn is None:
                    losses.sum().backward()
                else:
                    gn.backward(losses, tap)
                if proto.warmup:
                    opt.param_groups[0]["lr"] = cfg.lr * lr_factor((epoch - 1) * steps + k, cfg.epochs * steps,
                                                                   proto.warmup)
                opt.step()
                if gn is not None:
                    gn.step()
                loss_sum += losses.detach().mean() * len(idx)
            train_loss = loss_sum.item() / n * (scale**2 if proto.loss == "mse" else 1.0)
            eval_loss, eval_acc = evaluate(model, x_eval, y_eval, scale, cfg.precision)
            metrics = {"train_loss": train_loss}
            val_acc = evaluate(model, x_val, y_val, scale, cfg.precision)[1] if validate else []
            for j, robot in enumerate(robots):
                metrics[eval_loss_key(robot)] = eval_loss[j]
                metrics[eval_acc_key(robot)] = eval_acc[j]
                if validate:
                    metrics[val_acc_key(robot)] = val_acc[j]
                if gn is not None:
                    metrics[gradnorm_key(robot)] = float(gn.weights[j].detach())
            epochs.append(epoch)
            for key, value in metrics.items():
                curves.setdefault(key, []).append(value)
            if on_epoch is not None:
                on_epoch(epoch, metrics)
            weights_finite = all(torch.isfinite(p).all() for p in model.parameters())
            if why := divergence(train_loss, eval_loss, weights_finite):
                status, reason = "failed", f"diverged at epoch {epoch}: {why}"
                break
            if proto.early_stopping:
                score = float(np.mean(val_acc))
                if best is None or score > best.score:
                    best = _Best(score, epoch, copy.deepcopy(model.state_dict()), list(eval_acc))
                elif epoch - best.epoch >= proto.patience(cfg.epochs):
                    break
    final = {r: curves[eval_acc_key(r)][-1] for r in robots}
    if best is not None and status == "finished":
        model.load_state_dict(best.state)
        final = dict(zip(robots, best.eval_acc))
    fits = {r: fit_curve(epochs, curves[eval_acc_key(r)]) for r in robots} if status == "finished" else {}
    return TrainResult(cfg, status, reason, epochs, curves, final, fits, norm_robot, scale, model,
                       best_epoch=best.epoch if best is not None and status == "finished" else None)
