"""A consistent, gzipped copy of a SQLite MLflow store, taken while a grid writes to it:

    python -m sv_bench.perf.store_snapshot path/mlflow.db OUT/store.db.gz

The GPU scripts take one every minute into their OUT folder, so a call cut off by its time limit still brings back
every run that finished; ``sv-bench report --tracking-uri sqlite:///store.db`` (gunzipped) reports them, the tasks
with no run counted as missing. SQLite's backup API copies a consistent state beside a writer; the file appears
under its name only when whole (written beside it, then renamed).
"""

from __future__ import annotations

import argparse
import gzip
import os
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path


def snapshot(db: Path, out: Path) -> int:
    """Copy the SQLite file ``db`` into the gzip file ``out`` (replaced whole); returns its size in bytes."""
    if not db.is_file():
        raise FileNotFoundError(f"{db}: no such store file")
    out.parent.mkdir(parents=True, exist_ok=True)
    packed = out.with_name(f".{out.name}.part")  # beside out, for the rename; the copy itself in the system temp
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "store.db"
        src = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            dst = sqlite3.connect(copy)
            with dst:
                src.backup(dst)
            dst.close()
        finally:
            src.close()
        try:
            with open(copy, "rb") as f, gzip.open(packed, "wb", compresslevel=6) as g:
                shutil.copyfileobj(f, g)
            os.replace(packed, out)
        finally:
            packed.unlink(missing_ok=True)
    return out.stat().st_size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("db", type=Path, help="the store's SQLite file (only read)")
    ap.add_argument("out", type=Path, help="gzip file to write (replaced whole)")
    args = ap.parse_args(argv)
    try:
        size = snapshot(args.db, args.out)
    except (FileNotFoundError, sqlite3.Error) as exc:
        print(f"store_snapshot: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {size / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
