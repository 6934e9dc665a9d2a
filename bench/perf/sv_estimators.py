"""SV estimators ("count", "fraction") against closed forms, their speed, and Warp's own swept-volume field.

    python -m sv_bench.perf.sv_estimators [--hs 0.04,0.02,0.01] [--phases 8] [--device cpu] [--peer-hs 0.04,0.02] [--json OUT]

1. Convergence on CAD-free shapes with closed forms: RMS and max relative error over random grid phases.
2. SV/s of the engine on the built-in (primitive) Kuka, 20 Table I pairs, per device (CPU; CUDA when present).
3. The peer, ``warp.geometry.swept_volume_field`` / ``swept_volume_mesh`` (warp-lang 1.19), on the same
   poses: its exact-mesh signed distance at our voxel centres (counted, and as fractions) and its
   marching-cubes mesh's volume.
4. With $SV_BENCH_ROBOTS_DIR: the CAD arms, each h against h = min(hs) (or --cad-reference-h), both
   estimators (``--fraction-divisions 4,3``: fraction with link grids at h/4 and h/3, rows "fraction" and
   "fraction h/3"), and the accuracy-per-speed curve over the arms (table; --plot draws it).
Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import quad
from scipy.spatial.transform import Rotation

from sv.robots.catalogue import PAPER_ROBOTS, resolve
from sv.robots.limits import TABLE_I
from sv.robots.solids import voxelize_link
from sv.robots.urdf import Geometry, MovingLink
from sv.sweep import (
    ESTIMATOR_REVISIONS,
    ESTIMATORS,
    LINK_DIVISIONS,
    Grid,
    SweepConfig,
    SweptVolumeEngine,
    link_margin,
    resolve_device,
    sweep_poses,
    warp_runtime,
)
from sv.trajectories import sample_pairs

# The Table I pairs of the throughput and CAD runs (engine_convergence draws the same ones).
PAIRS_SEED = 777
DIRECTION = np.array([1.0, 0.37, 0.23]) / np.linalg.norm([1.0, 0.37, 0.23])


def rotating_rect_area(x0, x1, w, theta):
    """Area swept by [x0, x1] x [-w/2, w/2] (x0 > 0) turned about the origin through [0, theta].

    At radius rho the rectangle covers the angles a <= |phi| <= b; turning sweeps [a, b + theta] and
    [-b, -a + theta], which merge when theta >= 2a. The 1-D integral is done to 1e-13.
    """
    def measure(rho):
        a = math.acos(min(1.0, x1 / rho))
        b = min(math.acos(min(1.0, x0 / rho)), math.asin(min(1.0, w / (2 * rho))))
        if a >= b:
            return 0.0
        return min(2 * math.pi, 2 * b + theta if theta >= 2 * a else 2 * (b - a + theta))

    rmax = math.hypot(x1, w / 2)
    kinks = [p for p in (x1, w / 2, math.hypot(x0, w / 2)) if x0 < p < rmax]
    return quad(lambda r: r * measure(r), x0, rmax, points=kinks, limit=200, epsabs=1e-13)[0]


def _steps(travel: float, h: float) -> int:
    return math.ceil(travel / (0.5 * h))  # the engine's rule: no point moves more than h/2 a step


def shapes(h: float) -> dict:
    """name -> (geometry or a tuple of them (one rigid body), poses (S, 4, 4), grid, closed-form litres)."""
    out = {}
    size = (0.3, 0.1, 0.055)
    out["static bar 0.3x0.1x0.055"] = (Geometry("box", np.eye(4), size), np.eye(4)[None],
                                       Grid.around(np.zeros(3), 0.25, h), math.prod(size) * 1000)
    a, b, c, x0, theta = 0.3, 0.1, 0.05, 0.05, 1.0
    origin = np.eye(4)
    origin[0, 3] = x0 + a / 2
    reach = math.hypot(x0 + a, b / 2) + h
    n = _steps(theta * reach, h)
    poses = np.tile(np.eye(4), (n + 1, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.linspace(0, theta, n + 1), [0, 0, 1])).as_matrix()
    out["bar 0.05 thick turned 1 rad"] = (Geometry("box", origin, (a, b, c)), poses, Grid.around(np.zeros(3), reach + h, h),
                                          rotating_rect_area(x0, x0 + a, b, theta) * c * 1000)
    r, L = 0.1, 0.3
    n = _steps(L, h)
    poses = np.tile(np.eye(4), (n + 1, 1, 1))
    poses[:, :3, 3] = np.linspace(0, L, n + 1)[:, None] * DIRECTION
    out["sphere r=0.1 along 0.3"] = (Geometry("sphere", np.eye(4), (r,)), poses, Grid.around(DIRECTION * L / 2, L / 2 + r + h, h),
                                     (4 / 3 * math.pi * r**3 + math.pi * r**2 * L) * 1000)
    # Concave creases and a narrow gap, where a plane fitted to outside distances is too deep (the depth fit's
    # worst case): an L of two bars and a block 0.0275 m above its foot, static, tilted off the grid axes.
    boxes = (((0.15, 0, 0.0275), (0.3, 0.1, 0.055)), ((0.0275, 0, 0.155), (0.055, 0.1, 0.2)), ((0.2, 0, 0.105), (0.03, 0.1, 0.045)))
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_euler("xyz", [0.3, 0.5, 0.7]).as_matrix()
    out["L bracket + block, tilted"] = (tuple(Geometry("box", _at(xyz), size) for xyz, size in boxes), tilt[None],
                                        Grid.around(tilt[:3, :3] @ np.array([0.15, 0, 0.13]), 0.35, h),
                                        sum(math.prod(size) for _, size in boxes) * 1000)
    return out


def _at(xyz) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = xyz
    return m


def convergence(hs, n_phases, device) -> list[dict]:
    rows = []
    phases = np.random.default_rng(7).random((n_phases, 3))
    for h in hs:
        for name, (geom, poses, grid, want) in shapes(h).items():
            for est in ESTIMATORS:
                solid = _solid(geom, h, est)
                got = sweep_poses([solid], [poses[:, None]] * n_phases, grid, device=device, phases=phases * h, estimator=est)
                e = (got - want) / want
                rows.append({"shape": name, "h": h, "estimator": est, "want_l": want, "rms_rel": float(np.sqrt(np.mean(e**2))),
                             "max_rel": float(np.abs(e).max()), "mean_rel": float(e.mean())})
    return rows


def throughput(device: str, n: int, h: float) -> list[dict]:
    robot = resolve("kuka")  # built-in primitive approximation: no CAD needed
    pairs = sample_pairs(n, TABLE_I, seed=PAIRS_SEED)
    rows = []
    for est in ESTIMATORS:
        engine = SweptVolumeEngine(robot, SweepConfig(h=h, device=device, estimator=est))
        engine.volumes(pairs[:1])  # compiles the kernels
        t0 = time.perf_counter()
        sv = engine.volumes(pairs)
        dt = time.perf_counter() - t0
        rows.append({"device": device, "estimator": est, "h": h, "pairs": n, "seconds": dt, "sv_per_s": n / dt,
                     "mean_sv_l": float(sv.mean()), "chunk": engine.chunk, "memory_bound_mib": engine.memory_bound() / 2**20})
    return rows


def _mesh(geom):
    import trimesh

    if isinstance(geom, tuple):  # one body of several parts: their meshes together (winding numbers add up)
        return trimesh.util.concatenate([_mesh(g) for g in geom])
    if geom.kind == "box":
        m = trimesh.creation.box(extents=geom.size)
    else:
        m = trimesh.creation.icosphere(subdivisions=4, radius=geom.size[0])  # 5120 faces: 0.03 % short in volume
    m.apply_transform(geom.origin)
    return m


def peer(hs, device) -> list[dict]:
    """warp.geometry's swept-volume field on our voxel centres, and its marching-cubes mesh volume."""
    wp = warp_runtime(device)
    try:
        from warp.geometry import (
            SweptVolumeSignMode,
            swept_volume_field,
            swept_volume_mesh,
        )
    except ImportError:
        return []
    from sv.sweep import matrices_to_transforms

    rows = []
    for h in hs:
        for name, (geom, poses, grid, want) in shapes(h).items():
            m = _mesh(geom)
            wm = wp.Mesh(wp.array(np.asarray(m.vertices, np.float32), dtype=wp.vec3, device=device),
                         wp.array(np.asarray(m.faces, np.int32).ravel(), dtype=wp.int32, device=device),
                         support_winding_number=True)
            xf = matrices_to_transforms(poses).astype(np.float32)[None]  # (1 mesh, S, 7)
            lower = grid.origin + 0.5 * h  # nodes at our voxel centres (phase 0)
            upper = lower + (np.array(grid.dims) - 1) * h
            def field_once():
                field, _, _ = swept_volume_field([wm], xf, resolution=grid.dims, lower=tuple(lower), upper=tuple(upper),
                                                 sign_mode=SweptVolumeSignMode.WINDING_NUMBER, device=device)
                return field.numpy()

            t0 = time.perf_counter()
            d = field_once()  # the first call of a run also compiles the peer's kernels
            dt = time.perf_counter() - t0
            warm_peer = _warm_seconds(field_once)
            ours = {}
            for est in ESTIMATORS:  # the link grid is built once per robot, like the peer's mesh: timed apart
                t1 = time.perf_counter()
                solid = _solid(geom, h, est)
                ours[f"ours_{est}_build_seconds"] = time.perf_counter() - t1
                ours[f"ours_{est}_seconds"] = _warm_seconds(
                    lambda est=est, solid=solid: sweep_poses([solid], [poses[:, None]], grid, device=device, estimator=est))
            count = float((d <= 0).sum()) * h**3 * 1000
            frac = float(np.clip(0.5 - d / h, 0, 1).sum()) * h**3 * 1000
            verts, idx = swept_volume_mesh([wm], xf, voxel_size=h, device=device)
            v, f = verts.numpy().astype(np.float64), idx.numpy().reshape(-1, 3)
            mesh_l = float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6) * 1000
            for est, got in (("peer field, centres <= 0", count), ("peer field, fraction", frac), ("peer mesh (marching cubes)", mesh_l)):
                rows.append({"shape": name, "h": h, "estimator": est, "rel": (got - want) / want,
                             "field_seconds": dt, "peer_warm_seconds": warm_peer, **ours})
    return rows


def _warm_seconds(fn, repeats: int = 3) -> float:
    """Median wall time of ``fn()`` after one untimed call (compiles and caches out of the figure)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _solid(geom, h: float, est: str):
    """The engine's link grid of a shape for estimator ``est`` at voxel size ``h``."""
    parts = geom if isinstance(geom, tuple) else (geom,)
    return voxelize_link(MovingLink("body", 0, np.eye(4), parts), h / LINK_DIVISIONS[est],
                         link_margin(SweepConfig(h=h, estimator=est)))


def _reference(name, robot, pairs, ref_h, device, cache_dir, ref_cache: Path | None) -> np.ndarray:
    """Per-pair SVs of the CAD reference (fraction at ``ref_h`` with h/2 link grids), read from or added to
    ``ref_cache`` (JSON): the reference takes minutes per arm and does not change between runs of this script."""
    key = f"{name} h={ref_h} pairs={len(pairs)} seed={PAIRS_SEED} fraction-revision={ESTIMATOR_REVISIONS['fraction']}"
    cached = json.loads(ref_cache.read_text()) if ref_cache is not None and ref_cache.exists() else {}
    if key in cached:
        return np.array(cached[key])
    cfg = SweepConfig(h=ref_h, device=device, estimator="fraction", link_division=2)
    ref = SweptVolumeEngine(robot, cfg, cache_dir).volumes(pairs)
    if ref_cache is not None:
        cached[key] = ref.tolist()
        ref_cache.write_text(json.dumps(cached, indent=1))
    return ref


def variants(divisions=None) -> list[tuple[str, str, int | None]]:
    """(label, estimator, link division) of the CAD runs: count, then fraction at each link division of
    ``divisions`` (None: its default, LINK_DIVISIONS, labelled by the plain name; others "fraction h/D")."""
    out = [("count", "count", None)]
    for d in divisions or [None]:
        plain = d is None or d == LINK_DIVISIONS["fraction"]
        out.append(("fraction" if plain else f"fraction h/{d}", "fraction", None if plain else d))
    return out


def cad(hs, robots_dir, device, n, robots, cache_dir, ref_h=None, ref_cache=None, repeats=1,
        divisions=None) -> list[dict]:
    """Each estimator (``variants(divisions)``) at each h against a reference: ``ref_h`` (fraction with h/2 link
    grids, which fit in memory at a tiny h), else the estimator itself at the smallest h. Also SV/s of each run
    (the median of ``repeats`` timed passes over the pairs, after one warm-up pair)."""
    pairs = sample_pairs(n, TABLE_I, seed=PAIRS_SEED)
    rows = []
    for name in robots:
        robot = resolve(name, robots_dir=robots_dir)
        ref = None
        if ref_h is not None:
            ref = _reference(name, robot, pairs, ref_h, device, cache_dir, ref_cache)
            print(f"{name} reference h = {ref_h}: done", file=sys.stderr, flush=True)
            rows.append({"robot": name, "estimator": "fraction, link grids h/2 (reference)", "h": ref_h,
                         "mean_sv_l": float(ref.mean()), "mean_rel_diff": 0.0, "max_rel_diff": 0.0, "mean_signed": 0.0})
        for label, est, division in variants(divisions):
            sv, rate = {}, {}
            for h in hs:
                cfg = SweepConfig(h=h, device=device, estimator=est, link_division=division)
                engine = SweptVolumeEngine(robot, cfg, cache_dir)
                engine.volumes(pairs[:1])  # solids made, kernels compiled: the rate is the sweep's
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    sv[h] = engine.volumes(pairs)
                    times.append(time.perf_counter() - t0)
                rate[h] = len(pairs) / float(np.median(times))
            print(f"{name} {label}: done", file=sys.stderr, flush=True)
            base = ref if ref is not None else sv[min(hs)]
            for h in hs:
                rel = (sv[h] - base) / base
                rows.append({"robot": name, "estimator": label, "h": h, "mean_sv_l": float(sv[h].mean()),
                             "mean_rel_diff": float(np.abs(rel).mean()), "max_rel_diff": float(np.abs(rel).max()),
                             "mean_signed": float(rel.mean()), "sv_per_s": rate[h]})
    return rows


def _labels(rows: list[dict]) -> list[str]:
    """The timed estimator labels of ``rows`` in first-seen order ("count", "fraction", "fraction h/3", ...)."""
    return list(dict.fromkeys(r["estimator"] for r in rows if "sv_per_s" in r))


def curve(rows: list[dict]) -> list[dict]:
    """Accuracy per speed over the arms: for each estimator and h, the arms' mean absolute error against the
    reference and their SV/s (pairs over total seconds: the arms' harmonic mean)."""
    out = []
    timed = [r for r in rows if "sv_per_s" in r]
    for est in _labels(timed):
        for h in sorted({r["h"] for r in timed if r["estimator"] == est}, reverse=True):
            sel = [r for r in timed if r["estimator"] == est and r["h"] == h]
            out.append({"estimator": est, "h": h, "arms": len(sel),
                        "mean_abs_err": float(np.mean([r["mean_rel_diff"] for r in sel])),
                        "max_arm_err": float(max(r["mean_rel_diff"] for r in sel)),
                        "sv_per_s": float(len(sel) / sum(1.0 / r["sv_per_s"] for r in sel))})
    return out


def plot_curve(rows: list[dict], points: list[dict], path: Path, title: str) -> None:
    """Error against SV/s, log-log: one panel per arm and one for their mean, a line per estimator, h labelled."""
    from matplotlib.figure import Figure

    arms = list(dict.fromkeys(r["robot"] for r in rows if "sv_per_s" in r))
    fig = Figure(figsize=(3.2 * (len(arms) + 1), 3.4), layout="constrained")
    axes = fig.subplots(1, len(arms) + 1, sharey=True, squeeze=False)[0]
    panels = [(a, [r for r in rows if r["robot"] == a and "sv_per_s" in r], "mean_rel_diff") for a in arms]
    panels.append(("mean of the arms", points, "mean_abs_err"))
    for ax, (label, sel, key) in zip(axes, panels):
        for i, est in enumerate(_labels(rows)):
            pts = sorted((r for r in sel if r["estimator"] == est), key=lambda r: r["sv_per_s"])
            if not pts:
                continue
            x, y = [r["sv_per_s"] for r in pts], [100 * max(r[key], 1e-4) for r in pts]
            ax.loglog(x, y, "o-", color=f"C{i}", label=est)
            for r, xi, yi in zip(pts, x, y):
                ax.annotate(f"{r['h']:g}", (xi, yi), textcoords="offset points", xytext=(3, 3), fontsize=7)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("SV/s")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mean |SV error| vs reference (%)")
    axes[-1].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=110)


def _shapes_part(out: dict, hs, args, device) -> None:
    out["convergence"] = convergence(hs, args.phases, device)
    print("| shape | h (m) | estimator | closed form (L) | RMS rel. error | max rel. error |")
    print("|---|---|---|---|---|---|")
    for r in out["convergence"]:
        print(f"| {r['shape']} | {r['h']} | {r['estimator']} | {r['want_l']:.4f} | {100 * r['rms_rel']:.2f} % | {100 * r['max_rel']:.2f} % |")
    devices = ["cpu"] + (["cuda:0"] if warp_runtime().get_cuda_device_count() > 0 else [])
    out["throughput"] = [r for d in devices for r in throughput(d, args.pairs, 0.02)]
    print("\n| device | estimator | h (m) | pairs | SV/s | mean SV (L) | trajectories per chunk |")
    print("|---|---|---|---|---|---|---|")
    for r in out["throughput"]:
        print(f"| {r['device']} | {r['estimator']} | {r['h']} | {r['pairs']} | {r['sv_per_s']:.2f} | {r['mean_sv_l']:.2f} | {r['chunk']} |")
    if args.peer_hs:
        out["peer"] = peer(sorted((float(h) for h in args.peer_hs.split(",")), reverse=True), device)
        if out["peer"]:
            print("\n| shape | h (m) | warp.geometry peer | rel. error | field time (s) |")
            print("|---|---|---|---|---|")
            for r in out["peer"]:
                print(f"| {r['shape']} | {r['h']} | {r['estimator']} | {100 * r['rel']:+.2f} % | {r['field_seconds']:.2f} |")
            print(f"\n| shape | h (m) | peer field (s) | count (s) | fraction (s) | peer / fraction | ({device}, warm, median of 3) |")
            print("|---|---|---|---|---|---|---|")
            for r in out["peer"][::3]:  # one row per shape and h (the three peer readings share one field)
                print(f"| {r['shape']} | {r['h']} | {r['peer_warm_seconds']:.4f} | {r['ours_count_seconds']:.4f} | "
                      f"{r['ours_fraction_seconds']:.4f} | {r['peer_warm_seconds'] / r['ours_fraction_seconds']:.2f} | |")


def limits(rows: list[dict]) -> list[dict]:
    """Each arm's SV extrapolated to h = 0 from an estimator's two smallest h when they differ by 2x: count's
    first-order (2 V(h) - V(2h)), fraction's second-order ((4 V(h) - V(2h)) / 3) Richardson limit; beside the
    reference, a check on it that does not use it (count's error order is the weaker assumption)."""
    order = {"count": 1, "fraction": 2}
    out = []
    for arm in dict.fromkeys(r["robot"] for r in rows):
        ref = [r["mean_sv_l"] for r in rows if r["robot"] == arm and "sv_per_s" not in r]
        for est in _labels(rows):
            by_h = {r["h"]: r["mean_sv_l"] for r in rows if r["robot"] == arm and r["estimator"] == est}
            small = min(by_h, default=None)
            coarse = next((h for h in by_h if math.isclose(h, 2 * small)), None) if small else None
            if coarse is None:
                continue
            k = 2 ** order[est.split()[0]]
            lim = (k * by_h[small] - by_h[coarse]) / (k - 1)
            out.append({"robot": arm, "estimator": est, "from_h": [small, coarse], "order": order[est.split()[0]],
                        "limit_l": lim,
                        "vs_reference": (lim - ref[0]) / ref[0] if ref else None})
    return out


def _cad_tables(out: dict, plot: Path | None) -> None:
    """Print the CAD rows, the accuracy-per-speed curve and the h = 0 limits of ``out`` (adding the last two)."""
    rows, meta = out["cad"], out["cad_meta"]
    ref, device = meta["reference"], meta["device"]
    print(f"\n| robot | estimator | h (m) | mean SV (L) | mean rel. diff vs {ref} | mean signed | max rel. diff | SV/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        rate = f"{r['sv_per_s']:.2f}" if "sv_per_s" in r else "–"
        print(f"| {r['robot']} | {r['estimator']} | {r['h']} | {r['mean_sv_l']:.2f} | {100 * r['mean_rel_diff']:.2f} % | "
              f"{100 * r['mean_signed']:+.2f} % | {100 * r['max_rel_diff']:.2f} % | {rate} |")
    out["curve"] = curve(rows)
    print(f"\n| estimator | h (m) | arms | mean abs. error vs {ref} | worst arm | SV/s ({device}) |")
    print("|---|---|---|---|---|---|")
    for r in out["curve"]:
        print(f"| {r['estimator']} | {r['h']} | {r['arms']} | {100 * r['mean_abs_err']:.2f} % | "
              f"{100 * r['max_arm_err']:.2f} % | {r['sv_per_s']:.2f} |")
    out["limits"] = limits(rows)
    if out["limits"]:
        print(f"\n| robot | estimator | h = 0 limit from h (m) | order | limit (L) | vs reference {ref} |")
        print("|---|---|---|---|---|---|")
        for r in out["limits"]:
            vs = "–" if r["vs_reference"] is None else f"{100 * r['vs_reference']:+.2f} %"
            print(f"| {r['robot']} | {r['estimator']} | {r['from_h'][0]}, {r['from_h'][1]} | {r['order']} | "
                  f"{r['limit_l']:.2f} | {vs} |")
    if plot:
        plot_curve(rows, out["curve"], plot, f"CAD arms, {meta['pairs']} pairs, {device}, against {ref}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hs", default="0.04,0.02,0.01")
    ap.add_argument("--phases", type=int, default=8)
    ap.add_argument("--device", default="cpu", help="device of the convergence and peer runs")
    ap.add_argument("--pairs", type=int, default=20, help="pairs of the throughput (and CAD) runs")
    ap.add_argument("--peer-hs", default="0.04,0.02", help="h of the peer runs ('' for none): it is brute force over "
                    "every node x time step, minutes on a CPU at h = 0.01")
    ap.add_argument("--robots", default=",".join(PAPER_ROBOTS), help="CAD arms (with $SV_BENCH_ROBOTS_DIR)")
    ap.add_argument("--cache-dir", default=None, help="link-solid cache of the CAD runs (default: none)")
    ap.add_argument("--skip-shapes", action="store_true", help="only the CAD arms")
    ap.add_argument("--cad-reference-h", type=float, default=None,
                    help="CAD reference: fraction at this h with h/2 link grids (default: each estimator's smallest h)")
    ap.add_argument("--cad-reference-cache", type=Path, default=None,
                    help="JSON of the reference's per-pair SVs, read if it has them, else added to (minutes per arm)")
    ap.add_argument("--fraction-divisions", default=None, metavar="D[,D]",
                    help="CAD: fraction with link grids at h/D for each D (default: its own, h/4)")
    ap.add_argument("--repeats", type=int, default=1, help="CAD SV/s: median of this many timed passes")
    ap.add_argument("--plot", type=Path, default=None, help="CAD: the error against SV/s curve (PNG)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--summarise", type=Path, default=None,
                    help="print the CAD tables and curve of an earlier --json (with --plot: draw it) without running")
    args = ap.parse_args()
    if args.summarise is not None:
        out = json.loads(args.summarise.read_text())
        _cad_tables(out, args.plot)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))
        return 0
    hs = sorted((float(h) for h in args.hs.split(",")), reverse=True)
    device = resolve_device(args.device)
    out = {}

    def save() -> None:  # after each part: a run cut off in the CAD part keeps the shapes and the peer
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=2))

    if not args.skip_shapes:
        _shapes_part(out, hs, args, device)
        save()
    if os.environ.get("SV_BENCH_ROBOTS_DIR"):
        out["cad"] = cad(hs, os.environ["SV_BENCH_ROBOTS_DIR"], device, args.pairs, args.robots.split(","), args.cache_dir,
                         args.cad_reference_h, args.cad_reference_cache, args.repeats,
                         None if not args.fraction_divisions else [int(d) for d in args.fraction_divisions.split(",")])
        out["cad_meta"] = {"reference": f"h={args.cad_reference_h}" if args.cad_reference_h else f"h={min(hs)}",
                           "device": device, "pairs": args.pairs}
        _cad_tables(out, args.plot)
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
