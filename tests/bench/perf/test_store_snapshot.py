"""The store snapshot the GPU scripts take while a grid runs: a whole, readable copy, or a one-line error."""

import gzip
import sqlite3

from sv_bench.perf.store_snapshot import main, snapshot


def _rows(path):
    con = sqlite3.connect(path)
    try:
        return con.execute("select k, v from t order by k").fetchall()
    finally:
        con.close()


def test_snapshot_is_the_store_as_committed_beside_an_open_writer(tmp_path):
    db = tmp_path / "mlflow.db"
    writer = sqlite3.connect(db)
    writer.execute("create table t (k integer primary key, v text)")
    writer.executemany("insert into t values (?, ?)", [(i, f"run{i}") for i in range(100)])
    writer.commit()
    writer.execute("insert into t values (100, 'uncommitted')")  # an open transaction is not in the copy
    out = tmp_path / "out" / "store.db.gz"
    assert snapshot(db, out) == out.stat().st_size
    writer.rollback()
    writer.close()
    copy = tmp_path / "copy.db"
    copy.write_bytes(gzip.decompress(out.read_bytes()))
    assert _rows(copy) == [(i, f"run{i}") for i in range(100)]
    assert [p.name for p in out.parent.iterdir()] == ["store.db.gz"]  # no temporary left beside it


def test_missing_store_is_a_one_line_error_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "store.db.gz"
    assert main([str(tmp_path / "absent.db"), str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "absent.db" in err and "\n" not in err
    assert not out.exists()
