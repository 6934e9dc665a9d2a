"""data/paper was made on CUDA (meta.json: device cuda:0) and every committed table is computed from it. Here the
CPU engine recomputes a sample of its labels from the dataset's own seeded float64 pairs, so CI (no GPU) ties the
committed data to the engine it tests. Measured on a 2-core CPU (7 rows an arm): 27 of 28 labels equal to the last bit,
one WAM pair one voxel off (0.016 %); the tolerance is two voxels or 0.1 %, whichever is larger."""

import numpy as np
import pytest

from sv.datasets import load
from sv.datasets.generate import DataConfig, plan
from sv.sweep import SweepConfig, SweptVolumeEngine
from sv.trajectories import sample_pairs
from tests.conftest import ROOT

ROWS = {"train": [0, 49_999, 99_999], "eval": [9_999]}  # first, middle and last rows; the other split's stream


@pytest.fixture(scope="module")
def paper():
    ds = load(ROOT / "data" / "paper")
    cfg = DataConfig.from_record(ds.meta["config"])
    return ds, cfg


@pytest.mark.slow
@pytest.mark.shared_robots
@pytest.mark.parametrize("robot", ["kuka", "baxter", "sawyer", "wam"])
def test_cpu_engine_reproduces_the_cuda_labels_of_data_paper(robot, paper, cad_dir, tmp_path):
    ds, cfg = paper
    p = plan(cfg, robots_dir=cad_dir)
    assert p.key == ds.meta["key"]  # same config, robot sources and engine version as the committed data
    arm = next(r for r in p.robots if r.name == robot)
    engine = SweptVolumeEngine(arm, SweepConfig(h=cfg.h, step_fraction=cfg.step_fraction, device="cpu"), tmp_path)
    voxel_litres = cfg.h**3 * 1000.0
    for split, rows in ROWS.items():
        pairs = np.concatenate([sample_pairs(1, p.ranges, cfg.seed, split, i) for i in rows])
        # the stored inputs are these pairs (float32): the labels below belong to them
        np.testing.assert_array_equal(pairs.astype(np.float32), ds.inputs(split)[rows])
        got, want = engine.volumes(pairs), ds.labels(split, robot)[rows]
        tol = np.maximum(2 * voxel_litres, 1e-3 * want)
        assert np.all(np.abs(got - want) <= tol), f"{robot}/{split} rows {rows}: CPU {got} vs stored {want} litres"
