"""Tasks: the benchmark's units of work, declared as data (benchopt style).

A ``Task`` is a frozen dataclass: what to compute, never how or where. Its
``key`` is a stable string, stored as the MLflow tag ``task_key`` on the run
that computes it, e.g.::

    data/robots=baxter+kuka+sawyer+wam/train=100000/eval=10000/h=0.02/seed=0/id=3fa2c1d0e9
    baseline/tgt=kuka/n=1000/ep=100/seed=0/data=3fa2c1d0e9
    mt/src=kuka+wam/sl=2/n=100000/ep=100/seed=0/data=3fa2c1d0e9
    transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=100000/ep=100/seed=0/data=3fa2c1d0e9
    reference/est=ridge/tgt=kuka/n=100/seed=0/data=3fa2c1d0e9

``data=`` is the first 10 hex digits of the dataset's generation key (robot files
and their sha256, sampling ranges, h, sizes, seed: ``sv.datasets.generate.plan``),
so the same task on another dataset (built-in vs CAD arms, another h) is another
task. Source robots are sorted, so ``kuka+wam`` and ``wam+kuka`` are one task.
A baseline with tuned hyperparameters (``sv-bench run --tuned``) has them in its key,
``baseline/tgt=kuka/n=100/ep=12/bs=8/lr=0.0312/ai=0.0047/seed=0/data=3fa2c1d0e9``
(``repr`` of the floats), and the tag ``sv_tuned_study``; untuned keys have neither.
A task trained at another precision than float32 (``sv.protocols.PRECISIONS``) has it in its key,
``.../ep=100/prec=tf32/seed=0/...``; float32 (the default) keys have none, so they are unchanged.
Likewise a task of another training protocol than the paper's (``sv.protocols``): ``.../ep=100/proto=modern.2/seed=0/...`` (``Protocol.key_name``: the name and, from revision 2, the revision).

Dependencies are explicit keys in ``needs``: every training task needs its dataset
task; a transfer also needs its MT-Net task (same sources, SL, seed, epochs and
dataset). Stage-2 tasks (reduced-data transfers) carry ``selection``: the name of
the selection step (``sv_bench.selection``) that chose their triplet from stage-1 results.

What a task does is in ``runners`` (a registry by kind), what became of it in ``outcomes``,
what the tracking store holds for it in ``state``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from sv.errors import ConfigError
from sv.protocols import PROTOCOLS
from sv.references import REFERENCES
from sv.train import PRECISIONS, TrainConfig, default_batch_size

KINDS = ("data", "baseline", "mt", "transfer", "reference")
TRAIN_KINDS = ("baseline", "mt", "transfer")


def _join(robots: Sequence[str]) -> str:
    return "+".join(robots)


@dataclass(frozen=True)
class Task:
    """One unit of work. ``sources``: MT-Net source robots (data task: the dataset's
    robots). ``datasize``: training rows (data task: n_train). ``data``: the
    DataConfig, for the data task only. ``needs``: keys of the tasks it depends on."""

    kind: str
    sources: tuple[str, ...] = ()
    sl: int | None = None
    hl: int | None = None
    target: str | None = None
    datasize: int | None = None
    seed: int = 0
    epochs: int | None = None
    batch_size: int | None = None  # None: sv.train's rule max(1, datasize // 100)
    data_id: str = ""
    needs: tuple[str, ...] = ()
    stage: int = 1
    selection: str | None = None
    data: object | None = field(default=None, compare=False)  # DataConfig of a data task
    # Tuned hyperparameters (``sv-bench run --tuned``): None = the paper's (lr 0.1, initial accumulator 0.1).
    # Set, they are part of the key (``/lr=../ai=..``), so a tuned task is never the untuned one.
    lr: float | None = None
    adagrad_init: float | None = None
    tuned_study: str | None = field(default=None, compare=False)  # the Optuna study they came from (a tag)
    precision: str = "fp32"  # sv.train.TrainConfig.precision; other than fp32 it is part of the key (/prec=..)
    estimator: str | None = None  # a reference task's estimator (sv.references.REFERENCES)
    protocol: str = "paper"  # sv.protocols; other than the paper's it is part of the key (/proto=..)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"task kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.kind in ("mt", "transfer"):
            object.__setattr__(self, "sources", tuple(sorted(self.sources)))
        else:
            object.__setattr__(self, "sources", tuple(self.sources))
        object.__setattr__(self, "needs", tuple(self.needs))
        if self.kind == "data" and self.data is None:
            raise ConfigError("a data task needs its DataConfig (data=...)")
        if self.kind in TRAIN_KINDS and (not self.epochs or not self.datasize):
            raise ConfigError(f"a {self.kind} task needs epochs and datasize")
        if self.kind == "reference" and not (self.estimator in REFERENCES and self.target and self.datasize):
            raise ConfigError(f"a reference task needs an estimator ({', '.join(REFERENCES)}), a target and a "
                              f"datasize; got {self.estimator!r}, {self.target!r}, {self.datasize!r}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {self.protocol!r}")

    # ------------------------------------------------------------ identity
    @property
    def key(self) -> str:
        if self.kind == "data":
            d = self.data
            return (f"data/robots={_join(sorted(d.robots))}/train={d.n_train}/eval={d.n_eval}"
                    f"/h={d.h:g}/seed={d.seed}/id={self.data_id}")
        if self.kind == "reference":
            return (f"reference/est={self.estimator}/tgt={self.target}/n={self.datasize}/seed={self.seed}"
                    f"/data={self.data_id}")
        bs = f"/bs={self.batch_size}" if self.batch_size else ""
        bs += "".join(f"/{k}={float(v)!r}" for k, v in (("lr", self.lr), ("ai", self.adagrad_init)) if v is not None)
        bs += f"/prec={self.precision}" if self.precision != "fp32" else ""
        bs += f"/proto={PROTOCOLS[self.protocol].key_name}" if self.protocol != "paper" else ""
        tail = f"n={self.datasize}/ep={self.epochs}{bs}/seed={self.seed}/data={self.data_id}"
        if self.kind == "baseline":
            return f"baseline/tgt={self.target}/{tail}"
        if self.kind == "mt":
            return f"mt/src={_join(self.sources)}/sl={self.sl}/{tail}"
        return f"transfer/src={_join(self.sources)}/sl={self.sl}/hl={self.hl}/tgt={self.target}/{tail}"

    @property
    def n_src(self) -> int | None:
        return len(self.sources) if self.kind in ("mt", "transfer") else None

    @property
    def triplet(self) -> tuple[int, int, int] | None:
        """(number of source robots, SL, HL) of a transfer (paper Sec. V-B)."""
        return (len(self.sources), self.sl, self.hl) if self.kind == "transfer" else None

    def label(self) -> str:
        """Short run name, e.g. transfer-baxter-hl1-from-kuka+wam-sl1-n100-s0."""
        if self.kind == "data":
            return f"data-{self.data_id}"
        if self.kind == "reference":
            return f"reference-{self.estimator}-{self.target}-n{self.datasize}-s{self.seed}"
        parts = {"baseline": [self.target], "mt": [_join(self.sources), f"sl{self.sl}"],
                 "transfer": [self.target, f"hl{self.hl}", "from", _join(self.sources), f"sl{self.sl}"]}
        return "-".join([self.kind, *parts[self.kind], f"n{self.datasize}", f"s{self.seed}",
                         *(["tuned"] if self.lr is not None or self.adagrad_init is not None else []),
                         *([self.protocol] if self.protocol != "paper" else [])])

    def cost(self) -> float:
        """Rough relative run time (for the progress bar's ETA): optimiser steps x heads."""
        if self.kind == "data":
            d = self.data
            return 0.05 * len(d.robots) * (d.n_train + d.n_eval) * (0.05 / d.h) ** 2
        if self.kind == "reference":
            return 0.5 + self.datasize / 20_000  # seconds-scale fits; k-NN and trees grow with n
        bs = self.batch_size or default_batch_size(self.datasize, self.protocol)
        steps = -(-self.datasize // bs) * self.epochs
        heads = 1.0 + 0.6 * len(self.sources) if self.kind == "mt" else 1.0
        return steps * heads * (1.0 + bs / 200.0) / 100.0

    def train_config(self, device: str = "auto"):

        if self.kind == "baseline":
            hp = {k: v for k, v in (("lr", self.lr), ("adagrad_init", self.adagrad_init)) if v is not None}
            return TrainConfig("baseline", target=self.target, datasize=self.datasize, epochs=self.epochs,
                               batch_size=self.batch_size, seed=self.seed, device=device, precision=self.precision,
                               protocol=self.protocol, **hp)
        if self.kind == "mt":
            return TrainConfig("mt", robots=self.sources, sl=self.sl, datasize=self.datasize, epochs=self.epochs,
                               batch_size=self.batch_size, seed=self.seed, device=device, precision=self.precision,
                               protocol=self.protocol)
        if self.kind == "transfer":
            return TrainConfig("transfer", robots=self.sources, sl=self.sl, hl=self.hl, target=self.target,
                               datasize=self.datasize, epochs=self.epochs, batch_size=self.batch_size,
                               seed=self.seed, device=device, precision=self.precision, protocol=self.protocol)
        raise ConfigError(f"a {self.kind} task is not a training task")

    def tags(self) -> dict[str, str]:
        """Extra MLflow tags for the run (the key itself goes in ``task_key``)."""
        out = {"sv_kind": self.kind, "sv_stage": str(self.stage)}
        if self.tuned_study:
            out["sv_tuned_study"] = self.tuned_study
        if self.selection:
            out["sv_selection"] = self.selection
        if self.kind in TRAIN_KINDS:
            out["sv_protocol"] = self.protocol
        return out


def data_task(cfg, data_id: str) -> Task:
    return Task("data", sources=tuple(cfg.robots), datasize=cfg.n_train, data_id=data_id, data=cfg)


def reference_task(estimator: str, target: str, datasize: int, *, seed: int, data: Task) -> Task:
    return Task("reference", target=target, datasize=datasize, seed=seed, data_id=data.data_id, needs=(data.key,),
                estimator=estimator)


def baseline_task(target: str, datasize: int, *, epochs: int, seed: int, data: Task, batch_size: int | None = None,
                  stage: int = 1, selection: str | None = None, lr: float | None = None,
                  adagrad_init: float | None = None, tuned_study: str | None = None, precision: str = "fp32",
                  protocol: str = "paper") -> Task:
    return Task("baseline", target=target, datasize=datasize, epochs=epochs, batch_size=batch_size, seed=seed,
                data_id=data.data_id, needs=(data.key,), stage=stage, selection=selection, lr=lr,
                adagrad_init=adagrad_init, tuned_study=tuned_study, precision=precision, protocol=protocol)


def mt_task(sources: Sequence[str], sl: int, datasize: int, *, epochs: int, seed: int, data: Task,
            batch_size: int | None = None, precision: str = "fp32", protocol: str = "paper") -> Task:
    return Task("mt", sources=tuple(sources), sl=sl, datasize=datasize, epochs=epochs, batch_size=batch_size,
                seed=seed, data_id=data.data_id, needs=(data.key,), precision=precision, protocol=protocol)


def transfer_task(mt: Task, hl: int, target: str, datasize: int, *, data: Task, batch_size: int | None = None,
                  stage: int = 1, selection: str | None = None, precision: str | None = None) -> Task:
    """A transfer of ``mt``'s layer ``hl``; trained at ``precision`` (None: the MT-Net's)."""
    if mt.kind != "mt":
        raise ConfigError(f"a transfer's source must be an MT-Net task, got {mt.key}")
    if not 1 <= hl <= mt.sl:
        raise ConfigError(f"hl={hl} is not a shared layer of {mt.key} (sl={mt.sl})")
    if target in mt.sources:
        raise ConfigError(f"target {target} is a source robot of {mt.key}; transfer targets must be unseen")
    return Task("transfer", sources=mt.sources, sl=mt.sl, hl=hl, target=target, datasize=datasize,
                epochs=mt.epochs, batch_size=batch_size, seed=mt.seed, data_id=data.data_id, needs=(data.key, mt.key), stage=stage,
                selection=selection, precision=mt.precision if precision is None else precision, protocol=mt.protocol)


def check_graph(tasks: Sequence[Task], external: Sequence[str] = ()) -> None:
    """Every dependency is in ``tasks`` or ``external``; keys are unique; no cycles."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ConfigError(f"duplicate task keys: {', '.join(dup[:3])}")
    known = set(keys) | set(external)
    for t in tasks:
        missing = [k for k in t.needs if k not in known]
        if missing:
            raise ConfigError(f"task {t.key} needs unknown task(s) {', '.join(missing)}")
    by_key = {t.key: t for t in tasks}
    state: dict[str, int] = {}

    def visit(k: str, path: tuple[str, ...]) -> None:
        if state.get(k) == 2 or k not in by_key:
            return
        if state.get(k) == 1:
            raise ConfigError(f"dependency cycle: {' -> '.join((*path, k))}")
        state[k] = 1
        for d in by_key[k].needs:
            visit(d, (*path, k))
        state[k] = 2

    for k in keys:
        visit(k, ())
