"""Named grids: the paper's experiment (``full``), a CPU ``smoke`` grid and a ``tiny`` one for tests.

A grid is data: its dataset config, epochs, shared-layer counts, source-set sizes,
reduced data sizes and speedup thresholds. It expands into tasks in two stages:

* **Stage 1** (paper Sec. V-B): the dataset; an MT-Net for every source set of
  ``n_sources`` robots (all 2- and 3-robot subsets of the four; robots in ``targets`` are
  in none: targets only) x SL in ``sls``;
  a transfer of every HL k <= SL of each MT-Net to every *unseen* target at full
  data (the Table II "triplet x target" experiments); baselines of every robot at
  every reduced size and at full data.
* **Selection** ``best-triplets`` (paper: "triplets with the best transferability
  are selected"): computed from the Table II cells of the stage-1 runs, read back
  from MLflow. Rule, per number of source robots: the (SL, HL) cell with the
  highest speedup transferability + accuracy-gain transferability (equal weights);
  ties go to the higher accuracy-gain transferability, then fewer shared layers,
  then the lower HL. Cells with no usable occurrence (all failed) are not eligible.
  The paper's Table II gives [2 src, 1 SL, 1st HL] and [3 src, 1 SL, 1st HL] by
  this rule (both maxima of their column). See ``sv_bench.tables.select_triplets``.
* **Stage 2** (paper Sec. V-C, Tables III and IV): for each selected triplet, a
  transfer from every MT-Net with that (sources size, SL) to every unseen target at
  every reduced data size. These tasks carry ``selection="best-triplets"``.

**Protocols** (``sv.protocols``): a grid trains under one protocol, the paper's by default; the
``-modern`` grids (``full-modern``, ``smoke-modern``) are the same grids under the strong-learner
protocol (their full data size is the training file less its validation rows; their keys carry
``/proto=modern.2``: the protocol's key name, with its revision). ``Grid.variant`` makes either from the other, and sets the precision.

``--seeds N`` repeats every training task with seeds 0..N-1 (the dataset is shared);
a transfer uses the MT-Net of its own seed and is compared with the baseline of
its own seed. The selection pools all N seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from itertools import combinations

from sv.datasets.generate import DataConfig
from sv.datasets.store import validation_size
from sv.errors import ConfigError
from sv.gains import THRESHOLDS
from sv.protocols import PRECISIONS
from sv.protocols import get as get_protocol
from sv.references import REFERENCES
from sv.robots.catalogue import PAPER_ROBOTS, spec_name

from .tasks import Task, baseline_task, data_task, mt_task, reference_task, transfer_task

SELECTION = "best-triplets"


def check_seeds(seeds: int) -> None:
    """Seeds 0..seeds-1 are run; fewer than one is an argument error, checked before any store is opened."""
    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")


@dataclass(frozen=True)
class Grid:
    name: str
    description: str
    data: DataConfig
    epochs: int
    sls: tuple[int, ...] = (1, 2, 3)
    n_sources: tuple[int, ...] = (2, 3)
    small_sizes: tuple[int, ...] = (100, 1000)
    thresholds: tuple[float, ...] = THRESHOLDS
    steps_per_epoch: int | None = None  # None: the paper's rule (batch = datasize // 100, ~100 steps)
    robots_dir: str | None = None  # "builtin" pins the built-in arms; None: --robots-dir / $SV_BENCH_ROBOTS_DIR / toml
    notes: tuple[str, ...] = field(default=())
    # Reference estimators (sv.references) fitted for every robot, data size and seed: what the nets must beat.
    references: tuple[str, ...] = ()
    protocol: str = "paper"  # sv.protocols, for every training task
    precision: str = "fp32"  # sv.protocols.PRECISIONS, for every training task
    # Robots that are only ever transfer targets, in no MT-Net's source set (a new arm beside the paper's four:
    # transfer to it is then always from unseen arms, and the source sets stay the paper's).
    targets: tuple[str, ...] = ()

    def __post_init__(self):
        get_protocol(self.protocol)
        if self.precision not in PRECISIONS:
            raise ConfigError(f"grid {self.name}: precision must be one of {', '.join(PRECISIONS)}, "
                              f"got {self.precision!r}")
        n_rob = len(self.data.robots)
        for t in self.targets:
            if t not in self.robots:
                raise ConfigError(f"grid {self.name}: targets: {t!r} is not a robot of the grid's data "
                                  f"({', '.join(self.robots)})")
        n_pool = len(self.source_pool)
        for k in self.n_sources:
            if not 2 <= k < n_rob:
                raise ConfigError(f"grid {self.name}: {k} source robots needs at least {k + 1} robots (has {n_rob})")
            if k > n_pool:
                raise ConfigError(f"grid {self.name}: {k} source robots needs {k} robots that are not targets-only "
                                  f"(has {n_pool}: {', '.join(self.source_pool) or 'none'})")
        if any(s >= self.full_size for s in self.small_sizes):
            raise ConfigError(f"grid {self.name}: reduced sizes {self.small_sizes} must be below the full size "
                              f"{self.full_size}")
        if self.epochs < 4:
            raise ConfigError(f"grid {self.name}: epochs={self.epochs}; the accuracy fit needs at least 4 epochs")

    def batch_size(self, datasize: int) -> int | None:
        """Batch size for ``datasize`` rows: None (the protocol's rule) unless the grid sets steps_per_epoch
        (then the protocol's rule for that many steps: the paper's max(1, n // steps))."""
        if self.steps_per_epoch is None:
            return None
        return get_protocol(self.protocol).batch_size(datasize, self.steps_per_epoch)

    def variant(self, protocol: str | None = None, precision: str | None = None) -> Grid:
        """This grid under another protocol (named ``<paper grid>-<protocol>``) or precision (same name)."""
        out = self
        if precision is None:  # a protocol change keeps this grid's precision (the registered grids are fp32)
            precision = self.precision
        if protocol is not None and protocol != self.protocol:
            base = self.name.removesuffix(f"-{self.protocol}")
            name = base if protocol == "paper" else f"{base}-{protocol}"
            # The registered variant only of a registered grid (or of the grid that is it but for the protocol):
            # a grid file's grid (sv_bench.grid_files) of another name, or edited, is only itself otherwise.
            out = replace(self, name=name, protocol=protocol)
            if name in GRIDS and (GRIDS.get(self.name) == self or GRIDS[name] == out):
                out = GRIDS[name]
        if precision is not None and precision != out.precision:
            out = replace(out, precision=precision)
        return out

    @property
    def robots(self) -> tuple[str, ...]:
        """The robots' names (their dataset columns): a URDF spec ``name=path.urdf:root:tip`` gives its name."""
        return tuple(spec_name(spec) or spec for spec in self.data.robots)

    @property
    def full_size(self) -> int:
        """Full data: the training file, or (early stopping) the training file less its validation rows."""
        if get_protocol(self.protocol).early_stopping:
            return self.data.n_train - validation_size(self.data.n_train)
        return self.data.n_train

    def robots_source(self, explicit=None):
        """The robots folder to use: an explicit --robots-dir, else the grid's own choice, else the settings."""
        return explicit if explicit not in (None, "") else self.robots_dir

    def data_id(self, robots_dir=None, data=None) -> str:
        """Short dataset identity (robot files and their hashes, ranges, h, sizes, seed).

        ``data``: a dataset folder pinned with ``--data``; its recorded key is used (no robots needed).
        """
        from sv.datasets.generate import pinned, plan

        if data:
            return pinned(self.data, data)[1]["key"][:10]
        return plan(self.data, self.robots_source(robots_dir)).key[:10]

    def data_task(self, data_id: str) -> Task:
        return data_task(self.data, data_id)

    @property
    def source_pool(self) -> tuple[str, ...]:
        """The robots a source set draws from: all but the targets-only ones."""
        return tuple(r for r in self.robots if r not in self.targets)

    def source_sets(self, n: int) -> list[tuple[str, ...]]:
        return [tuple(sorted(c)) for c in combinations(sorted(self.source_pool), n)]

    def mt_tasks(self, seed: int, data: Task) -> list[Task]:
        return [mt_task(src, sl, self.full_size, epochs=self.epochs, seed=seed, data=data,
                        batch_size=self.batch_size(self.full_size), precision=self.precision, protocol=self.protocol)
                for n in sorted(self.n_sources, reverse=True) for src in self.source_sets(n) for sl in self.sls]

    def stage1(self, seeds: int, data_id: str, tuned=None) -> list[Task]:
        """Data, MT-Nets, full-data transfers, baselines; in priority order (long tasks that gate others first).

        ``tuned``: {(robot, datasize): hyperparameters (``lr``, ``batch_size``, ``adagrad_init``, ``study``
        attributes: ``sv_bench.tuned.TunedBaseline``)}; those baselines (every seed) use them instead of the
        paper's, as other tasks (``sv_bench.tasks.Task.key``). None or {}: the paper's protocol, keys unchanged."""
        check_seeds(seeds)
        data = self.data_task(data_id)
        mts, transfers, baselines = [], [], []
        for seed in range(seeds):
            for mt in self.mt_tasks(seed, data):
                mts.append(mt)
                for hl in range(1, mt.sl + 1):
                    transfers.extend(transfer_task(mt, hl, tgt, self.full_size, data=data,
                                                   batch_size=self.batch_size(self.full_size))
                                     for tgt in sorted(self.robots) if tgt not in mt.sources)
            for size in (self.full_size, *sorted(self.small_sizes, reverse=True)):
                baselines.extend(self._baseline(r, size, seed, data, (tuned or {}).get((r, size)))
                                 for r in sorted(self.robots))
        return [data, *mts, *baselines, *transfers, *self.reference_tasks(seeds, data)]

    def reference_tasks(self, seeds: int, data: Task) -> list[Task]:
        """Every reference estimator for every robot, data size and seed (cheap CPU fits: run last)."""
        return [reference_task(est, r, size, seed=seed, data=data) for seed in range(seeds) for est in self.references
                for size in (self.full_size, *sorted(self.small_sizes)) for r in sorted(self.robots)]

    def _baseline(self, robot: str, size: int, seed: int, data: Task, hp=None) -> Task:
        opts = dict(epochs=self.epochs, seed=seed, data=data, precision=self.precision, protocol=self.protocol)
        if hp is None:
            return baseline_task(robot, size, batch_size=self.batch_size(size), **opts)
        return baseline_task(robot, size, batch_size=int(hp.batch_size), lr=float(hp.lr),
                             adagrad_init=float(hp.adagrad_init), tuned_study=hp.study, **opts)

    def stage2(self, selection: dict[int, tuple[int, int]], seeds: int, data_id: str) -> list[Task]:
        """Reduced-data transfers of the selected triplets ({n_src: (sl, hl)}) to every unseen target."""
        data = self.data_task(data_id)
        out = []
        for seed in range(seeds):
            for mt in self.mt_tasks(seed, data):
                pick = selection.get(len(mt.sources))
                if pick is None or pick[0] != mt.sl:
                    continue
                for size in sorted(self.small_sizes):
                    out.extend(transfer_task(mt, pick[1], tgt, size, data=data, batch_size=self.batch_size(size),
                                             stage=2, selection=SELECTION)
                               for tgt in sorted(self.robots) if tgt not in mt.sources)
        return out

    def spec(self, seeds: int) -> dict:
        """What the tables need besides the runs (written to the report as spec.json)."""
        return {"grid": self.name, "robots": sorted(self.robots), "full_size": self.full_size,
                "small_sizes": sorted(self.small_sizes), "sls": list(self.sls), "n_sources": list(self.n_sources),
                "thresholds": list(self.thresholds), "epochs": self.epochs, "seeds": seeds,
                "steps_per_epoch": self.steps_per_epoch, "protocol": self.protocol, "precision": self.precision,
                "data": {"n_train": self.data.n_train, "n_eval": self.data.n_eval, "h": self.data.h,
                         "seed": self.data.seed},
                # only when set: the committed reports' spec.json (and its recompute test) stay as they are
                **({"targets": sorted(self.targets)} if self.targets else {})}


GRIDS: dict[str, Grid] = {}


def register(grid: Grid) -> Grid:
    if grid.name in GRIDS:
        raise ConfigError(f"grid {grid.name!r} is already registered")
    GRIDS[grid.name] = grid
    return grid


def get(name: str) -> Grid:
    try:
        return GRIDS[name]
    except KeyError:
        raise ConfigError(f"unknown grid {name!r}; known: {', '.join(GRIDS)}") from None


register(Grid(
    name="full",
    description="the paper: 4 arms, 100k/10k pairs at h=0.02, SL 1-3, 2 and 3 sources, reduced sizes 100 and 1000",
    data=DataConfig(robots=PAPER_ROBOTS, n_train=100_000, n_eval=10_000),
    epochs=100,
    references=tuple(REFERENCES),
))

# Smoke: the whole pipeline on a 2-core CPU in a few minutes. Everything is scaled
# down: full data 400 rows, reduced 20 and 100 (the paper's 100 and 1000), 12 epochs
# of 25 steps (batch = n // 25; the paper: ~100 steps), so accuracies are far below
# the paper's. The speedup thresholds are lowered to the band these short curves
# reach; with the paper's 80..100 % almost every threshold would be unreached by
# both curves and the speedup measures would say nothing.
register(Grid(
    name="smoke",
    description="CPU smoke test: built-in arms at h=0.05, 400/100 pairs, 12 epochs x 25 steps, SL 1-2, "
                "reduced sizes 20 and 100",
    data=DataConfig(robots=PAPER_ROBOTS, n_train=400, n_eval=100, h=0.05),
    epochs=12,
    steps_per_epoch=25,
    robots_dir="builtin",
    sls=(1, 2),
    small_sizes=(20, 100),
    thresholds=tuple(float(t) for t in range(50, 71)),
    references=tuple(REFERENCES),
    notes=("speedup thresholds are 50..70 % (the paper: 80..100 %), the band the smoke grid's short curves reach",
           "batches are n // 25 (25 steps per epoch; the paper: n // 100), to fit a 2-core CPU",
           "a smoke test of the pipeline at 1/250 of the paper's data: the numbers are not a reproduction"),
))

# Tiny: three arms (so only 2-source MT-Nets), for the end-to-end and kill tests.
register(Grid(
    name="tiny",
    description="unit-test grid: 3 built-in arms at h=0.05, 50/20 pairs, 8 epochs x 10 steps, SL 1, reduced size 10",
    data=DataConfig(robots=("kuka", "sawyer", "wam"), n_train=50, n_eval=20, h=0.05),
    epochs=8,
    steps_per_epoch=10,
    robots_dir="builtin",
    sls=(1,),
    n_sources=(2,),
    small_sizes=(10,),
    thresholds=tuple(float(t) for t in range(30, 51)),
    notes=("speedup thresholds are 30..50 % (the paper: 80..100 %); batches are n // 10; a test grid, not a result",),
))

# The strong-learner protocol (sv.protocols) on the same grids: "does transfer help?" asked of a net a
# practitioner would train today. Smoke-modern gets 30 epochs: early stopping needs room to stop.
register(replace(get("full").variant(protocol="modern"),
                 description="the full grid under the modern protocol (sv.protocols): 4 arms, 100k/10k pairs at h=0.02, "
                             "SL 1-3, 2 and 3 sources, reduced sizes 100 and 1000"))
register(replace(get("smoke").variant(protocol="modern"), epochs=30,
                 description="the smoke grid under the modern protocol (sv.protocols), 30 epochs"))
