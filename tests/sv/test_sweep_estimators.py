"""The sub-voxel ("fraction") SV estimator against closed forms, beside the default ("count").

A bar a few voxels thick is where counting voxel centres fails: its volume jumps by whole
layers with the grid phase. Errors are RMS over a fixed set of random grid phases.
Measured (CPU, these phases, estimator revision 4: h/4 link grids with the margin the ramp needs): static bar
0.055 m thick, fraction RMS 12.6 / 3.3 / 0.66 % at h = 0.04 / 0.02 / 0.01 (its lattice-aligned edges: the
worst case), count 43 / 11 / 9.1 %; the bar of the issue turned 1 rad about a joint at h = 0.02: fraction
within 1.8 % at every phase, count off by up to 22 %.
"""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sv_bench.perf.sv_estimators import rotating_rect_area
from sv_bench.perf.thin_parts import plate_error

from sv.errors import ConfigError
from sv.robots.solids import voxelize_link
from sv.robots.urdf import Geometry, MovingLink, load_robot
from sv.sweep import (
    LINK_DIVISIONS,
    Grid,
    SweepConfig,
    SweptVolumeEngine,
    footprint,
    link_margin,
    robot_shapes,
    sweep_poses,
)
from tests.conftest import write_urdf

HS = (0.04, 0.02, 0.01)
PHASES = np.random.default_rng(7).random((8, 3))  # in voxels
BAR = (0.3, 0.1, 0.05)  # the issue's bar: 0.05 m thick along the joint axis (z)
X0, THETA = 0.05, 1.0  # bar spans x in [X0, X0 + 0.3]; turned through [0, THETA] about z


def _solid(kind, size, h, estimator, origin=None, margin=None):
    """The body's link grid at the engine's pitch and margin for ``estimator`` (h / LINK_DIVISIONS[estimator])."""
    origin = np.eye(4) if origin is None else origin
    margin = link_margin(SweepConfig(h=h, estimator=estimator)) if margin is None else margin
    return voxelize_link(MovingLink("body", 0, np.eye(4), (Geometry(kind, origin, size),)), h / LINK_DIVISIONS[estimator],
                         margin)


def _errors(solid, poses, grid, want, estimator):
    got = sweep_poses([solid], [poses] * len(PHASES), grid, device="cpu", phases=PHASES * grid.h, estimator=estimator)
    return (got - want) / want


def _rms(e):
    return float(np.sqrt(np.mean(np.square(e))))


def test_closed_form_of_the_rotating_rectangle():
    assert rotating_rect_area(0.05, 0.35, 0.1, 0.0) == pytest.approx(0.03, rel=1e-9)
    # A full turn sweeps the annulus between the nearest point (r = x0) and the far corner.
    full = rotating_rect_area(0.05, 0.35, 0.1, 2 * math.pi - 1e-9)
    assert full == pytest.approx(math.pi * (0.35**2 + 0.05**2 - 0.05**2), rel=1e-6)


def _rotating_bar(h, estimator, thickness=BAR[2]):
    a, b = BAR[0], BAR[1]
    origin = np.eye(4)
    origin[0, 3] = X0 + a / 2
    solid = _solid("box", (a, b, thickness), h, estimator, origin)
    reach = math.hypot(X0 + a, b / 2) + h
    n = math.ceil(THETA * reach / (0.5 * h))  # the engine's step rule: <= h/2 per step
    poses = np.tile(np.eye(4), (n + 1, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, THETA, n + 1), [0, 0, 1])).as_matrix()
    want = rotating_rect_area(X0, X0 + a, b, THETA) * thickness * 1000
    return solid, poses[:, None], Grid.around(np.zeros(3), reach + h, h), want


def test_rotating_bar_within_3_percent_at_any_phase():
    fraction = _errors(*_rotating_bar(0.02, "fraction"), "fraction")
    count = _errors(*_rotating_bar(0.02, "count"), "count")
    assert np.abs(fraction).max() < 0.03, fraction
    assert np.abs(count).max() > 0.10, count  # what the issue reports for counting: whole layers


@pytest.mark.parametrize("t, worst", [(0.02, 0.015), (0.01, 0.03)])
def test_a_plate_as_thin_as_a_voxel_or_half_swept_through_itself(t, worst):
    """The minimum over time of a part's signed distance never goes below minus half its thickness, so the ramp
    alone counted the inside of a thin part's sweep as 1/2 + t / 2h per voxel: a plate h thick moved 0.2 m along
    its normal came out 13.5 % short (phase mean), h/2 thick 36 %. Voxels whose centre and six neighbours were
    swept through count whole (revision 4: -4.1 % and -14.2 % left, the sweep's boundary layer); there the depth
    the outside neighbours see replaces the pinned minimum (revision 5: -0.70 % and -1.68 % measured)."""
    e = plate_error(t, LINK_DIVISIONS["fraction"], 0.5)  # h = 0.02, moved 0.2 m at the engine's step rule
    assert abs(e) < worst, e


def test_a_plate_thinner_than_a_quarter_voxel_needs_finer_steps_and_link_grids():
    """A plate h/4 thick moved along its normal in steps of h/2 (the default step rule) leaves voxel centres between
    two steps that no step comes near, and its h/4 link grid (one pitch thick) rounds it off: -43.6 % (phase mean)
    measured; steps of h/4 (`--step-fraction 0.25`) -22.7 %; with link grids at h/8 as well (`--link-division 8`)
    -0.82 %. Either alone is not enough (h/8 grids at the default step: -37.6 %)."""
    err = {(n, f): plate_error(0.005, n, f) for n, f in ((4, 0.5), (4, 0.25), (8, 0.5), (8, 0.25))}
    assert err[4, 0.5] < -0.30 and err[8, 0.5] < -0.30 and err[4, 0.25] < -0.15, err
    assert abs(err[8, 0.25]) < 0.02, err


@pytest.mark.parametrize("division", [4, 8])
def test_fraction_does_not_depend_on_the_link_grids_margin(division):
    """The ramp reads distances up to h/2 outside a face, so the link grid must reach that far: with the
    engine's margin (``link_margin``) a wider one changes nothing; with 2 pitches (what h/2 grids need) the
    ramp was cut off 3h/8 (h/4 grids) or 3h/16 (h/8) outside the faces on the grid's box."""
    h, size = 0.02, (0.3, 0.1, 0.055)
    grid = Grid.around(np.zeros(3), 0.25, h)
    poses = np.eye(4)[None, None]
    cfg = SweepConfig(h=h, estimator="fraction", link_division=division)

    def sv(margin):
        body = MovingLink("body", 0, np.eye(4), (Geometry("box", np.eye(4), size),))
        solid = voxelize_link(body, h / division, margin)
        return sweep_poses([solid], [poses] * len(PHASES), grid, device="cpu", phases=PHASES * h, estimator="fraction")

    engine, wider, two = sv(link_margin(cfg)), sv(link_margin(cfg) + 3), sv(2)
    np.testing.assert_allclose(engine, wider, rtol=1e-6)  # float32 samples of the same lattice
    assert np.abs(two - engine).max() / engine.mean() > 2e-3  # the cut-off the margin removes


def test_rotating_bar_through_the_engine(tmp_path):
    a, b, c = BAR
    path = write_urdf(tmp_path / "bar.urdf", [{"geometry": f'<box size="{a} {b} {c}"/>', "geom_xyz": f"{X0 + a / 2} 0 0"}])
    robot = load_robot(path, "base", "l1")
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu", estimator="fraction"))
    got = engine.volumes(np.array([[0.0, THETA], [-0.4, -0.4 + THETA]]))
    want = rotating_rect_area(X0, X0 + a, b, THETA) * c * 1000
    np.testing.assert_allclose(got, want, rtol=0.03)


def test_static_bar_error_order():
    # 0.055 m: 1.4, 2.75 and 5.5 voxels thick, never a whole number of layers.
    size = (0.3, 0.1, 0.055)
    want = math.prod(size) * 1000
    pose = np.eye(4)[None, None]
    err = {est: [_rms(_errors(_solid("box", size, h, est), pose, Grid.around(np.zeros(3), 0.25, h), want, est)) for h in HS]
           for est in ("fraction", "count")}
    f, c = err["fraction"], err["count"]
    assert f[0] > f[1] > f[2] and f[0] / f[2] > 10, f  # second order: 16x for h / 4 (measured 15.6x)
    assert c[0] / c[2] < 6, c  # first order: 4x (measured 4.1x)
    assert f[2] < 0.01 and c[2] > 4 * f[2], (f, c)


def test_rotating_bar_error_order():
    err = {est: [_rms(_errors(*_rotating_bar(h, est, 0.055), est)) for h in HS] for est in ("fraction", "count")}
    f, c = err["fraction"], err["count"]
    assert f[0] > f[1] > f[2] and f[0] / f[2] > 10, f
    assert all(fi < ci for fi, ci in zip(f, c)), (f, c)


DIRECTION = np.array([1.0, 0.37, 0.23]) / np.linalg.norm([1.0, 0.37, 0.23])


def test_sphere_segment_error_order():
    r, L = 0.1, 0.3
    want = (4 / 3 * math.pi * r**3 + math.pi * r**2 * L) * 1000
    err = {}
    for est in ("fraction", "count"):
        err[est] = []
        for h in HS:
            n = math.ceil(L / (0.5 * h))
            poses = np.tile(np.eye(4), (n + 1, 1, 1))
            poses[:, :3, 3] = np.linspace(0, L, n + 1)[:, None] * DIRECTION
            grid = Grid.around(DIRECTION * L / 2, L / 2 + r + h, h)
            err[est].append(_rms(_errors(_solid("sphere", (r,), h, est), poses[:, None], grid, want, est)))
    f, c = err["fraction"], err["count"]
    assert f[0] / f[2] > 10 and f[2] < 0.001, f  # measured 0.38 / 0.11 / 0.023 %
    assert all(fi < ci for fi, ci in zip(f, c)), (f, c)


def _two_link_arm(tmp_path):
    path = write_urdf(tmp_path / "arm.urdf", [
        {"geometry": '<box size="0.3 0.08 0.05"/>', "geom_xyz": "0.15 0 0"},
        {"geometry": '<cylinder radius="0.03" length="0.25"/>', "xyz": "0.3 0 0", "axis": "0 1 0",
         "geom_xyz": "0 0 0.12"},
    ])
    return load_robot(path, "base", "l2")


def test_fraction_sv_is_continuous_in_the_pair(tmp_path):
    # A 1e-6 rad change of any joint of either configuration moves the fraction SV by far less than
    # its stated error (3 % at h = 0.02); counting, whose grid phase hashes the pair, jumps by layers.
    robot = _two_link_arm(tmp_path)
    base = np.array([[0.1, -0.3, 0.9, 0.4], [-1.2, 0.5, -0.6, 1.1]])
    moved = np.concatenate([base + 1e-6 * np.eye(4)[j] for j in range(4)])
    jumps = {}
    for est in ("fraction", "count"):
        engine = SweptVolumeEngine(robot, SweepConfig(device="cpu", estimator=est))
        sv0, sv1 = engine.volumes(base), engine.volumes(moved).reshape(4, len(base))
        jumps[est] = float(np.max(np.abs(sv1 - sv0) / sv0))
    assert jumps["fraction"] < 1e-4, jumps
    assert jumps["count"] > 1e-3, jumps  # the check can fail: the default estimator does


def test_estimator_option_and_memory(tmp_path):
    with pytest.raises(ConfigError, match="estimator must be one of count, fraction"):
        SweepConfig(estimator="area")
    assert SweepConfig().estimator == "count"  # the default: old datasets stay reproducible
    robot = _two_link_arm(tmp_path)
    shapes = robot_shapes(robot)
    count = footprint(robot, SweepConfig(), "cpu", shapes, pairs_per_call=1)
    frac = footprint(robot, SweepConfig(estimator="fraction"), "cpu", shapes, pairs_per_call=1)
    grid = lambda fp: next(b for p in fp.phases for w, b in p if "grid of" in w)
    assert grid(frac) / grid(count) == pytest.approx(32, rel=0.01)  # float32 per voxel instead of one bit
    engine = SweptVolumeEngine(robot, SweepConfig(device="cpu", estimator="fraction", grid_bytes=64 << 20))
    assert engine.chunk == (64 << 20) // (engine.grid.cells * 4 + 8 * engine.grid.dims[0])
    assert engine.memory_bound() <= (64 << 20) + 64 * 2**20  # grids within the budget, plus steps and solids


def test_fraction_link_grids_are_finer_and_its_dataset_keys_follow_its_revision(tmp_path, monkeypatch):
    from dataclasses import replace

    from sv.datasets.generate import DataConfig, plan
    from sv.sweep import ESTIMATOR_REVISIONS

    robot = _two_link_arm(tmp_path)
    for est, div in (("count", 2), ("fraction", 4)):
        engine = SweptVolumeEngine(robot, SweepConfig(h=0.02, device="cpu", estimator=est))
        assert {s.pitch for s in engine.solids} == {0.02 / div}, est
    engine = SweptVolumeEngine(robot, SweepConfig(h=0.02, device="cpu", estimator="fraction", link_division=2))
    assert {s.pitch for s in engine.solids} == {0.01}  # a benchmark's reference may ask for another pitch
    with pytest.raises(ConfigError, match=r"link_division must be a positive integer, got 0"):
        SweepConfig(link_division=0)
    count = DataConfig(robots=("kuka", "wam"), n_train=5, n_eval=2)
    fraction = replace(count, estimator="fraction")
    keys = plan(count).key, plan(fraction).key
    monkeypatch.setitem(ESTIMATOR_REVISIONS, "count", 99)  # the default estimator's keys never carry it
    monkeypatch.setitem(ESTIMATOR_REVISIONS, "fraction", 99)
    assert plan(count).key == keys[0] and plan(fraction).key != keys[1]


def test_distance_keys_order_like_the_floats_and_decode_exactly_in_the_kernels_too():
    """The fraction keeps its per-voxel minimum as int32 keys (an int atomic_min on a GPU, not a float CAS loop)."""
    import warp as wp

    from sv.sweep import distance_keys, key_distances
    from sv_kernels.fraction import distance_key, key_distance

    d = np.concatenate([np.random.default_rng(3).normal(0, 0.02, 5000), [0.0, -1e-30, 1e-30, -0.01, 0.02, -0.02]])
    d = d.astype(np.float32)
    keys = distance_keys(d)
    assert keys.dtype == np.int32 and np.array_equal(key_distances(keys).view(np.int32), d.view(np.int32))
    order = np.argsort(keys, kind="stable")
    assert np.all(np.diff(d[order]) >= 0)  # the int order is the float order

    @wp.kernel
    def roundtrip(x: wp.array(dtype=wp.float32), k: wp.array(dtype=wp.int32), back: wp.array(dtype=wp.float32),
                  low: wp.array(dtype=wp.int32)):
        i = wp.tid()
        k[i] = distance_key(x[i])
        back[i] = key_distance(k[i])
        wp.atomic_min(low, 0, k[i])

    x = wp.array(d, dtype=wp.float32, device="cpu")
    k, back = wp.zeros(len(d), dtype=wp.int32, device="cpu"), wp.zeros(len(d), dtype=wp.float32, device="cpu")
    low = wp.array(distance_keys(np.array([1.0])), dtype=wp.int32, device="cpu")
    wp.launch(roundtrip, dim=len(d), inputs=[x, k, back, low], device="cpu")
    assert np.array_equal(k.numpy(), keys) and np.array_equal(back.numpy().view(np.int32), d.view(np.int32))
    assert key_distances(low.numpy())[0] == d.min()
