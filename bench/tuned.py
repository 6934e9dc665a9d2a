"""``sv-bench run --tuned``: grid baselines trained with the best hyperparameters of Optuna studies."""

from __future__ import annotations

from dataclasses import asdict, dataclass

# IMPORTS
from sv.errors import ConfigError
from sv.tuning import (
    _optuna,
    best_params,
    check_storage,
    default_study_name,
    load_study,
    storage_for,
    selects_on,
    summary,
)

AUTO = "auto"  # --tuned auto: every grid baseline with a study under its default name


@dataclass(frozen=True)
class TunedBaseline:
    """A grid baseline (robot, datasize) trained with the best hyperparameters of ``study``."""

    study: str
    robot: str
    datasize: int
    lr: float
    batch_size: int
    adagrad_init: float
    best_value: float | None = None  # the study's best final accuracy on select_on's split (on its tuning seed)
    best_trial: int | None = None
    n_trials: int = 0  # complete + pruned
    tuning_seed: int | None = None
    select_on: str = "val"  # the split the study selected on: "val", or "eval" (made before; sv.tuning.selects_on)

    def row(self) -> dict:
        return asdict(self)


def check_tuned_args(studies, storage: str | None) -> None:
    """--tuned and --tune-storage as given: each needs the other, and the storage must be one that can be
    opened and exists (``sv.tuning.check_storage``). Opens nothing, so grid commands call it before any
    store is opened or created."""
    studies = list(studies or ())
    if any(not str(s).strip() for s in studies):
        raise ConfigError("--tuned must not be empty (a study name, or auto)")
    if studies and not storage:
        raise ConfigError("--tuned needs --tune-storage URL (the Optuna storage `sv-bench tune --storage` wrote)")
    if storage is not None and not studies:
        raise ConfigError(f"--tune-storage {storage} needs --tuned STUDY (repeatable) or --tuned {AUTO}")
    if storage is not None:
        check_storage(storage, create=False, what="--tune-storage")


def _open_storage(url: str):
    """The study storage, only read; a sqlite file that does not exist is refused (nothing is created)."""
    check_storage(url, create=False, what="--tune-storage")
    try:
        return storage_for(url, create=False, what="--tune-storage")
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - an unreadable database: one line
        raise ConfigError(f"--tune-storage {url}: cannot open it ({type(exc).__name__}: {exc})"[:500]) from None


def grid_dataset_hash(grid, tracker=None, data_id: str | None = None, *, robots_dir=None, data_dir=None,
                      data=None) -> str | None:
    """Content hash of the dataset the grid trains on, without making it: the pinned ``--data`` folder,
    else the grid's finished data run in ``tracker``, else a finished copy under ./data or ``data_dir``;
    None when there is none yet."""
    from sv import settings
    from sv.datasets.generate import find_committed, plan
    from sv.datasets.store import read_meta
    from sv.errors import DatasetError

    if data:
        from sv.datasets.generate import pinned

        return pinned(grid.data, data)[1]["content_hash"]
    if tracker is not None:
        run = tracker.find_run(grid.data_task(data_id or grid.data_id(robots_dir)).key)
        if run is not None and run.tags.get("dataset_hash"):
            return run.tags["dataset_hash"]
    key = plan(grid.data, grid.robots_source(robots_dir)).key
    for folder in (find_committed(key), settings.data_dir(data_dir) / f"sv-{key[:16]}"):
        try:
            meta = read_meta(folder) if folder is not None else None
        except DatasetError:
            continue
        if meta is not None and meta.get("key") == key:
            return meta["content_hash"]
    return None


def tuned_baselines(grid, studies, storage: str | None, *, dataset_hash: str | None) -> dict[tuple[str, int], TunedBaseline]:
    """{(robot, datasize): TunedBaseline} for the grid's baselines tuned by ``studies``.

    ``studies``: study names (each applies to the robot and data size it was made for) and/or
    ``auto`` (every (robot, size) of the grid's baselines with a study named
    ``default_study_name("baseline", robot, size)`` in ``storage``). A study is refused (one-line
    ConfigError naming it and the field) unless its recorded config is a baseline of one of the
    grid's robots at one of its baseline sizes, with the grid's epochs, on the grid's dataset."""
    studies = [s for s in (studies or ()) if s]
    if not studies:
        if storage:
            raise ConfigError(f"--tune-storage {storage} needs --tuned STUDY (repeatable) or --tuned {AUTO}")
        return {}
    if not storage:
        raise ConfigError("--tuned needs --tune-storage URL (the Optuna storage `sv-bench tune --storage` wrote)")
    optuna = _optuna()
    rdb = _open_storage(storage)
    sizes = sorted({grid.full_size, *grid.small_sizes})
    names: list[str] = []
    for s in studies:
        if s != AUTO:
            names.append(s)
            continue
        have = set(optuna.get_all_study_names(storage=rdb))
        found = [n for r in sorted(grid.robots) for size in sizes
                 if (n := default_study_name("baseline", r, size)) in have]
        if not found:
            raise ConfigError(f"--tuned {AUTO}: no study named baseline-<robot>-n<size> for a baseline of grid "
                              f"{grid.name} (robots {', '.join(sorted(grid.robots))}; sizes {sizes}) in {storage}")
        names.extend(found)
    out: dict[tuple[str, int], TunedBaseline] = {}
    for name in dict.fromkeys(names):
        study = load_study(name, rdb)
        cfg = study.user_attrs.get("sv_config")
        if not isinstance(cfg, dict):
            raise ConfigError(f"study {name}: no sv_config in its user_attrs (it was not made by `sv-bench tune`)")
        robot, size = cfg.get("robot"), cfg.get("datasize")
        if cfg.get("kind") != "baseline":
            raise ConfigError(f"study {name}: kind is {cfg.get('kind')!r}; --tuned takes baseline studies "
                              f"(`sv-bench tune --kind baseline`)")
        if robot not in grid.robots:
            raise ConfigError(f"study {name}: robot is {robot!r}, not a robot of grid {grid.name} "
                              f"({', '.join(sorted(grid.robots))})")
        if size not in sizes:
            raise ConfigError(f"study {name}: datasize is {size!r}; grid {grid.name} trains baselines at n = "
                              f"{', '.join(map(str, sizes))}")
        if cfg.get("epochs") != grid.epochs:
            raise ConfigError(f"study {name}: epochs is {cfg.get('epochs')!r}; grid {grid.name} trains for "
                              f"{grid.epochs} epochs (tune with --epochs {grid.epochs})")
        if dataset_hash is None:
            raise ConfigError(f"study {name}: cannot check its dataset_hash: grid {grid.name}'s dataset is not made "
                              f"yet (run `sv-bench run --grid {grid.name}` untuned, or `sv-bench data`, first)")
        if cfg.get("dataset_hash") != dataset_hash:
            raise ConfigError(f"study {name}: dataset_hash is {str(cfg.get('dataset_hash'))[:16]}, grid {grid.name}'s "
                              f"dataset is {dataset_hash[:16]} (tune with --dataset <the grid's dataset folder>)")
        if (robot, size) in out:
            raise ConfigError(f"studies {out[robot, size].study} and {name} both tune the {robot} baseline at "
                              f"n={size}; pass one of them")
        hp = best_params(study)
        s = summary(study)
        out[robot, size] = TunedBaseline(name, robot, int(size), hp["lr"], hp["batch_size"], hp["adagrad_init"],
                                         s.get("best_value"), s.get("best_trial"),
                                         sum(s["trials"].get(k, 0) for k in ("COMPLETE", "PRUNED")), cfg.get("seed"),
                                         selects_on(study))
    return out


def resolve_tuned(grid, studies, storage, tracker=None, data_id: str | None = None, *, robots_dir=None,
                  data_dir=None, data=None) -> dict[tuple[str, int], TunedBaseline]:
    """``tuned_baselines`` with the grid's dataset hash looked up (``grid_dataset_hash``); {} untuned."""
    if not studies and not storage:
        return {}
    dataset_hash = None
    if studies and storage:
        dataset_hash = grid_dataset_hash(grid, tracker, data_id, robots_dir=robots_dir, data_dir=data_dir, data=data)
    return tuned_baselines(grid, studies, storage, dataset_hash=dataset_hash)


def tuned_cli(studies, storage: str | None) -> str:
    """The ``--tuned``/``--tune-storage`` part of a command line, as reports print it ("" untuned)."""
    return "".join(f" --tuned {s}" for s in studies) + (f" --tune-storage {storage}" if storage else "")


def tuned_tag(tuned) -> str:
    """One-line summary of a grid's tuned baselines (a parent run tag)."""
    return ";".join(f"{t.robot}:n{t.datasize}={t.study}" for _, t in sorted(tuned.items())) or "none"
