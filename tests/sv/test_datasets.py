"""Dataset generation through the CLI: layout, metadata, resume, cache, integrity, bad input."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from sv_bench.cli import main
from sv.datasets import load
from sv.datasets.generate import DataConfig, generate
from sv.errors import DatasetError
from tests.conftest import write_urdf

SMALL = dict(robots=("kuka", "wam"), n_train=12, n_eval=5, h=0.05)


def _gen(tmp_path, **kw):
    cfg = DataConfig(**{**SMALL, **kw})
    return generate(cfg, robots_dir="builtin", data_dir=tmp_path / "data", device="cpu", progress=False)


def test_dataset_layout_and_metadata(tmp_path):
    folder = _gen(tmp_path)
    df = pd.read_parquet(folder / "train.parquet")  # plain pandas
    assert list(df.columns) == [f"c1_{j}" for j in range(7)] + [f"c2_{j}" for j in range(7)] + ["sv_kuka", "sv_wam"]
    assert len(df) == 12 and (df[["sv_kuka", "sv_wam"]] > 0).all().all()
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["config"]["h"] == 0.05 and meta["config"]["seed"] == 0
    assert meta["approximate_robots"] == ["kuka", "wam"]
    assert meta["robot_info"]["kuka"]["sources"]["kuka.urdf"]
    assert meta["units"]["sv"] == "litre" and "step_rule" in meta and meta["code_version"]
    ds = load(folder)
    assert ds.inputs("eval").shape == (5, 14) and ds.content_hash == meta["content_hash"]
    # Same pairs for every robot: seeded pairs in Table I (narrowed by < 1e-3 rad where the
    # WAM's limits are rounded tighter than the paper's printed degrees).
    from sv.robots.limits import TABLE_I
    from sv.trajectories import sample_pairs

    ranges = np.array(meta["sampling_ranges_rad"])
    assert np.abs(ranges - TABLE_I).max() < 1e-3
    np.testing.assert_allclose(ds.inputs("train"), sample_pairs(12, ranges, 0).astype(np.float32))


def test_same_config_is_cached_and_subset_consistent(tmp_path):
    a = _gen(tmp_path)
    stamp = (a / "train.parquet").stat().st_mtime_ns
    assert _gen(tmp_path) == a and (a / "train.parquet").stat().st_mtime_ns == stamp
    b = _gen(tmp_path, n_train=6)
    assert b != a
    # The first 6 pairs of the 12-pair dataset are the 6-pair dataset, labels included.
    np.testing.assert_allclose(load(b).labels("train", "kuka"), load(a).labels("train", "kuka", 6))


def test_regenerated_data_gets_the_same_hash(tmp_path):
    # Wall time and device are provenance: recorded, but neither in the Parquet bytes nor in the hash.
    a = _gen(tmp_path / "a")
    b = _gen(tmp_path / "b")
    ma, mb = (json.loads((f / "meta.json").read_text()) for f in (a, b))
    assert ma["provenance"]["device"] == "cpu" and ma["provenance"]["generation_seconds"] >= 0
    assert ma["content_hash"] == mb["content_hash"]
    assert (a / "train.parquet").read_bytes() == (b / "train.parquet").read_bytes()
    # ... while the provenance itself is free to differ, and any other change still shows.
    from sv.datasets.store import content_hash

    assert content_hash({**ma, "provenance": {"device": "cuda:0"}}) == content_hash(ma)
    assert content_hash({**ma, "code_version": "other"}) != content_hash(ma)


def test_resume_keeps_finished_parts(tmp_path, monkeypatch):
    import sv.datasets.generate as gen

    calls = []
    real = gen.SweptVolumeEngine.volumes

    def crash_on_second(self, pairs, progress=None):
        calls.append(self.robot.name)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as if killed mid-run
        return real(self, pairs, progress)

    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", crash_on_second)
    with pytest.raises(KeyboardInterrupt):
        _gen(tmp_path)
    folders = list((tmp_path / "data").iterdir())
    assert len(folders) == 1 and not (folders[0] / "meta.json").exists()  # nothing looks complete
    assert len(list((folders[0] / ".parts").rglob("*.npy"))) == 1
    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", real)
    done = []
    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", lambda self, p, progress=None: done.append(1) or real(self, p, progress))
    folder = _gen(tmp_path)
    assert len(done) == 3  # 4 parts in all, 1 kept from the killed run
    assert not (folder / ".parts").exists()
    fresh = generate(DataConfig(**SMALL), robots_dir="builtin", data_dir=tmp_path / "fresh", device="cpu", progress=False)
    pd.testing.assert_frame_equal(load(folder).train, load(fresh).train)


@pytest.mark.parametrize("target", ["train.parquet", "eval.parquet", "meta.json"])
def test_any_changed_byte_is_detected(tmp_path, target):
    folder = _gen(tmp_path)
    path = folder / target
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=target.replace(".", r"\.")):
        load(folder)


def test_truncated_and_missing_files_are_detected(tmp_path):
    folder = _gen(tmp_path)
    (folder / "eval.parquet").write_bytes((folder / "eval.parquet").read_bytes()[:100])
    with pytest.raises(DatasetError, match="eval.parquet: sha256 mismatch"):
        load(folder)
    (folder / "meta.json").unlink()
    with pytest.raises(DatasetError, match="meta.json: missing"):
        load(folder)


def _cli(capsys, *args):
    code = main(list(args))
    return code, capsys.readouterr()


@pytest.mark.parametrize(
    "args, match",
    [
        (["--robots", "kuka,r2d2"], "unknown robot 'r2d2'"),
        (["--h", "0"], "voxel size h must be a positive"),
        (["--h", "-0.1"], "voxel size h must be a positive"),
        (["--train", "0"], "--train must be a positive integer"),
        (["--robots", "kuka,kuka"], "duplicate robot"),
        (["--robots-dir", "/nonexistent/robots"], "robots folder /nonexistent/robots does not exist"),
    ],
)
def test_data_cli_bad_input_is_one_line(tmp_path, capsys, args, match):
    code, out = _cli(capsys, "data", "--data-dir", str(tmp_path / "d"), "--quiet", *args)
    assert code == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sv-bench: error:") and __import__("re").search(match, lines[0])
    assert not (tmp_path / "d").exists()  # nothing half-written


def test_data_cli_user_urdf_and_strict_ranges(tmp_path, capsys):
    arm = write_urdf(tmp_path / "arm.urdf", [{"geometry": '<box size="0.05 0.05 0.2"/>', "xyz": "0 0 0.1"}] * 7)
    code, out = _cli(capsys, "data", "--robots", f"{arm}:base:l7", "--train", "3", "--eval", "2", "--h", "0.05",
                     "--data-dir", str(tmp_path / "d"), "--device", "cpu", "--quiet")
    assert code == 0, out.err
    assert list(load(out.out.strip()).robots) == ["arm"]
    tight = write_urdf(tmp_path / "tight.urdf", [{"geometry": '<box size="0.1 0.1 0.1"/>', "lower": -1, "upper": 1}] * 7)
    code, out = _cli(capsys, "data", "--robots", f"{tight}:base:l7", "--ranges", "strict", "--data-dir", str(tmp_path / "e"))
    assert code == 2 and "Table I" in out.err and not (tmp_path / "e").exists()
    code, out = _cli(capsys, "data", "--robots", f"{arm}:base:l6", "--data-dir", str(tmp_path / "e"))
    assert code == 2 and "has 6 revolute joints" in out.err


def test_console_script_runs_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sv_bench.cli", "data", "--h", "-1", "--data-dir", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_common_ranges_narrow_to_the_cad_wam(cad_dir):
    from sv.datasets.generate import plan

    p = plan(DataConfig(robots=("kuka", "wam"), n_train=1, n_eval=1), robots_dir=cad_dir)
    assert any(n.startswith("J1 min -114.600 -> -113.732") for n in p.range_notes)
    assert np.rad2deg(p.ranges[4, 1]) == pytest.approx(71.62, abs=0.01)
    from sv.errors import RobotError

    with pytest.raises(RobotError, match="Table I"):
        plan(DataConfig(robots=("kuka", "wam"), n_train=1, n_eval=1, ranges="strict"), robots_dir=cad_dir)


def test_committed_dataset_is_found_by_its_key(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = DataConfig(**SMALL)
    shipped = generate(cfg, robots_dir="builtin", out=tmp_path / "data" / "shipped", device="cpu", progress=False)
    import sv.datasets.generate as gen

    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes", lambda *a, **k: pytest.fail("recomputed"))
    assert generate(cfg, robots_dir="builtin", device="cpu", progress=False).resolve() == shipped.resolve()


def test_reuse_computes_only_the_missing_robots_and_gives_the_same_dataset(tmp_path, monkeypatch, capsys):
    # Adding an arm to a finished dataset (e.g. data/paper): the shared robots' labels are taken as they are,
    # only the new arm is swept, and the result is the dataset a full generation makes (the same content hash).
    import sv.datasets.generate as gen

    old = _gen(tmp_path / "old")  # kuka, wam
    full = _gen(tmp_path / "full", robots=("kuka", "wam", "sawyer"))
    swept = []
    real = gen.SweptVolumeEngine.volumes
    monkeypatch.setattr(gen.SweptVolumeEngine, "volumes",
                        lambda self, p, **kw: swept.append(self.robot.name) or real(self, p, **kw))
    cfg = DataConfig(**{**SMALL, "robots": ("kuka", "wam", "sawyer")})
    new = generate(cfg, robots_dir="builtin", out=tmp_path / "new", device="cpu", progress=False, reuse=[old])
    assert set(swept) == {"sawyer"}  # the two reused robots are never swept
    a, b = (json.loads((f / "meta.json").read_text()) for f in (new, full))
    assert a["content_hash"] == b["content_hash"] and a["key"] == b["key"]
    assert a["provenance"]["reused"] == {load(old).content_hash: ["kuka", "wam"]}
    pd.testing.assert_frame_equal(load(new).train, load(full).train)
    assert "reusing the labels of kuka, wam" in capsys.readouterr().err
    # A longer source serves a shorter dataset's first pairs (pair i is the same whatever the size).
    swept.clear()
    short = generate(DataConfig(**{**SMALL, "n_train": 6}), robots_dir="builtin", out=tmp_path / "short",
                     device="cpu", progress=False, reuse=[new])
    assert swept == [] and np.array_equal(load(short).labels("train", "wam"), load(full).labels("train", "wam", 6))


@pytest.mark.parametrize("change, match", [
    ({"h": 0.06}, "h is 0.05 there, 0.06 here"),
    ({"seed": 1}, "its train pairs differ"),
    ({"robots": ("sawyer",)}, "holds none of the robots still to compute"),
])
def test_reuse_refuses_another_dataset_in_one_line(tmp_path, capsys, change, match):
    old = _gen(tmp_path / "old")
    capsys.readouterr()  # its warnings
    args = {**SMALL, **change}
    code, out = _cli(capsys, "data", "--robots", ",".join(args["robots"]), "--train", str(args["n_train"]),
                     "--eval", str(args["n_eval"]), "--h", str(args["h"]), "--seed", str(args.get("seed", 0)),
                     "--robots-dir", "builtin", "--device", "cpu", "--quiet", "--reuse", str(old),
                     "--out", str(tmp_path / "new"))
    assert code == 2
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sv-bench: error: --reuse {old}:") and match in lines[0], lines
    assert not (tmp_path / "new").exists()  # refused before any work


def test_reuse_refuses_a_robot_made_from_other_files(tmp_path):
    arm = write_urdf(tmp_path / "arm.urdf", [{"geometry": '<box size="0.05 0.05 0.2"/>', "xyz": "0 0 0.1"}] * 7)
    spec = f"{arm}:base:l7"
    cfg = DataConfig(robots=(spec,), n_train=3, n_eval=2, h=0.05)
    old = generate(cfg, out=tmp_path / "old", device="cpu", progress=False)
    write_urdf(arm, [{"geometry": '<box size="0.06 0.05 0.2"/>', "xyz": "0 0 0.1"}] * 7)  # the arm's file changed
    with pytest.raises(DatasetError, match="robot 'arm' there differs in its sources"):
        generate(cfg, out=tmp_path / "new", device="cpu", progress=False, reuse=[old])
