"""All MLflow access, behind one small interface (like Optuna's storage).

``Tracker(uri, experiment)`` opens (or creates) an experiment; ``start_run`` gives a
``TrackedRun`` that logs params, per-epoch metrics (step = epoch), the curve fit,
the state_dict and a curves PNG, and ends FINISHED or FAILED (tag
``failure_reason``). Lookups (``find_run`` by task key, ``load_mt_net`` from a run
id) return plain objects, so callers never import mlflow.

Conventions: params are strings, 'none' for unset; ``robots`` is comma-joined.
Tags: task_key, code_version, source_run_id (transfers), status
(running/finished/failed), failure_reason. Nested runs use MLflow's own
``mlflow.parentRunId`` tag, so the UI shows children under their parent. The data a run
read are MLflow dataset inputs (``DataInput``: name, digest, source folder, schema, row
count; never the rows). Experiments get ``mlflow.experimentKind``, so MLflow 3's UI
opens them on its model-training view.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass
from collections.abc import Sequence
from pathlib import Path

import torch
from mlflow.entities import Dataset as MlflowDataset
from mlflow.entities import DatasetInput, InputTag, Metric, Param, RunTag, ViewType
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from . import __version__
from .errors import ConfigError, failure_reason
from .settings import tracking_uri

DEFAULT_EXPERIMENT = "sv-bench"
MODEL_ARTIFACT = "model.pt"
PARENT_TAG = "mlflow.parentRunId"
FLUSH_SECONDS = 5.0  # how often buffered per-epoch metrics are written (TrackedRun.log_metrics)
MAX_BATCH_METRICS = 1000  # MLflow's limit per log_batch call
BULK_RUNS = 500  # run ids per bulk metric query (well under SQLite's limit on bound parameters)
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"  # read by MLflow 3's UI to pick an experiment's view
EXPERIMENT_KIND = "custom_model_development"  # its "Machine learning" (model training) view
# Values MLflow's UI writes by itself (its guesses): not a user's choice, so replaced.
UNSET_KINDS = ("", "no_inferred_type", "genai_development_inferred", "custom_model_development_inferred")
CONTEXT_TAG = "mlflow.data.context"  # MLflow's input tag for the role of a dataset (train, val, eval)
INPUT_RETRIES = 5  # TrackedRun.log_inputs: tries when a concurrent writer inserted the same dataset first
# How SQLite, PostgreSQL and MySQL word a unique-key violation (also through a tracking server's error text).
DUPLICATE_KEY_MARKERS = ("UNIQUE constraint failed", "duplicate key value", "Duplicate entry")
DIGEST_CHARS = 32  # MLflow's datasets.digest column holds 36 characters; a content hash has 64

# Schema-migration chatter and download progress bars are noise on a CLI's stderr.
for _name in ("alembic", "mlflow.store.db.utils"):
    logging.getLogger(_name).setLevel(logging.WARNING)
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


@dataclass(frozen=True)
class RunRecord:
    """A run as read back: params/tags as strings, metrics as their latest values."""

    run_id: str
    status: str  # MLflow: RUNNING, FINISHED, FAILED, KILLED
    params: dict[str, str]
    tags: dict[str, str]
    metrics: dict[str, float]
    start_time: int | None
    end_time: int | None

    @property
    def parent_run_id(self) -> str | None:
        return self.tags.get(PARENT_TAG)


@dataclass(frozen=True)
class DataInput:
    """A dataset a run read, as an MLflow dataset input: listed on the run's page, filterable
    (``datasets.name``, ``datasets.digest``, ``datasets.context``). MLflow keeps one record per
    (experiment, name, digest), so ``name`` must tell apart what differs between runs (the rows)."""

    name: str  # e.g. paper/train[:100]
    digest: str  # the dataset's content hash (stored cut to DIGEST_CHARS)
    source: str  # the dataset folder
    context: str  # train | val | eval
    rows: int
    columns: dict[str, str]  # column -> MLflow type name (double, float, long, string)


def _dataset_input(d: DataInput) -> DatasetInput:
    # The entity MetaDataset(source, name, digest, schema) would give, plus a profile (MetaDataset has
    # none) and without building mlflow.data objects: source type "local" with {"uri": folder}, as
    # mlflow.data's local source, so mlflow.data.get_source() resolves it.
    schema = [{"type": t, "name": c, "required": True} for c, t in d.columns.items()]
    entity = MlflowDataset(name=d.name, digest=d.digest[:DIGEST_CHARS], source_type="local",
                           source=json.dumps({"uri": d.source}), schema=json.dumps({"mlflow_colspec": schema}),
                           profile=json.dumps({"num_rows": d.rows}))
    return DatasetInput(entity, tags=[InputTag(CONTEXT_TAG, d.context)])


def _data_input(inp: DatasetInput) -> DataInput:
    ds = inp.dataset
    context = next((t.value for t in inp.tags if t.key == CONTEXT_TAG), "")
    schema = json.loads(ds.schema or "{}").get("mlflow_colspec", [])
    return DataInput(ds.name, ds.digest, json.loads(ds.source).get("uri", ""), context,
                     int(json.loads(ds.profile or "{}").get("num_rows", -1)), {c["name"]: c["type"] for c in schema})


def _duplicate_key(exc: Exception) -> bool:
    return any(m in str(exc) for m in DUPLICATE_KEY_MARKERS)


def _steps_values(metrics) -> tuple[list[int], list[float]]:
    hist = sorted(metrics, key=lambda m: (m.step, m.timestamp))
    return [m.step for m in hist], [float(m.value) for m in hist]


def _record(run) -> RunRecord:
    return RunRecord(run.info.run_id, run.info.status, dict(run.data.params), dict(run.data.tags),
                     dict(run.data.metrics), run.info.start_time, run.info.end_time)


def _quote(value: str) -> str:
    value = str(value)
    if "'" not in value:
        return f"'{value}'"
    if '"' not in value:
        return f'"{value}"'
    raise ConfigError(f"tag value {value!r} holds both quote characters; MLflow search cannot match it")


def _now_ms() -> int:
    return int(time.time() * 1000)


class TrackedRun:
    """One MLflow run. Use as a context manager: an exception ends it FAILED with the reason."""

    def __init__(self, client: MlflowClient, run_id: str, flush_seconds: float = FLUSH_SECONDS):
        self.client = client
        self.run_id = run_id
        self.ended = False
        self.flush_seconds = flush_seconds
        self._pending: list[Metric] = []
        self._flushed = time.monotonic()

    def log_metrics(self, step: int, metrics: dict[str, float]) -> None:
        """Per-epoch metrics (step = epoch); non-finite values are logged as is (MLflow stores NaN).

        Buffered and written in one batch every ``flush_seconds`` (and at ``end``): one store
        write per epoch costs ~4 ms on SQLite, which on a GPU is longer than the epoch itself.
        The UI lags by at most that long; a killed run loses only its unwritten tail, and a
        killed run is retrained anyway.
        """
        ts = _now_ms()
        self._pending.extend(Metric(k, float(v), ts, int(step)) for k, v in metrics.items())
        if time.monotonic() - self._flushed >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        """Write buffered metrics (MLflow takes at most 1000 per batch)."""
        while self._pending:
            chunk, self._pending = self._pending[:MAX_BATCH_METRICS], self._pending[MAX_BATCH_METRICS:]
            self.client.log_batch(self.run_id, metrics=chunk)
        self._flushed = time.monotonic()

    def set_tags(self, tags: dict[str, str | None]) -> None:
        tags = [RunTag(k, str(v)) for k, v in tags.items() if v is not None]
        if tags:
            self.client.log_batch(self.run_id, tags=tags)

    def log_fit(self, fit, suffix: str = "") -> None:
        """Fitted a, b, c as metrics fit_a<suffix>..., or a fit_failed<suffix> tag with the reason."""
        if fit.ok:
            ts = _now_ms()
            self.client.log_batch(self.run_id, metrics=[
                Metric(f"fit_{k}{suffix}", float(getattr(fit, k)), ts, 0) for k in ("a", "b", "c")])
        else:
            self.set_tags({f"fit_failed{suffix}": "true", f"fit_failure_reason{suffix}": fit.reason})

    def log_inputs(self, inputs: Sequence[DataInput]) -> None:
        """The datasets the run read, in one store call: metadata and schema only, never the rows
        (a grid logs hundreds of runs on one 100k-row dataset)."""
        if not inputs:
            return
        datasets = [_dataset_input(d) for d in inputs]
        for attempt in range(INPUT_RETRIES):
            try:
                self.client.log_inputs(self.run_id, datasets=datasets)
                return
            except MlflowException as exc:
                # The store looks a dataset up, then inserts it when absent: two processes logging one new
                # dataset at once (grid workers on one store) can both insert, and the second violates the
                # unique key. Its transaction is rolled back, and a retry finds the first one's row.
                if attempt + 1 == INPUT_RETRIES or not _duplicate_key(exc):
                    raise
                time.sleep(0.05 * (attempt + 1))

    def log_state_dict(self, state_dict: dict, name: str = MODEL_ARTIFACT) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            torch.save({k: v.detach().cpu() for k, v in state_dict.items()}, path)
            self.client.log_artifact(self.run_id, str(path))

    def log_bytes(self, data: bytes, name: str) -> None:
        """``data`` as the artifact ``name`` (e.g. a PNG from ``sv.figures.curves_png``)."""
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / name
            path.write_bytes(data)
            self.client.log_artifact(self.run_id, str(path))

    def end(self, status: str = "finished", reason: str | None = None) -> None:
        """status: finished | failed | killed (MLflow FINISHED/FAILED/KILLED)."""
        if self.ended:
            return
        self.flush()
        self.set_tags({"status": status, "failure_reason": reason})
        self.client.set_terminated(self.run_id, status=status.upper())
        self.ended = True

    def __enter__(self) -> TrackedRun:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.end("finished")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.end("killed", "interrupted")
        else:
            self.end("failed", failure_reason(exc))


ACCEPTED_URIS = "use sqlite:///path/to/mlflow.db or http(s)://host:port"
DB_SCHEMES = ("postgresql", "mysql", "mssql")  # MLflow's other database backends (need their driver installed)


class MissingStoreError(ConfigError):
    """A reader asked for a store or experiment that is not there (readers never create one)."""


def _scheme_problem(uri: str) -> str | None:
    """Why ``uri`` is not a tracking URI sv-bench can use, or None. No network, no files."""
    if uri.startswith(("http://", "https://")):
        return None if uri.split("://", 1)[1].strip("/") else "no host"
    if uri.startswith("sqlite:"):
        if uri == "sqlite:///:memory:" or (uri.startswith("sqlite:///") and len(uri) > len("sqlite:///")):
            return None
        return "a SQLite URI is sqlite:/// followed by the database file's path"
    if "://" not in uri:
        if uri.startswith("file:"):
            return "file: stores are MLflow's deprecated filesystem backend, which sv-bench does not use"
        return "a plain path is MLflow's deprecated filesystem backend, which sv-bench does not use"
    scheme = uri.split("://", 1)[0].split("+", 1)[0]
    if scheme == "file":
        return "file: stores are MLflow's deprecated filesystem backend, which sv-bench does not use"
    if scheme in DB_SCHEMES:
        try:
            import sqlalchemy

            sqlalchemy.engine.make_url(uri).get_dialect().import_dbapi()
        except Exception as exc:  # noqa: BLE001 - a malformed URL or a missing driver: one line
            return f"cannot use it ({type(exc).__name__}: {str(exc).splitlines()[0][:150]})"
        return None
    return f"unknown scheme {scheme!r}"


def check_uri_scheme(uri: str) -> None:
    """One-line ``ConfigError`` for a URI sv-bench cannot use (file:, a plain path, an unknown scheme)."""
    problem = _scheme_problem(uri)
    if problem is not None:
        raise ConfigError(f"tracking URI {uri!r} is not supported ({problem}); {ACCEPTED_URIS}")


def check_uri(uri: str, create: bool = True) -> None:
    """Fail fast, in one line, on a store that cannot work: MLflow itself retries for minutes. Creates nothing.

    ``create=True`` (writers: train, run, tune): a local SQLite store's folder must be creatable and
    writable (SQLite writes its journal beside the database), the database file writable if there.
    ``create=False`` (readers: tasks, report, analyze): a local SQLite store must already exist and be
    readable; it may be read-only. A mistyped URI is an error instead of a new, empty store."""
    from .settings import folder_problem

    check_uri_scheme(uri)
    if uri.startswith(("http://", "https://")):
        import urllib.error
        import urllib.request

        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=5) as reply:
                reply.read(64)
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ConfigError(f"tracking server {uri} is unreachable ({reason}); start it or fix --tracking-uri") from None
    elif (db := sqlite_file(uri)) is not None:
        if db.is_dir():
            raise ConfigError(f"tracking URI {uri}: {db} is a folder, not a database file")
        if not create:
            if not db.is_file():
                raise MissingStoreError(f"tracking URI {uri}: no MLflow store at {db} (it is only read here, never "
                                        f"created); run the grid first or fix --tracking-uri")
            if not os.access(db, os.R_OK):
                raise ConfigError(f"tracking URI {uri}: {db} is not readable")
            return
        folder = db.parent if db.parent != Path("") else Path(".")
        problem = folder_problem(folder)
        if problem is not None and problem.startswith("cannot create"):
            raise ConfigError(f"tracking URI {uri}: {problem}")
        if problem is not None or (db.exists() and not os.access(db, os.W_OK)):
            raise ConfigError(f"tracking URI {uri}: {db if db.exists() else folder} is not writable")


def _local_path(location: str | None) -> Path | None:
    """The local folder of an artifact location (file: URI or plain path); None for remote ones."""
    if not location:
        return None
    if location.startswith("file:"):
        from urllib.parse import unquote, urlparse

        return Path(unquote(urlparse(location).path))
    if "://" in location or location.startswith("mlflow-artifacts:"):
        return None
    return Path(location)


def check_artifacts(location: str | None, where: str) -> None:
    """A local artifact folder must be creatable and writable: checked before a run starts, not
    after it has trained (MLflow writes model.pt and curves.png at the end)."""
    from .settings import folder_problem

    folder = _local_path(location)
    if folder is None:
        return
    problem = folder_problem(folder)
    if problem is not None:
        raise ConfigError(f"{where}: its artifacts (model.pt, curves.png) cannot be written: {problem}; fix "
                          f"that, or use another --tracking-uri or --experiment")


def sqlite_file(url: str) -> Path | None:
    """The database file of a local ``sqlite:///PATH`` URL (user-expanded); None for other URLs and :memory:."""
    if not url.startswith("sqlite:///") or url == "sqlite:///:memory:":
        return None
    return Path(url[len("sqlite:///"):]).expanduser()


def create_sqlite_atomically(db: Path, init) -> None:
    """Create a new SQLite database at ``db`` with ``init(url)`` under a temporary name, then link it
    into place: a process killed mid-way, or two processes creating it at once, never leave a
    half-built schema (MLflow and Optuna build theirs in many steps). No-op if ``db`` exists."""
    db = Path(db).expanduser()
    if db.exists():
        return
    db.parent.mkdir(parents=True, exist_ok=True)  # checked creatable up front (check_uri); made only now
    tmp = db.with_name(f".{db.name}.{os.getpid()}.tmp")
    try:
        init(f"sqlite:///{tmp}")
        try:
            os.link(tmp, db)  # never replaces a database another process linked first
        except FileExistsError:
            pass
    finally:
        tmp.unlink(missing_ok=True)


def _create_sqlite_store_atomically(uri: str) -> None:
    """A new MLflow SQLite store is either absent or fully migrated (see create_sqlite_atomically)."""
    if (db := sqlite_file(uri)) is not None:
        create_sqlite_atomically(db, lambda url: MlflowClient(tracking_uri=url).search_experiments(max_results=1))


class Tracker:
    """An MLflow experiment at a tracking URI (default: sv.settings.tracking_uri()).

    For a local ``sqlite:///path/mlflow.db`` a new experiment's artifacts go to
    ``path/mlartifacts/<run id>`` (next to the database, not the current folder).
    """

    def __init__(self, uri: str | None = None, experiment: str = DEFAULT_EXPERIMENT, create: bool = True,
                 need_experiment: bool = True):
        """``create=False``: a reader; the store (and, with ``need_experiment``, the experiment) must
        exist (``MissingStoreError`` otherwise) and nothing is written. ``need_experiment=False`` (a
        reader that only looks runs up by id): ``experiment_id`` is None if the experiment is not there.
        A writer (``create=True``) checks that the experiment's local artifact folder is writable."""
        self.uri = tracking_uri(uri)
        if not experiment:
            raise ConfigError("--experiment must not be empty")
        check_uri(self.uri, create)
        if create and (db := sqlite_file(self.uri)) is not None and not db.exists():
            check_artifacts(self._default_artifacts(), f"tracking URI {self.uri}")  # before the store is made
        if create:
            _create_sqlite_store_atomically(self.uri)
        self.client = MlflowClient(tracking_uri=self.uri)
        self.experiment = experiment
        try:
            self.experiment_id = self._experiment_id(experiment, create, need_experiment)
        except MlflowException as exc:
            raise ConfigError(f"tracking URI {self.uri}: cannot open experiment {experiment!r} "
                              f"({str(exc).splitlines()[0][:200]})") from None

    def _default_artifacts(self) -> str | None:
        """A new experiment's artifact location: beside a local SQLite database (else MLflow's default)."""
        if (db := sqlite_file(self.uri)) is not None:
            return (db.resolve().parent / "mlartifacts").as_uri()
        return None

    def _experiment_id(self, name: str, create: bool = True, need_experiment: bool = True) -> str | None:
        exp = self.client.get_experiment_by_name(name)
        if exp is not None:
            if create:
                check_artifacts(exp.artifact_location, f"experiment {name!r} at {self.uri}")
                self._set_kind(exp)
            return exp.experiment_id
        if not create:
            if not need_experiment:
                return None
            raise MissingStoreError(f"tracking URI {self.uri}: no experiment {name!r}; run the grid first, "
                                    f"or fix --tracking-uri/--experiment")
        location = self._default_artifacts()
        check_artifacts(location, f"experiment {name!r} at {self.uri}")
        try:
            return self.client.create_experiment(name, artifact_location=location,
                                                 tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND})
        except MlflowException:  # created concurrently by another worker
            exp = self.client.get_experiment_by_name(name)
            if exp is None:
                raise
            return exp.experiment_id

    def _set_kind(self, exp) -> None:
        """Tag an existing experiment with the model-training kind unless a user chose a kind."""
        if exp.tags.get(EXPERIMENT_KIND_TAG, "") in UNSET_KINDS:
            self.client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)

    def write_problem(self) -> str | None:
        """Why runs cannot be logged here (a read-only database, folder or artifact folder), or None.
        For a reader that logs a run of its own at the end (``sv-bench analyze``), asked before its work."""
        try:
            check_uri(self.uri, create=True)
            if self.experiment_id is not None:
                check_artifacts(self.client.get_experiment(self.experiment_id).artifact_location,
                                f"experiment {self.experiment!r} at {self.uri}")
        except ConfigError as exc:
            return str(exc)
        return None

    # ------------------------------------------------------------------ writing
    def start_run(self, params: dict[str, str], tags: dict[str, str | None] | None = None,
                  parent_run_id: str | None = None, run_name: str | None = None) -> TrackedRun:
        """Start a run (a child of ``parent_run_id`` if given) with ``params`` logged up front."""
        all_tags = {"code_version": __version__, "status": "running", **(tags or {})}
        if parent_run_id:
            self.get_run(parent_run_id)  # fail early on a wrong id
            all_tags[PARENT_TAG] = parent_run_id
        run = self.client.create_run(self.experiment_id, run_name=run_name,
                                     tags={k: str(v) for k, v in all_tags.items() if v is not None})
        self.client.log_batch(run.info.run_id, params=[Param(k, str(v)) for k, v in params.items()])
        return TrackedRun(self.client, run.info.run_id)

    # ------------------------------------------------------------------ reading
    def get_run(self, run_id: str) -> RunRecord:
        try:
            return _record(self.client.get_run(run_id))
        except MlflowException:
            raise ConfigError(f"no MLflow run with id {run_id!r} at {self.uri}") from None

    def find_runs(self, tags: dict[str, str] | None = None, status: str | None = "FINISHED") -> list[RunRecord]:
        """Runs of this experiment whose tags equal ``tags`` (and with this MLflow status), newest first."""
        clauses = [f"tags.`{k}` = {_quote(v)}" for k, v in (tags or {}).items()]
        if status:
            clauses.append(f"attributes.status = '{status}'")
        out, token = [], None
        while True:
            page = self.client.search_runs([self.experiment_id], filter_string=" and ".join(clauses),
                                           run_view_type=ViewType.ACTIVE_ONLY, max_results=1000,
                                           order_by=["attributes.start_time DESC"], page_token=token)
            out.extend(_record(r) for r in page)
            token = page.token
            if not token:
                return out

    def find_run(self, task_key: str, status: str | None = "FINISHED") -> RunRecord | None:
        """The newest run tagged ``task_key`` (finished ones only by default), or None."""
        runs = self.find_runs({"task_key": task_key}, status=status)
        return runs[0] if runs else None

    def children(self, parent_run_id: str, status: str | None = None) -> list[RunRecord]:
        return self.find_runs({PARENT_TAG: parent_run_id}, status=status)

    def inputs(self, run_id: str) -> list[DataInput]:
        """The dataset inputs of a run, as logged (``TrackedRun.log_inputs``)."""
        try:
            run = self.client.get_run(run_id)
        except MlflowException:
            raise ConfigError(f"no MLflow run with id {run_id!r} at {self.uri}") from None
        return [_data_input(i) for i in run.inputs.dataset_inputs]

    def metric_history(self, run_id: str, key: str) -> tuple[list[int], list[float]]:
        """(steps, values) of one metric, in step order (e.g. eval_acc_kuka per epoch)."""
        return _steps_values(self.client.get_metric_history(run_id, key))

    def metric_histories(self, run_ids: Sequence[str], key: str) -> dict[str, tuple[list[int], list[float]]]:
        """``metric_history`` of one metric for many runs: {run id: (steps, values)}, every id there (([], [])
        where a run has none). On a database store one query per ``BULK_RUNS`` runs: MLflow's metrics table is
        keyed by metric name first, so a query per run reads every run's rows of that name, and reading five
        seeds' 540 stage-1 curves that way grows with the store (``python -m sv_bench.perf.curve_reads``: 2.5x on
        a store of that size). A tracking server has no bulk call: one request per run."""
        out: dict[str, tuple[list[int], list[float]]] = {r: ([], []) for r in run_ids}
        bulk = getattr(getattr(getattr(self.client, "_tracking_client", None), "store", None),
                       "get_metric_history_bulk", None)  # SqlAlchemyStore's; not on the REST store
        if bulk is None:
            for r in out:
                out[r] = self.metric_history(r, key)
            return out
        ids = list(out)
        for i in range(0, len(ids), BULK_RUNS):
            per_run: dict[str, list[Metric]] = {}
            for row in bulk(ids[i : i + BULK_RUNS], key, max_results=2**62):
                per_run.setdefault(row.run_id, []).append(row)  # a Metric with its run id
            out.update({r: _steps_values(ms) for r, ms in per_run.items()})
        return out

    def load_state_dict(self, run_id: str, name: str = MODEL_ARTIFACT) -> dict:
        with tempfile.TemporaryDirectory() as tmp:
            try:
                path = self.client.download_artifacts(run_id, name, tmp)
            except (MlflowException, OSError):
                raise ConfigError(f"run {run_id} has no {name} artifact") from None
            return torch.load(path, map_location="cpu", weights_only=True)

    def end_run(self, run_id: str, status: str = "failed", reason: str | None = None) -> None:
        """End a run by id (e.g. one left RUNNING by a killed process) with ``status`` and ``reason``."""
        TrackedRun(self.client, run_id).end(status, reason)
