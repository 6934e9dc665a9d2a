"""Network analysis (paper Sec. V-D): KS tests, Eq. 5 proxy, neuron-wise proxy, and the orchestration."""

import json
import math
import re

import numpy as np
import pandas as pd
import pytest
import torch

from sv.analysis import HIDDEN_LAYERS, LAYERS, PAPER_TABLE_V, cumulative_activations, distance_proxy, evaluate_claims, fixed_configuration, ks_matrix, layer_weights, neuronwise_proxy, offdiag_mean, paper_p, robot_order, sweep_pairs
from sv.errors import ConfigError
from sv.models import HIDDEN, SVNet
from sv.robots.limits import TABLE_I
from tests.conftest import refused


# ---------------------------------------------------------------- KS
def test_ks_identical_samples_give_p_one_and_shifted_give_p_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=5000)
    p, d = ks_matrix({"a": x, "b": x.copy(), "c": x + 1.0}, ["a", "b", "c"])
    assert p[0, 1] == pytest.approx(1.0) and d[0, 1] == 0.0
    assert p[0, 2] < 1e-100 and p[1, 2] < 1e-100 and d[0, 2] > 0.3
    assert np.allclose(p, p.T) and np.all(np.diag(p) == 1.0)


def test_ks_same_parent_distribution_is_not_rejected():
    rng = np.random.default_rng(1)
    p, _ = ks_matrix({"a": rng.uniform(size=4000), "b": rng.uniform(size=4000)}, ["a", "b"])
    assert p[0, 1] > 0.01


def test_layer_weights_are_the_four_weight_matrices():
    net = SVNet()
    w = layer_weights(net)
    assert list(w) == list(LAYERS)
    assert [len(v) for v in w.values()] == [14 * HIDDEN[0], HIDDEN[0] * HIDDEN[1], HIDDEN[1] * HIDDEN[2], HIDDEN[2]]
    assert np.array_equal(w["W12"], net.hidden[1].weight.detach().numpy().ravel().astype(np.float64))


def test_paper_table_v_is_symmetric_with_unit_diagonal():
    for m in PAPER_TABLE_V.values():
        assert np.array_equal(m, m.T) and np.all(np.diag(m) == 1)
    assert paper_p("W01", "kuka", "wam") == 0.3 and paper_p("W12", "baxter", "kuka") == 0.0
    assert math.isnan(paper_p("W01", "kuka", "myarm"))
    assert robot_order(["wam", "sawyer", "kuka", "zz", "baxter"]) == ["kuka", "baxter", "wam", "sawyer", "zz"]


# ---------------------------------------------------------------- Eq. 5
def test_distance_proxy_identical_is_zero_and_known_difference():
    a = np.linspace(10, 20, 200)
    assert distance_proxy(a, a) == 0.0
    assert distance_proxy(a, a + 0.5) == pytest.approx(0.5 * math.sqrt(200))
    assert distance_proxy([0, 0], [3, 4]) == pytest.approx(5.0)
    with pytest.raises(ConfigError):
        distance_proxy([1, 2], [1, 2, 3])


@pytest.mark.parametrize("sequence", ["consecutive", "from-start"])
def test_sweep_pairs_cover_each_range_in_increments(sequence):
    pairs, joints, angles = sweep_pairs(TABLE_I, increments=10, sequence=sequence)
    assert pairs.shape == (70, 14) and np.array_equal(np.bincount(joints), [10] * 7)
    base = fixed_configuration(TABLE_I)
    assert np.array_equal(base, np.zeros(7))  # every Table I range holds 0
    for j in range(7):
        rows = pairs[joints == j]
        others = [k for k in range(7) if k != j]
        assert np.all(rows[:, others] == base[others]) and np.all(rows[:, [7 + k for k in others]] == base[others])
        assert rows[-1, 7 + j] == pytest.approx(TABLE_I[j, 1]) and np.allclose(angles[joints == j], rows[:, 7 + j])
        step = (TABLE_I[j, 1] - TABLE_I[j, 0]) / 10
        if sequence == "consecutive":
            assert rows[0, j] == pytest.approx(TABLE_I[j, 0])
            assert np.allclose(rows[:, 7 + j] - rows[:, j], step)
        else:
            assert np.allclose(rows[:, j], TABLE_I[j, 0])
    mid = fixed_configuration(TABLE_I, "midpoint")
    assert np.allclose(mid, TABLE_I.mean(axis=1))
    with pytest.raises(ConfigError):
        sweep_pairs(TABLE_I, increments=0)


# ---------------------------------------------------------------- Fig. 6
def test_neuronwise_proxy_is_invariant_to_neuron_permutation():
    rng = np.random.default_rng(2)
    a, b = rng.uniform(size=(64, 7)), rng.uniform(size=(64, 7))
    d = neuronwise_proxy(a, b)
    assert d.shape == (64,)
    assert np.allclose(neuronwise_proxy(a[rng.permutation(64)], b[rng.permutation(64)]), d)
    assert np.all(neuronwise_proxy(a, a[rng.permutation(64)]) == 0)


def test_neuronwise_proxy_known_values():
    # ranks by magnitude: ref (5, 3, 1); other (4, 2, 0) -> d = (1, 1, 1), whatever the neuron order
    assert np.allclose(neuronwise_proxy(np.array([1.0, 5.0, 3.0]), np.array([2.0, 0.0, 4.0])), [1, 1, 1])
    ref = np.array([[3.0, 4.0], [0.0, 0.0]])
    assert np.allclose(neuronwise_proxy(ref, np.zeros((2, 2))), [5.0, 0.0])


def test_cumulative_activations_and_permuted_net_give_zero_proxy():
    torch.manual_seed(0)
    net = SVNet(hidden=(16, 8, 4))
    perm = SVNet(hidden=(16, 8, 4))
    perm.load_state_dict(net.state_dict())
    idx = torch.randperm(16)  # permute HL1's neurons (rows of W01, columns of W12): same function
    with torch.no_grad():
        perm.hidden[0].weight.copy_(net.hidden[0].weight[idx])
        perm.hidden[0].bias.copy_(net.hidden[0].bias[idx])
        perm.hidden[1].weight.copy_(net.hidden[1].weight[:, idx])
    pairs, joints, _ = sweep_pairs(TABLE_I, increments=5)
    ca, cb = cumulative_activations(net, pairs, joints), cumulative_activations(perm, pairs, joints)
    assert [c.shape for c in ca] == [(16, 7), (8, 7), (4, 7)]
    for a, b in zip(ca, cb):
        assert np.allclose(neuronwise_proxy(a, b), 0, atol=1e-5)
    assert not np.allclose(ca[0], cb[0])  # the neurons really moved


# ---------------------------------------------------------------- claims
def test_claims_follow_the_numbers():
    robots = ["kuka", "baxter", "wam", "sawyer"]
    hi, lo = np.full((4, 4), 0.5), np.full((4, 4), 0.5)
    lo[1, :] = lo[:, 1] = 1e-9  # baxter's row low
    np.fill_diagonal(hi, 1)
    np.fill_diagonal(lo, 1)
    ks = {"W01": (hi, 0 * hi), "W12": (lo, 0 * lo), "W23": (hi, 0 * hi)}
    proxy = {"kuka": 0.0, "wam": 2.0, "sawyer": 8.0, "baxter": 25.0}
    top = {f"Phi{k}": {"baxter": 3.0, "wam": 1.0, "sawyer": 2.0} for k in (1, 2, 3)}
    verdicts = {c["claim"][:4]: c["verdict"] for c in evaluate_claims(robots, ks, proxy, top)}
    assert verdicts == {"(a) ": "holds", "(b1)": "holds", "(b2)": "holds", "(b3)": "holds", "(c) ": "holds"}
    proxy["wam"] = 30.0
    ks = {"W01": (lo, 0 * lo), "W12": (hi, 0 * hi), "W23": (hi, 0 * hi)}
    verdicts = {c["claim"][:4]: c["verdict"] for c in evaluate_claims(robots, ks, proxy, top)}
    assert verdicts["(a) "] == verdicts["(b2)"] == verdicts["(b3)"] == "does not hold"
    # exact ties on p (all underflow to 0) go to the larger KS statistic
    zero = np.eye(4)
    d_big = np.full((4, 4), 0.3)
    ks = {"W01": (zero, 0.1 * d_big), "W12": (zero, d_big), "W23": (zero, 0.2 * d_big)}
    assert evaluate_claims(robots, ks, {}, {})[0]["verdict"] == "holds"
    assert offdiag_mean(np.array([[1, 2], [2, 1]])) == 2.0


# ---------------------------------------------------------------- end to end (fake runs, real engine)
def _log_baseline(tracker, key, net, tags=None):
    run = tracker.start_run({"kind": "baseline", "normaliser_litres": "50.0"}, tags={"task_key": key, **(tags or {})})
    with run:
        run.log_state_dict(net.state_dict())
    return run.run_id


@pytest.mark.timeout(120)
def test_analyze_end_to_end_on_fake_tiny_runs(tmp_path):
    from sv_bench.cli import main
    from sv_bench.grids import get
    from sv.tracking import Tracker

    grid = get("tiny")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    tracker = Tracker(uri)
    data_id = grid.data_id(None)
    tasks = grid.stage1(1, data_id)
    meta_dir = tmp_path / "ds"
    meta_dir.mkdir()
    ranges = TABLE_I.copy()
    (meta_dir / "meta.json").write_text(json.dumps({
        "format": 1, "config": {"h": 0.05, "step_fraction": 0.5, "robots": list(grid.robots)},
        "sampling_ranges_rad": ranges.tolist(), "approximate_robots": list(grid.robots), "content_hash": "abc"}))
    data = tracker.start_run({"kind": "data"}, tags={"task_key": tasks[0].key, "dataset_path": str(meta_dir),
                                                     "dataset_hash": "abc"})
    data.end()
    nets = {}
    for seed, robot in ((0, "kuka"), (0, "sawyer"), (1, "wam")):  # kuka and sawyer: identical nets
        torch.manual_seed(seed)
        nets[robot] = SVNet()
    with torch.no_grad():
        nets["wam"].hidden[1].weight.mul_(3.0)  # a robot-specific W12
    ids = {}
    for t in tasks:
        if t.kind == "baseline" and t.datasize == grid.full_size:
            ids[t.target] = _log_baseline(tracker, t.key, nets[t.target])

    out = tmp_path / "analysis"
    rc = main(["analyze", "--grid", "tiny", "--tracking-uri", uri, "--out", str(out), "--increments", "3"])
    assert rc == 0
    for f in ("README.md", "table5.csv", "table5_W12.csv", "distance_proxy.csv", "neuron_proxy.csv", "claims.csv",
              "sv_sequences.csv", "weight_stats.csv", "fig5_weight_densities.png", "fig6_neuron_proxy.png"):
        assert (out / f).is_file(), f
    t5 = pd.read_csv(out / "table5.csv")
    ks_pair = t5[(t5["robot_a"] == "kuka") & (t5["robot_b"] == "sawyer")]
    assert np.allclose(ks_pair["p_value"], 1.0)
    w12 = t5[(t5["layer"] == "W12") & (t5["robot_b"] == "wam")]
    assert (w12["p_value"] < 1e-10).all()
    neuron = pd.read_csv(out / "neuron_proxy.csv")
    assert (neuron[neuron["robot"] == "sawyer"]["distance"] == 0).all()
    assert len(neuron) == 2 * sum(HIDDEN)
    prox = pd.read_csv(out / "distance_proxy.csv")
    assert set(prox["robot"]) == {"sawyer", "wam"} and (prox["proxy_true_litres"] > 0).all()
    seq = pd.read_csv(out / "sv_sequences.csv")
    assert len(seq) == 21 and (seq[["sv_kuka", "sv_sawyer", "sv_wam"]] > 0).all().all()
    readme = (out / "README.md").read_text()
    assert "built-in approximations" in readme and "Table V" in readme and "W12 is the most robot-specific" in readme
    assert f"kuka `{ids['kuka'][:8]}`;" in readme and "tuned" not in readme

    claims = pd.read_csv(out / "claims.csv")
    assert claims.iloc[0]["verdict"] == "holds"  # W12 was made robot-specific
    runs = tracker.find_runs({"kind": "analysis", "grid": "tiny"})
    assert len(runs) == 1
    arts = {a.path for a in tracker.client.list_artifacts(runs[0].run_id)}
    assert {"README.md", "table5.csv", "fig5_weight_densities.png"} <= arts
    assert set(HIDDEN_LAYERS) == {"W01", "W12", "W23"}

    # --tuned: a study of the full-data kuka baseline; the grid's tuned task (another key) is analysed instead.
    from sv_bench.tuned import resolve_tuned
    from tests.conftest import fake_study

    storage = f"sqlite:///{tmp_path}/tune.db"
    fake_study(storage, "kuka-full", datasize=grid.full_size, epochs=grid.epochs, dataset_hash="abc")
    tuning = resolve_tuned(grid, ["kuka-full"], storage, tracker, data_id)
    tuned_key = next(t.key for t in grid.stage1(1, data_id, tuning)
                     if t.kind == "baseline" and t.target == "kuka" and t.datasize == grid.full_size)
    cli = ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--increments", "3", "--tuned", "kuka-full",
           "--tune-storage", storage, "--out", str(tmp_path / "tuned")]
    assert main(cli) == 0  # not trained yet: listed as missing, and the untuned kuka net is not used in its place
    readme = (tmp_path / "tuned" / "README.md").read_text()
    assert f"`{tuned_key}`" in readme.split("Missing full-data baselines", 1)[1] and ids["kuka"][:8] not in readme
    tuned_id = _log_baseline(tracker, tuned_key, nets["wam"], {"sv_tuned_study": "kuka-full"})
    assert main(cli) == 0
    readme = (tmp_path / "tuned" / "README.md").read_text()
    assert f"kuka `{tuned_id[:8]}` (tuned by study `kuka-full`" in readme and "--tuned kuka-full" in readme
    w12 = pd.read_csv(tmp_path / "tuned" / "table5.csv")
    pair = w12[(w12["layer"] == "W12") & (w12["robot_a"] == "kuka") & (w12["robot_b"] == "wam")]
    assert np.allclose(pair["p_value"], 1.0)  # the tuned kuka net is the wam net here


# ---------------------------------------------------------------- --true-sv / --engine-only (fake runs, real engine)
def _fake_tiny_store(root, baselines: bool = True) -> str:
    """A store with the tiny grid's data run (meta.json of a fake dataset) and, with ``baselines``, a full-data
    baseline of every robot (untrained nets); its URI."""
    from sv_bench.grids import get
    from sv.tracking import Tracker

    grid = get("tiny")
    uri = f"sqlite:///{root}/mlflow.db"
    tracker = Tracker(uri)
    tasks = grid.stage1(1, grid.data_id(None))
    meta_dir = root / "ds"
    meta_dir.mkdir()
    (meta_dir / "meta.json").write_text(json.dumps({
        "format": 1, "config": {"h": 0.05, "step_fraction": 0.5, "robots": list(grid.robots)},
        "sampling_ranges_rad": TABLE_I.tolist(), "approximate_robots": list(grid.robots), "content_hash": "abc"}))
    tracker.start_run({"kind": "data"}, tags={"task_key": tasks[0].key, "dataset_path": str(meta_dir),
                                              "dataset_hash": "abc"}).end()
    if baselines:
        for i, t in enumerate(t for t in tasks if t.kind == "baseline" and t.datasize == grid.full_size):
            torch.manual_seed(i)
            _log_baseline(tracker, t.key, SVNet())
    return uri


@pytest.mark.timeout(120)
def test_true_sv_file_is_written_then_read_instead_of_the_engine(tmp_path, monkeypatch, capsys):
    import sv.analysis
    from sv_bench.reports import analysis
    from sv_bench.cli import main

    uri = _fake_tiny_store(tmp_path)
    sv_file = tmp_path / "svs" / "true.npz"
    sv_file.parent.mkdir()
    cli = ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--increments", "3", "--true-sv", str(sv_file)]
    assert main([*cli, "--out", str(tmp_path / "a1")]) == 0
    assert sorted(p.name for p in sv_file.parent.iterdir()) == ["true.npz"]  # written atomically: no .tmp left
    with np.load(sv_file) as f:
        assert f["pairs"].shape == (21, 14) and float(f["h"]) == 0.05 and float(f["step_fraction"]) == 0.5
        assert list(f["robots"]) == ["kuka", "wam", "sawyer"]
        written = {r: f[f"sv_{r}"] for r in ("kuka", "wam", "sawyer")}
    assert all(v.shape == (21,) and (v > 0).all() for v in written.values())
    seq = pd.read_csv(tmp_path / "a1" / "sv_sequences.csv")
    assert all(np.allclose(seq[f"sv_{r}"], v) for r, v in written.items())
    stamp = sv_file.stat().st_mtime_ns

    def no_engine(*a, **k):
        raise AssertionError("the engine ran although --true-sv FILE holds the SVs")

    # Both names: the analysis imports true_sv_sequences into its own module.
    monkeypatch.setattr(sv.analysis, "true_sv_sequences", no_engine)
    monkeypatch.setattr(analysis, "true_sv_sequences", no_engine)
    capsys.readouterr()
    assert main([*cli, "--out", str(tmp_path / "a2")]) == 0
    tables = sorted(p.name for p in (tmp_path / "a1").glob("*.csv"))
    assert {"table5.csv", "distance_proxy.csv", "sv_sequences.csv", "neuron_proxy.csv", "claims.csv"} <= set(tables)
    for name in tables:
        assert (tmp_path / "a2" / name).read_bytes() == (tmp_path / "a1" / name).read_bytes(), name
    assert "true SVs read from true.npz" in (tmp_path / "a2" / "README.md").read_text()
    assert sv_file.stat().st_mtime_ns == stamp  # read, not rewritten


@pytest.mark.timeout(120)
def test_engine_only_resolves_a_grid_files_urdf_arm_by_its_spec(tmp_path, capsys):
    """A URDF arm's name alone resolves nothing: the analysis takes the spec its dataset was made from."""
    import shutil

    from sv_bench.cli import main
    from sv_bench.grid_files import grid_toml
    from sv_bench.grids import get

    from sv.robots.catalogue import BUILTIN_DIR

    uri = _fake_tiny_store(tmp_path, baselines=False)  # a store; its data run is the tiny grid's, not this one's
    shutil.copy(BUILTIN_DIR / "kuka.urdf", tmp_path / "k2.urdf")
    grid_file = tmp_path / "mine.toml"
    grid_file.write_text(grid_toml(get("tiny")).replace('name = "tiny"', 'name = "mine"').replace(
        '"wam"]', '"k2=k2.urdf:iiwa_link_0:iiwa_link_ee"]'))
    sv_file = tmp_path / "true.npz"
    assert main([str(a) for a in ["analyze", "--grid", grid_file, "--tracking-uri", uri, "--engine-only",
                                  "--increments", "1", "--true-sv", sv_file]]) == 0, capsys.readouterr().err
    with np.load(sv_file) as f:
        assert sorted(f["robots"]) == ["k2", "kuka", "sawyer"]
        assert np.array_equal(f["sv_k2"], f["sv_kuka"]) and (f["sv_k2"] > 0).all()  # the same URDF, swept alike


@pytest.mark.timeout(120)
def test_true_sv_file_of_other_sweeps_is_refused(tmp_path, capsys):
    from sv_bench.cli import main

    uri = _fake_tiny_store(tmp_path)
    sv_file = tmp_path / "true.npz"
    base = ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--true-sv", sv_file]
    assert main([str(a) for a in [*base, "--engine-only", "--increments", "1"]]) == 0
    capsys.readouterr()
    with np.load(sv_file) as f:
        saved = {k: f[k] for k in f.files}
    error = refused(capsys, [*base, "--increments", "2", "--out", tmp_path / "a"])  # other pairs
    assert re.search(r"--true-sv .*true\.npz: made for other sweeps, h, step fraction, estimator, link grids or robots "
                     r"\(kuka, wam, sawyer; count\); delete it to recompute", error), error
    assert refused(capsys, [*base, "--increments", "1", "--fixed", "midpoint", "--out", tmp_path / "b"]) == error
    for changes in ({"h": np.float64(0.02)}, {"step_fraction": np.float64(0.25)}, {"robots": np.array(["kuka", "wam"])},
                    {"estimator": np.array("fraction")}, {"link_division": np.int64(8)}):
        other = tmp_path / "other.npz"
        np.savez(other, **{**saved, **changes})
        error = refused(capsys, [*base[:-1], other, "--increments", "1", "--out", tmp_path / "c"])
        assert "made for other sweeps" in error and "other.npz" in error, (changes, error)
    assert main([str(a) for a in [*base, "--increments", "1", "--out", tmp_path / "ok"]]) == 0  # its own options


def test_garbage_true_sv_file_is_refused_before_the_store(tmp_path, monkeypatch, capsys):
    from sv_bench.reports.analysis import check_true_sv_file

    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.npz"
    bad.write_text("not an archive\n")
    with pytest.raises(ConfigError, match=r"--true-sv .*bad\.npz: not a \.npz of true SVs \(\w+\); delete it"):
        check_true_sv_file(bad)
    partial = tmp_path / "partial.npz"
    np.savez(partial, pairs=np.zeros((7, 14)))
    with pytest.raises(ConfigError, match=r"partial\.npz: not a \.npz of true SVs \(no h, step_fraction, robots\)"):
        check_true_sv_file(partial)
    npy = tmp_path / "array.npz"
    with open(npy, "wb") as f:  # a .npy under an .npz name
        np.save(f, np.zeros(3))
    with pytest.raises(ConfigError, match=r"array\.npz: not a \.npz of true SVs"):
        check_true_sv_file(npy)
    uri = f"sqlite:///{tmp_path}/none.db"  # no store: the file is checked first
    for path in (bad, partial):
        for extra in ([], ["--engine-only"]):
            error = refused(capsys, ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--true-sv", path,
                                             "--out", tmp_path / "ana", *extra])
            assert f"--true-sv {path}: not a .npz of true SVs" in error, error
    assert bad.read_text() == "not an archive\n"  # refused, never overwritten
    # A new file that could not be written is refused before the store and the engine, not after them.
    for path, match in ((bad / "sub" / "sv.npz", r"cannot be written: cannot create folder .*\(Not a directory\)"),
                        (tmp_path, r"is a folder, not a \.npz file")):
        with pytest.raises(ConfigError, match=match):
            check_true_sv_file(path)
        for extra in ([], ["--engine-only"]):
            error = refused(capsys, ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--true-sv", path,
                                             "--out", tmp_path / "ana", *extra])
            assert error.startswith(f"sv-bench: error: --true-sv {path}: ") and re.search(match, error), error
    check_true_sv_file(tmp_path / "new" / "sv.npz")  # a folder that can be made is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["array.npz", "bad.npz", "partial.npz"]


@pytest.mark.timeout(120)
def test_engine_only_writes_the_file_without_baselines(tmp_path, monkeypatch, capsys):
    from sv_bench.cli import main
    from sv.tracking import Tracker

    monkeypatch.chdir(tmp_path)
    uri = _fake_tiny_store(tmp_path, baselines=False)  # only the data run
    runs = len(Tracker(uri).find_runs({}, status=None))
    assert "--engine-only needs --true-sv FILE" in refused(
        capsys, ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--engine-only"])
    sv_file = tmp_path / "new" / "true.npz"  # its folder is made
    assert main(["analyze", "--grid", "tiny", "--tracking-uri", uri, "--increments", "2", "--engine-only",
                 "--true-sv", str(sv_file)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(sv_file)
    with np.load(sv_file) as f:
        assert f["pairs"].shape == (14, 14) and list(f["robots"]) == ["kuka", "wam", "sawyer"]
        assert all(f[f"sv_{r}"].shape == (14,) and (f[f"sv_{r}"] > 0).all() for r in ("kuka", "wam", "sawyer"))
    assert not (tmp_path / "reports").exists()  # no analysis folder
    assert len(Tracker(uri).find_runs({}, status=None)) == runs  # nothing logged
    # The analysis itself still needs the baselines.
    assert "no finished full-data baseline" in refused(
        capsys, ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--increments", "2", "--true-sv", sv_file])


@pytest.mark.timeout(120)
def test_true_svs_use_the_datasets_estimator(tmp_path, capsys):
    """A dataset made with the fraction estimator is analysed against fraction SVs, not the default's counts."""
    from sv_bench.cli import main

    uri = _fake_tiny_store(tmp_path, baselines=False)
    files = {}
    for estimator in ("count", "fraction"):
        meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
        meta["config"]["estimator"] = estimator
        (tmp_path / "ds" / "meta.json").write_text(json.dumps(meta))
        files[estimator] = tmp_path / f"{estimator}.npz"
        assert main([str(a) for a in ["analyze", "--grid", "tiny", "--tracking-uri", uri, "--engine-only",
                                      "--increments", "1", "--true-sv", files[estimator]]]) == 0, capsys.readouterr().err
    with np.load(files["count"]) as c, np.load(files["fraction"]) as f:
        assert str(c["estimator"]) == "count" and str(f["estimator"]) == "fraction"
        assert np.array_equal(c["pairs"], f["pairs"])
        assert not np.allclose(c["sv_kuka"], f["sv_kuka"], rtol=1e-3)  # the estimators differ at h = 0.05


def test_a_damaged_meta_json_is_an_error_and_an_absent_dataset_falls_back_to_the_grid(tmp_path, capsys):
    from sv_bench.grids import get
    from sv_bench.reports.analysis import _dataset_info

    from sv.errors import DatasetError
    from sv.tracking import Tracker

    uri = _fake_tiny_store(tmp_path, baselines=False)
    grid, tracker = get("tiny"), Tracker(uri, create=False)
    assert _dataset_info(tracker, grid, grid.data_id(None), None)["source"].endswith("ds/meta.json")
    (tmp_path / "ds" / "meta.json").write_text('{"config": {}}')  # no format: not a dataset's metadata
    with pytest.raises(DatasetError, match=r"ds/meta\.json: not an sv-bench dataset metadata file"):
        _dataset_info(tracker, grid, grid.data_id(None), None)
    (tmp_path / "ds" / "meta.json").unlink()
    (tmp_path / "ds").rmdir()  # the dataset made on another host
    info = _dataset_info(tracker, grid, grid.data_id(None), None)
    assert info["source"].startswith("grid spec (the dataset folder") and info["h"] == grid.data.h
