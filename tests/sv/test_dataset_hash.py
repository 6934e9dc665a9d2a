"""The content hash names the values, not the Parquet bytes (hash_version 2); version-1 datasets keep theirs."""

import json
from pathlib import Path

import numpy as np
import pytest

from sv.datasets import load, verify, write_dataset
from sv.datasets.store import HASH_VERSION, content_hash, sha256_file
from sv.errors import DatasetError

ROOT = Path(__file__).resolve().parents[2]


def _splits(n=40, bump=0.0):
    rng = np.random.default_rng(3)
    out = {}
    for split, rows in (("train", n), ("eval", n // 4)):
        sv = rng.uniform(1, 2, rows)
        sv[0] += bump
        out[split] = (rng.uniform(-1, 1, (rows, 14)), {"kuka": sv})
    return out


INFO = {"synthetic": True, "config": {"seed": 0}}


@pytest.mark.parametrize("options", [{"compression": "zstd"}, {"compression": "none", "row_group_size": 7},
                                     {"use_dictionary": False, "data_page_size": 256}])
def test_same_values_written_another_way_have_the_same_hash(tmp_path, options):
    a = write_dataset(tmp_path / "a", _splits(), INFO)
    b = write_dataset(tmp_path / "b", _splits(), INFO, parquet_options=options)
    assert a["hash_version"] == b["hash_version"] == HASH_VERSION
    assert a["files"]["train.parquet"]["sha256"] != b["files"]["train.parquet"]["sha256"]  # other bytes ...
    assert a["content_hash"] == b["content_hash"]  # ... same data
    assert load(tmp_path / "a").content_hash == load(tmp_path / "b").content_hash == a["content_hash"]


def test_other_values_have_another_hash(tmp_path):
    a = write_dataset(tmp_path / "a", _splits(), INFO)
    b = write_dataset(tmp_path / "b", _splits(bump=1e-12), INFO)
    assert a["content_hash"] != b["content_hash"]


def test_a_file_rewritten_by_another_writer_keeps_the_hash(tmp_path):
    # As if another pyarrow version rewrote train.parquet: new bytes, new sha256 (integrity), same content hash.
    import pyarrow.parquet as pq

    meta = write_dataset(tmp_path / "a", _splits(), INFO)
    path = tmp_path / "a" / "train.parquet"
    pq.write_table(pq.read_table(path), path, compression="gzip", row_group_size=5)
    with pytest.raises(DatasetError, match=r"train\.parquet: sha256 mismatch"):
        verify(tmp_path / "a")  # the byte checksum still guards the file
    meta["files"]["train.parquet"]["sha256"] = sha256_file(path)
    (tmp_path / "a" / "meta.json").write_text(json.dumps(meta))
    assert load(tmp_path / "a").content_hash == meta["content_hash"]


def test_values_that_differ_from_the_recorded_ones_are_refused(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = write_dataset(tmp_path / "a", _splits(), INFO)
    path = tmp_path / "a" / "eval.parquet"
    table = pq.read_table(path)
    sv = table.column("sv_kuka").to_numpy().copy()
    sv[1] += 0.5
    pq.write_table(table.set_column(table.schema.get_field_index("sv_kuka"), "sv_kuka", pa.array(sv)), path)
    meta["files"]["eval.parquet"]["sha256"] = sha256_file(path)  # a writer that updated only the checksum
    (tmp_path / "a" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"eval\.parquet: values differ from those recorded \(values_sha256\)"):
        load(tmp_path / "a")


def test_version_2_metadata_without_values_hashes_is_refused(tmp_path):
    meta = write_dataset(tmp_path / "a", _splits(), INFO)
    meta.pop("content_hash")
    del meta["files"]["eval.parquet"]["values_sha256"]
    meta["content_hash"] = content_hash(meta)
    (tmp_path / "a" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"meta\.json: a file has no values_sha256"):
        verify(tmp_path / "a")


def test_committed_version_1_dataset_keeps_its_hash_and_loads():
    folder = ROOT / "data" / "paper"
    recorded = json.loads((folder / "meta.json").read_text())
    assert "hash_version" not in recorded  # version 1: hashed with the byte checksums
    meta = dict(recorded)
    stored = meta.pop("content_hash")
    assert content_hash(meta) == stored
    files = {k: {**v, "sha256": "0" * 64} for k, v in meta["files"].items()}
    assert content_hash({**meta, "files": files}) != stored  # its bytes are part of its (version 1) hash
    ds = load(folder)
    assert ds.content_hash == stored and len(ds.train) == 100_000
