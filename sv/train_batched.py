"""Train many independent networks of one shape together (stacked weights, one bmm per layer).

The paper's grid is ~170 small training runs per seed (each net ~0.7 M parameters):
one at a time they leave a GPU mostly idle. Here T tasks of the same shape are
trained in lock step:

* **Shapes.** Baselines and transfers are all SVNets (14-1024-512-256-1); MT-Nets
  share a shape when they have the same number of robots and SL. A layer of T nets
  is one tensor ``W`` of shape (T, in, out) (heads of an MT-Net: (T * R, in, out))
  and a bias (T, 1, out); a forward pass is ``torch.baddbmm`` per layer.
* **Independence.** The loss that is back-propagated is the SUM of the per-task
  losses, so each task's slice of the gradient is its own gradient. Adagrad is
  elementwise, so one Adagrad over the stacked tensors is T Adagrads (done here by
  hand so that ``lr`` and ``adagrad_init`` can differ per task); GradNorm is
  ``sv.gradnorm.GradNorm`` with ``n_models=T``: (T, R) task weights, one Adam (also
  elementwise), renormalised per row.
* **Same numbers as sv.train.train.** Each net is built by ``sv.train.build_model``
  under ``sv.train._deterministic(seed)`` (same initial weights, transfer layer
  included), each task draws its batches from its own ``torch.Generator().manual_seed(seed)``
  (same data order), labels use ``label_normaliser``, accuracy/MSE are
  ``sv.train.evaluate``'s formulas, fits are ``sv.gains.fit_curve``. Only the matmul
  kernels differ (bmm instead of addmm), so curves agree to float tolerance, not bitwise.
* **Grouping.** Tasks of one batch share the shape, the number of steps per epoch, the
  device and the precision (and, for MT-Nets, ``gradnorm_lr``); their data sizes, batch
  sizes, targets / robots, seeds, lr and epochs may differ. Each step gathers a (T, B, 14)
  batch, B the group's largest batch size; task t's rows are ``step * bs_t + (0..bs_t-1)``
  of its own permutation and a row mask drops its padding and its ragged last batch, so its
  loss is the mean over its own rows (exactly sv.train's). A task with fewer epochs retires
  early. ``group_configs`` sorts a list of configs into such groups (``mix_batch_sizes=False``:
  one batch size per group, the grouping before mixed batches).
* **CUDA graphs** (``cuda_graphs``, default on for CUDA, never on the CPU). One optimisation
  step (``_step``: batch gather driven by a device-side step counter, forward, masked loss,
  backward / GradNorm, Adagrad, loss sum) reads and writes only static tensors (``_Batch``,
  the stacks, the optimiser state). After ``GRAPH_WARMUP_STEPS`` real steps run eagerly on a
  non-default stream (the group's), one step is captured (``_capture``) and replayed for the rest of every epoch;
  per epoch, outside the graph, the next permutation is copied into the static buffer, then
  evaluation and one host sync. Retiring tasks rebuilds the stacks, so the graph is captured
  again. The eager path runs the same ``_step`` (gradients set to None instead of zeroed in
  place; GradNorm's Adam non-capturable): same numbers.
* **Groups at once in one process** (the batched executor's thread workers). On CUDA each group
  runs on its own stream (one per thread, ``_thread_stream``), so the kernels of several groups'
  graphs run side by side on one card instead of time-slicing it as separate processes do. What is
  process-wide is guarded: seeding and building the nets, and every capture, hold ``CUDA_LOCK``
  (a capture must not see another thread's device synchronisation; captures use the thread-local
  error mode so other threads may allocate meanwhile); the deterministic-kernels and TF32 flags
  are held with ``sv.train``'s thread-safe blocks. ``batched_options(stop=event)``: a set event
  ends every loop after its epoch (KeyboardInterrupt: the runs end KILLED).
* **Protocols** (``sv.protocols``): a group shares its protocol. Under ``modern`` the inputs go
  through the group's ``sv.train.input_map`` once, on the host side of the loop (the stacks start at
  HL1), the loss is the relative error, AdamW is done by hand like Adagrad (per-task lr, torch's
  update order, the warm-up/cosine factor computed on the device from a step counter, so it is
  graph-safe), and every epoch the validation accuracy picks each task's best weights (kept as
  stacked copies) and retires a task after ``patience`` epochs without a better one.
* **Failures.** After every epoch each task is checked by ``sv.train.divergence``
  (non-finite train loss, eval loss or weights). A failed task gets status ``failed``
  with the same reason text, keeps its curves up to that epoch and its (diverged)
  weights, and is dropped from the stacks, so the others go on unaffected.

``train_batched(cfgs, dataset, sources)`` returns one ``sv.train.TrainResult`` per
config, in order, each with its own model (an SVNet / MTNet holding that task's
weights). ``run_tasks_batched`` does the same with MLflow: one run per task, logged
exactly like ``sv.train.run_task``.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .datasets.store import Dataset
from .errors import ConfigError
from .gains import fit_curve
from .gradnorm import GradNorm, SharedTap
from .models import MTNet, SVNet
from .protocols import ADAMW_BETAS, ADAMW_EPS, PROTOCOLS
from .train import (
    TrainConfig,
    TrainResult,
    _deterministic,
    autocast,
    build_model,
    deterministic_kernels,
    default_batch_size,
    divergence,
    eval_acc_key,
    eval_loss_key,
    fused_adagrad,
    gradnorm_key,
    input_map,
    label_normaliser,
    losses_of,
    output_bias,
    pick_device,
    precision_mode,
    train_tensors,
    val_acc_key,
)

ADAGRAD_EPS = 1e-10  # torch.optim.Adagrad's default
EVAL_CHUNK_ELEMS = 1 << 25  # bound on T * rows * width of one eval forward chunk (128 MiB of float32)
GRAPH_WARMUP_STEPS = 3  # eager steps on the group's stream before a CUDA-graph capture (PyTorch's recipe)

# train_batched's defaults for calls that cannot pass them (sv.runs.run_tasks_batched): batched_options.
_CUDA_GRAPHS: contextvars.ContextVar[bool | None] = contextvars.ContextVar("sv_cuda_graphs", default=None)
_STOP: contextvars.ContextVar[threading.Event | None] = contextvars.ContextVar("sv_stop", default=None)
_COMPILED: contextvars.ContextVar[frozenset] = contextvars.ContextVar("sv_compiled", default=frozenset())
COMPILE_PARTS = ("forward", "optimiser")  # what ``compiled`` may name (``_compiles``)
COMPILE_BACKEND = "inductor"  # torch.compile's backend for them (tests trace with "aot_eager")

# Held by whatever touches process-wide CUDA state while groups may train in other threads: seeding and
# building nets, graph captures, and (the executor) any other device work such as a dataset made on the GPU.
CUDA_LOCK = threading.RLock()
_STREAMS = threading.local()  # this thread's stream per device


@contextlib.contextmanager
def batched_options(*, cuda_graphs: bool | None = None, stop: threading.Event | None = None,
                    compiled: Sequence[str] = ()):
    """Defaults for every ``train_batched`` call in the block that does not pass them (e.g. through
    ``sv.runs.run_tasks_batched``). ``cuda_graphs`` None: on for CUDA. ``stop``: once set, each
    loop raises KeyboardInterrupt after its current epoch (a caller that cannot kill a thread stops it so).
    ``compiled``: parts of an SVNet group's step run under torch.compile (``_compiles``)."""
    tokens = _CUDA_GRAPHS.set(cuda_graphs), _STOP.set(stop), _COMPILED.set(compile_parts(compiled))
    try:
        yield
    finally:
        _CUDA_GRAPHS.reset(tokens[0])
        _STOP.reset(tokens[1])
        _COMPILED.reset(tokens[2])


def compile_parts(parts: Sequence[str] | str) -> frozenset:
    """``compiled`` checked: a subset of COMPILE_PARTS (a comma-separated string is split)."""
    parts = [p for p in parts.split(",") if p] if isinstance(parts, str) else list(parts)
    bad = [p for p in parts if p not in COMPILE_PARTS]
    if bad:
        raise ConfigError(f"compiled parts must be among {', '.join(COMPILE_PARTS)}, got {bad[0]!r}")
    return frozenset(parts)


def rows(cfg: TrainConfig) -> int:
    """Training rows an epoch of the task passes over (``Protocol.rows``: 2n with reversed pairs)."""
    return PROTOCOLS[cfg.protocol].rows(cfg.datasize)


def steps_per_epoch(cfg: TrainConfig) -> int:
    return -(-rows(cfg) // cfg.batch_size)


def shape_key(cfg: TrainConfig) -> tuple:
    """Tasks with the same shape key have nets of the same shape."""
    return ("mt", len(cfg.robots), cfg.sl) if cfg.kind == "mt" else ("svnet",)


def group_key(cfg: TrainConfig, mix_batch_sizes: bool = True) -> tuple:
    """Configs with equal keys can be trained in one batch. Resolved or not (the batch size and device
    are taken as ``TrainConfig.resolve`` fills them), so a scheduler can group tasks before loading data.
    ``mix_batch_sizes=False`` adds the batch size (one batch size per group)."""
    bs = cfg.batch_size or default_batch_size(cfg.datasize, cfg.protocol)
    key = (*shape_key(cfg), *(() if mix_batch_sizes else (bs,)), -(-rows(cfg) // bs), pick_device(cfg.device),
           cfg.precision, cfg.protocol)
    return (*key, cfg.gradnorm_lr) if cfg.kind == "mt" else key


def _resolve_all(cfgs, dataset, sources):
    sources = list(sources) if sources is not None else [None] * len(cfgs)
    if len(sources) != len(cfgs):
        raise ConfigError(f"{len(cfgs)} configs but {len(sources)} sources")
    return [c.resolve(dataset, s) for c, s in zip(cfgs, sources)], sources


def group_configs(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence | None = None,
                  max_batch: int | None = None, mix_batch_sizes: bool = True) -> list[list[int]]:
    """Indices of ``cfgs`` grouped into trainable batches (first-seen order, at most ``max_batch`` each)."""
    resolved, _ = _resolve_all(cfgs, dataset, sources)
    groups: dict[tuple, list[list[int]]] = {}
    for i, cfg in enumerate(resolved):
        chunks = groups.setdefault(group_key(cfg, mix_batch_sizes), [[]])
        if max_batch and len(chunks[-1]) >= max_batch:
            chunks.append([])
        chunks[-1].append(i)
    return [chunk for chunks in groups.values() for chunk in chunks]


# ---------------------------------------------------------------- stacked nets
def _layer_lists(model: nn.Module) -> tuple[list[nn.Linear], list[list[nn.Linear]]]:
    """(trunk layers, one list of head layers per output) of an SVNet or MTNet."""
    if isinstance(model, MTNet):
        return list(model.shared), [[*h.hidden, h.out] for h in model.heads]
    if isinstance(model, SVNet):
        return list(model.hidden), [[model.out]]
    raise TypeError(f"cannot stack a {type(model).__name__}")


class _Stack:
    """T nets of one shape as stacked tensors: trunk (T, in, out), heads (T * R, in, out).

    ``params`` is the flat list of leaf tensors [W, b, W, b, ...] (trunk first);
    ``per_task`` has, for each, how many leading rows belong to one task (1 or R).
    """

    def __init__(self, models: Sequence[nn.Module]):
        trunks, heads = zip(*(_layer_lists(m) for m in models))
        self.n_robots = len(heads[0])
        self.n_trunk = len(trunks[0])
        self.n_head = len(heads[0][0])
        params = []
        with torch.no_grad():
            for k in range(self.n_trunk):
                params.append(torch.stack([t[k].weight.T for t in trunks]).contiguous())
                params.append(torch.stack([t[k].bias[None] for t in trunks]).contiguous())
            for k in range(self.n_head):
                params.append(torch.stack([h[j][k].weight.T for h in heads for j in range(self.n_robots)]).contiguous())
                params.append(torch.stack([h[j][k].bias[None] for h in heads for j in range(self.n_robots)]).contiguous())
        self.params = [p.requires_grad_(True) for p in params]
        self.per_task = [1] * (2 * self.n_trunk) + [self.n_robots] * (2 * self.n_head)

    @property
    def n_tasks(self) -> int:
        return self.params[0].shape[0] // self.per_task[0]

    def last_shared_weight(self) -> torch.Tensor:
        return self.params[2 * (self.n_trunk - 1)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (T, n, 14) or (n, 14) shared by all -> predictions (T, n, R)."""
        return stacked_forward(self.params, self.n_trunk, self.n_head, self.n_robots, x)

    def finite(self) -> torch.Tensor:
        """(T,) bool: every weight of task t is finite."""
        T = self.n_tasks
        flags = [torch.isfinite(p).reshape(T, -1).all(dim=1) for p in self.params]
        return torch.stack(flags).all(dim=0)

    def rows(self, tasks: torch.Tensor, j: int) -> torch.Tensor:
        """Leading-dim indices of param ``j`` that belong to ``tasks``."""
        r = self.per_task[j]
        return (tasks[:, None] * r + torch.arange(r, device=tasks.device)).reshape(-1)

    def keep(self, tasks: torch.Tensor) -> None:
        """Keep only the stacked tasks ``tasks`` (indices, in their new order): new leaf tensors."""
        with torch.no_grad():
            for j, p in enumerate(self.params):
                self.params[j] = p.detach()[self.rows(tasks, j)].clone().requires_grad_(True)

    def write_into(self, t: int, model: nn.Module, params: Sequence[torch.Tensor] | None = None) -> None:
        """Copy task ``t``'s weights (of ``params``, stacked like ``self.params``; None: the live ones) into
        ``model`` (an SVNet/MTNet of the same shape)."""
        trunk, heads = _layer_lists(model)
        R = self.n_robots
        params = self.params if params is None else params
        with torch.no_grad():
            for k, layer in enumerate(trunk):
                layer.weight.copy_(params[2 * k][t].T)
                layer.bias.copy_(params[2 * k + 1][t, 0])
            off = 2 * self.n_trunk
            for j, head in enumerate(heads):
                for k, layer in enumerate(head):
                    layer.weight.copy_(params[off + 2 * k][t * R + j].T)
                    layer.bias.copy_(params[off + 2 * k + 1][t * R + j, 0])


def stacked_forward(params: Sequence[torch.Tensor], n_trunk: int, n_head: int, n_robots: int,
                    x: torch.Tensor, tap: SharedTap | None = None) -> torch.Tensor:
    """``_Stack.forward`` on its ``params``: x (T, n, 14) or (n, 14) shared by all -> predictions (T, n, R).
    ``tap``: the trunk's output is split per head there, for GradNorm (``sv.gradnorm.SharedTap``)."""
    T, R = params[0].shape[0], n_robots
    h = x
    for k in range(n_trunk):
        w, b = params[2 * k], params[2 * k + 1]
        a, h = h, torch.relu(torch.baddbmm(b, h, w) if h.dim() == 3 else torch.matmul(h, w) + b)
    if h.dim() == 2:
        h = h.expand(T, *h.shape)
    n = h.shape[1]
    if tap is not None:
        h = tap.split(a, h, R).reshape(T * R, *h.shape[1:])
    else:
        h = h.unsqueeze(1).expand(T, R, *h.shape[1:]).reshape(T * R, *h.shape[1:])
    off = 2 * n_trunk
    for k in range(n_head):
        h = torch.baddbmm(params[off + 2 * k + 1], h, params[off + 2 * k])
        if k < n_head - 1:
            h = torch.relu(h)
    return h.reshape(T, R, n).transpose(1, 2)


# ---------------------------------------------------------------- the loop
@dataclass
class _Task:
    index: int  # position in the caller's list
    cfg: TrainConfig
    model: nn.Module
    cols: list[int]  # label columns (dataset robots) of its outputs
    order: torch.Generator
    curves: dict
    epochs: list
    status: str = "running"
    reason: str | None = None
    best_epoch: int | None = None  # early stopping
    best_eval: list[float] | None = None


def _per_task(values: Sequence[float], stack: _Stack, j: int, device) -> torch.Tensor:
    """Per-task scalars broadcast to param ``j``'s leading rows: shape (rows, 1, 1)."""
    v = torch.tensor(values, dtype=torch.float32, device=device)
    return v.repeat_interleave(stack.per_task[j])[:, None, None]


def _use_graphs(cuda_graphs: bool | None, device: str) -> bool:
    """CUDA graphs: asked for (None: the batched_options default, else on) and on a CUDA device."""
    if cuda_graphs is None:
        cuda_graphs = _CUDA_GRAPHS.get()
    return torch.device(device).type == "cuda" and cuda_graphs is not False


def train_batched(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence[MTNet | None] | None = None,
                  on_epoch: Callable[[int, int, dict[str, float]], None] | None = None,
                  cuda_graphs: bool | None = None, compiled: Sequence[str] | None = None) -> list[TrainResult]:
    """Train ``cfgs`` (one group: see ``group_key``) together; one TrainResult per config, in order.

    ``sources[i]`` is the MT-Net of transfer config i (None otherwise). ``on_epoch(i,
    epoch, metrics)`` is called after every epoch of task i, with sv.train's metrics.
    ``cuda_graphs``: replay each step from a CUDA graph (None: ``batched_options``' default, on for
    CUDA; never on the CPU). ``compiled`` (None: ``batched_options``' default, none): see ``_compiles``.
    """
    if not cfgs:
        return []
    cfgs, sources = _resolve_all(cfgs, dataset, sources)
    device = cfgs[0].device
    token = None if compiled is None else _COMPILED.set(compile_parts(compiled))
    try:
        if torch.device(device).type != "cuda":
            return _train_group(cfgs, dataset, sources, on_epoch, cuda_graphs)
        # this thread's stream on the group's device: every tensor of the group is made and used on it;
        # synchronised before the nets are handed back (the caller reads them on its own stream)
        stream = _thread_stream(device)
        with torch.cuda.device(device), torch.cuda.stream(stream):
            try:
                return _train_group(cfgs, dataset, sources, on_epoch, cuda_graphs)
            finally:
                stream.synchronize()
    finally:
        if token is not None:
            _COMPILED.reset(token)


def _thread_stream(device) -> torch.cuda.Stream:
    """This thread's stream on ``device`` (groups in other threads run on theirs, side by side)."""
    streams = _STREAMS.__dict__.setdefault("streams", {})
    key = torch.device(device)
    if key not in streams:
        streams[key] = torch.cuda.Stream(key)
    return streams[key]


def _train_group(cfgs, dataset, sources, on_epoch, cuda_graphs) -> list[TrainResult]:
    """``train_batched`` of resolved configs, on the current stream."""
    keys = {group_key(c) for c in cfgs}
    if len(keys) != 1:
        raise ConfigError("configs of one batch must share shape, steps per epoch, device and precision "
                          f"(and gradnorm_lr for MT-Nets); got {sorted(keys, key=str)}")
    device, steps = cfgs[0].device, steps_per_epoch(cfgs[0])
    norm_robot, scale = label_normaliser(dataset)
    robots = sorted({r for c in cfgs for r in c.train_robots})
    n_max = max(c.datasize for c in cfgs)
    # sv.train's layout: the n_max pairs, then (reversed pairs) the same reversed; _draw_perms maps each task's rows
    x, y = train_tensors(dataset, robots, n_max, device, PROTOCOLS[cfgs[0].protocol].reversed_pairs)
    y = y / scale
    x_eval = torch.tensor(dataset.inputs("eval", None), device=device)
    y_eval = torch.tensor(np.stack([dataset.labels("eval", r, None) for r in robots], axis=1),
                          dtype=torch.float32, device=device)
    val = None
    if PROTOCOLS[cfgs[0].protocol].early_stopping:
        val = (torch.tensor(dataset.inputs("val", None), device=device),
               torch.tensor(np.stack([dataset.labels("val", r, None) for r in robots], axis=1), dtype=torch.float32,
                            device=device))
    inputs = input_map(cfgs[0], dataset)  # the group's protocol; the same map for every task (sv.train.input_map)
    if inputs is not None:  # mapped once here; the stacks start at HL1
        with torch.no_grad():
            imap = inputs.to(device)
            x, x_eval = imap(x), imap(x_eval)
            val = (imap(val[0]), val[1]) if val is not None else None

    tasks = []
    for i, (cfg, src) in enumerate(zip(cfgs, sources)):
        with CUDA_LOCK, _deterministic(cfg.seed):  # the same init as sv.train.train (the global RNG: locked)
            model = build_model(cfg, src, inputs, output_bias(cfg, dataset, scale)).to(device)
        tasks.append(_Task(i, cfg, model, [robots.index(r) for r in cfg.train_robots],
                           torch.Generator().manual_seed(cfg.seed), {}, []))
    is_mt = cfgs[0].kind == "mt"
    graphs = _use_graphs(cuda_graphs, device)
    # deterministic kernels, as sv.train.train; the group's precision (part of the group key)
    with deterministic_kernels(), precision_mode(cfgs[0].precision):
        _loop(tasks, x, y, x_eval, y_eval, scale, steps, is_mt, device, on_epoch, graphs, val)

    results = []
    for t in tasks:
        names = t.cfg.train_robots
        final = {r: t.curves[eval_acc_key(r)][-1] for r in names}
        ok = t.status == "finished"
        if ok and t.best_eval is not None:
            final = dict(zip(names, t.best_eval))
        fits = {r: fit_curve(t.epochs, t.curves[eval_acc_key(r)]) for r in names} if ok else {}
        results.append(TrainResult(t.cfg, t.status, t.reason, t.epochs, t.curves, final, fits, norm_robot, scale,
                                   t.model, best_epoch=t.best_epoch if ok else None))
    return results


@torch.no_grad()
def _evaluate(stack: _Stack, x_eval, y_eval, cols, scale, precision: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, R) eval MSE (litres^2) and accuracy per task and robot (sv.train.evaluate's formulas, its forward
    pass at ``precision``), on the device."""
    T, n = stack.n_tasks, len(x_eval)
    width = max(p.shape[-1] for p in stack.params)
    chunk = max(1, EVAL_CHUNK_ELEMS // max(1, T * width * stack.n_robots))
    sq = torch.zeros(T, stack.n_robots, device=x_eval.device)
    rel = torch.zeros_like(sq)
    for start in range(0, n, chunk):
        xb = x_eval[start:start + chunk]
        truth = y_eval[start:start + chunk][:, cols].permute(1, 0, 2)  # (T, rows, R)
        with autocast(precision, xb.device):
            pred = stack.forward(xb)
        pred = pred.float() * scale
        sq += ((pred - truth) ** 2).sum(dim=1)
        rel += ((pred - truth).abs() / truth).sum(dim=1)
    return sq / n, 100.0 * (1.0 - rel / n)


class _Batch:
    """The static tensors one step reads and writes besides the weights (a CUDA graph replays on these).

    ``perm`` (T, width): each task's permutation of its rows for this epoch (zero-padded), refilled in
    place every epoch; ``step``: the step counter, on the device; ``loss_sum`` (T,): the epoch's sum of
    each step's loss (mean over robots) times its rows, as sv.train sums it.
    """

    def __init__(self, live: list[_Task], device):
        bs = [t.cfg.batch_size for t in live]
        self.bs = torch.tensor(bs, device=device)
        self.protocol = live[0].cfg.protocol
        self.precision = live[0].cfg.precision  # part of the group key
        self.n = torch.tensor([rows(t.cfg) for t in live], device=device)
        self.cols = torch.tensor([t.cols for t in live], device=device)  # (T, R) label columns
        self.ar = torch.arange(max(bs), device=device)
        self.width = max(rows(t.cfg) for t in live)
        self.perm = torch.zeros(len(live), self.width, dtype=torch.long, device=device)
        self.step = torch.zeros((), dtype=torch.long, device=device)
        self.loss_sum = torch.zeros(len(live), device=device)
        # Rows to mask: padding up to the largest batch size, or a ragged last batch.
        self.ragged = any(t.cfg.batch_size != max(bs) or rows(t.cfg) % t.cfg.batch_size for t in live)

    def start_epoch(self, perm: torch.Tensor) -> None:
        self.perm.copy_(perm, non_blocking=True)
        self.step.zero_()
        self.loss_sum.zero_()


def _draw_perms(live: list[_Task], width: int, pin: bool, half: int | None = None) -> torch.Tensor:
    """Next epoch's data order of every task from its own generator (sv.train's), (T, width), zero-padded.

    ``half``: the shared rows hold ``half`` pairs and then the same reversed; a task of n < half pairs draws
    sv.train's permutation of its 2n rows, and its reversed rows n + i are row half + i here."""
    out = torch.empty(len(live), width, dtype=torch.long, pin_memory=pin)
    for i, t in enumerate(live):
        m = rows(t.cfg)
        p = torch.randperm(m, generator=t.order)
        if half is not None:
            n = t.cfg.datasize
            p = torch.where(p >= n, p + (half - n), p)
        out[i, :m] = p
        out[i, m:] = 0
    return out


def _capturable(gn: GradNorm) -> None:
    """Let GradNorm's Adam step run inside a CUDA graph: torch's capturable Adam (step count on the device)."""
    opt = gn.optimizer
    opt.param_groups[0]["capturable"] = True
    opt._warned_capturable_if_run_uncaptured = True  # the warm-up steps before a capture run uncaptured on purpose
    state = opt.state.get(gn.weights)
    if state and state["step"].device != gn.weights.device:
        state["step"] = state["step"].to(gn.weights.device)


def lr_factor_tensor(step: torch.Tensor, total: torch.Tensor, warmup: float) -> torch.Tensor:
    """``sv.protocols.lr_factor`` of a device step counter (0-based) for per-task step totals (T,)."""
    warm = torch.round(warmup * total).clamp_min(1)
    lin = (step + 1) / warm
    cos = 0.5 * (1.0 + torch.cos(torch.pi * ((step - warm) / (total - warm).clamp_min(1)).clamp(max=1.0)))
    return torch.where(step < warm, lin, cos)


class _Optimiser:
    """Adagrad or AdamW by hand (lr, and Adagrad's starting accumulator, may differ per task) and, for
    MT-Nets, GradNorm.

    ``in_place``: gradients stay the same tensors from step to step, zeroed in place (a CUDA graph
    needs them static); otherwise set to None before each backward, as sv.train's ``zero_grad``.

    Adagrad on CUDA is torch's foreach update: five passes over every parameter-sized tensor, and a
    full-sized -lr tensor so that they take the multi-tensor path (profiled on an H100, 96 SVNets at batch
    1,000: 1.4 of 6.4 ms a step; reports/performance.md). With "optimiser" ``compiled`` (``_compiles``) the
    same operations run in the same order per tensor (``_adagrad_lists``) under ``torch.compile``: one kernel
    per tensor that reads p, g and the accumulator once, with -lr broadcast per task.
    MT-Nets keep the foreach update (GradNorm turns ulp differences into other runs: ``sv.train.fused_adagrad``).
    """

    def __init__(self, stack: _Stack, live: list[_Task], is_mt: bool, in_place: bool, compiled: bool = False):
        self.stack, self.in_place = stack, in_place
        self.grads = self.std = None  # the last step's gradients and Adagrad denominators (see step)
        device = stack.params[0].device

        def per_task(values, j):
            return _per_task(values, stack, j, device)

        proto = PROTOCOLS[live[0].cfg.protocol]  # part of the group key
        self.adamw, self.wd, self.warmup = proto.optimiser == "adamw", proto.weight_decay, proto.warmup
        if self.adamw:
            self.m = [torch.zeros_like(p) for p in stack.params]
            self.v = [torch.zeros_like(p) for p in stack.params]
            self.t = torch.zeros((), device=device)  # optimiser steps taken (the same for every task of a group)
            self.total = torch.tensor([float(t.cfg.epochs * steps_per_epoch(t.cfg)) for t in live], device=device)
            self.accum = []
        else:
            self.accum = [torch.empty_like(p).copy_(per_task([t.cfg.adagrad_init for t in live], j).expand_as(p))
                          for j, p in enumerate(stack.params)]
        # torch's fused CPU kernel, as sv.train's optimiser there; elementwise, so a stacked step gives each task
        # the numbers of its own net. It takes one lr: applied to runs of consecutive tasks that share one.
        self.fused = not self.adamw and fused_adagrad(device, "mt" if is_mt else "svnet")
        self.compiled = compiled and not self.adamw and not self.fused
        self.lrs = [float(t.cfg.lr) for t in live]
        self.lr_runs = _lr_runs(self.lrs)
        self.steps = [torch.ones((), device=device) for _ in stack.params]  # lr_decay 0: the step count is unused
        # Full-shaped so that the foreach ops below take their fused multi-tensor path on CUDA (not needed by
        # the fused kernel, which takes the lr as a number).
        # The compiled update broadcasts it inside its one kernel: (rows, 1, 1).
        self.neg_lr = [] if self.fused else [per_task([-t.cfg.lr for t in live], j) for j in range(len(stack.params))]
        if not self.fused and not self.compiled:
            self.neg_lr = [nl.expand_as(p).contiguous() for nl, p in zip(self.neg_lr, stack.params)]
        # gradnorm_lr is part of the group key: one for all tasks.
        self.gn = GradNorm(stack.n_robots, stack.last_shared_weight(), lr=live[0].cfg.gradnorm_lr,
                           n_models=len(live)) if is_mt else None
        if self.gn is not None and in_place and device.type == "cuda":
            _capturable(self.gn)

    def step(self, losses: torch.Tensor, tap: SharedTap | None = None) -> None:
        """Backward of the (T, R) losses (their sum, or GradNorm's, with the forward's ``tap``), then one
        Adagrad (and GradNorm) step."""
        params = self.stack.params
        if self.in_place:
            grads = [p.grad for p in params if p.grad is not None]
            if grads:
                torch._foreach_zero_(grads)
        else:
            for p in params:
                p.grad = None
        if self.gn is None:
            losses.sum().backward()
        else:
            self.gn.backward(losses, tap)
        with torch.no_grad():  # Adagrad (torch's update, with a per-task lr)
            # Kept until the next step's are made, as in the loop this came from: on the CPU, freeing them
            # earlier lets malloc hand the pages back to the OS and fault them in again every step (~25 %).
            self.grads = grads = [p.grad for p in params]
            if self.adamw:
                self._adamw(params, grads)
            elif self.fused:
                self._fused_adagrad(params, grads)
            elif self.compiled:  # only in _capture's steps, under CUDA_LOCK (_compiles)
                _compiled("optimiser")(params, grads, self.accum, self.neg_lr)
            else:
                torch._foreach_addcmul_(self.accum, grads, grads, value=1)
                self.std = std = torch._foreach_sqrt(self.accum)
                torch._foreach_add_(std, ADAGRAD_EPS)
                torch._foreach_mul_(grads, self.neg_lr)
                torch._foreach_addcdiv_(params, grads, std)
            if self.gn is not None:
                self.gn.step()

    def _fused_adagrad(self, params, grads) -> None:
        for lo, hi, lr in self.lr_runs:
            rows = [slice(lo * r, hi * r) for r in self.stack.per_task]  # tasks lo..hi-1: leading rows of each param
            torch._fused_adagrad_([p[s] for p, s in zip(params, rows)], [g[s] for g, s in zip(grads, rows)],
                                  [a[s] for a, s in zip(self.accum, rows)], self.steps, lr=lr, lr_decay=0.0,
                                  weight_decay=0.0, eps=ADAGRAD_EPS, maximize=False)

    def _adamw(self, params, grads) -> None:
        """torch.optim.AdamW's update in its order, with per-task lr times the warm-up/cosine factor."""
        stack, (b1, b2) = self.stack, ADAMW_BETAS
        factor = lr_factor_tensor(self.t, self.total, self.warmup)  # (T,)
        neg_lr = [nl * factor.repeat_interleave(stack.per_task[j])[:, None, None] for j, nl in enumerate(self.neg_lr)]
        torch._foreach_add_(params, torch._foreach_mul(params, neg_lr), alpha=self.wd)  # p *= 1 - lr * wd
        self.t += 1
        torch._foreach_lerp_(self.m, grads, 1 - b1)
        torch._foreach_mul_(self.v, b2)
        torch._foreach_addcmul_(self.v, grads, grads, value=1 - b2)
        bc1 = 1 - torch.pow(b1, self.t)
        bc2_sqrt = torch.sqrt(1 - torch.pow(b2, self.t))
        self.std = denom = torch._foreach_div(torch._foreach_sqrt(self.v), bc2_sqrt)
        torch._foreach_add_(denom, ADAMW_EPS)
        step = torch._foreach_div(self.m, denom)
        torch._foreach_mul_(step, torch._foreach_div(neg_lr, bc1))
        torch._foreach_add_(params, step)

    def keep(self, tasks: torch.Tensor) -> None:
        """Keep the optimiser state of ``tasks`` only (after ``_Stack.keep``)."""
        stack = self.stack
        self.grads = self.std = None
        for j in range(len(stack.params)):
            r = stack.rows(tasks, j)
            if self.adamw:
                self.m[j], self.v[j] = self.m[j][r].clone(), self.v[j][r].clone()
            else:
                self.accum[j] = self.accum[j][r].clone()
            if self.neg_lr:
                self.neg_lr[j] = self.neg_lr[j][r].clone()  # full-sized or (rows, 1, 1): rows index both
        if self.adamw:
            self.total = self.total[tasks].clone()
        self.lrs = [self.lrs[i] for i in tasks.tolist()]
        self.lr_runs = _lr_runs(self.lrs)
        if self.gn is not None:
            self.gn.keep_models(tasks, stack.last_shared_weight())
            if self.in_place and tasks.device.type == "cuda":
                _capturable(self.gn)


def _adagrad_lists(params, grads, accum, neg_lr) -> None:
    """torch's foreach Adagrad (lr_decay 0, no weight decay) one tensor at a time, in its order:
    accum += g * g; p += (g * -lr) / (sqrt(accum) + eps). ``neg_lr`` broadcasts to each tensor."""
    for p, g, a, nl in zip(params, grads, accum, neg_lr):
        a.addcmul_(g, g)
        p.addcdiv_(g * nl, a.sqrt().add_(ADAGRAD_EPS))


def _compiles(part: str, device, graphs: bool, is_mt: bool) -> bool:
    """Whether ``part`` of a group's step runs under torch.compile: named in ``compiled`` (``batched_options``
    or ``train_batched``), an SVNet group (MT-Nets: GradNorm turns ulp differences into other runs) on CUDA with
    CUDA graphs. With graphs, compiled code runs only in ``_capture``'s steps, which hold CUDA_LOCK: compiling
    is process-wide and not thread-safe, and replays run no Python."""
    return part in _COMPILED.get() and not is_mt and graphs and torch.device(device).type == "cuda"


@functools.cache
def _compiled(part: str):
    """The compiled function of ``part`` (made on first use; dynamic shapes, so retiring tasks and other data
    sizes do not recompile)."""
    fn = {"forward": _losses, "optimiser": _adagrad_lists}[part]
    return torch.compile(fn, dynamic=True, fullgraph=True, backend=COMPILE_BACKEND)


def _lr_runs(lrs: list[float]) -> list[tuple[int, int, float]]:
    """(first task, one past the last, lr) of each run of consecutive tasks that share an lr."""
    runs: list[tuple[int, int, float]] = []
    for i, lr in enumerate(lrs):
        if runs and runs[-1][2] == lr:
            runs[-1] = (runs[-1][0], i + 1, lr)
        else:
            runs.append((i, i + 1, lr))
    return runs


def _losses(params: list[torch.Tensor], shape: tuple[int, int, int], x, y, perm, step, bs, n, cols, ar,
            width: int, ragged: bool, protocol: str, precision: str,
            tap: SharedTap | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """This step's (T, R) losses and (T,) rows per task: the batch gather, the forward pass and the loss of
    ``_step``, a pure function of tensors (so torch.compile can fuse the elementwise work around the matmuls).
    ``shape``: the stack's (n_trunk, n_head, n_robots); the rest are ``_Batch``'s fields and the training data;
    ``tap``: MT-Nets' GradNorm tap (never compiled: MT-Nets run eagerly or captured)."""
    T, B, R = perm.shape[0], ar.shape[0], shape[2]
    start = step * bs  # (T,) first position of this step in each task's permutation
    cnt = torch.minimum((n - start).clamp_min(0), bs)  # (T,) rows of this batch per task
    pos = (start[:, None] + ar).clamp_max(width - 1)  # positions past a task's rows are masked
    idx = torch.gather(perm, 1, pos)
    with autocast(precision, x.device):
        pred = stacked_forward(params, *shape, x[idx], tap)  # (T, B, R)
    pred = pred.float()  # the loss in float32 (sv.train's)
    truth = torch.gather(y[idx], 2, cols[:, None, :].expand(T, B, R))
    if ragged:  # elementwise losses (losses_of over one row), masked, averaged over each task's rows
        err = losses_of(pred[..., None], truth[..., None], protocol, dim=-1)
        mask = (ar < cnt[:, None]).to(err.dtype)[:, :, None]
        return (err * mask).sum(dim=1) / cnt[:, None].clamp_min(1), cnt  # (T, R)
    return losses_of(pred, truth, protocol, dim=1), cnt


def _step(stack: _Stack, batch: _Batch, x: torch.Tensor, y: torch.Tensor, opt: _Optimiser,
          compiled_forward: bool = False) -> None:
    """One optimisation step of every stacked task; only device tensors, no host sync (CUDA-graph safe)."""
    args = (stack.params, (stack.n_trunk, stack.n_head, stack.n_robots), x, y, batch.perm, batch.step, batch.bs,
            batch.n, batch.cols, batch.ar, batch.width, batch.ragged, batch.protocol, batch.precision)
    tap = SharedTap() if opt.gn is not None else None  # GradNorm's norms from the one backward
    losses, cnt = _compiled("forward")(*args) if compiled_forward else _losses(*args, tap)
    opt.step(losses, tap)
    with torch.no_grad():
        batch.loss_sum += losses.detach().mean(dim=1) * cnt
        batch.step += 1


def _capture(step: Callable[[], None], warmup: int, device):
    """Run ``warmup`` real steps eagerly, then capture one more (not run) into a CUDA graph, all on the group's
    stream (``train_batched`` runs a CUDA group on its thread's stream, never the default one), so its cuBLAS
    workspace is there before the capture. One capture at a time in the process (``CUDA_LOCK``): entering
    ``torch.cuda.graph`` synchronises the device, which would break another thread's capture; "thread_local"
    lets other threads allocate while this one captures."""
    stream = torch.cuda.current_stream(device)
    with CUDA_LOCK:
        for _ in range(warmup):
            step()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, stream=stream, capture_error_mode="thread_local"):
            step()
    return graph


class _Best:
    """Early stopping on the device: each task's best mean validation accuracy and a stacked copy of its
    weights at that epoch (updated in place where a task improved)."""

    def __init__(self, stack: _Stack):
        self.stack = stack
        self.score = torch.full((stack.n_tasks,), -torch.inf, device=stack.params[0].device)
        self.params = [p.detach().clone() for p in stack.params]

    @torch.no_grad()
    def update(self, val_acc: torch.Tensor) -> torch.Tensor:
        """(T, R) validation accuracies -> (T,) improved flags (float); the improved tasks' weights are copied."""
        score = val_acc.mean(dim=1)
        better = score > self.score
        self.score = torch.where(better, score, self.score)
        for j, p in enumerate(self.stack.params):
            rows = better.repeat_interleave(self.stack.per_task[j])[:, None, None]
            self.params[j] = torch.where(rows, p.detach(), self.params[j])
        return better.float()

    def keep(self, tasks: torch.Tensor) -> None:
        self.score = self.score[tasks]
        self.params = [b[self.stack.rows(tasks, j)] for j, b in enumerate(self.params)]


def _loop(tasks: list[_Task], x, y, x_eval, y_eval, scale, steps, is_mt, device, on_epoch, graphs: bool, val=None):
    live = list(tasks)  # tasks still training, in stack order
    stack = _Stack([t.model for t in live])
    best = _Best(stack) if val is not None else None  # val: (x, y) of the validation split, for early stopping
    proto = PROTOCOLS[live[0].cfg.protocol]
    R = stack.n_robots
    captured = graphs and steps > GRAPH_WARMUP_STEPS  # compiled code runs only in _capture's locked steps
    opt = _Optimiser(stack, live, is_mt, in_place=graphs, compiled=_compiles("optimiser", device, captured, is_mt))
    compiled_forward = _compiles("forward", device, captured, is_mt)
    batch = _Batch(live, device)
    pin = torch.device(device).type == "cuda"
    half = len(x) // 2 if proto.reversed_pairs else None
    perm = _draw_perms(live, batch.width, pin, half)
    graph = None
    epoch = 0
    stop = _STOP.get()
    while live:
        if epoch and stop is not None and stop.is_set():  # after a whole epoch, logged
            raise KeyboardInterrupt("stopped")
        epoch += 1
        T = len(live)
        batch.start_epoch(perm)
        done = 0
        if captured and graph is None:
            graph = _capture(functools.partial(_step, stack, batch, x, y, opt, compiled_forward), GRAPH_WARMUP_STEPS,
                             device)
            done = GRAPH_WARMUP_STEPS
        for _ in range(done, steps):
            if graph is not None:
                graph.replay()
            else:
                _step(stack, batch, x, y, opt, compiled_forward)
        eval_loss, eval_acc = _evaluate(stack, x_eval, y_eval, batch.cols, scale, batch.precision)
        # One packed tensor, one sync: [loss sums T | eval loss T*R | eval acc T*R | finite T | GradNorm T*R |
        # val acc T*R, improved T]
        parts = [batch.loss_sum, eval_loss.flatten(), eval_acc.flatten(), stack.finite().float()]
        if opt.gn is not None:
            parts.append(opt.gn.weights.detach().flatten())
        if best is not None:
            val_acc = _evaluate(stack, val[0], val[1], batch.cols, scale, batch.precision)[1]
            parts += [val_acc.flatten(), best.update(val_acc)]
        packed = torch.cat(parts)
        perm = _draw_perms(live, batch.width, pin, half)  # next epoch's order, on the host while the device works
        values = packed.tolist()  # the epoch's one host sync
        # As sv.train: the float32 sum, then Python floats / n (* scale**2 for an MSE).
        unit = scale**2 if proto.loss == "mse" else 1.0
        train_loss = [v / rows(t.cfg) * unit for v, t in zip(values[:T], live)]
        eval_loss = [values[T + i * R:T + (i + 1) * R] for i in range(T)]
        eval_acc = [values[T + T * R + i * R:T + T * R + (i + 1) * R] for i in range(T)]
        finite = [v != 0.0 for v in values[T + 2 * T * R:2 * T + 2 * T * R]]
        at = 2 * T + 2 * T * R
        weights = values[at:at + T * R] if opt.gn is not None else None
        at += T * R if opt.gn is not None else 0
        val_acc = [values[at + i * R:at + (i + 1) * R] for i in range(T)] if best is not None else None
        improved = values[at + T * R:at + T * R + T] if best is not None else None
        keep = []
        for i, t in enumerate(live):
            metrics = {"train_loss": train_loss[i]}
            for j, robot in enumerate(t.cfg.train_robots):
                metrics[eval_loss_key(robot)] = eval_loss[i][j]
                metrics[eval_acc_key(robot)] = eval_acc[i][j]
                if val_acc is not None:
                    metrics[val_acc_key(robot)] = val_acc[i][j]
                if weights is not None:
                    metrics[gradnorm_key(robot)] = weights[i * R + j]
            t.epochs.append(epoch)
            for key, value in metrics.items():
                t.curves.setdefault(key, []).append(value)
            if on_epoch is not None:
                on_epoch(t.index, epoch, metrics)
            why = divergence(train_loss[i], eval_loss[i], finite[i])
            if improved is not None and improved[i]:
                t.best_epoch, t.best_eval = epoch, list(eval_acc[i])
            if why:
                t.status, t.reason = "failed", f"diverged at epoch {epoch}: {why}"
            elif epoch >= t.cfg.epochs:
                t.status = "finished"
            elif best is not None and epoch - t.best_epoch >= proto.patience(t.cfg.epochs):
                t.status = "finished"  # early stopping: no better validation accuracy for `patience` epochs
            if t.status == "finished" and best is not None:
                stack.write_into(i, t.model, best.params)  # the best epoch's weights
            elif t.status != "running":
                stack.write_into(i, t.model)
            else:
                keep.append(i)
        if len(keep) == len(live):
            continue
        # Drop finished and failed tasks from every stacked tensor (and their optimiser state); a new graph.
        live = [live[i] for i in keep]
        graph = None
        if live:
            kt = torch.tensor(keep, dtype=torch.long, device=device)
            stack.keep(kt)
            opt.keep(kt)
            if best is not None:
                best.keep(kt)
            batch = _Batch(live, device)
            perm = perm[keep, :batch.width]


# ---------------------------------------------------------------- several groups, MLflow
def train_many(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence | None = None,
               max_batch: int | None = 16,
               on_epoch: Callable[[int, int, dict[str, float]], None] | None = None,
               mix_batch_sizes: bool = True, cuda_graphs: bool | None = None) -> list[TrainResult]:
    """Group ``cfgs`` (``group_configs``) and train each group batched; results in ``cfgs`` order."""
    sources = list(sources) if sources is not None else [None] * len(cfgs)
    out: list[TrainResult | None] = [None] * len(cfgs)
    for group in group_configs(cfgs, dataset, sources, max_batch, mix_batch_sizes):
        cb = None if on_epoch is None else (lambda i, e, m, g=group: on_epoch(g[i], e, m))
        for i, res in zip(group, train_batched([cfgs[i] for i in group], dataset, [sources[i] for i in group], cb,
                                               cuda_graphs=cuda_graphs)):
            out[i] = res
    return out
