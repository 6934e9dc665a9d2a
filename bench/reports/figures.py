"""Figures 1, 3-6 of the paper from a report's frames (matplotlib, no pyplot state)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

# IMPORTS
from sv.analysis import LAYER_TITLES, LAYERS, density_curve

ROBOT_COLOURS = {"kuka": "tab:orange", "baxter": "tab:red", "wam": "tab:green", "sawyer": "tab:blue"}


def _colour(robot: str, i: int = 0) -> str:
    return ROBOT_COLOURS.get(robot, f"C{i % 10}")


def _rows(raw: pd.DataFrame, **eq) -> pd.DataFrame:
    sel = raw
    for k, v in eq.items():
        sel = sel[sel[k] == str(v)]
    return sel[sel["status"] == "finished"]


def _curves(row, what: str):
    epochs = json.loads(row["epochs_json"])
    values = json.loads(row[what])[row["target"]]
    return epochs[:len(values)], values


def _fig_robot(spec, preferred: str) -> str:
    return preferred if preferred in spec["robots"] else sorted(spec["robots"])[0]


def figure1(raw: pd.DataFrame, spec: dict, selection: dict, path: Path) -> str:
    """Fig. 1: eval loss vs epoch for Kuka: baselines at a small size and at full data, transfers at the small size."""
    from matplotlib.figure import Figure

    robot = _fig_robot(spec, "kuka")
    small = sorted(spec["small_sizes"])[-1] if spec["small_sizes"] else spec["full_size"]
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    drawn = 0
    for size, colour in ((small, "tab:blue"), (spec["full_size"], "tab:orange")):
        for _, r in _rows(raw, kind="baseline", target=robot, datasize=size, seed=0).iterrows():
            ax.plot(*_curves(r, "eval_loss_json"), color=colour, lw=2, label=f"baseline, n={size}")
            drawn += 1
    for n, colour in ((2, "tab:purple"), (3, "tab:green")):
        if n not in selection:
            continue
        sl, hl = selection[n]
        rows = _rows(raw, kind="transfer", target=robot, datasize=small, seed=0, n_src=n, sl=sl, hl=hl)
        for i, (_, r) in enumerate(rows.iterrows()):
            ax.plot(*_curves(r, "eval_loss_json"), color=colour, ls="--", lw=1.5,
                    label=f"transfer, n={small}, {n} src (SL{sl} HL{hl})" if i == 0 else None)
            drawn += 1
    ax.set(yscale="log", xlabel="epoch", ylabel="evaluation loss (litre$^2$)",
           title=f"Fig. 1: learning curves for {robot} (seed 0)")
    if drawn:
        ax.legend(fontsize="small")
    fig.savefig(path, dpi=110)
    return (f"{robot}: baselines at n={small} (blue) and n={spec['full_size']} (orange); transfers at n={small} "
            f"from the selected 2-source (dashed purple) and 3-source (dashed green) MT-Nets, one curve per source set")


def _first_pair(raw, occ, spec, selection, robot):
    n = 2 if 2 in selection else (min(selection) if selection else None)
    if n is None:
        return None
    sl, hl = selection[n]
    cand = occ[(occ["status"] == "ok") & (occ["datasize"] == str(spec["full_size"])) & (occ["n_src"] == str(n))
               & (occ["sl"] == str(sl)) & (occ["hl"] == str(hl)) & (occ["seed"].isin(["0"]))]
    pick = cand[cand["target"] == robot]
    if not len(pick):
        pick = cand
    if not len(pick):
        return None
    o = pick.iloc[0]
    t = raw[raw["run_id"] == o["transfer_run_id"]].iloc[0]
    b = raw[raw["run_id"] == o["baseline_run_id"]].iloc[0]
    return o, t, b


def figure3(raw, occ, spec, selection, path: Path) -> str:
    """Fig. 3: accuracy curves and their fits for one baseline/transfer pair, with the speedup and gain marked."""
    import numpy as np
    from matplotlib.figure import Figure

    from sv.gains import fit_curve

    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.subplots()
    pair = _first_pair(raw, occ, spec, selection, _fig_robot(spec, "wam"))
    if pair is None:
        ax.text(0.5, 0.5, "no finished baseline/transfer pair", ha="center", transform=ax.transAxes)
        fig.savefig(path, dpi=110)
        return "no finished pair"
    o, t, b = pair
    robot = o["target"]
    colour = _colour(robot)
    be, ba = _curves(b, "eval_acc_json")
    te, ta = _curves(t, "eval_acc_json")
    fb, ft = fit_curve(be, ba), fit_curve(te, ta)
    ax.plot(be, ba, "o", color=colour, alpha=0.35, label="baseline")
    ax.plot(te, ta, "o", color=colour, label="transfer")
    xs = np.linspace(0, max(be[-1], te[-1]), 200)
    if fb.ok:
        ax.plot(xs, fb(xs), color="magenta", label=f"baseline fit (c = {fb.c:.1f} %)")
        ax.axhline(fb.c, color="magenta", ls=":", lw=1)
    if ft.ok:
        ax.plot(xs, ft(xs), color="tab:orange", label=f"transfer fit (c = {ft.c:.1f} %)")
        ax.axhline(ft.c, color="tab:orange", ls=":", lw=1)
    note = ""
    reached = [th for th in spec["thresholds"] if math.isfinite(fb.epochs_to(th)) and math.isfinite(ft.epochs_to(th))]
    if reached:
        th = max(reached)
        a_ep, b_ep = ft.epochs_to(th), fb.epochs_to(th)
        ax.axhline(th, color="grey", lw=0.8)
        ax.axvline(a_ep, color="tab:orange", ls="--", lw=1)
        ax.axvline(b_ep, color="magenta", ls="--", lw=1)
        note = f"; at {th:g} %: transfer {a_ep:.2f} epochs (A), baseline {b_ep:.2f} (B), speedup {b_ep - a_ep:+.2f}"
    lo = min(min(ba), min(ta))
    bottom = max(lo, min(ba[-1], ta[-1]) - 40)
    ax.set_ylim(bottom - 2, 100)
    if bottom > lo:
        note += f"; y axis cut at {bottom:.0f} % (early epochs go down to {lo:.0f} %)"
    ax.set(xlabel="epoch", ylabel="evaluation accuracy (%)",
           title=f"Fig. 3: {robot}, n={o['datasize']}, transfer HL{o['hl']} from {o['sources']} (SL{o['sl']})")
    ax.legend(fontsize="small", loc="lower right")
    fig.savefig(path, dpi=110)
    return (f"{robot} at n={o['datasize']}: baseline run {b['run_id'][:8]} and transfer run {t['run_id'][:8]} "
            f"(HL{o['hl']} of the {o['sources']} MT-Net, SL{o['sl']}); asymptotes C/D dotted{note}")


def figure4(occ, spec, selection, path: Path) -> str:
    """Fig. 4: speedup vs threshold (left) and transfer vs baseline asymptote (right), per target."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5), layout="constrained")
    ax_s, ax_a = fig.subplots(1, 2)
    n = 2 if 2 in selection else (min(selection) if selection else None)
    if n is None:
        fig.savefig(path, dpi=110)
        return "no selected triplet"
    sl, hl = selection[n]
    cand = occ[(occ["status"] == "ok") & (occ["datasize"] == str(spec["full_size"])) & (occ["n_src"] == str(n))
               & (occ["sl"] == str(sl)) & (occ["hl"] == str(hl))]
    thresholds = [float(x) for x in spec["thresholds"]]
    seen, unreached = set(), 0
    xs_all = []
    for i, (_, o) in enumerate(cand.iterrows()):
        robot = o["target"]
        label = robot if robot not in seen else None
        seen.add(robot)
        speeds = json.loads(o["speedups_json"])
        pts = [(th, s) for th, s in zip(thresholds, speeds) if s is not None]
        unreached += len(speeds) - len(pts)
        if pts:
            ax_s.plot([p[0] for p in pts], [p[1] for p in pts], "o", color=_colour(robot, i), alpha=0.8, label=label)
        bc, tc = float(o["baseline_c"] or "nan"), float(o["transfer_c"] or "nan")
        if math.isfinite(bc) and math.isfinite(tc):
            ax_a.plot(bc, tc, "o", color=_colour(robot, i), label=label)
            xs_all += [bc, tc]
    ax_s.axhline(0, color="black", lw=0.8)
    ax_s.set(xlabel="accuracy threshold (%)", ylabel="speedup (baseline - transfer epochs)",
             title=f"speedup ({unreached} threshold points not reached by both: not drawn)")
    if xs_all:
        lo, hi = min(xs_all), max(xs_all)
        pad = 0.05 * (hi - lo or 1)
        ax_a.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="black", lw=0.8)
    ax_a.set(xlabel="baseline asymptote c (%)", ylabel="transfer asymptote c (%)",
             title="accuracy gain (above the diagonal: positive)")
    for ax in (ax_s, ax_a):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small", title="target")
    fig.suptitle(f"Fig. 4: [{n} source robots, {sl} SL, HL{hl}] at n={spec['full_size']}, unseen targets")
    fig.savefig(path, dpi=110)
    return (f"triplet [{n} src, SL{sl}, HL{hl}], full data, {len(cand)} occurrences; "
            f"{unreached} (occurrence, threshold) points not reached by both curves")


def figure5(weights: Mapping[str, Mapping[str, np.ndarray]], robots: Sequence[str], path: Path) -> str:
    """Fig. 5: density of weight values per layer (2x2), one curve per robot."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7.5), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    for ax, layer in zip(axes, LAYERS):
        pooled = np.concatenate([weights[r][layer] for r in robots])
        lo, hi = np.quantile(pooled, [0.001, 0.999])
        pad = 0.05 * (hi - lo or 1.0)
        for i, r in enumerate(robots):
            x, y = density_curve(weights[r][layer], lo - pad, hi + pad)
            ax.plot(x, y, color=_colour(r, i), lw=1.3, label=f"{r} (n={len(weights[r][layer]):,})")
        ax.set(title=LAYER_TITLES[layer], xlabel="weight value", ylabel="probability density")
        ax.legend(fontsize="small")
    fig.suptitle("Fig. 5: weight densities of the baseline nets at full data (seed 0)")
    fig.savefig(path, dpi=110)
    return "histogram densities (120 bins over the pooled 0.1-99.9 % range), seed-0 baselines at full data"


def figure6(dists: Mapping[str, Mapping[str, np.ndarray]], path: Path) -> str:
    """Fig. 6: neuron-wise proxy vs magnitude rank, Kuka vs each robot, one panel per feature layer."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 9), layout="constrained")
    axes = fig.subplots(len(dists), 1)
    for k, (ax, (layer, per_robot)) in enumerate(zip(np.atleast_1d(axes), dists.items())):
        for i, (r, d) in enumerate(per_robot.items()):
            ax.plot(np.arange(1, len(d) + 1), d, color=_colour(r, i), lw=1.0, label=f"kuka vs {r}")
        ax.set(title=f"$\\Phi_{k + 1}$", xlabel="neuron rank (descending cumulative activation)",
               ylabel="distance proxy")
        ax.legend(fontsize="small")
    fig.suptitle("Fig. 6: neuron-wise distance proxy of the cumulative activations (seed 0)")
    fig.savefig(path, dpi=110)
    return "d_r per magnitude rank r, seed-0 baselines; Baxter red, WAM green, Sawyer blue"


def figure_sv(joints: np.ndarray, angles: np.ndarray, sv: Mapping[str, np.ndarray], path: Path) -> str:
    from matplotlib.figure import Figure

    ids = sorted(set(np.asarray(joints).tolist()))
    cols = 4
    fig = Figure(figsize=(13, 6), layout="constrained")
    axes = fig.subplots(-(-len(ids) // cols), cols).ravel()
    for ax, j in zip(axes, ids):
        sel = joints == j
        for i, (r, v) in enumerate(sv.items()):
            ax.plot(np.rad2deg(angles[sel]), v[sel], color=_colour(r, i), lw=1.0, label=r)
        ax.set(title=f"sweep of J{j}", xlabel="joint angle (deg)", ylabel="SV (L)")
    for ax in axes[len(ids):]:
        ax.axis("off")
    axes[0].legend(fontsize="small")
    fig.suptitle("True SV sequences of the Eq. 5 sweeps")
    fig.savefig(path, dpi=100)
    return "true SV of each motion step along each joint's sweep"


# ====================================================================== orchestration
