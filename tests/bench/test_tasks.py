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


# ---------------------------------------------------------------- protocol and precision variants
ID = "XXXXXXXXXX"


def _keys(grid) -> list[str]:
    return [t.key for t in grid.stage1(1, ID)]


def test_variant_names_the_registered_protocol_grids():
    full, modern = get("full"), get("full-modern")
    assert full.variant(protocol="modern") is modern and modern.variant(protocol="paper") is full
    assert _keys(full.variant(protocol="modern")) == _keys(modern)
    assert _keys(modern.variant(protocol="paper")) == _keys(full)
    assert full.variant() is full and full.variant(protocol="paper", precision="fp32") is full
    smoke = get("smoke").variant(protocol="modern")
    assert smoke is get("smoke-modern") and smoke.epochs == 30 and smoke.variant(protocol="paper") is get("smoke")
    # An unregistered grid gets <name>-<protocol>, and back.
    tiny = get("tiny").variant(protocol="modern")
    assert (tiny.name, tiny.protocol) == ("tiny-modern", "modern") and "tiny-modern" not in GRIDS
    assert tiny.variant(protocol="paper") is get("tiny")
    with pytest.raises(ConfigError):
        get("full").variant(protocol="bogus")
    with pytest.raises(ConfigError, match="precision must be one of fp32, tf32"):
        get("full").variant(precision="fp16")


def test_modern_grid_keys_carry_the_protocol_and_its_full_size():
    from sv.datasets.store import validation_size

    g = get("full-modern")
    full_size = 100_000 - validation_size(100_000)
    assert g.full_size == full_size == 98_000 and g.protocol == "modern" and get("full").full_size == 100_000
    tasks = g.stage1(1, ID)
    check_graph(tasks)
    train = [t for t in tasks if t.kind in ("baseline", "mt", "transfer")]
    assert Counter(t.kind for t in train) == Counter(t.kind for t in get("full").stage1(1, ID)
                                                     if t.kind in ("baseline", "mt", "transfer"))
    for t in train:
        assert "/proto=modern.2/" in t.key and t.protocol == "modern" and t.tags()["sv_protocol"] == "modern", t.key
        assert t.train_config("cpu").protocol == "modern"
    assert all(t.datasize == 98_000 for t in train if t.kind in ("mt", "transfer"))
    assert {t.datasize for t in train if t.kind == "baseline"} == {100, 1000, 98_000}
    refs = [t for t in tasks if t.kind == "reference"]
    assert refs and all("proto" not in t.key for t in refs) and 98_000 in {t.datasize for t in refs}
    assert tasks[0].key == get("full").data_task(ID).key  # one dataset for both protocols
    stage2 = g.stage2({2: (1, 1), 3: (1, 1)}, 1, ID)
    assert stage2 and all("/proto=modern.2/" in t.key for t in stage2)
    assert "baseline/tgt=kuka/n=98000/ep=100/proto=modern.2/seed=0/data=XXXXXXXXXX" in {t.key for t in train}
    spec = g.spec(1)
    assert (spec["grid"], spec["protocol"], spec["full_size"]) == ("full-modern", "modern", 98_000)


def test_precision_variant_adds_prec_to_training_keys_only():
    full = get("full")
    keys = set(_keys(full))
    # The paper protocol at fp32: the keys stored before protocols and precisions existed.
    assert {"baseline/tgt=kuka/n=100/ep=100/seed=0/data=XXXXXXXXXX",
            "mt/src=kuka+wam/sl=1/n=100000/ep=100/seed=0/data=XXXXXXXXXX",
            "transfer/src=kuka+wam/sl=1/hl=1/tgt=baxter/n=100000/ep=100/seed=0/data=XXXXXXXXXX",
            "reference/est=ridge/tgt=kuka/n=100/seed=0/data=XXXXXXXXXX"} <= keys
    assert not any("prec=" in k or "proto=" in k for k in keys)
    tf32 = full.variant(precision="tf32")
    assert tf32.name == "full" and tf32.precision == "tf32" and tf32.protocol == "paper" and tf32.spec(1)["precision"] == "tf32"
    for t in tf32.stage1(1, ID) + tf32.stage2({2: (1, 1)}, 1, ID):
        assert ("/prec=tf32/" in t.key) == (t.kind in ("baseline", "mt", "transfer")), t.key
        if t.kind in ("baseline", "mt", "transfer"):
            assert t.precision == "tf32" and t.key.replace("/prec=tf32", "") in keys | {
                x.key for x in full.stage2({2: (1, 1)}, 1, ID)}
    both = get("full-modern").variant(precision="tf32")
    assert both.name == "full-modern"
    assert "baseline/tgt=kuka/n=100/ep=100/prec=tf32/proto=modern.2/seed=0/data=XXXXXXXXXX" in _keys(both)
    assert both.variant(protocol="paper").precision == "tf32"  # back to the paper grid at tf32, not the registered one
    assert _keys(both.variant(protocol="paper")) == _keys(tf32)


def test_tasks_cli_lists_the_modern_keys(tmp_path, monkeypatch, capsys):
    from sv_bench.cli import main

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/none.db"
    assert main(["tasks", "--grid", "tiny", "--protocol", "modern", "--tracking-uri", uri]) == 0
    lines = capsys.readouterr().out.splitlines()
    keys = [line.split()[1] for line in lines if line.startswith("pending ")]
    assert keys == _keys_of(get("tiny").variant(protocol="modern"))
    assert keys[0].startswith("data/") and "proto" not in keys[0]
    assert len(keys) > 1 and all("/proto=modern.2/" in k for k in keys[1:])
    assert f"{len(keys)} tasks: {len(keys)} pending" in lines
    assert main(["tasks", "--grid", "tiny", "--protocol", "modern", "--precision", "tf32", "--tracking-uri", uri]) == 0
    keys = [line.split()[1] for line in capsys.readouterr().out.splitlines() if line.startswith("pending ")]
    assert all("/prec=tf32/proto=modern.2/" in k for k in keys[1:])
    assert list(tmp_path.iterdir()) == []  # a reader: no store made


def _keys_of(grid) -> list[str]:
    return [t.key for t in grid.stage1(1, grid.data_id(None))]
