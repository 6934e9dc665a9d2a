"""CLI hardening by class: every option's type and range, every path's writability, every URI scheme.

Each refusal is checked up front, before any work: exit status 2, ONE stderr line
``sv-bench: error: <why>`` (no usage block, no traceback) and nothing written (no new file
under the test's folders or the current folder, no new MLflow store, no new run).

* ``test_every_option_is_refused_in_one_line``: table-driven over ``OPTIONS``, which must
  cover every option that takes a value of every subcommand of ``build_parser()``
  (``test_the_table_covers_every_option``): a wrong type, an out-of-range value and, for
  a path that is written, one through a file and one in a read-only folder. Every other
  argument is valid and minimal, so an option checked too late would start real work.
* One test per reported case below it (tracking URIs, Optuna storages, read-only artifact
  folders, output folders, missing seeds, read-only stores, transfers from a wrong source,
  Ctrl-C, --version and help texts, task_key tags, the progress bar).
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from sv_bench.cli import build_parser, main

from sv.datasets.synthetic import make_synthetic
from sv.tracking import Tracker
from tests.conftest import refused

ROOT = Path(__file__).resolve().parents[2]
UNTUNED = ROOT / "reports" / "tuned_vs_untuned" / "grid" / "untuned"
TUNED = ROOT / "reports" / "tuned_vs_untuned" / "grid" / "tuned"
NO_CUDA = not torch.cuda.is_available()


# ------------------------------------------------------------------ helpers
def _snapshot(*roots: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``roots`` with its size and mtime: what "nothing written" is checked against."""
    out = {}
    for root in roots:
        for path in Path(root).rglob("*"):
            if path.is_file():
                st = path.stat()
                out[str(path)] = (st.st_size, st.st_mtime_ns)
            elif path.is_dir() and not any(path.iterdir()):
                out[str(path)] = (-1, 0)  # an empty folder counts as written too
    return out


def _chattr(flag: str, path: Path) -> bool:
    if shutil.which("chattr") is None:
        return False
    return subprocess.run(["chattr", flag, str(path)], capture_output=True, check=False).returncode == 0


class ReadOnly:
    """Makes paths read-only for this test: mode bits, and ``chattr +i`` where root ignores them."""

    def __init__(self):
        self.paths: list[Path] = []

    def __call__(self, path: Path) -> Path:
        path = Path(path)
        path.chmod(0o555 if path.is_dir() else 0o444)
        self.paths.append(path)
        if os.access(path, os.W_OK) and not (_chattr("+i", path) and not os.access(path, os.W_OK)):
            pytest.skip("cannot make a read-only folder here (root without chattr)")
        return path

    def undo(self) -> None:
        for path in reversed(self.paths):
            _chattr("-i", path)
            path.chmod(0o755 if path.is_dir() else 0o644)


@pytest.fixture
def read_only():
    ro = ReadOnly()
    yield ro
    ro.undo()


# ------------------------------------------------------------------ shared, read-only inputs
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A synthetic dataset, a store holding one MT-Net (kuka, wam; SL 1) and a file in the way."""
    root = tmp_path_factory.mktemp("hardening")
    make_synthetic(root / "ds", n_train=60, n_eval=20)
    store = f"sqlite:///{root}/store/mlflow.db"
    assert main(["train", "mt", "--robots", "kuka,wam", "--sl", "1", "--dataset", str(root / "ds"), "--epochs", "1",
                 "--device", "cpu", "--quiet", "--tracking-uri", store]) == 0
    mt = Tracker(store).find_runs({}, status=None)[0].run_id
    (root / "afile").write_text("a file, not a folder")
    paper, modern = _protocol_reports(root)
    return {"root": root, "ds": str(root / "ds"), "store": store, "mt": mt, "afile": str(root / "afile"),
            "paper": paper, "modern": modern}


def _protocol_reports(root: Path) -> tuple[str, str]:
    """A paper- and a modern-protocol report of one grid for compare-protocols: the committed untuned smoke report,
    and a copy of it whose spec.json says smoke-modern (its numbers do not matter: every case is refused)."""
    import json

    from sv.datasets.store import validation_size

    paper, modern = root / "reports" / "paper", root / "reports" / "modern"
    shutil.copytree(UNTUNED, paper)
    modern.mkdir()
    shutil.copy(UNTUNED / "raw_runs.csv", modern / "raw_runs.csv")
    spec = json.loads((UNTUNED / "spec.json").read_text())
    n_train = spec["data"]["n_train"]
    spec.update(grid=spec["grid"] + "-modern", protocol="modern", full_size=n_train - validation_size(n_train))
    (modern / "spec.json").write_text(json.dumps(spec))
    return str(paper), str(modern)


# ------------------------------------------------------------------ the table
U_NEW = "sqlite:///{tmp}/new.db"  # a store that must not be created by a refused command
TUNE_BASE = ["tune", "--kind", "baseline", "--robot", "kuka", "--datasize", "10", "--trials", "1",
             "--storage", "sqlite:///{tmp}/tune.db", "--dataset", "{ds}", "--epochs", "1", "--device", "cpu",
             "--tracking-uri", U_NEW]
TRAIN_COMMON = ["--dataset", "{ds}", "--epochs", "1", "--device", "cpu", "--quiet", "--tracking-uri", U_NEW]
BASE = {
    ("data",): ["data", "--robots", "kuka", "--train", "3", "--eval", "2", "--h", "0.05", "--seed", "0",
                "--device", "cpu", "--quiet", "--data-dir", "{tmp}/d"],
    ("train", "baseline"): ["train", "baseline", "--robot", "kuka", *TRAIN_COMMON],
    ("train", "mt"): ["train", "mt", "--robots", "kuka,wam", "--sl", "1", *TRAIN_COMMON],
    ("train", "transfer"): ["train", "transfer", "--source", "{mt}", "--hl", "1", "--target", "baxter",
                            *TRAIN_COMMON[:-1], "{store}"],
    ("tasks",): ["tasks", "--grid", "tiny", "--tracking-uri", U_NEW],
    ("run",): ["run", "--grid", "tiny", "--quiet", "--tracking-uri", U_NEW, "--data-dir", "{tmp}/data"],
    ("report",): ["report", "--grid", "tiny", "--tracking-uri", U_NEW, "--out", "{tmp}/rep"],
    ("analyze",): ["analyze", "--grid", "tiny", "--tracking-uri", U_NEW, "--out", "{tmp}/ana"],
    ("tune",): TUNE_BASE,
    ("compare-tuned",): ["compare-tuned", str(UNTUNED), str(TUNED), "--out", "{tmp}/cmp"],
    ("compare-protocols",): ["compare-protocols", "{paper}", "{modern}", "--out", "{tmp}/cmp"],
    ("predict",): ["predict", "--model", "runs:/{mt}/model", "--pairs", "{ds}/eval.parquet", "--tracking-uri", "{store}",
                   "--device", "cpu", "--out", "{tmp}/pred.csv"],
    ("grids",): ["grids", "--show", "tiny", "--out", "{tmp}/g.toml"],
    ("planner",): ["planner", "--data", "{ds}", "--model", "kuka=runs:/{mt}/model", "--tracking-uri", "{store}",
                   "--robots-dir", "builtin", "--out", "{tmp}/pl", "--quiet"],
    ("sv",): ["sv", "--robot", "kuka", "--pairs", "{ds}/eval.parquet", "--h", "0.2", "--device", "cpu",
              "--robots-dir", "builtin", "--quiet", "--out", "{tmp}/sv.csv"],
}
INT = r"must be an integer, got 'x'"
POS = r"must be >= 1, got 0"
EMPTY = r"must not be empty"
URI_CASES = [  # any --tracking-uri: a plain path, file:, an unknown scheme
    ("type", "./mlruns", r"tracking URI './mlruns' is not supported \(a plain path"),
    ("type", "file:./mlruns", r"tracking URI 'file:./mlruns' is not supported \(file: stores"),
    ("range", "foo://x", r"tracking URI 'foo://x' is not supported \(unknown scheme 'foo'\)"),
    ("range", "sqlite://rel.db", r"a SQLite URI is sqlite:/// followed by"),
    ("type", "", EMPTY),
]
WRITER_URI = URI_CASES + [  # ... and, where runs are written, a store that cannot be
    ("path", "sqlite:///{afile}/m.db", r"tracking URI .*: cannot create folder .*afile \(File exists\)"),
    ("path", "sqlite:///{ro}/sub/m.db", r"tracking URI .*: cannot create folder .*sub \(.*\): .* is not writable"),
    ("path", "sqlite:///{tmp}", r"is a folder, not a database file"),
]
READER_URI = URI_CASES + [("range", "sqlite:///{tmp}/none.db", r"no MLflow store at .*none\.db"),
                          ("path", "sqlite:///{tmp}", r"is a folder, not a database file")]
DEVICE = [("type", "tpu", r"--device must be auto, cpu, cuda or cuda:N, got 'tpu'"),
          ("range", "cuda", r"(no CUDA device|CUDA)")]
TRAIN_OPTS = {
    "--dataset": [("type", "{afile}", r"dataset .*afile is a file, not a dataset folder"),
                  ("range", "{tmp}/nowhere", r"dataset folder .*nowhere does not exist"), ("type", "", EMPTY)],
    "--epochs": [("type", "x", "--epochs " + INT), ("range", "0", "--epochs " + POS)],
    "--seed": [("type", "x", "--seed " + INT), ("range", "-1", r"--seed must be >= 0, got -1")],
    "--lr": [("type", "x", r"--lr must be a number, got 'x'"), ("range", "0", r"--lr must be > 0 and finite"),
             ("range", "nan", r"--lr must be > 0 and finite"), ("range", "inf", r"--lr must be > 0 and finite")],
    "--batch-size": [("type", "x", "--batch-size " + INT), ("range", "0", "--batch-size " + POS)],
    "--protocol": [("type", "keras", r"--protocol: invalid choice: 'keras'")],
    "--device": DEVICE,
    "--tracking-uri": WRITER_URI,
    "--experiment": [("type", "", "--experiment " + EMPTY), ("type", "  ", "--experiment " + EMPTY)],
    "--datasize": [("type", "x", "--datasize " + INT), ("range", "0", "--datasize " + POS),
                   ("range", "61", r"datasize=61 is larger than the training split")],
    "--register": [("type", "", "--register " + EMPTY),
                   ("range", "nets/kuka", r"--register 'nets/kuka': a registered model name must .* no '/' or ':'")],
}
GRID_OPTS = {
    "--grid": [("type", "", "--grid " + EMPTY), ("range", "everything", r"unknown grid 'everything'"),
               ("range", "{tmp}/none.toml", r"none\.toml: no such grid file"),
               ("type", "{tmp}", r"unknown grid .*; or give a grid file FILE\.toml")],
    "--seeds": [("type", "x", "--seeds " + INT), ("range", "0", "--seeds " + POS),
                ("range", "-1", r"--seeds must be >= 1, got -1")],
    "--robots-dir": [("type", "{afile}", r"robots folder .*afile is a file"),
                     ("range", "{tmp}/nowhere", r"robots folder .*nowhere does not exist"), ("type", "", EMPTY)],
    "--data": [("type", "{afile}", r"--data .*afile: is a file"), ("range", "{tmp}/nowhere", r"--data .*nowhere"),
               ("type", "", EMPTY)],
    "--tracking-uri": READER_URI,
    "--experiment": [("type", "", "--experiment " + EMPTY)],
    "--tuned": [("type", "", "--tuned " + EMPTY), ("range", "nosuch", r"--tuned needs --tune-storage")],
    "--protocol": [("type", "keras", r"--protocol: invalid choice: 'keras'")],
    "--precision": [("type", "fp8", r"--precision: invalid choice: 'fp8'")],
    "--tune-storage": [("type", "", "--tune-storage " + EMPTY),
                       ("range", "sqlite:///{tmp}/t.db", r"--tune-storage .* needs --tuned"),
                       ("range", "foo://x", r"--tune-storage foo://x: not a database .*NoSuchModuleError", ["--tuned", "auto"]),
                       ("range", "sqlite:///{tmp}/none.db", r"--tune-storage .*none\.db: no such file", ["--tuned", "auto"])],
}
OUT = [("type", "", "--out " + EMPTY),
       ("path", "{afile}/sub", r"--out .*afile/sub: cannot create folder .*\(Not a directory\): .*afile is a file"),
       ("path", "{afile}", r"--out .*afile: cannot create folder .*\(File exists\)"),
       ("path", "{ro}/sub", r"--out .*sub: cannot create folder .*\((Permission denied|Read-only file system)\)")]
PAIRS = [("type", "", "--pairs " + EMPTY), ("type", "{afile}", r"--pairs .*afile: unknown file type"),
         ("range", "{tmp}/none.csv", r"--pairs .*none\.csv: no such file"),
         ("range", "{ds}/meta.json", r"--pairs .*meta\.json: unknown file type '\.json'")]
OUT_FILE = [("type", "", "--out " + EMPTY), ("type", "{tmp}/p.txt", r"--out .*p\.txt: unknown file type '\.txt'"),
            ("path", "{afile}/p.csv", r"--out .*afile/p\.csv: cannot create folder .*afile \(File exists\)"),
            ("path", "{ro}/p.csv", r"--out .*p\.csv: .* is not writable"),
            ("path", "{tmp}", r"--out .*: unknown file type")]
OPTIONS: dict[tuple[str, ...], dict[str, list]] = {
    ("data",): {  # its values are checked by sv/datasets (DataConfig, generate): the data side's hardening
        "--robots": [("type", ",", r"--robots must be a comma-separated list"),
                     ("range", "kuka,optimus", r"unknown robot 'optimus'")],
        "--train": [("type", "x", r"--train.*'x'"), ("range", "0", r"--train must be a positive integer")],
        "--eval": [("type", "x", r"--eval.*'x'"), ("range", "0", r"--eval must be a positive integer")],
        "--h": [("type", "x", r"--h.*'x'"), ("range", "0", r"voxel size h must be a positive number")],
        "--seed": [("type", "x", r"--seed.*'x'"), ("range", "-1", r"--seed")],
        "--geometry": [("type", "mesh", r"--geometry: invalid choice: 'mesh'")],
        "--estimator": [("type", "area", r"--estimator: invalid choice: 'area'")],
        "--step-fraction": [("type", "x", r"--step-fraction.*'x'"), ("range", "0", r"step_fraction must be in \(0, 1\], got 0")],
        "--link-division": [("type", "x", r"--link-division.*'x'"), ("range", "0", r"link_division must be a positive integer, got 0")],
        "--ranges": [("type", "loose", r"--ranges must be common, strict, urdf or a ranges file FILE\.toml, got 'loose'"),
                     ("range", "{tmp}/nowhere.toml", r"ranges file .*nowhere\.toml: no such file")],
        "--package-path": [("type", "", "--package-path " + EMPTY),
                           ("range", "{tmp}/nowhere", r"--package-path .*nowhere does not exist"),
                           ("type", "{afile}", r"--package-path .*afile is a file, not a folder")],
        "--device": [("type", "tpu", r"--device must be cpu, cuda or cuda:N, got 'tpu'")],
        "--robots-dir": [("type", "{afile}", r"robots folder .*afile is a file"),
                         ("range", "{tmp}/nowhere", r"robots folder .*nowhere does not exist")],
        "--data-dir": [("path", "{afile}/sub", r"afile"), ("path", "{ro}/sub", r"sub")],
        "--out": [("path", "{afile}/sub", r"afile"), ("path", "{ro}/sub", r"sub")],
        "--reuse": [("type", "", "--reuse " + EMPTY), ("range", "{tmp}/nowhere", r"--reuse .*nowhere: no such folder"),
                    ("range", "{afile}", r"--reuse .*afile: is a file, not a dataset folder")],
    },
    ("train", "baseline"): {**TRAIN_OPTS, "--robot": [("type", "", "--robot " + EMPTY),
                                                      ("range", "ur5", r"robot 'ur5' is not in dataset")]},
    ("train", "mt"): {**TRAIN_OPTS,
                      "--robots": [("type", ",", r"--robots must be a comma-separated list"),
                                   ("range", "kuka", r"at least 2 distinct robots"),
                                   ("range", "kuka,ur5", r"'ur5' is not in dataset")],
                      "--sl": [("type", "x", "--sl " + INT), ("range", "0", r"--sl must be in 1\.\.3, got 0"),
                               ("range", "4", r"--sl must be in 1\.\.3, got 4")]},
    ("train", "transfer"): {**TRAIN_OPTS,
                            "--tracking-uri": WRITER_URI + [("range", U_NEW, r"--source .*: no MLflow store at")],
                            "--source": [("type", "", "--source " + EMPTY),
                                         ("range", "deadbeef", r"no MLflow run with id 'deadbeef'")],
                            "--hl": [("type", "x", "--hl " + INT), ("range", "0", r"--hl must be in 1\.\.3, got 0"),
                                     ("range", "4", r"--hl must be in 1\.\.3"), ("range", "2", r"hl=2 > sl=1")],
                            "--target": [("type", "", "--target " + EMPTY),
                                         ("range", "kuka", r"target='kuka' is one of the source robots"),
                                         ("range", "ur5", r"'ur5' is not in dataset")]},
    ("tasks",): {**GRID_OPTS,  # a reader that needs no store: none yet lists every task as pending
                 "--tracking-uri": URI_CASES + [("path", "sqlite:///{tmp}", r"is a folder, not a database file")],
                 "--max-attempts": [("type", "x", "--max-attempts " + INT),
                                                 ("range", "0", "--max-attempts " + POS)]},
    ("run",): {**GRID_OPTS,
               "--tracking-uri": WRITER_URI,
               "--workers": [("type", "x", "--workers " + INT), ("range", "0", "--workers " + POS)],
               "--threads": [("type", "x", "--threads " + INT), ("range", "0", "--threads " + POS)],
               "--device": DEVICE,
               "--data-dir": [("type", "", "--data-dir " + EMPTY),
                              ("path", "{afile}/sub", r"--data-dir .*: cannot create folder .*\(Not a directory\)"),
                              ("path", "{ro}/sub", r"--data-dir .*sub: cannot create folder .* is not writable")],
               "--max-attempts": [("type", "x", "--max-attempts " + INT), ("range", "0", "--max-attempts " + POS)],
               "--executor": [("type", "slurm", r"--executor: invalid choice: 'slurm'")],
               "--address": [("type", "", "--address " + EMPTY),
                             ("range", "host:6379", r"--address is for --executor ray")],
               "--max-batch": [("type", "x", "--max-batch " + INT), ("range", "0", "--max-batch " + POS),
                               ("range", "4", r"--max-batch is for --executor batched")],
               "--cpu-workers": [("type", "x", "--cpu-workers " + INT),
                                 ("range", "-1", r"--cpu-workers must be >= 0, got -1"),
                                 ("range", "2", r"--cpu-workers is for --executor batched")],
               "--worker-kind": [("type", "fiber", r"--worker-kind: invalid choice: 'fiber'"),
                                 ("range", "thread", r"--worker-kind is for --executor batched")],
               "--compiled": [("type", "", "--compiled " + EMPTY),
                              ("range", "fwd", r"compiled parts must be among forward, optimiser, got 'fwd'",
                               ["--executor", "batched"]),
                              ("range", "optimiser", r"--compiled is for --executor batched")],
               "--reuse": [("type", "", "--reuse " + EMPTY),
                           ("range", "{tmp}/nowhere", r"--reuse .*nowhere: no such folder"),
                           ("range", "{afile}", r"--reuse .*afile: is a file, not a dataset folder")],
               "--kinds": [("type", "", "--kinds " + EMPTY),
                           ("range", "svm", r"--kinds: unknown task kind\(s\) svm"),
                           ("range", "transfer", r"--kinds transfer: transfer tasks need mt tasks; add them")],
               "--time-limit": [("type", "x", r"--time-limit must be a number"),
                                ("range", "0", r"--time-limit must be > 0 and finite"),
                                ("range", "-5", r"--time-limit must be > 0 and finite")]},
    ("report",): {**GRID_OPTS, "--out": OUT,
                  "--raw-from": [("type", "", "--raw-from " + EMPTY),
                                 ("path", "{tmp}/none.csv", r"--raw-from .*none\.csv: no such file")],
                  "--rebuild": [("type", "", "--rebuild " + EMPTY),
                                ("range", "{tmp}", r"--rebuild takes no --grid, --out, --tracking-uri")]},
    ("analyze",): {**GRID_OPTS, "--out": OUT,
                   "--increments": [("type", "x", "--increments " + INT), ("range", "0", "--increments " + POS)],
                   "--fixed": [("type", "top", r"--fixed: invalid choice: 'top'")],
                   "--sequence": [("type", "reverse", r"--sequence: invalid choice: 'reverse'")],
                   "--true-sv": [("type", "", "--true-sv " + EMPTY),
                                 ("range", "{afile}", r"--true-sv .*afile: not a \.npz of true SVs")],
                   "--device": DEVICE},
    ("tune",): {
        "--kind": [("type", "mt", r"--kind: invalid choice: 'mt'")],
        "--robot": [("type", "", "--robot " + EMPTY), ("range", "ur5", r"robot 'ur5' is not in dataset")],
        "--datasize": [("type", "x", "--datasize " + INT), ("range", "0", "--datasize " + POS),
                       ("range", "61", r"--datasize 61 overlaps the validation split .* pass --datasize <= 50")],
        "--trials": [("type", "x", "--trials " + INT), ("range", "0", "--trials " + POS)],
        "--storage": [("type", "", "--storage " + EMPTY),
                      ("range", "foo://x", r"--storage foo://x: not a database sv-bench can open \(NoSuchModuleError"),
                      ("range", "sqlite://rel.db", r"--storage sqlite://rel\.db: a SQLite URL is sqlite:///"),
                      ("path", "sqlite:///{afile}/t.db", r"--storage .*: cannot create folder .*afile \(File exists\)"),
                      ("path", "sqlite:///{ro}/sub/t.db", r"--storage .*: cannot create folder .* is not writable"),
                      ("path", "sqlite:///{tmp}", r"--storage .*: .* is a folder, not a database file")],
        "--study": [("type", "", "--study " + EMPTY)],
        "--dataset": TRAIN_OPTS["--dataset"],
        "--source": [("type", "", "--source " + EMPTY), ("range", "abc", r"a baseline study takes no --source")],
        "--source-tracking-uri": [("type", "", "--source-tracking-uri " + EMPTY),
                                  ("range", "{store}", r"--source-tracking-uri is for --kind transfer"),
                                  ("range", "sqlite:///{tmp}/none.db", r"no MLflow store at .*none\.db",
                                   ["--kind", "transfer", "--robot", "baxter", "--source", "{mt}", "--hl", "1"]),
                                  ("type", "./mlruns", r"tracking URI './mlruns' is not supported",
                                   ["--kind", "transfer", "--robot", "baxter", "--source", "{mt}", "--hl", "1"])],
        "--hl": [("type", "x", "--hl " + INT), ("range", "0", r"--hl must be in 1\.\.3, got 0"),
                 ("range", "1", r"a baseline study takes no --source or --hl")],
        "--epochs": [("type", "x", "--epochs " + INT), ("range", "0", "--epochs " + POS)],
        "--batch-size": [("type", "x", "--batch-size " + INT), ("range", "0", "--batch-size " + POS)],
        "--seed": [("type", "x", "--seed " + INT), ("range", "-1", r"--seed must be >= 0, got -1")],
        "--device": DEVICE,
        "--threads": [("type", "x", "--threads " + INT), ("range", "0", "--threads " + POS)],
        "--tracking-uri": WRITER_URI,
    },
    ("compare-tuned",): {
        "untuned": [("type", "", "untuned " + EMPTY), ("range", "{tmp}", r"not a report folder")],
        "tuned": [("type", "", "tuned " + EMPTY), ("range", str(UNTUNED), r"lists no tuned baselines")],
        "--out": OUT,
        "--datasize": [("type", "x", "--datasize " + INT), ("range", "0", "--datasize " + POS),
                       ("range", "7", r"--datasize 7: not a data size of the grid")],
    },
    ("predict",): {
        "--model": [("type", "", "--model " + EMPTY),
                    ("range", "runs:/deadbeef/model", r"--model runs:/deadbeef/model: cannot load it from .*deadbeef"),
                    ("range", "models:/nonet/1", r"--model models:/nonet/1: cannot load it"),
                    ("range", "{tmp}/nowhere", r"--model .*nowhere: no such model folder"),
                    ("range", "{ds}", r"not an sv-bench model \(no artifacts/net\.json")],
        "--pairs": PAIRS,
        "--robot": [("type", "", "--robot " + EMPTY),
                    ("range", "baxter", r"robot 'baxter' is not an output of this mt net \(it predicts kuka, wam\)")],
        "--out": OUT_FILE,
        "--device": DEVICE,
        "--precision": [("type", "fp16", r"--precision: invalid choice: 'fp16'")],
        "--tracking-uri": READER_URI,
    },
    ("sv",): {
        "--robot": [("type", "", "--robot " + EMPTY), ("range", "optimus", r"unknown robot 'optimus'")],
        "--pairs": PAIRS,
        "--h": [("type", "x", r"--h must be a number, got 'x'"), ("range", "0", r"--h must be > 0 and finite"),
                ("range", "inf", r"--h must be > 0 and finite")],
        # (no "cuda" row, as for `data`: Warp's own driver notice precedes the one-line refusal on a machine without one)
        "--device": [("type", "", "--device " + EMPTY), ("type", "tpu", r"--device must be cpu, cuda or cuda:N, got 'tpu'")],
        "--geometry": [("type", "mesh", r"--geometry: invalid choice: 'mesh'")],
        "--estimator": [("type", "area", r"--estimator: invalid choice: 'area'")],
        "--step-fraction": [("type", "x", r"--step-fraction must be a number, got 'x'"),
                            ("range", "2", r"step_fraction must be in \(0, 1\], got 2\.0")],
        "--link-division": [("type", "x", "--link-division " + INT), ("range", "0", "--link-division " + POS)],
        "--robots-dir": [("type", "", "--robots-dir " + EMPTY),
                         ("type", "{afile}", r"robots folder .*afile is a file"),
                         ("range", "{tmp}/nowhere", r"robots folder .*nowhere does not exist")],
        "--out": OUT_FILE,
    },
    ("grids",): {  # bad grid files: tests/bench/test_grid_files.py
        "--show": [("type", "", "--show " + EMPTY), ("range", "everything", r"unknown grid 'everything'"),
                   ("range", "{tmp}/none.toml", r"none\.toml: no such grid file")],
        "--out": [("type", "", "--out " + EMPTY), ("type", "{tmp}/g.txt", r"--out .*g\.txt: a grid file ends in \.toml"),
                  ("path", "{afile}/g.toml", r"--out .*afile: cannot create folder .*\(File exists\)"),
                  ("path", "{ro}/g.toml", r"--out .*: .* is not writable"),
                  ("path", "{tmp}", r"--out .*: a grid file ends in \.toml")],
    },
    ("planner",): {  # the synthetic dataset is refused last ("made from other robots"): every case fails before
        "--data": [("type", "{afile}", r"dataset .*afile is a file, not a dataset folder"),
                   ("range", "{tmp}/nowhere", r"dataset folder .*nowhere does not exist"), ("type", "", EMPTY)],
        "--model": [("type", "", "--model " + EMPTY), ("type", "kuka", r"--model must be ROBOT=URI"),
                    ("range", "optimus=runs:/{mt}/model", r"--model optimus: not a robot of"),
                    ("range", "kuka=runs:/deadbeef/model", r"--model runs:/deadbeef/model: cannot load it from")],
        "--tracking-uri": READER_URI,
        "--experiment": [("type", "", "--experiment " + EMPTY)],
        "--protocol": [("type", "keras", r"--protocol: invalid choice: 'keras'")],
        "--run-seed": [("type", "x", "--run-seed " + INT), ("range", "-1", r"--run-seed must be >= 0, got -1")],
        "--robots-dir": [("type", "{afile}", r"robots folder .*afile is a file"),
                         ("range", "{tmp}/nowhere", r"robots folder .*nowhere does not exist"), ("type", "", EMPTY)],
        "--queries": [("type", "x", "--queries " + INT), ("range", "0", "--queries " + POS),
                      ("range", "1", r"--queries must be >= 2")],
        "--candidates": [("type", "x", "--candidates " + INT), ("range", "0", "--candidates " + POS)],
        "--ks": [("type", "x", r"--ks must be comma-separated integers, got 'x'"), ("type", "", "--ks " + EMPTY),
                 ("range", "0,5", r"--ks must be in 1\.\.50")],
        "--seed": [("type", "x", "--seed " + INT), ("range", "-1", r"--seed must be >= 0, got -1")],
        "--device": DEVICE,
        # (no "cuda" row, as for `sv`: Warp's driver notice precedes the one-line refusal on a machine without one)
        "--engine-device": [("type", "tpu", r"--engine-device must be auto, cpu, cuda or cuda:N, got 'tpu'")],
        "--out": OUT,
    },
    ("compare-protocols",): {
        "paper_dir": [("type", "", "PAPER_DIR " + EMPTY), ("range", "{tmp}", r"raw_runs\.csv: no such file"),
                      ("range", "{modern}", r"modern/spec\.json: a report of the modern protocol")],
        "modern_dir": [("type", "", "MODERN_DIR " + EMPTY),
                       ("range", "{paper}", r"paper/spec\.json: a report of the paper protocol"),
                       ("range", "{tmp}", r"raw_runs\.csv: no such file; the second folder must be a report")],
        "--out": OUT,
    },
}


def _value_options(parser: argparse.ArgumentParser, path=()):
    """{command path: [option names that take a value (long form; positionals by dest)]}, walking subparsers."""
    out = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.update(_value_options(sub, (*path, name)))
    if path and not any(isinstance(a, argparse._SubParsersAction) for a in parser._actions):
        out[path] = [(a.option_strings[-1] if a.option_strings else a.dest) for a in parser._actions
                     if a.nargs != 0 and not isinstance(a, (argparse._HelpAction, argparse._VersionAction))]
    return out


def _cases():
    for path, options in OPTIONS.items():
        for option, cases in options.items():
            for case in cases:
                kind, value, match = case[:3]
                rest = case[3:]
                extra = next((r for r in rest if isinstance(r, list)), [])
                marks = []
                if value == "cuda" and not NO_CUDA:
                    marks.append(pytest.mark.skip(reason="a CUDA device is present: cuda is in range here"))
                yield pytest.param(path, option, value, match, extra, id=f"{' '.join(path)} {option} {kind}={value!r}",
                                   marks=marks)


CASES = list(_cases())


def test_the_table_covers_every_option():
    """A new option without a row here fails: its type, range and path must be checked up front too."""
    parsers = _value_options(build_parser())
    assert set(parsers) == set(OPTIONS), set(parsers) ^ set(OPTIONS)
    for path, names in parsers.items():
        assert set(names) == set(OPTIONS.get(path, {})), (path, set(names) ^ set(OPTIONS.get(path, {})))
    for path, options in OPTIONS.items():
        for option, cases in options.items():
            assert {c[0] for c in cases} & {"type", "range", "path"}, (path, option)


def _argv(path, option, value, extra, ctx) -> list[str]:
    argv = list(BASE[path]) + list(extra)
    if not option.startswith("--"):  # a positional: replace it in place
        index = {"untuned": 1, "tuned": 2, "paper_dir": 1, "modern_dir": 2}[option]
        argv[index] = value
    elif option in argv and option not in ("--tuned",):
        argv[argv.index(option) + 1] = value
    else:
        argv += [option, value]
    if path == ("tune",) and "--kind" in extra:  # a transfer study: --robot baxter, one --kind
        first = argv.index("--kind")
        del argv[first:first + 2]
        first = argv.index("--robot")
        del argv[first:first + 2]
    return [a.format(**ctx) for a in argv]


@pytest.mark.parametrize("path,option,value,match,extra", CASES)
def test_every_option_is_refused_in_one_line(world, tmp_path, monkeypatch, capsys, read_only,
                                             path, option, value, match, extra):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    ctx = {"tmp": tmp_path, "ds": world["ds"], "store": world["store"], "mt": world["mt"], "afile": world["afile"],
           "ro": "", "paper": world["paper"], "modern": world["modern"]}
    if "{ro}" in value:
        ro = tmp_path / "ro"
        ro.mkdir()
        ctx["ro"] = str(read_only(ro))
    before = _snapshot(tmp_path, world["root"])
    refused(capsys, _argv(path, option, value, extra, ctx), match.format(**ctx) if "{" in match else match)
    assert _snapshot(tmp_path, world["root"]) == before, "a refused command wrote something"
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "new.db").exists()


# ------------------------------------------------------------------ one test per reported case
@pytest.mark.parametrize("uri", ["file:./mlruns", "./mlruns", "mlruns", "/tmp/some/folder", "file:///tmp/mlruns"])
def test_filesystem_tracking_uris_are_refused_everywhere(world, tmp_path, monkeypatch, capsys, uri):
    monkeypatch.chdir(tmp_path)
    for argv in (["train", "baseline", "--robot", "kuka", "--dataset", world["ds"], "--epochs", "1"],
                 ["run", "--grid", "tiny", "--quiet"], ["tasks", "--grid", "tiny"], ["report", "--grid", "tiny"],
                 ["analyze", "--grid", "tiny"], TUNE_BASE[:-2]):
        argv = [a.format(tmp=tmp_path, ds=world["ds"]) for a in argv]
        err = refused(capsys, [*argv, "--tracking-uri", uri], r"is not supported .*; use sqlite:///path/to/"
                                                               r"mlflow\.db or http\(s\)://host:port")
        assert "MlflowException" not in err
    monkeypatch.setenv("SV_BENCH_TRACKING_URI", uri)  # the same from the environment
    refused(capsys, ["tasks", "--grid", "tiny"], r"is not supported")
    assert list(tmp_path.iterdir()) == []


def test_tune_storage_with_an_unknown_scheme(world, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path, ds=world["ds"]) for a in TUNE_BASE]
    argv[argv.index("--storage") + 1] = "foo://x"
    err = refused(capsys, argv, r"--storage foo://x: not a database sv-bench can open")
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_read_only_artifact_folder_is_refused_before_training(world, tmp_path, capsys, read_only):
    uri = f"sqlite:///{tmp_path}/s/mlflow.db"
    train = ["train", "baseline", "--robot", "kuka", "--dataset", world["ds"], "--epochs", "1", "--device", "cpu",
             "--tracking-uri", uri]
    assert main(train) == 0  # the store and its artifact folder exist now
    capsys.readouterr()
    read_only(tmp_path / "s" / "mlartifacts")
    before = _snapshot(tmp_path)
    refused(capsys, train, r"experiment 'sv-bench' at .*: its artifacts \(model\.pt, curves\.png\) cannot be written: "
                            r".*mlartifacts is not writable")
    assert _snapshot(tmp_path) == before
    assert len(Tracker(uri, create=False).find_runs({}, status=None)) == 1  # no second run, not even a failed one


def test_new_store_beside_a_read_only_artifact_folder(world, tmp_path, capsys, read_only):
    (tmp_path / "s" / "mlartifacts").mkdir(parents=True)
    read_only(tmp_path / "s" / "mlartifacts")
    refused(capsys, ["train", "baseline", "--robot", "kuka", "--dataset", world["ds"], "--epochs", "1",
                      "--tracking-uri", f"sqlite:///{tmp_path}/s/mlflow.db"], r"cannot be written")
    assert not (tmp_path / "s" / "mlflow.db").exists()


@pytest.mark.parametrize("command", ["report", "analyze"])
def test_output_folder_through_a_file_or_read_only(world, tmp_path, monkeypatch, capsys, read_only, command):
    monkeypatch.chdir(tmp_path)
    base = [command, "--grid", "tiny", "--tracking-uri", world["store"]]
    refused(capsys, [*base, "--out", f"{world['afile']}/sub"], r"--out .*afile/sub: cannot create folder")
    (tmp_path / "ro").mkdir()
    ro = read_only(tmp_path / "ro")
    refused(capsys, [*base, "--out", f"{ro}/sub"], r"--out .*ro/sub: cannot create folder .* is not writable")
    # The default folder (reports/<grid>...) too: a file named reports in the current folder.
    (tmp_path / "reports").write_text("in the way")
    refused(capsys, base, r"(report|analysis) folder reports/tiny.*: cannot create folder")


# ------------------------------------------------------------------ a grid's runs, without training
def _fake_tiny_runs(uri: str, seeds=(0,)) -> None:
    """FINISHED runs for the stage-1 tasks of grid tiny (seeds ``seeds``), with plausible accuracy curves."""
    from sv_bench.grids import get

    grid = get("tiny")
    data_id = grid.data_id(grid.robots_source(None))
    tracker = Tracker(uri)
    rng = np.random.default_rng(0)
    tasks = [t for t in grid.stage1(max(seeds) + 1, data_id) if t.kind == "data" or t.seed in seeds]
    for task in tasks:
        run = tracker.start_run({"kind": task.kind}, tags={"task_key": task.key, **task.tags(),
                                                            "dataset_hash": "f" * 64, "approximate_robots": "none"})
        robots = task.sources if task.kind == "mt" else ((task.target,) if task.target else ())
        for epoch in range(1, grid.epochs + 1):
            metrics = {}
            for r in robots:
                c = 80 + rng.uniform(-3, 3)
                metrics[f"eval_acc_{r}"] = c - 40 * np.exp(-0.5 * epoch)
                metrics[f"eval_loss_{r}"] = 100 * np.exp(-0.5 * epoch)
            if metrics:
                run.log_metrics(epoch, metrics)
        run.end("finished")


@pytest.fixture(scope="module")
def fake_tiny_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    uri = f"sqlite:///{root}/store/mlflow.db"
    _fake_tiny_runs(uri)
    return root, uri


def test_report_seeds_beyond_the_runs_is_refused_not_counted_failed(fake_tiny_store, tmp_path, monkeypatch, capsys):
    _, uri = fake_tiny_store
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "rep"
    refused(capsys, ["report", "--grid", "tiny", "--seeds", "2", "--tracking-uri", uri, "--out", out],
             r"grid tiny: seed 1 of --seeds 2 has no runs at .*; run `sv-bench run --grid tiny --seeds 2` first, "
             r"or report with --seeds 1")
    refused(capsys, ["report", "--grid", "tiny", "--seeds", "3", "--tracking-uri", uri, "--out", out],
             r"seeds 1, 2 of --seeds 3 have no runs .*or report with --seeds 1")
    refused(capsys, ["analyze", "--grid", "tiny", "--seeds", "2", "--tracking-uri", uri, "--out", out],
             r"seed 1 of --seeds 2 has no finished full-data baseline .*or analyze with --seeds 1")
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_readers_work_on_a_read_only_store_and_count_missing_apart(fake_tiny_store, tmp_path, monkeypatch, capsys,
                                                                    read_only):
    root, uri = fake_tiny_store
    monkeypatch.chdir(tmp_path)
    store = root / "store"
    read_only(store / "mlflow.db")
    read_only(store)
    before = _snapshot(store)
    assert main(["tasks", "--grid", "tiny", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert "done" in out and "pending" in out  # stage 1 done, stage 2 (not in the fake store) pending
    assert main(["report", "--grid", "tiny", "--tracking-uri", uri, "--out", str(tmp_path / "rep")]) == 0
    err = capsys.readouterr().err
    # The stage-2 tasks never ran: missing, said so, and not called failed.
    assert re.search(r"sv-bench: warning: grid tiny: \d+ of \d+ tasks have no finished or failed run \(missing", err)
    readme = (tmp_path / "rep" / "README.md").read_text()
    assert re.search(r"\d+ tasks: \d+ finished, \d+ missing\.", readme)
    assert "missing]" in readme and "failed]" not in readme  # the cells count them apart
    assert _snapshot(store) == before


# ------------------------------------------------------------------ readers never create a store
def test_transfer_from_an_unknown_source_leaves_no_store(world, tmp_path, capsys):
    new = tmp_path / "new.db"
    refused(capsys, ["train", "transfer", "--source", "deadbeef", "--hl", "1", "--target", "baxter",
                      "--dataset", world["ds"], "--tracking-uri", f"sqlite:///{new}"],
             r"--source deadbeef: no MLflow store at .*new\.db")
    assert list(tmp_path.iterdir()) == []
    n = len(Tracker(world["store"], create=False).find_runs({}, status=None))
    refused(capsys, ["train", "transfer", "--source", "deadbeef", "--hl", "1", "--target", "baxter",
                      "--dataset", world["ds"], "--tracking-uri", world["store"], "--experiment", "other"],
             r"no MLflow run with id 'deadbeef'")
    tracker = Tracker(world["store"], create=False, need_experiment=False)
    assert tracker.client.get_experiment_by_name("other") is None  # no experiment made for it either
    assert len(Tracker(world["store"], create=False).find_runs({}, status=None)) == n


def test_tasks_is_a_reader(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/new.db"
    refused(capsys, ["tasks", "--grid", "tiny", "--seeds", "-1", "--tracking-uri", uri], r"--seeds must be >= 1, got -1")
    assert main(["tasks", "--grid", "tiny", "--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^\d+ tasks: \d+ pending$", out, re.MULTILINE) and "no MLflow store or experiment at" in out
    assert list(tmp_path.iterdir()) == []


def test_analyze_increments_zero_leaves_no_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    refused(capsys, ["analyze", "--grid", "tiny", "--increments", "0", "--out", tmp_path / "ana"],
             r"--increments must be >= 1, got 0")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ train: Ctrl-C, task_key, progress
def test_ctrl_c_in_train_marks_the_run_killed_and_promises_no_resume(world, tmp_path, monkeypatch, capsys):
    import sv.runs

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sv.runs, "train", interrupted)
    uri = f"sqlite:///{tmp_path}/m.db"
    code = main(["train", "baseline", "--robot", "kuka", "--dataset", world["ds"], "--tracking-uri", uri])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 130 and len(err) == 1, err
    assert "marked KILLED" in err[0] and "does not resume" in err[0] and "to resume" not in err[0]
    [run] = Tracker(uri, create=False).find_runs({}, status=None)
    assert run.status == "KILLED" and run.tags["failure_reason"] == "interrupted"


def test_train_runs_carry_a_task_key(world, tmp_path, capsys):
    from sv.datasets.store import load

    uri = f"sqlite:///{tmp_path}/m.db"
    data = load(world["ds"]).content_hash[:10]
    common = ["--dataset", world["ds"], "--epochs", "2", "--device", "cpu", "--tracking-uri", uri]
    assert main(["train", "baseline", "--robot", "kuka", "--datasize", "40", *common]) == 0
    assert main(["train", "mt", "--robots", "wam,kuka", "--sl", "1", "--batch-size", "8", *common]) == 0
    capsys.readouterr()
    tracker = Tracker(uri, create=False)
    mt = next(r for r in tracker.find_runs({}) if r.params["kind"] == "mt")
    assert main(["train", "transfer", "--source", mt.run_id, "--hl", "1", "--target", "baxter", "--lr", "0.05",
                 *common]) == 0
    keys = sorted(r.tags["task_key"] for r in tracker.find_runs({}))
    assert keys == [f"baseline/tgt=kuka/n=40/ep=2/seed=0/data={data}",
                    f"mt/src=kuka+wam/sl=1/n=60/ep=2/bs=8/seed=0/data={data}",
                    f"transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=60/ep=2/lr=0.05/seed=0/data={data}"]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("quiet", [False, True])
def test_train_shows_a_per_epoch_progress_bar_unless_quiet(world, tmp_path, monkeypatch, capsys, quiet):
    import sys

    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    argv = ["train", "baseline", "--robot", "kuka", "--dataset", world["ds"], "--epochs", "3", "--device", "cpu",
            "--tracking-uri", f"sqlite:///{tmp_path}/m.db"]
    assert main(argv + (["--quiet"] if quiet else [])) == 0
    shown = term.getvalue()
    if quiet:
        assert shown == ""
    else:
        assert re.search(r"baseline-kuka-n60-s0: 100%.*3/3.*kuka \d+\.\d %", shown), shown


# ------------------------------------------------------------------ parser: one line, --version, help
def test_parser_errors_are_one_line(capsys):
    for argv, match in (([], r"the following arguments are required: command"),
                        (["tasks"], r"the following arguments are required: --grid"),
                        (["tasks", "--grid", "tiny", "--bogus"], r"unrecognized arguments: --bogus"),
                        (["train", "baseline", "--robot", "kuka", "--dataset", "d", "--sl", "1"], r"unrecognized"),
                        (["nope"], r"argument command: invalid choice: 'nope'")):
        refused(capsys, argv, match)


def test_version_and_help_texts(capsys):
    import sv

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"sv-bench {sv.__version__}"
    parser = build_parser()

    def walk(p, path=()):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from walk(sub, (*path, name))
            elif not isinstance(a, argparse._HelpAction):
                yield path, a

    def parsers(p, path=()):
        yield path, p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from parsers(sub, (*path, name))

    for path, p in parsers(parser):
        assert p.format_help(), path  # renders (a '%' in a help text would raise here)
    for path, action in walk(parser):
        assert action.help, f"{' '.join(path)} {action.option_strings or action.dest} has no help text"
        if path and path[0] in ("tasks", "report", "analyze"):  # readers: nothing is trained there
            assert not re.search(r"\btrain", action.help), (path, action.option_strings, action.help)


def test_report_rebuild_refuses_a_folder_without_raw_runs(tmp_path, capsys):
    refused(capsys, ["report", "--rebuild", str(tmp_path)], r"--rebuild .*: no raw_runs\.csv")
    refused(capsys, ["report"], r"report needs --grid NAME \(or --rebuild FOLDER\)")


def test_report_rebuild_rewrites_a_copy_of_a_committed_report_with_the_same_tables(tmp_path):
    import shutil

    from sv_bench.tables import recompute

    folder = tmp_path / "smoke"
    shutil.copytree(ROOT / "reports" / "smoke", folder)
    (folder / "table2.csv").write_text("stale")
    assert main(["report", "--rebuild", str(folder)]) == 0
    assert all((folder / name).read_text() == text for name, text in recompute(folder).items())
    assert "from the MLflow runs at" in (folder / "README.md").read_text()
