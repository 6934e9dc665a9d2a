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
* **Grouping.** Tasks of one batch share the shape, the batch size and the number of
  steps per epoch (and, for MT-Nets, ``gradnorm_lr``); their data sizes, targets /
  robots, seeds, lr and epochs may differ (a task with fewer epochs retires early; a
  ragged last batch is masked). ``group_configs`` sorts a list of configs into such groups.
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

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .datasets.store import Dataset
from .errors import ConfigError
from .gains import fit_curve
from .gradnorm import GradNorm
from .models import MTNet, SVNet
from .train import (
    TrainConfig,
    TrainResult,
    _deterministic,
    build_model,
    default_batch_size,
    divergence,
    eval_acc_key,
    eval_loss_key,
    gradnorm_key,
    label_normaliser,
    pick_device,
)

ADAGRAD_EPS = 1e-10  # torch.optim.Adagrad's default
EVAL_CHUNK_ELEMS = 1 << 25  # bound on T * rows * width of one eval forward chunk (128 MiB of float32)


def steps_per_epoch(cfg: TrainConfig) -> int:
    return -(-cfg.datasize // cfg.batch_size)


def shape_key(cfg: TrainConfig) -> tuple:
    """Tasks with the same shape key have nets of the same shape."""
    return ("mt", len(cfg.robots), cfg.sl) if cfg.kind == "mt" else ("svnet",)


def group_key(cfg: TrainConfig) -> tuple:
    """Configs with equal keys can be trained in one batch. Resolved or not (the batch size and device
    are taken as ``TrainConfig.resolve`` fills them), so a scheduler can group tasks before loading data."""
    bs = cfg.batch_size or default_batch_size(cfg.datasize)
    key = (*shape_key(cfg), bs, -(-cfg.datasize // bs), pick_device(cfg.device))
    return (*key, cfg.gradnorm_lr) if cfg.kind == "mt" else key


def _resolve_all(cfgs, dataset, sources):
    sources = list(sources) if sources is not None else [None] * len(cfgs)
    if len(sources) != len(cfgs):
        raise ConfigError(f"{len(cfgs)} configs but {len(sources)} sources")
    return [c.resolve(dataset, s) for c, s in zip(cfgs, sources)], sources


def group_configs(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence | None = None,
                  max_batch: int | None = None) -> list[list[int]]:
    """Indices of ``cfgs`` grouped into trainable batches (first-seen order, at most ``max_batch`` each)."""
    resolved, _ = _resolve_all(cfgs, dataset, sources)
    groups: dict[tuple, list[list[int]]] = {}
    for i, cfg in enumerate(resolved):
        chunks = groups.setdefault(group_key(cfg), [[]])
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
        T, R = self.n_tasks, self.n_robots
        h = x
        for k in range(self.n_trunk):
            w, b = self.params[2 * k], self.params[2 * k + 1]
            h = torch.relu(torch.baddbmm(b, h, w) if h.dim() == 3 else torch.matmul(h, w) + b)
        if h.dim() == 2:
            h = h.expand(T, *h.shape)
        n = h.shape[1]
        h = h.unsqueeze(1).expand(T, R, *h.shape[1:]).reshape(T * R, *h.shape[1:])
        off = 2 * self.n_trunk
        for k in range(self.n_head):
            h = torch.baddbmm(self.params[off + 2 * k + 1], h, self.params[off + 2 * k])
            if k < self.n_head - 1:
                h = torch.relu(h)
        return h.reshape(T, R, n).transpose(1, 2)

    def finite(self) -> torch.Tensor:
        """(T,) bool: every weight of task t is finite."""
        T = self.n_tasks
        flags = [torch.isfinite(p).reshape(T, -1).all(dim=1) for p in self.params]
        return torch.stack(flags).all(dim=0)

    def rows(self, tasks: torch.Tensor, j: int) -> torch.Tensor:
        """Leading-dim indices of param ``j`` that belong to ``tasks``."""
        r = self.per_task[j]
        return (tasks[:, None] * r + torch.arange(r, device=tasks.device)).reshape(-1)

    def write_into(self, t: int, model: nn.Module) -> None:
        """Copy task ``t``'s weights into ``model`` (an SVNet/MTNet of the same shape)."""
        trunk, heads = _layer_lists(model)
        R = self.n_robots
        with torch.no_grad():
            for k, layer in enumerate(trunk):
                layer.weight.copy_(self.params[2 * k][t].T)
                layer.bias.copy_(self.params[2 * k + 1][t, 0])
            off = 2 * self.n_trunk
            for j, head in enumerate(heads):
                for k, layer in enumerate(head):
                    layer.weight.copy_(self.params[off + 2 * k][t * R + j].T)
                    layer.bias.copy_(self.params[off + 2 * k + 1][t * R + j, 0])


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


def _per_task(values: Sequence[float], stack: _Stack, j: int, device) -> torch.Tensor:
    """Per-task scalars broadcast to param ``j``'s leading rows: shape (rows, 1, 1)."""
    v = torch.tensor(values, dtype=torch.float32, device=device)
    return v.repeat_interleave(stack.per_task[j])[:, None, None]


def train_batched(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence[MTNet | None] | None = None,
                  on_epoch: Callable[[int, int, dict[str, float]], None] | None = None) -> list[TrainResult]:
    """Train ``cfgs`` (one group: see ``group_key``) together; one TrainResult per config, in order.

    ``sources[i]`` is the MT-Net of transfer config i (None otherwise). ``on_epoch(i,
    epoch, metrics)`` is called after every epoch of task i, with sv.train's metrics.
    """
    if not cfgs:
        return []
    cfgs, sources = _resolve_all(cfgs, dataset, sources)
    keys = {group_key(c) for c in cfgs}
    if len(keys) != 1:
        raise ConfigError("configs of one batch must share shape, batch size, steps per epoch and device; "
                          f"got {sorted(keys)}")
    device, bs, steps = cfgs[0].device, cfgs[0].batch_size, steps_per_epoch(cfgs[0])
    norm_robot, scale = label_normaliser(dataset)
    robots = sorted({r for c in cfgs for r in c.train_robots})
    n_max = max(c.datasize for c in cfgs)
    x = torch.tensor(dataset.inputs("train", n_max), device=device)
    y = torch.tensor(np.stack([dataset.labels("train", r, n_max) for r in robots], axis=1),
                     dtype=torch.float32, device=device) / scale
    x_eval = torch.tensor(dataset.inputs("eval", None), device=device)
    y_eval = torch.tensor(np.stack([dataset.labels("eval", r, None) for r in robots], axis=1),
                          dtype=torch.float32, device=device)

    tasks = []
    for i, (cfg, src) in enumerate(zip(cfgs, sources)):
        with _deterministic(cfg.seed):  # the same init as sv.train.train
            model = build_model(cfg, src).to(device)
        tasks.append(_Task(i, cfg, model, [robots.index(r) for r in cfg.train_robots],
                           torch.Generator().manual_seed(cfg.seed), {}, []))
    is_mt = cfgs[0].kind == "mt"
    with _deterministic(cfgs[0].seed):  # deterministic kernels, as sv.train.train
        _loop(tasks, x, y, x_eval, y_eval, scale, bs, steps, is_mt, device, on_epoch)

    results = []
    for t in tasks:
        names = t.cfg.train_robots
        final = {r: t.curves[eval_acc_key(r)][-1] for r in names}
        fits = {r: fit_curve(t.epochs, t.curves[eval_acc_key(r)]) for r in names} if t.status == "finished" else {}
        results.append(TrainResult(t.cfg, t.status, t.reason, t.epochs, t.curves, final, fits, norm_robot, scale,
                                   t.model))
    return results


@torch.no_grad()
def _evaluate(stack: _Stack, x_eval, y_eval, cols, scale) -> tuple[list[list[float]], list[list[float]]]:
    """Per task and robot: eval MSE (litres^2) and accuracy (sv.train.evaluate's formulas)."""
    T, n = stack.n_tasks, len(x_eval)
    width = max(p.shape[-1] for p in stack.params)
    chunk = max(1, EVAL_CHUNK_ELEMS // max(1, T * width * stack.n_robots))
    sq = torch.zeros(T, stack.n_robots, device=x_eval.device)
    rel = torch.zeros_like(sq)
    for start in range(0, n, chunk):
        xb = x_eval[start:start + chunk]
        truth = y_eval[start:start + chunk][:, cols].permute(1, 0, 2)  # (T, rows, R)
        pred = stack.forward(xb) * scale
        sq += ((pred - truth) ** 2).sum(dim=1)
        rel += ((pred - truth).abs() / truth).sum(dim=1)
    mse = sq / n
    acc = 100.0 * (1.0 - rel / n)
    return mse.tolist(), acc.tolist()


def _loop(tasks: list[_Task], x, y, x_eval, y_eval, scale, bs, steps, is_mt, device, on_epoch):
    stack = _Stack([t.model for t in tasks])
    R = stack.n_robots
    live = list(tasks)  # tasks still training, in stack order

    def per_task(values, j):
        return _per_task(values, stack, j, device)

    # Adagrad by hand: lr and the starting accumulator may differ per task.
    accum = [torch.empty_like(p).copy_(per_task([t.cfg.adagrad_init for t in live], j).expand_as(p))
             for j, p in enumerate(stack.params)]
    # Full-shaped so that the foreach ops below take their fused multi-tensor path on CUDA.
    neg_lr = [per_task([-t.cfg.lr for t in live], j).expand_as(p).contiguous() for j, p in enumerate(stack.params)]
    # gradnorm_lr is part of the group key: one for all tasks.
    gn = GradNorm(R, stack.last_shared_weight(), lr=live[0].cfg.gradnorm_lr, n_models=len(live)) if is_mt else None
    ar = torch.arange(bs, device=device)
    epoch = 0
    while live:
        epoch += 1
        T = len(live)
        n = torch.tensor([t.cfg.datasize for t in live], device=device)
        cols = torch.tensor([t.cols for t in live], device=device)  # (T, R)
        perm = torch.nn.utils.rnn.pad_sequence(
            [torch.randperm(t.cfg.datasize, generator=t.order) for t in live], batch_first=True).to(device)
        loss_sum = torch.zeros(T, device=device)
        ragged = any(t.cfg.datasize != live[0].cfg.datasize or t.cfg.datasize % bs for t in live)
        for s in range(steps):
            start = s * bs
            cnt = (n - start).clamp(0, bs)  # (T,) rows of this batch per task
            idx = perm[:, start:start + bs]
            if idx.shape[1] < bs:
                idx = torch.cat([idx, idx.new_zeros(T, bs - idx.shape[1])], dim=1)
            pred = stack.forward(x[idx])  # (T, bs, R)
            truth = torch.gather(y[idx], 2, cols[:, None, :].expand(T, bs, R))
            sq = (pred - truth) ** 2
            if ragged:
                mask = (ar[None, :] < cnt[:, None]).to(sq.dtype)[:, :, None]
                losses = (sq * mask).sum(dim=1) / cnt[:, None].clamp_min(1)  # (T, R)
            else:
                losses = sq.mean(dim=1)
            for p in stack.params:
                p.grad = None
            if gn is None:
                losses.sum().backward()
            else:
                gn.backward(losses)
            with torch.no_grad():  # Adagrad (torch's update, with a per-task lr)
                grads = [p.grad for p in stack.params]
                torch._foreach_addcmul_(accum, grads, grads, value=1)
                std = torch._foreach_sqrt(accum)
                torch._foreach_add_(std, ADAGRAD_EPS)
                torch._foreach_mul_(grads, neg_lr)
                torch._foreach_addcdiv_(stack.params, grads, std)
                if gn is not None:
                    gn.step()
                loss_sum += losses.detach().mean(dim=1) * cnt
        # As sv.train: the float32 sum, then Python floats / n * scale**2.
        train_loss = [v / t.cfg.datasize * scale**2 for v, t in zip(loss_sum.tolist(), live)]
        eval_loss, eval_acc = _evaluate(stack, x_eval, y_eval, cols, scale)
        finite = stack.finite().tolist()
        weights = gn.weights.detach().tolist() if gn is not None else None
        keep = []
        for i, t in enumerate(live):
            metrics = {"train_loss": train_loss[i]}
            for j, robot in enumerate(t.cfg.train_robots):
                metrics[eval_loss_key(robot)] = eval_loss[i][j]
                metrics[eval_acc_key(robot)] = eval_acc[i][j]
                if weights is not None:
                    metrics[gradnorm_key(robot)] = weights[i][j]
            t.epochs.append(epoch)
            for key, value in metrics.items():
                t.curves.setdefault(key, []).append(value)
            if on_epoch is not None:
                on_epoch(t.index, epoch, metrics)
            why = divergence(train_loss[i], eval_loss[i], finite[i])
            if why:
                t.status, t.reason = "failed", f"diverged at epoch {epoch}: {why}"
            elif epoch >= t.cfg.epochs:
                t.status = "finished"
            if t.status != "running":
                stack.write_into(i, t.model)
            else:
                keep.append(i)
        if len(keep) == len(live):
            continue
        # Drop finished and failed tasks from every stacked tensor (and their optimiser state).
        kt = torch.tensor(keep, dtype=torch.long, device=device)
        with torch.no_grad():
            for j, p in enumerate(stack.params):
                r = stack.rows(kt, j)
                stack.params[j] = p.detach()[r].clone().requires_grad_(True)
                accum[j] = accum[j][r].clone()
                neg_lr[j] = neg_lr[j][r].clone()
        live = [live[i] for i in keep]
        if gn is not None and live:
            gn.keep_models(kt, stack.last_shared_weight())


# ---------------------------------------------------------------- several groups, MLflow
def train_many(cfgs: Sequence[TrainConfig], dataset: Dataset, sources: Sequence | None = None,
               max_batch: int | None = 16,
               on_epoch: Callable[[int, int, dict[str, float]], None] | None = None) -> list[TrainResult]:
    """Group ``cfgs`` (``group_configs``) and train each group batched; results in ``cfgs`` order."""
    sources = list(sources) if sources is not None else [None] * len(cfgs)
    out: list[TrainResult | None] = [None] * len(cfgs)
    for group in group_configs(cfgs, dataset, sources, max_batch):
        cb = None if on_epoch is None else (lambda i, e, m, g=group: on_epoch(g[i], e, m))
        for i, res in zip(group, train_batched([cfgs[i] for i in group], dataset, [sources[i] for i in group], cb)):
            out[i] = res
    return out
