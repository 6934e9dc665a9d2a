"""Trained nets as products: MLflow Models (pyfunc) of every run, loading them, and exact SVs for given pairs.

Every finished training run carries an MLflow Model in its artifact folder ``model/`` (``log_model``,
called by ``sv.runs.log_result``): a pyfunc model from code whose input is the 14 dataset columns
``c1_0..c1_6, c2_0..c2_6`` (radians, float64) and whose output is one column ``sv_<robot>`` per robot
of the net (litres). Its own files are ``artifacts/model.pt`` (the state dict) and ``artifacts/net.json``
(what builds the net: kind, robots, sl, input map, label normaliser), so loading needs no pickle.

``load(uri)`` returns a ``Predictor``: called on an (N, 14) array of radians it gives the SVs in litres.
``precision``: ``fp32`` (default; reproduces the run's eval accuracy), ``tf32`` (TF32 matmuls on CUDA) or
``bf16`` (a bfloat16 copy of the net; on the H100 5.6x the fp32 rate at a batch of 1e6, and 2.3x on a CPU
with AVX-512 BF16, for -0.009 / -0.0005 points of eval accuracy on a Kuka baseline: reports/performance.md).
``uri``: ``runs:/<run id>/model``, ``models:/<name>/<version>`` or a local model folder. The same
model answers ``mlflow.pyfunc.load_model(uri).predict(frame)`` and ``mlflow models serve``.

``exact_sv`` runs the engine (``sv.sweep.SweptVolumeEngine``, as ``sv.datasets.generate`` does) on
given pairs, so a dataset's labels reproduce at its h and device.

Pair files (``read_pairs``): CSV or Parquet with the dataset's column names; label columns
``sv_<robot>`` may be there (a dataset's own train/eval.parquet is a pair file) and are kept apart.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .datasets.store import INPUT_COLS, atomic_write_bytes, sv_column
from .errors import ConfigError, DatasetError
from .models import InputMap, MTNet, SVNet
from .protocols import PRECISIONS

MODEL_PATH = "model"  # the run artifact folder holding the MLflow Model
NET_FILE = "net.json"
STATE_FILE = "model.pt"
NET_FORMAT = 1
DEGREES_BOUND = 2 * math.pi  # a joint value beyond one turn is taken for degrees, not radians
SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
# What the served model needs besides the Python standard library (explicit: inferring them imports and
# times the model in a subprocess, seconds per run).
PIP_REQUIREMENTS = [f"torch=={torch.__version__.split('+')[0]}", "pandas", "numpy"]
# The pyfunc entry point, saved with each model (MLflow "models from code": no pickled object to trust).
MODEL_CODE = "import mlflow.models\nfrom sv.predict import SVPyfunc\n\nmlflow.models.set_model(SVPyfunc())\n"


# ------------------------------------------------------------------ the net description
def net_spec(config, normaliser_robot: str, normaliser_litres: float, input_map: bool) -> dict:
    """``net.json`` of a trained net (``config``: its resolved ``sv.train.TrainConfig``)."""
    return {"format": NET_FORMAT, "kind": config.kind, "robots": list(config.train_robots),
            "sl": config.sl if config.kind == "mt" else None, "protocol": config.protocol,
            "input_map": bool(input_map), "normaliser_robot": normaliser_robot,
            "normaliser_litres": float(normaliser_litres), "inputs": list(INPUT_COLS),
            "units": {"inputs": "rad", "outputs": "litre"}}


def build_net(spec: dict, state_dict: dict) -> torch.nn.Module:
    """The net described by ``spec`` with ``state_dict`` loaded, in eval mode, on the CPU."""
    inputs = InputMap() if spec["input_map"] else None  # its buffers come with the state dict
    if spec["kind"] == "mt":
        net = MTNet(spec["robots"], int(spec["sl"]), input_map=inputs)
    else:
        net = SVNet(input_map=inputs)
    net.load_state_dict(state_dict)
    return net.eval()


# ------------------------------------------------------------------ checking pairs
def check_pairs(x, where: str = "pairs") -> np.ndarray:
    """(N, 14) float64 radians, or a one-line ``DatasetError`` naming ``where``, the column and the value."""
    try:
        x = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: not numbers ({exc})") from None
    if x.ndim != 2 or x.shape[1] != len(INPUT_COLS):
        raise DatasetError(f"{where}: expected an (N, {len(INPUT_COLS)}) array of pairs (c1, c2), got shape {x.shape}")
    if len(x) == 0:
        raise DatasetError(f"{where}: no pairs (0 rows)")
    bad = ~np.isfinite(x)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise DatasetError(f"{where}: {INPUT_COLS[col]} of row {row} is {x[row, col]}; every joint value must be finite")
    big = np.abs(x) > DEGREES_BOUND
    if big.any():
        row, col = map(int, np.argwhere(big)[0])
        raise DatasetError(f"{where}: {INPUT_COLS[col]} of row {row} is {x[row, col]:g}, beyond 2*pi: looks like "
                           f"degrees; joint values are radians (convert with numpy.deg2rad)")
    return x


def _format(path: Path, what: str) -> str:
    fmt = SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise ConfigError(f"{what} {path}: unknown file type {path.suffix or '(no suffix)'!r}; use .csv or .parquet")
    return fmt


def read_pairs(path, what: str = "--pairs") -> tuple[np.ndarray, pd.DataFrame]:
    """(pairs (N, 14) float64 radians, label columns ``sv_<robot>`` of the file, maybe none) of a CSV or Parquet."""
    path = Path(path)
    fmt = _format(path, what)
    if not path.is_file():
        raise DatasetError(f"{what} {path}: {'is a folder, not a file' if path.is_dir() else 'no such file'}")
    try:
        df = pd.read_csv(path) if fmt == "csv" else pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pandas and pyarrow raise many types for bad files
        raise DatasetError(f"{what} {path}: unreadable {fmt} ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0][:150] if str(exc) else ''})") from None
    cols = [str(c) for c in df.columns]
    missing = [c for c in INPUT_COLS if c not in cols]
    if missing:
        raise DatasetError(f"{what} {path}: missing column(s) {', '.join(missing)}; a pair file has the 14 columns "
                           f"{INPUT_COLS[0]}..{INPUT_COLS[6]}, {INPUT_COLS[7]}..{INPUT_COLS[-1]} (radians), and maybe "
                           f"sv_<robot> labels")
    other = [c for c in cols if c not in INPUT_COLS and not c.startswith("sv_")]
    if other:
        raise DatasetError(f"{what} {path}: unknown column(s) {', '.join(other[:5])}; a pair file has only "
                           f"{INPUT_COLS[0]}..{INPUT_COLS[-1]} and sv_<robot> labels")
    values = df[list(INPUT_COLS)]
    if len(values) == 0:
        raise DatasetError(f"{what} {path}: no pairs (0 rows)")
    for col in INPUT_COLS:
        if not pd.api.types.is_numeric_dtype(values[col]):
            raise DatasetError(f"{what} {path}: column {col} is not numeric (e.g. {values[col].iloc[0]!r})")
    x = check_pairs(values.to_numpy(dtype=np.float64), f"{what} {path}")
    return x, df[[c for c in cols if c.startswith("sv_")]]


def check_out_file(path, what: str = "--out") -> Path:
    """An output file that cannot be written fails before any work: a known suffix, a writable folder."""
    from .settings import folder_problem

    path = Path(path)
    _format(path, what)
    if path.is_dir():
        raise ConfigError(f"{what} {path}: is a folder, not a file")
    problem = folder_problem(path.parent if str(path.parent) else Path("."))
    if problem is not None:
        raise ConfigError(f"{what} {path}: {problem}")
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{what} {path}: not writable")
    return path


def table(pairs: np.ndarray, values: dict[str, np.ndarray]) -> pd.DataFrame:
    """The pairs and ``sv_<robot>`` columns: a dataset table's layout."""
    data = {c: pairs[:, i] for i, c in enumerate(INPUT_COLS)}
    data.update({sv_column(r): np.asarray(v, dtype=np.float64) for r, v in values.items()})
    return pd.DataFrame(data)


def write_table(df: pd.DataFrame, path) -> None:
    """CSV or Parquet by suffix, written whole or not at all (a temporary file renamed into place)."""
    path = Path(path)
    if _format(path, "--out") == "csv":
        data = df.to_csv(index=False, float_format="%.17g").encode()  # round-trips float64
    else:
        import io

        buf = io.BytesIO()
        df.to_parquet(buf, index=False)
        data = buf.getvalue()
    atomic_write_bytes(path, data)


# ------------------------------------------------------------------ the predictor
def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: not one of {', '.join(PRECISIONS)}")
    return precision


def at_precision(net: torch.nn.Module, precision: str) -> tuple[torch.nn.Module, torch.dtype]:
    """(net, input dtype) that computes at ``precision``: bf16 is a bfloat16 copy (input map included),
    fp32/tf32 the net itself (tf32 is a matmul flag, set around each call by ``sv.train.precision_mode``)."""
    import copy

    if check_precision(precision) == "bf16":
        return copy.deepcopy(net).to(torch.bfloat16), torch.bfloat16
    return net, torch.float32


class Predictor:
    """A trained net as a function: ``predictor(x)`` -> (N, len(robots)) litres; ``predictor(x, robot)`` -> (N,)."""

    def __init__(self, net: torch.nn.Module, spec: dict, device: str = "cpu", batch: int = 65536,
                 precision: str = "fp32"):
        self.spec = spec
        self.robots = tuple(spec["robots"])
        self.scale = float(spec["normaliser_litres"])
        self.device = device
        self.batch = batch
        self.precision = precision
        self.net, self.dtype = at_precision(net.to(device).eval(), precision)

    def column(self, robot: str) -> int:
        if robot not in self.robots:
            raise ConfigError(f"robot {robot!r} is not an output of this {self.spec['kind']} net "
                              f"(it predicts {', '.join(self.robots)})")
        return self.robots.index(robot)

    @torch.no_grad()
    def __call__(self, x, robot: str | None = None) -> np.ndarray:
        from .train import precision_mode

        j = None if robot is None else self.column(robot)
        x = check_pairs(x)
        out = []
        with precision_mode(self.precision):  # bf16: TF32 off; the bfloat16 copy does the rest
            for start in range(0, len(x), self.batch):
                # float32 like training (then the precision's dtype); the scale as sv.train.evaluate applies
                # it, so fp32 accuracies reproduce
                xb = torch.tensor(x[start:start + self.batch], dtype=torch.float32, device=self.device)
                y = self.net(xb.to(self.dtype)).float()
                out.append((y.reshape(len(xb), -1) * self.scale).cpu().numpy())
        y = np.concatenate(out).astype(np.float64)
        return y if j is None else y[:, j]


def _read_model_folder(folder: Path, where: str) -> tuple[dict, dict]:
    art = folder / "artifacts"
    spec_path, state_path = art / NET_FILE, art / STATE_FILE
    if not spec_path.is_file() or not state_path.is_file():
        raise ConfigError(f"{where}: not an sv-bench model (no artifacts/{NET_FILE} and artifacts/{STATE_FILE}); "
                          f"give runs:/<run id>/{MODEL_PATH}, models:/<name>/<version> or a model folder")
    try:
        spec = json.loads(spec_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{spec_path}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(spec, dict) or spec.get("format") != NET_FORMAT:
        raise ConfigError(f"{spec_path}: not an sv-bench net description (format {NET_FORMAT})")
    return spec, torch.load(state_path, map_location="cpu", weights_only=True)


def local_model(uri: str, tracking_uri: str | None, dst: str) -> Path:
    """The local folder of a model URI (downloaded from the store into ``dst`` for runs:/ and models:/)."""
    if not uri.startswith(("runs:/", "models:/")) and "://" not in uri:
        folder = Path(uri).expanduser()
        if not folder.is_dir():
            raise ConfigError(f"--model {uri}: no such model folder (give runs:/<run id>/{MODEL_PATH}, "
                              f"models:/<name>/<version> or a local folder)")
        return folder
    from mlflow.exceptions import MlflowException

    from .settings import tracking_uri as default_uri
    from .tracking import check_uri

    store = default_uri(tracking_uri)
    check_uri(store, create=False)
    from mlflow.tracking import MlflowClient

    try:
        if uri.startswith("models:/"):  # the registry of this store, not MLflow's process-wide default
            name, _, version = uri[len("models:/"):].partition("/")
            uri = MlflowClient(store, registry_uri=store).get_model_version_download_uri(name, version)
        import mlflow.artifacts

        return Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=dst, tracking_uri=store))
    except (MlflowException, OSError) as exc:
        raise ConfigError(f"--model {uri}: cannot load it from {store} "
                          f"({' '.join(str(exc).split())[:200]})") from None


def load(uri: str, device: str = "cpu", tracking_uri: str | None = None, precision: str = "fp32") -> Predictor:
    """The trained net at ``uri`` (module docstring) as a ``Predictor`` on ``device`` (cpu, cuda, auto) at
    ``precision`` (fp32, tf32, bf16)."""
    from .train import pick_device

    check_precision(precision)
    device = pick_device(device)
    with tempfile.TemporaryDirectory(prefix="sv-model-") as tmp:  # a download is read into memory, then removed
        spec, state = _read_model_folder(local_model(str(uri), tracking_uri, tmp), f"--model {uri}")
    return Predictor(build_net(spec, state), spec, device, precision=precision)


# ------------------------------------------------------------------ the MLflow Model
try:
    import mlflow.pyfunc as _pyfunc

    _Base = _pyfunc.PythonModel
except ImportError:  # pragma: no cover - mlflow is a dependency; keeps the module importable without it
    _Base = object


class SVPyfunc(_Base):
    """The pyfunc flavour: a frame with the 14 input columns -> a frame of ``sv_<robot>`` litres."""

    def load_context(self, context):
        folder = Path(context.artifacts["net"]).parent.parent
        spec, state = _read_model_folder(folder, str(folder))
        self.predictor = Predictor(build_net(spec, state), spec, "cpu")

    def predict(self, context, model_input: pd.DataFrame, params=None) -> pd.DataFrame:
        # The frame type hint only stops MLflow asking for hints; the signature validates the input.
        df = pd.DataFrame(model_input)
        missing = [c for c in INPUT_COLS if c not in df.columns]
        if missing:
            raise ValueError(f"input lacks column(s) {', '.join(missing)}")
        y = self.predictor(df[list(INPUT_COLS)].to_numpy(dtype=np.float64))
        return pd.DataFrame(y, columns=[sv_column(r) for r in self.predictor.robots])


def signature(robots: Sequence[str]):
    from mlflow.models import ModelSignature
    from mlflow.types import ColSpec, Schema

    return ModelSignature(inputs=Schema([ColSpec("double", c) for c in INPUT_COLS]),
                          outputs=Schema([ColSpec("double", sv_column(r)) for r in robots]))


def save_model(folder: Path, spec: dict, state_dict: dict, example: np.ndarray | None = None) -> Path:
    """Write the MLflow Model of a net to ``folder`` (which must not exist). ``example``: rows of the
    input example (default: one pair at zero)."""
    import logging

    import mlflow.pyfunc

    folder = Path(folder)
    example = np.zeros((1, len(INPUT_COLS))) if example is None else np.asarray(example, dtype=np.float64)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / NET_FILE).write_text(json.dumps(spec, indent=1, sort_keys=True))
        torch.save({k: v.detach().cpu() for k, v in state_dict.items()}, tmp / STATE_FILE)
        (tmp / "sv_model.py").write_text(MODEL_CODE)
        logger = logging.getLogger("mlflow.pyfunc")
        level = logger.level
        logger.setLevel(logging.WARNING)  # "Validating input example": routine, not news, once per run
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mlflow.pyfunc.save_model(str(folder), python_model=str(tmp / "sv_model.py"),
                                         artifacts={"net": str(tmp / NET_FILE), "state": str(tmp / STATE_FILE)},
                                         signature=signature(spec["robots"]),
                                         input_example=pd.DataFrame(example, columns=list(INPUT_COLS)),
                                         pip_requirements=PIP_REQUIREMENTS)
        finally:
            logger.setLevel(level)
    return folder


def log_model(run, result) -> None:
    """The run's MLflow Model under ``model/`` (``run``: a ``sv.tracking.TrackedRun``; ``result``: its
    finished ``sv.train.TrainResult``). Written with ``save_model`` and logged as plain artifacts, the cost
    of a few small files (the grid logs hundreds of runs; ``mlflow.pyfunc.log_model`` would add a logged-model
    entity per run and nothing ``load`` or ``mlflow models serve`` need)."""
    model = result.model
    spec = net_spec(result.config, result.normaliser_robot, result.normaliser_litres,
                    getattr(model, "input_map", None) is not None)
    with tempfile.TemporaryDirectory() as tmp:
        folder = save_model(Path(tmp) / MODEL_PATH, spec, model.state_dict())
        run.client.log_artifacts(run.run_id, str(folder), MODEL_PATH)


def register(tracking_uri: str, run_id: str, name: str) -> int:
    """Put run ``run_id``'s model in the Model Registry of ``tracking_uri`` as a new version of ``name``
    (created if new); returns the version. A client of its own: no process-wide MLflow URI is changed."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri, registry_uri=tracking_uri)
    try:
        try:
            client.create_registered_model(name)
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise
        source = f"{client.get_run(run_id).info.artifact_uri.rstrip('/')}/{MODEL_PATH}"
        return int(client.create_model_version(name, source, run_id=run_id).version)
    except MlflowException as exc:
        raise ConfigError(f"--register {name}: cannot register run {run_id}'s model "
                          f"({' '.join(str(exc).split())[:200]})") from None


def check_model_name(name: str) -> None:
    """MLflow's own rule for registered model names, checked before training."""
    if not name.strip() or any(c in name for c in "/:"):
        raise ConfigError(f"--register {name!r}: a registered model name must be non-empty and hold no '/' or ':'")


# ------------------------------------------------------------------ exact SVs
def exact_sv(robot, pairs: np.ndarray, h: float | None = None, device: str | None = None,
             robots_dir=None, geometry: str = "visual", cache_dir=None, progress=None,
             estimator: str | None = None, step_fraction: float | None = None,
             link_division: int | None = None) -> np.ndarray:
    """The engine's SV in litres of each pair for ``robot`` (a catalogue name, a URDF spec or a loaded
    ``sv.robots.urdf.Robot``), computed as ``sv.datasets.generate`` computes labels: the same engine, step
    rule and link solids, so a dataset's labels reproduce exactly at its h, step fraction, link grids, geometry,
    estimator and device."""
    from . import settings
    from .robots.catalogue import resolve
    from .sweep import (DEFAULT_ESTIMATOR, DEFAULT_H, DEFAULT_STEP_FRACTION, SweepConfig, SweptVolumeEngine,
                        resolve_device, robot_shapes)

    cfg = SweepConfig(h=DEFAULT_H if h is None else h,
                      step_fraction=DEFAULT_STEP_FRACTION if step_fraction is None else step_fraction,
                      device=resolve_device(device), estimator=estimator or DEFAULT_ESTIMATOR,
                      link_division=link_division)
    pairs = check_pairs(pairs)
    r = resolve(robot, robots_dir=robots_dir, geometry=geometry) if isinstance(robot, str) else robot
    engine = SweptVolumeEngine(r, cfg, settings.cache_dir(cache_dir), shapes=robot_shapes(r))
    return engine.volumes(pairs, progress=progress)
