"""Task declarations, keys, dependencies and the grids' expansion (no training)."""

from collections import Counter
from dataclasses import replace

import pytest

from sv.datasets.generate import DataConfig
from sv.errors import ConfigError
from sv_bench.grids import GRIDS, SELECTION, Grid, get
from sv_bench.tasks import Task, baseline_task, check_graph, data_task, mt_task, transfer_task

DATA = data_task(DataConfig(robots=("kuka", "baxter", "sawyer", "wam"), n_train=100_000, n_eval=10_000), "0123456789")


def test_keys_are_stable_strings():
    mt = mt_task(("wam", "kuka"), 1, 100_000, epochs=100, seed=0, data=DATA)
    tr = transfer_task(mt, 1, "baxter", 100_000, data=DATA)
    base = baseline_task("kuka", 1000, epochs=100, seed=2, data=DATA)
    assert DATA.key == "data/robots=baxter+kuka+sawyer+wam/train=100000/eval=10000/h=0.02/seed=0/id=0123456789"
    assert mt.key == "mt/src=kuka+wam/sl=1/n=100000/ep=100/seed=0/data=0123456789"
    assert tr.key == "transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=100000/ep=100/seed=0/data=0123456789"
    assert base.key == "baseline/tgt=kuka/n=1000/ep=100/seed=2/data=0123456789"
    assert replace(base, batch_size=40).key == "baseline/tgt=kuka/n=1000/ep=100/bs=40/seed=2/data=0123456789"
    # Source order does not matter; tasks are values.
    assert mt_task(("kuka", "wam"), 1, 100_000, epochs=100, seed=0, data=DATA) == mt
    assert tr.needs == (DATA.key, mt.key) and base.needs == (DATA.key,)
    assert tr.triplet == (2, 1, 1) and tr.label() == "transfer-baxter-hl1-from-kuka+wam-sl1-n100000-s0"


def test_transfer_declaration_is_checked():
    mt = mt_task(("kuka", "wam"), 1, 100_000, epochs=100, seed=0, data=DATA)
    with pytest.raises(ConfigError, match="hl=2"):
        transfer_task(mt, 2, "baxter", 100, data=DATA)
    with pytest.raises(ConfigError, match="unseen"):
        transfer_task(mt, 1, "kuka", 100, data=DATA)
    with pytest.raises(ConfigError, match="kind"):
        Task("bogus")


def test_train_config_matches_the_task():
    mt = mt_task(("kuka", "wam"), 2, 400, epochs=12, seed=1, data=DATA, batch_size=16)
    cfg = transfer_task(mt, 2, "sawyer", 20, data=DATA, batch_size=1).train_config("cpu")
    assert (cfg.kind, cfg.robots, cfg.sl, cfg.hl, cfg.target, cfg.datasize, cfg.epochs, cfg.batch_size, cfg.seed) == (
        "transfer", ("kuka", "wam"), 2, 2, "sawyer", 20, 12, 1, 1)


def test_graph_checks():
    a = baseline_task("kuka", 100, epochs=5, seed=0, data=DATA)
    check_graph([DATA, a])
    with pytest.raises(ConfigError, match="unknown"):
        check_graph([a])
    check_graph([a], external=[DATA.key])
    with pytest.raises(ConfigError, match="duplicate"):
        check_graph([DATA, a, a])
    x = Task("baseline", target="kuka", datasize=1, epochs=5, needs=("y",))
    y = Task("baseline", target="kuka", datasize=2, epochs=5, needs=(x.key,))
    x = replace(x, needs=(y.key,))
    with pytest.raises(ConfigError, match="cycle"):
        check_graph([x, y])


def test_full_grid_is_the_papers_experiment():
    g = get("full")
    tasks = g.stage1(1, "0123456789")
    check_graph(tasks)
    kinds = Counter(t.kind for t in tasks)
    # 6 two-robot + 4 three-robot source sets x 3 SL; 4 robots x (100, 1000, 100k).
    assert kinds["data"] == 1 and kinds["mt"] == 30 and kinds["baseline"] == 12
    # Transfers: per SL, sum_{k<=SL} 1 HL choices x (6 sets x 2 unseen + 4 sets x 1 unseen) targets.
    assert kinds["transfer"] == (1 + 2 + 3) * (6 * 2 + 4 * 1) == 96
    assert all(t.datasize == 100_000 for t in tasks if t.kind == "transfer")
    assert {t.triplet for t in tasks if t.kind == "transfer"} == {(n, sl, hl) for n in (2, 3) for sl in (1, 2, 3)
                                                                  for hl in range(1, sl + 1)}
    assert all(t.target not in t.sources for t in tasks if t.kind == "transfer")
    assert g.thresholds == tuple(float(t) for t in range(80, 101))
    # Stage 2 for the paper's selection: 2 sizes x (12 + 4) set-target pairs, all from SL1 MT-Nets, HL1.
    stage2 = g.stage2({2: (1, 1), 3: (1, 1)}, 1, "0123456789")
    check_graph(stage2, external=[t.key for t in tasks])
    assert len(stage2) == 2 * 16 and {t.datasize for t in stage2} == {100, 1000}
    assert all(t.selection == SELECTION and t.stage == 2 and (t.sl, t.hl) == (1, 1) for t in stage2)
    # A different selection changes which MT-Nets stage 2 uses.
    other = g.stage2({2: (3, 2)}, 1, "0123456789")
    assert len(other) == 2 * 12 and all((t.n_src, t.sl, t.hl) == (2, 3, 2) for t in other)


def test_seeds_repeat_training_tasks_not_the_data():
    g = get("smoke")
    one, three = g.stage1(1, "x"), g.stage1(3, "x")
    assert Counter(t.kind for t in three)["data"] == 1
    assert len(three) - 1 == 3 * (len(one) - 1)
    assert {t.seed for t in three if t.kind != "data"} == {0, 1, 2}
    for t in three:  # a transfer uses the MT-Net of its own seed
        if t.kind == "transfer":
            assert f"/seed={t.seed}/" in t.needs[1]
    assert len({t.key for t in three}) == len(three)


def test_grids_are_registered_and_validated():
    assert {"full", "smoke", "tiny"} <= set(GRIDS)
    with pytest.raises(ConfigError, match="unknown grid"):
        get("nope")
    with pytest.raises(ConfigError, match="3 source robots"):
        Grid("bad", "", DataConfig(robots=("kuka", "wam", "sawyer"), n_train=10, n_eval=5), epochs=5)
    with pytest.raises(ConfigError, match="epochs"):
        Grid("bad", "", DataConfig(n_train=10, n_eval=5), epochs=3, small_sizes=(5,))
    smoke = get("smoke")
    assert smoke.batch_size(400) == 16 and smoke.batch_size(20) == 1 and get("full").batch_size(1000) is None


def test_data_id_names_the_dataset():
    g = get("tiny")
    a = g.data_id(None)
    assert len(a) == 10 and a == g.data_id("builtin")
    other = replace(g, data=replace(g.data, h=0.06))
    assert other.data_id(None) != a
