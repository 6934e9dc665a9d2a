"""Every refusal is one line naming the problem, a non-zero exit, and nothing half-written.

Each case drives the real CLI (``sv.cli.main``) and checks: exit code 2, exactly one stderr line
starting ``sv-bench: error:`` that matches the expected reason, no traceback, and no output left
behind (no dataset folder, no MLflow run).
"""

import errno
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from sv_bench.cli import main
from sv.datasets.store import write_dataset
from sv.datasets.synthetic import make_synthetic
from tests.conftest import refused, write_urdf

BOX = '<box size="0.1 0.1 0.1"/>'


def _data(tmp_path, robots, *extra):
    out = tmp_path / "d"
    return ["data", "--robots", robots, "--train", 3, "--eval", 2, "--h", 0.05, "--data-dir", out,
            "--device", "cpu", "--quiet", *extra], [out]


def _arm(tmp_path, name="arm.urdf", n=7, **link):
    spec = {"geometry": BOX, **link}
    return write_urdf(tmp_path / name, [spec] * n)


# ------------------------------------------------------------------ robots and data generation
def test_urdf_not_xml(tmp_path, capsys):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    argv, absent = _data(tmp_path, f"{bad}:a:b")
    refused(capsys, argv, r"bad\.urdf: not valid XML", absent)


def test_missing_urdf(tmp_path, capsys):
    argv, absent = _data(tmp_path, f"{tmp_path}/nope.urdf:base:l7")
    refused(capsys, argv, r"URDF file .*nope\.urdf does not exist", absent)


def test_missing_mesh(tmp_path, capsys):
    arm = _arm(tmp_path, geometry='<mesh filename="meshes/gone.stl"/>')
    argv, absent = _data(tmp_path, f"{arm}:base:l7")
    refused(capsys, argv, r"mesh file .*gone\.stl does not exist", absent)


def test_unreadable_mesh(tmp_path, capsys):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "junk.stl").write_bytes(b"\x00\x01not a mesh" * 3)
    arm = _arm(tmp_path, geometry='<mesh filename="meshes/junk.stl"/>')
    argv, absent = _data(tmp_path, f"{arm}:base:l7")
    refused(capsys, argv, r"mesh file .*junk\.stl: (unreadable|contains no triangles)", absent)


def test_chain_not_found(tmp_path, capsys):
    arm = _arm(tmp_path)
    argv, absent = _data(tmp_path, f"{arm}:base:hand")
    refused(capsys, argv, r"tip link 'hand' not found", absent)


def test_chain_of_six_joints(tmp_path, capsys):
    arm = _arm(tmp_path, n=6)
    argv, absent = _data(tmp_path, f"{arm}:base:l6")
    refused(capsys, argv, r"has 6 revolute joints \(j1, j2, j3, j4, j5, j6\); the paper's grid needs 7", absent)


def test_prismatic_joint_in_chain(tmp_path, capsys):
    arm = _arm(tmp_path, type="prismatic")
    argv, absent = _data(tmp_path, f"{arm}:base:l7")
    refused(capsys, argv, r"joint 'j1' in chain base->l7 is prismatic", absent)


def test_inverted_limits(tmp_path, capsys):
    arm = _arm(tmp_path, lower=1.0, upper=-1.0)
    argv, absent = _data(tmp_path, f"{arm}:base:l7")
    refused(capsys, argv, r"joint 'j1' has inverted limits", absent)


def test_nan_limits(tmp_path, capsys):
    arm = _arm(tmp_path, upper="nan")
    argv, absent = _data(tmp_path, f"{arm}:base:l7")
    refused(capsys, argv, r"joint 'j1' has non-finite limits", absent)


def test_table_i_outside_urdf_limits(tmp_path, capsys):
    arm = _arm(tmp_path, lower=-0.5, upper=0.5)
    argv, absent = _data(tmp_path, f"{arm}:base:l7", "--ranges", "strict")
    refused(capsys, argv, r"joint j1 limits \[-0\.5000, 0\.5000\] rad do not contain the sampling range J0", absent)


def test_unknown_robot(tmp_path, capsys):
    argv, absent = _data(tmp_path, "kuka,optimus")
    refused(capsys, argv, r"unknown robot 'optimus'", absent)


@pytest.mark.parametrize("h", ["0", "-0.02", "nan"])
def test_voxel_size_not_positive(tmp_path, capsys, h):
    argv, absent = _data(tmp_path, "kuka", "--h", h)
    refused(capsys, argv, r"voxel size h must be a positive number of metres", absent)


def test_unknown_device(tmp_path, capsys):
    argv, absent = _data(tmp_path, "kuka", "--device", "tpu")
    refused(capsys, argv, r"--device must be cpu, cuda or cuda:N, got 'tpu'", absent)


def test_out_of_disk_leaves_no_dataset(tmp_path, capsys, monkeypatch):
    import sv.datasets.generate as gen

    def full(path, values):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(gen, "_save_part", full)
    argv, _ = _data(tmp_path, "kuka")
    refused(capsys, argv, r"No space left on device")
    assert not list((tmp_path / "d").rglob("meta.json"))


# ------------------------------------------------------------------ datasets
def _write(tmp_path, name, n=20, labels=None, robots=("kuka", "wam")):
    rng = np.random.default_rng(0)
    pairs = rng.uniform(-1, 1, size=(n, 14))
    lab = labels or {r: rng.uniform(10, 100, size=n) for r in robots}
    splits = {"train": (pairs, lab), "eval": (pairs[: max(n // 2, 0)], {r: v[: max(n // 2, 0)] for r, v in lab.items()})}
    return write_dataset(tmp_path / name, splits, {"synthetic": True}) and tmp_path / name


def _train(tmp_path, dataset, *extra):
    uri = f"sqlite:///{tmp_path}/runs.db"
    return ["train", "baseline", "--robot", "kuka", "--dataset", dataset, "--epochs", 1, "--device", "cpu",
            "--tracking-uri", uri, *extra], [tmp_path / "runs.db"]


def test_nan_in_dataset(tmp_path, capsys):
    labels = {"kuka": np.array([10.0, np.nan] + [20.0] * 18), "wam": np.full(20, 30.0)}
    folder = _write(tmp_path, "nan", labels=labels)
    argv, absent = _train(tmp_path, folder)
    refused(capsys, argv, r"train\.parquet: non-finite value in column sv_kuka at row 1", absent)


def test_empty_dataset(tmp_path, capsys):
    folder = _write(tmp_path, "empty", n=0)
    argv, absent = _train(tmp_path, folder)
    refused(capsys, argv, r"train\.parquet: empty dataset \(0 rows\)", absent)


def test_wrong_columns(tmp_path, capsys):
    from sv.datasets.store import content_hash

    folder = _write(tmp_path, "cols", robots=("kuka",))
    meta = json.loads((folder / "meta.json").read_text())
    meta.pop("content_hash")
    meta["robots"] = ["kuka", "wam"]  # a writer that claims a column it did not write
    meta["content_hash"] = content_hash(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    argv, absent = _train(tmp_path, folder)
    refused(capsys, argv, r"train\.parquet: missing columns sv_wam", absent)


def test_tampered_dataset(tmp_path, capsys):
    folder = _write(tmp_path, "tamper")
    data = bytearray((folder / "eval.parquet").read_bytes())
    data[-20] ^= 0xFF
    (folder / "eval.parquet").write_bytes(bytes(data))
    argv, absent = _train(tmp_path, folder)
    refused(capsys, argv, r"eval\.parquet: sha256 mismatch .*regenerate it with `sv-bench data`", absent)


def test_missing_dataset(tmp_path, capsys):
    argv, absent = _train(tmp_path, tmp_path / "nowhere")
    refused(capsys, argv, r"dataset folder .*nowhere does not exist", absent)


@pytest.fixture
def synth(tmp_path):
    make_synthetic(tmp_path / "syn", n_train=60, n_eval=20)
    return tmp_path / "syn"


def test_datasize_larger_than_dataset(tmp_path, capsys, synth):
    argv, absent = _train(tmp_path, synth, "--datasize", 61)
    refused(capsys, argv, r"datasize=61 is larger than the training split .* \(60 rows\)", absent)


def test_robot_not_in_dataset(tmp_path, capsys, synth):
    argv, absent = _train(tmp_path, synth)
    argv[argv.index("kuka")] = "atlas"
    refused(capsys, argv, r"robot 'atlas' is not in dataset", absent)


def test_hl_above_sl_and_target_among_sources(tmp_path, capsys, synth):
    uri = f"sqlite:///{tmp_path}/runs.db"
    assert main(["train", "mt", "--robots", "kuka,wam", "--sl", "1", "--dataset", str(synth), "--epochs", "1",
                 "--device", "cpu", "--tracking-uri", uri]) == 0
    run_id = re.search(r"run ([0-9a-f]{32})", capsys.readouterr().out).group(1)
    base = ["train", "transfer", "--source", run_id, "--dataset", synth, "--epochs", 1, "--device", "cpu",
            "--tracking-uri", uri]
    refused(capsys, base + ["--hl", 2, "--target", "baxter"], r"hl=2 > sl=1")
    refused(capsys, base + ["--hl", 1, "--target", "wam"], r"target='wam' is one of the source robots")
    from sv.tracking import Tracker

    assert len(Tracker(uri).find_runs({}, status=None)) == 1  # only the MT-Net: no half-made transfer runs


# ------------------------------------------------------------------ tracking and grids
def test_unreachable_tracking_server(tmp_path, capsys, synth):
    argv, _ = _train(tmp_path, synth)
    argv[argv.index("--tracking-uri") + 1] = "http://127.0.0.1:9"
    refused(capsys, argv, r"tracking server http://127\.0\.0\.1:9 is unreachable")


def test_tracking_uri_not_writable(tmp_path, capsys, synth):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    argv, _ = _train(tmp_path, synth)
    argv[argv.index("--tracking-uri") + 1] = f"sqlite:///{blocker}/mlflow.db"
    refused(capsys, argv, r"tracking URI .*: cannot create folder .*file \((File exists|Not a directory)\)")
    argv[argv.index("--tracking-uri") + 1] = f"sqlite:///{tmp_path}"
    refused(capsys, argv, r"is a folder, not a database file")


def test_unknown_grid(tmp_path, capsys):
    refused(capsys, ["run", "--grid", "everything", "--tracking-uri", f"sqlite:///{tmp_path}/g.db"],
             r"unknown grid 'everything'; known: full, smoke, tiny", [tmp_path / "g.db"])


def test_user_errors_print_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sv_bench.cli", "train", "baseline", "--robot", "kuka",
                           "--dataset", str(tmp_path / "none")], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("sv-bench: error: dataset folder")
