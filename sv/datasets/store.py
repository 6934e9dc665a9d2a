"""On-disk SV datasets: Parquet tables plus a metadata file, verified by content hash.

A dataset is a folder::

    <folder>/train.parquet   c1_0..c1_6, c2_0..c2_6, sv_<robot>... (litres)
    <folder>/eval.parquet    same columns
    <folder>/meta.json       config, robot sources and hashes, file hashes, content hash

The content hash names what the data is. Version 2 (``hash_version``) hashes the metadata with each file's
*values* (``values_sha256``: column names and float64 values), not its Parquet bytes, so the same data written
by another pyarrow version or with other Parquet options has the same hash; each file's ``sha256`` stays for
integrity. Datasets without ``hash_version`` (version 1, e.g. data/paper) hash the metadata with the byte
checksums and are verified that way, so they keep their hash.

Both Parquet files also carry the metadata in their schema (key ``sv_bench``),
so plain ``pandas.read_parquet`` users see where the numbers came from.
Every write goes to a temporary name first and is renamed into place, so a
killed writer never leaves a half-written dataset that looks complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DatasetError

FORMAT_VERSION = 1
HASH_VERSION = 2  # of new datasets; metadata without "hash_version" is version 1 (see the module docstring)
SPLITS = ("train", "eval")  # the files
VIEWS = ("train", "val", "eval")  # what code may read: "val" is the tail of the training file
# The validation split: the LAST n_val rows of the training file, n_val = clip(n_train // 10, 10, 2000) (2,000 of
# data/paper's 100,000). The first rows are what a data size n trains on, so for every n <= n_train - n_val the
# validation pairs are the same pairs, disjoint from the training rows, for every robot and every data size.
VAL_FRACTION, VAL_MIN, VAL_MAX = 10, 10, 2000
N_JOINTS = 7
C1_COLS = tuple(f"c1_{j}" for j in range(N_JOINTS))
C2_COLS = tuple(f"c2_{j}" for j in range(N_JOINTS))
INPUT_COLS = C1_COLS + C2_COLS
META_FILE = "meta.json"
REGENERATE_HINT = "regenerate it with `sv-bench data` (delete the folder first)"


def sv_column(robot: str) -> str:
    return f"sv_{robot}"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


# Where, on what and how fast a dataset was made: recorded in meta.json but kept out of the content hash and
# the Parquet files, so that two generations of the same data get the same hash.
PROVENANCE = "provenance"


def content_hash(meta_without_hash: dict) -> str:
    """Hash of what the data is: the metadata less its provenance, with each file's values hash (version 2) or,
    for version-1 metadata, each file's sha256 (its bytes)."""
    meta = {k: v for k, v in meta_without_hash.items() if k != PROVENANCE}
    if meta.get("hash_version", 1) != 1:
        meta["files"] = {name: {k: v for k, v in rec.items() if k != "sha256"} for name, rec in meta["files"].items()}
    return hashlib.sha256(_canonical(meta)).hexdigest()


def values_hash(df: pd.DataFrame) -> str:
    """sha256 of a table's column names, row count and float64 values (little-endian): independent of Parquet bytes."""
    h = hashlib.sha256(_canonical({"columns": list(map(str, df.columns)), "rows": len(df), "dtype": "<f8"}))
    for col in df.columns:
        h.update(np.ascontiguousarray(df[col].to_numpy(dtype=np.float64), dtype="<f8").tobytes())
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; datasets are meant to be shared
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _frame(pairs: np.ndarray, labels: dict[str, np.ndarray]) -> pd.DataFrame:
    pairs = np.asarray(pairs, dtype=np.float64)
    if pairs.ndim != 2 or pairs.shape[1] != 2 * N_JOINTS:
        raise ValueError(f"pairs must have shape (n, {2 * N_JOINTS}), got {pairs.shape}")
    data = {c: pairs[:, i] for i, c in enumerate(INPUT_COLS)}
    for robot, sv in labels.items():
        sv = np.asarray(sv, dtype=np.float64)
        if sv.shape != (len(pairs),):
            raise ValueError(f"labels for {robot} must have shape ({len(pairs)},), got {sv.shape}")
        data[sv_column(robot)] = sv
    return pd.DataFrame(data)


def write_dataset(folder: Path, splits: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]], info: dict,
                  provenance: dict | None = None, parquet_options: dict | None = None) -> dict:
    """Write a complete dataset atomically-per-file; meta.json is written last.

    ``splits`` maps "train"/"eval" to (pairs (n, 14) radians, {robot: SV litres}).
    ``info`` is free metadata (config, robots, code version...), hashed; ``provenance`` (device, wall time)
    is recorded in meta.json only, not hashed. ``parquet_options`` go to pyarrow.parquet.write_table (they change
    the bytes, not the content hash). Returns the metadata.
    A folder with no meta.json is, by construction, incomplete.
    """
    if PROVENANCE in info or "hash_version" in info:  # checked before anything is written
        raise ValueError(f"info must not hold {PROVENANCE!r} or 'hash_version'; pass provenance as provenance=")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / META_FILE).unlink(missing_ok=True)  # an old meta must never bless new files
    robots = sorted({r for _, labels in splits.values() for r in labels})
    files = {}
    for split in SPLITS:
        pairs, labels = splits[split]
        df = _frame(pairs, labels)
        table = pa.Table.from_pandas(df, preserve_index=False)
        table = table.replace_schema_metadata({b"sv_bench": _canonical(info)})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, **(parquet_options or {}))
        name = f"{split}.parquet"
        atomic_write_bytes(folder / name, sink.getvalue().to_pybytes())
        files[name] = {"sha256": sha256_file(folder / name), "rows": len(df), "values_sha256": values_hash(df)}
    meta = {"format": FORMAT_VERSION, "hash_version": HASH_VERSION, "robots": robots, "files": files, **info}
    if provenance:
        meta[PROVENANCE] = dict(provenance)
    meta["content_hash"] = content_hash(meta)
    atomic_write_bytes(folder / META_FILE, json.dumps(meta, indent=2, sort_keys=True).encode())
    return meta


def read_meta(folder: Path) -> dict:
    path = Path(folder) / META_FILE
    if not path.is_file():
        raise DatasetError(f"{path}: missing; the dataset is incomplete or absent; {REGENERATE_HINT}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc.__class__.__name__}); {REGENERATE_HINT}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION or "content_hash" not in meta:
        raise DatasetError(f"{path}: not an sv-bench dataset metadata file (format {FORMAT_VERSION}); {REGENERATE_HINT}")
    if meta.get("hash_version", 1) not in (1, HASH_VERSION):
        raise DatasetError(f"{path}: hash_version {meta['hash_version']!r} is newer than this sv-bench reads "
                           f"(1..{HASH_VERSION}); upgrade sv-bench")
    return meta


def verify(folder: Path) -> dict:
    """Check every byte of the dataset against its recorded hashes; return the metadata."""
    folder = Path(folder)
    meta = read_meta(folder)
    stored = meta.pop("content_hash")
    if content_hash(meta) != stored:
        raise DatasetError(f"{folder / META_FILE}: content hash mismatch (metadata changed); {REGENERATE_HINT}")
    meta["content_hash"] = stored
    if meta.get("hash_version", 1) != 1 and not all("values_sha256" in rec for rec in meta["files"].values()):
        raise DatasetError(f"{folder / META_FILE}: a file has no values_sha256 (hash_version 2); {REGENERATE_HINT}")
    for name, rec in meta["files"].items():
        path = folder / name
        if not path.is_file():
            raise DatasetError(f"{path}: missing; {REGENERATE_HINT}")
        if sha256_file(path) != rec["sha256"]:
            raise DatasetError(f"{path}: sha256 mismatch (file changed or truncated); {REGENERATE_HINT}")
    return meta


@dataclass(frozen=True)
class Dataset:
    """A verified dataset in memory: inputs in radians, labels in litres."""

    path: Path
    meta: dict
    train: pd.DataFrame
    eval: pd.DataFrame

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self.meta["robots"])

    @property
    def content_hash(self) -> str:
        return self.meta["content_hash"]

    @property
    def n_val(self) -> int:
        """Rows of the validation split (module docstring: the tail of the training file)."""
        return validation_size(len(self.train))

    @property
    def n_fit(self) -> int:
        """The most training rows that never overlap the validation split."""
        return len(self.train) - self.n_val

    def split(self, name: str) -> pd.DataFrame:
        if name not in VIEWS:
            raise DatasetError(f"unknown split {name!r}; expected one of {', '.join(VIEWS)}")
        if name == "val":
            return self.train.iloc[self.n_fit:]
        return self.train if name == "train" else self.eval

    def size(self, split: str) -> int:
        return len(self.split(split))

    def inputs(self, split: str, n: int | None = None) -> np.ndarray:
        """(n, 14) float32 array x0 = (c1, c2); the first n rows (the same pairs for every robot)."""
        df = self._rows(split, n)
        return df[list(INPUT_COLS)].to_numpy(dtype=np.float32)

    def labels(self, split: str, robot: str, n: int | None = None) -> np.ndarray:
        """(n,) float64 SV in litres for ``robot``."""
        if robot not in self.robots:
            raise DatasetError(f"{self.path}: no SV column for robot {robot!r} (has {', '.join(self.robots)})")
        return self._rows(split, n)[sv_column(robot)].to_numpy(dtype=np.float64)

    def _rows(self, split: str, n: int | None) -> pd.DataFrame:
        df = self.split(split)
        if n is None:
            return df
        if n <= 0 or n > len(df):
            raise DatasetError(f"{self.path}: requested {n} {split} samples but the dataset has {len(df)}")
        return df.iloc[:n]


def validation_size(n_train: int) -> int:
    """n_val for a training file of ``n_train`` rows (at most half of it, for tiny test sets)."""
    return min(max(n_train // VAL_FRACTION, VAL_MIN), VAL_MAX, n_train // 2)


def load(folder: str | os.PathLike) -> Dataset:
    """Verify then read a dataset. Raises DatasetError naming the file on any problem."""
    folder = Path(folder)
    if folder.is_file():
        raise DatasetError(f"dataset {folder} is a file, not a dataset folder (give the folder `sv-bench data` printed)")
    if not folder.is_dir():
        raise DatasetError(f"dataset folder {folder} does not exist; create it with `sv-bench data`")
    meta = verify(folder)
    frames = {}
    expected = list(INPUT_COLS) + [sv_column(r) for r in meta["robots"]]
    for split in SPLITS:
        path = folder / f"{split}.parquet"
        try:
            df = pd.read_parquet(path)
        except Exception as exc:  # pyarrow raises many types for corrupt files
            raise DatasetError(f"{path}: unreadable Parquet ({exc.__class__.__name__}); {REGENERATE_HINT}") from None
        missing = [c for c in expected if c not in df.columns]
        if missing:
            raise DatasetError(f"{path}: missing columns {', '.join(missing)}")
        recorded = meta["files"].get(path.name, {}).get("values_sha256")
        if recorded is not None and values_hash(df) != recorded:  # version 2: the values the content hash names
            raise DatasetError(f"{path}: values differ from those recorded (values_sha256); {REGENERATE_HINT}")
        if len(df) == 0:
            raise DatasetError(f"{path}: empty dataset (0 rows)")
        values = df[expected].to_numpy(dtype=np.float64)
        if not np.isfinite(values).all():
            row, col = np.argwhere(~np.isfinite(values))[0]
            raise DatasetError(f"{path}: non-finite value in column {expected[col]} at row {row}")
        frames[split] = df[expected]
    return Dataset(path=folder, meta=meta, train=frames["train"], eval=frames["eval"])
