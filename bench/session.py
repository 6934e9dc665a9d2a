"""``GridSession``: the setup every grid command shares, built once.

``run``, ``tasks``, ``report`` and ``analyze`` all need the same things before they can
look at a single run: the grid and its seeds, the tracking store, the robots folder, the
dataset identity (``data_id``, from the robot files or a pinned ``--data`` folder) and the
tuned baselines of a ``--tuned`` grid. Built here, in one place, they cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sv import settings
from sv.tracking import (
    DEFAULT_EXPERIMENT,
    MissingStoreError,
    Tracker,
    check_uri,
    check_uri_scheme,
)

from .grids import Grid, check_seeds
from .tasks import Task
from .tuned import TunedBaseline, check_tuned_args, resolve_tuned


@dataclass(frozen=True)
class GridSession:
    grid: Grid
    seeds: int
    tracker: Tracker | None  # None: a reader (tasks) found no store or experiment yet
    data_id: str
    robots_dir: object = None  # the grid's robots source: --robots-dir, the grid's own choice, or None (settings)
    data_dir: object = None
    data: str | None = None  # a finished dataset folder pinned with --data
    tuned: tuple[str, ...] = ()  # the --tuned study names (or "auto") as given
    tune_storage: str | None = None
    tuning: dict[tuple[str, int], TunedBaseline] = field(default_factory=dict)

    @classmethod
    def open(cls, grid: Grid, *, seeds: int = 1, tracking_uri: str | None = None, experiment: str | None = None,
             robots_dir=None, data_dir=None, data=None, tuned=(), tune_storage: str | None = None,
             create: bool = True, optional: bool = False) -> GridSession:
        """``create=True``: a writer (run). ``create=False``: a reader (tasks, report, analyze): the store
        is only read (it may be read-only) and a missing store or experiment is a one-line error, or,
        with ``optional`` (tasks), a session with ``tracker`` None: nothing has run yet.

        Every argument is checked before a store is opened, and a writer creates its store only once
        the tuned studies are resolved: a refused command leaves no new store behind."""
        check_seeds(seeds)
        uri = settings.tracking_uri(tracking_uri)
        check_uri_scheme(uri)
        if create:
            check_uri(uri, create=True)  # an unwritable store fails before the robots are hashed
        check_tuned_args(tuned, tune_storage)
        robots_dir = grid.robots_source(robots_dir)
        data_id = grid.data_id(robots_dir, data)
        experiment = experiment or DEFAULT_EXPERIMENT
        tracker = None
        if not create or tuned:
            try:
                tracker = Tracker(tracking_uri, experiment, create=False)
            except MissingStoreError:
                if not (optional or create):
                    raise
        tuning = resolve_tuned(grid, tuned, tune_storage, tracker, data_id, robots_dir=robots_dir, data_dir=data_dir,
                               data=data)
        if create:
            tracker = Tracker(tracking_uri, experiment, create=True)
        return cls(grid, seeds, tracker, data_id, robots_dir, data_dir, None if data is None else str(data),
                   tuple(tuned or ()), tune_storage, tuning)

    def stage1(self) -> list[Task]:
        return self.grid.stage1(self.seeds, self.data_id, self.tuning)

    def stage2(self, selection: dict[int, tuple[int, int]]) -> list[Task]:
        return self.grid.stage2(selection, self.seeds, self.data_id)

    def spec(self) -> dict:
        """What the tables need besides the runs (``spec.json``), with the tuned baselines of a --tuned grid."""
        spec = self.grid.spec(self.seeds)
        if self.tuning:
            spec["tuned"] = [t.row() for _, t in sorted(self.tuning.items())]
        return spec
