"""``sv-bench analyze``: network analysis of the baseline nets (paper Sec. V-D, Table V, Figs. 5, 6, Eqs. 4-5).

Three quantities, each a pure function on arrays (top half of this module), and
the orchestration that reads a grid's runs back from MLflow (bottom half):

* **Weight distributions** (Fig. 5, Table V). The elements of W(0,1), W(1,2),
  W(2,3), W(3,out) of each robot's baseline net at full data are samples of one
  random variable per (robot, layer). Fig. 5 plots their densities; Table V is
  the two-sample Kolmogorov-Smirnov p-value (``scipy.stats.ks_2samp``) between
  every pair of robots for each hidden layer's weights.
* **SV distance proxy** (Eq. 5). For each joint j, the joint is swept over its
  sampling range [a, b]_j (the dataset's ranges: Table I narrowed to every robot,
  i.e. "common to all robots") in ``increments`` equal steps while the other joints
  stay at 0 clipped into their range (every range holds 0, so: the URDF zero
  configuration, the same numbers for every robot). **Reading of the SV sequence**
  (default ``sequence="consecutive"``): SV_n = SV(q_n, q_{n+1}), n = 0 .. increments-1,
  the swept volume of each of the ``increments`` successive motion steps from the
  initial to the final configuration. This is the paper's "successive values of SV
  for a given interval" used to approximate the configuration-space integral of
  Eq. 4 (one SV per element dc), and the same 200 motion steps are what Fig. 6 feeds
  the nets. (``sequence="from-start"``, SV(q_0, q_n), is available but is a running
  union, not a sample of the integrand.) The proxy between robots K and R is
  (sum_n |SV_K,n - SV_R,n|^2)^(1/2) over all joints' steps, in litres.
* **Neuron-wise proxy** (Fig. 6). Along the same motion steps (net input
  x0 = (q_n, q_{n+1})), each feature layer's activations Phi_k are summed over the
  steps of each joint's sweep: A[neuron, j]. Neurons are ranked per robot by their
  total activation magnitude sum_j |A[neuron, j]| (descending) and the Eq. 5 proxy
  is taken between the neurons of equal rank over the joints:
  d_r = (sum_j |A_K[(r), j] - A_R[(r), j]|^2)^(1/2). Ranking makes it invariant to
  any permutation of a layer's neurons.

Files written (``--out``, default reports/<grid>/analysis)::

    README.md             tables, claims (computed), figures, run ids
    table5.csv            long form: seed, layer, robot pair, KS p-value and statistic, the paper's p
    table5_W01.csv ...    the p-value matrices (median over seeds), W01, W12, W23
    weight_stats.csv      per seed/robot/layer: count, mean, std, quantiles
    distance_proxy.csv    Kuka vs each robot: Eq. 5 on the true SVs (total and per joint), on the
                          nets' predictions (per seed), the paper's value
    sv_sequences.csv      the sweep: joint, step, q, true SV per robot
    neuron_proxy.csv      seed, layer, robot, rank, d_r
    claims.csv            the paper's observations, evaluated on these numbers
    fig5_weight_densities.png fig6_neuron_proxy.png fig_sv_sequences.png
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .errors import ConfigError

LAYERS = ("W01", "W12", "W23", "W3out")  # W^{i,i+1} = SVNet.layers()[i]
HIDDEN_LAYERS = LAYERS[:3]  # Table V compares the three hidden layers
LAYER_TITLES = {"W01": "$W^{0,1}$", "W12": "$W^{1,2}$", "W23": "$W^{2,3}$", "W3out": "$W^{3,out}$"}
REFERENCE = "kuka"
PAPER_ORDER = ("kuka", "baxter", "wam", "sawyer")  # Table V's row order: K, B, W, S
ROBOT_COLOURS = {"kuka": "tab:orange", "baxter": "tab:red", "wam": "tab:green", "sawyer": "tab:blue"}
FIXED_RULES = ("zero", "midpoint")
SEQUENCES = ("consecutive", "from-start")
DEFAULT_INCREMENTS = 200  # the paper: "200 increments for each robot"
TOP_FRACTION = 0.1  # Fig. 6 summary: the top 10 % ranks ("neurons with highest activation values")
FIG5, FIG6, FIG_SV = "fig5_weight_densities.png", "fig6_neuron_proxy.png", "fig_sv_sequences.png"


def _sym(rows: Sequence[Sequence[float]]) -> np.ndarray:
    return np.array(rows, dtype=float)


# The paper's Table V (two-sample KS p-values of the hidden-layer weight distributions),
# rows and columns in the order K, B, W, S (PAPER_ORDER); a printed "0" is 0.0.
PAPER_TABLE_V: dict[str, np.ndarray] = {
    "W01": _sym([[1, 7e-22, 3e-1, 1e-14],
                 [7e-22, 1, 1e-18, 6e-9],
                 [3e-1, 1e-18, 1, 2e-13],
                 [1e-14, 6e-9, 2e-13, 1]]),
    "W12": _sym([[1, 0, 3e-13, 5e-64],
                 [0, 1, 0, 1e-107],
                 [3e-13, 0, 1, 6e-125],
                 [5e-64, 1e-107, 6e-125, 1]]),
    "W23": _sym([[1, 4e-27, 3e-4, 6e-6],
                 [4e-27, 1, 9e-15, 1e-11],
                 [3e-4, 9e-15, 1, 9e-2],
                 [6e-6, 1e-11, 9e-2, 1]]),
}
# The paper's Eq. 5 distance proxy between Kuka and each robot (Sec. V-D text), litres.
PAPER_PROXY_LITRES = {"wam": 2.3, "sawyer": 8.0, "baxter": 25.2}


def paper_p(layer: str, a: str, b: str) -> float:
    """The paper's Table V p-value for robots a, b (NaN when either is not one of the paper's four)."""
    if layer not in PAPER_TABLE_V or a not in PAPER_ORDER or b not in PAPER_ORDER:
        return math.nan
    return float(PAPER_TABLE_V[layer][PAPER_ORDER.index(a), PAPER_ORDER.index(b)])


def robot_order(robots: Sequence[str]) -> list[str]:
    """The paper's K, B, W, S order first, then any other robot by name."""
    known = [r for r in PAPER_ORDER if r in robots]
    return known + sorted(r for r in robots if r not in PAPER_ORDER)


# ====================================================================== pure functions
def layer_weights(net) -> dict[str, np.ndarray]:
    """{layer name: flattened weight elements} of an SVNet (float64; biases are not weights)."""
    layers = net.layers()
    if len(layers) != len(LAYERS):
        raise ConfigError(f"expected {len(LAYERS)} linear layers, got {len(layers)}")
    return {name: layer.weight.detach().cpu().numpy().astype(np.float64).ravel() for name, layer in zip(LAYERS, layers)}


def ks_matrix(samples: Mapping[str, np.ndarray], robots: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Two-sample KS p-values and statistics D between every pair of ``robots`` (symmetric; diagonal 1 and 0)."""
    from scipy.stats import ks_2samp

    n = len(robots)
    p, d = np.eye(n), np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            res = ks_2samp(np.asarray(samples[robots[i]]), np.asarray(samples[robots[j]]))
            p[i, j] = p[j, i] = float(res.pvalue)
            d[i, j] = d[j, i] = float(res.statistic)
    return p, d


def offdiag_mean(m: np.ndarray) -> float:
    """Mean of the off-diagonal entries (each robot pair counted twice, which does not change the mean)."""
    m = np.asarray(m, dtype=float)
    mask = ~np.eye(len(m), dtype=bool)
    return float(m[mask].mean()) if mask.any() else math.nan


def row_means(m: np.ndarray) -> np.ndarray:
    """Per robot: the mean of its row without the diagonal."""
    m = np.asarray(m, dtype=float)
    n = len(m)
    return np.array([np.delete(m[i], i).mean() if n > 1 else math.nan for i in range(n)])


def distance_proxy(a, b) -> float:
    """Eq. 5: (sum_n |a_n - b_n|^2)^(1/2) over aligned sequences (any shape; all elements are summed)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ConfigError(f"distance proxy needs sequences of one shape, got {a.shape} and {b.shape}")
    return float(np.sqrt(np.sum((a - b) ** 2)))


def noise_floor(a, b) -> float:
    """Eq. 5 proxy that step-to-step scatter alone would give: sqrt(N (s_a^2 + s_b^2)), s = std(diff) / sqrt(2).

    An upper bound on the voxel-count noise (the first differences also hold real variation), so a
    proxy near it says the two SV sequences are not resolved apart at this h.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    var = lambda v: np.var(np.diff(v)) / 2.0 if len(v) > 2 else 0.0  # noqa: E731
    return float(np.sqrt(len(a) * (var(a) + var(b))))


def fixed_configuration(ranges: np.ndarray, rule: str = "zero") -> np.ndarray:
    """Where the joints not being swept stay: 0 clipped into each range ('zero') or the range midpoint."""
    ranges = np.asarray(ranges, dtype=float)
    if rule == "zero":
        return np.clip(0.0, ranges[:, 0], ranges[:, 1])
    if rule == "midpoint":
        return ranges.mean(axis=1)
    raise ConfigError(f"fixed-joint rule must be one of {', '.join(FIXED_RULES)}, got {rule!r}")


def sweep_pairs(ranges: np.ndarray, increments: int = DEFAULT_INCREMENTS, fixed: str = "zero",
                sequence: str = "consecutive") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Eq. 5 motions: for each joint j, q_n = fixed config with q_j = a_j + n (b_j - a_j) / increments.

    Returns (pairs (dof * increments, 2 dof) radians, joint index per row, swept angle q_j of the pair's end).
    consecutive: rows (q_n, q_{n+1}), n = 0..increments-1; from-start: rows (q_0, q_n), n = 1..increments.
    """
    if sequence not in SEQUENCES:
        raise ConfigError(f"sequence must be one of {', '.join(SEQUENCES)}, got {sequence!r}")
    if not isinstance(increments, int) or increments < 1:
        raise ConfigError(f"increments must be a positive integer, got {increments!r}")
    ranges = np.asarray(ranges, dtype=float)
    dof = len(ranges)
    base = fixed_configuration(ranges, fixed)
    rows, joints, angles = [], [], []
    for j in range(dof):
        q = np.tile(base, (increments + 1, 1))
        q[:, j] = np.linspace(ranges[j, 0], ranges[j, 1], increments + 1)
        start = q[:-1] if sequence == "consecutive" else np.repeat(q[:1], increments, axis=0)
        rows.append(np.concatenate([start, q[1:]], axis=1))
        joints.append(np.full(increments, j))
        angles.append(q[1:, j])
    return np.concatenate(rows), np.concatenate(joints), np.concatenate(angles)


def cumulative_activations(net, pairs: np.ndarray, joints: np.ndarray) -> list[np.ndarray]:
    """Per feature layer Phi_k: (n_neurons, n_joints) sums of the activations over each joint's motion steps."""
    import torch

    x = torch.as_tensor(np.asarray(pairs, dtype=np.float32))
    joints = np.asarray(joints)
    ids = sorted(set(joints.tolist()))
    with torch.no_grad():
        acts = [a.cpu().numpy().astype(np.float64) for a in net.activations(x)]
    return [np.stack([a[joints == j].sum(axis=0) for j in ids], axis=1) for a in acts]


def _as_2d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def rank_neurons(cum: np.ndarray) -> np.ndarray:
    """Rows of ``cum`` (neurons x sweeps, or a vector) in descending order of total |activation|; stable."""
    cum = _as_2d(cum)
    order = np.argsort(-np.abs(cum).sum(axis=1), kind="stable")
    return cum[order]


def neuronwise_proxy(cum_ref: np.ndarray, cum_other: np.ndarray) -> np.ndarray:
    """d_r: the Eq. 5 proxy between the neurons of rank r (by activation magnitude) of two nets' layer.

    ``cum_*``: (n_neurons,) or (n_neurons, n_sweeps) cumulative activations; d_r is the 2-norm over
    the sweeps of the difference of the rank-r rows. Invariant to permuting either layer's neurons.
    """
    a, b = rank_neurons(cum_ref), rank_neurons(cum_other)
    if a.shape != b.shape:
        raise ConfigError(f"neuron-wise proxy needs layers of one width, got {a.shape} and {b.shape}")
    return np.sqrt(np.sum((a - b) ** 2, axis=1))


def top_summary(d: np.ndarray, fraction: float = TOP_FRACTION) -> float:
    """Mean d_r over the top ``fraction`` of ranks (at least one): the highest-activation neurons."""
    d = np.asarray(d, dtype=float)
    k = max(1, int(round(fraction * len(d))))
    return float(d[:k].mean())


def density_curve(samples: np.ndarray, lo: float, hi: float, bins: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """Histogram density on [lo, hi] (bin centres, density); mass outside the window is not renormalised."""
    samples = np.asarray(samples, dtype=float)
    counts, edges = np.histogram(samples, bins=bins, range=(lo, hi))
    width = edges[1] - edges[0]
    return 0.5 * (edges[:-1] + edges[1:]), counts / (len(samples) * width)


def _argbest(values: Mapping[str, float], tiebreak: Mapping[str, float], lowest: bool) -> str:
    """Key with the lowest (or highest) value; exact ties go to the larger tie-break value."""
    sign = 1.0 if lowest else -1.0
    return min(values, key=lambda k: (sign * values[k], -tiebreak.get(k, 0.0), k))


def evaluate_claims(robots: Sequence[str], ks: Mapping[str, tuple[np.ndarray, np.ndarray]],
                    proxy: Mapping[str, float], top: Mapping[str, Mapping[str, float]]) -> list[dict]:
    """The paper's Sec. V-D observations on our numbers.

    ks: layer -> (p matrix, D matrix) in ``robots`` order (seed-averaged); proxy: robot -> Eq. 5
    distance to Kuka on true SVs; top: layer -> robot -> top-rank neuron-wise summary (Fig. 6).
    """
    rows = []
    mean_p = {l: offdiag_mean(ks[l][0]) for l in HIDDEN_LAYERS if l in ks}
    mean_d = {l: offdiag_mean(ks[l][1]) for l in HIDDEN_LAYERS if l in ks}
    if len(robots) >= 2 and mean_p:
        best = _argbest(mean_p, mean_d, lowest=True)
        rows.append({"claim": "(a) W12 is the most robot-specific hidden layer",
                     "verdict": "holds" if best == "W12" else "does not hold",
                     "evidence": "mean off-diagonal p: " + ", ".join(f"{l} {mean_p[l]:.3g}" for l in mean_p)
                                 + "; mean KS D: " + ", ".join(f"{l} {mean_d[l]:.3g}" for l in mean_d)
                                 + f"; lowest: {best}",
                     "rule": "lowest mean off-diagonal KS p-value among W01, W12, W23 (exact ties: larger mean D)",
                     "paper": "W12 (its p-values are the lowest; Table V)"})
    has_baxter = "baxter" in robots and len(robots) >= 3
    if has_baxter and mean_p:
        pr = {r: float(np.mean([row_means(ks[l][0])[i] for l in mean_p])) for i, r in enumerate(robots)}
        dr = {r: float(np.mean([row_means(ks[l][1])[i] for l in mean_p])) for i, r in enumerate(robots)}
        best = _argbest(pr, dr, lowest=True)
        rows.append({"claim": "(b1) Baxter's weights differ most (KS)",
                     "verdict": "holds" if best == "baxter" else "does not hold",
                     "evidence": "row-mean p over W01-W23: " + ", ".join(f"{r} {pr[r]:.3g}" for r in robots)
                                 + f"; lowest: {best}",
                     "rule": "lowest mean off-diagonal p-value of the robot's row, averaged over the hidden layers "
                             "(exact ties: larger mean D)",
                     "paper": "Baxter (its tests give consistently lower p-values)"})
    others = {r: v for r, v in proxy.items() if r != REFERENCE and math.isfinite(v)}
    if "baxter" in others and len(others) >= 2:
        best = max(others, key=lambda r: (others[r], r))
        rows.append({"claim": "(b2) Baxter has the largest SV distance proxy to Kuka",
                     "verdict": "holds" if best == "baxter" else "does not hold",
                     "evidence": ", ".join(f"{r} {v:.1f} L" for r, v in sorted(others.items(), key=lambda kv: kv[1])),
                     "rule": "largest Eq. 5 proxy on the true SV sequences",
                     "paper": "Baxter 25.2 L > Sawyer 8.0 L > WAM 2.3 L"})
        if {"wam", "sawyer"} <= set(others):
            order = sorted(others, key=lambda r: others[r])
            paper_order = [r for r in sorted(PAPER_PROXY_LITRES, key=PAPER_PROXY_LITRES.get) if r in others]
            rows.append({"claim": "(b3) the proxy orders WAM < Sawyer < Baxter",
                         "verdict": "holds" if order == paper_order else "does not hold",
                         "evidence": " < ".join(order), "rule": "ascending Eq. 5 proxy to Kuka",
                         "paper": " < ".join(paper_order)})
    if "baxter" in robots and top and all(len([r for r in t if r != REFERENCE]) >= 2 for t in top.values()):
        winners = {l: max((r for r in t if r != REFERENCE), key=lambda r: (t[r], r)) for l, t in top.items()}
        ok = all(w == "baxter" for w in winners.values())
        rows.append({"claim": "(c) Baxter's top neurons deviate most from Kuka's at every layer (Fig. 6)",
                     "verdict": "holds" if ok else "does not hold",
                     "evidence": "; ".join(f"Phi{i + 1}: " + ", ".join(f"{r} {v:.3g}" for r, v in t.items()
                                                                       if r != REFERENCE)
                                           for i, t in enumerate(top.values())),
                     "rule": f"largest mean neuron-wise proxy over the top {TOP_FRACTION:.0%} ranks, per layer",
                     "paper": "Baxter shows the largest deviation at all layers"})
    return rows


# ====================================================================== figures
def _colour(robot: str, i: int) -> str:
    return ROBOT_COLOURS.get(robot, f"C{i % 10}")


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
def load_baseline_net(tracker, run_id: str):
    """Rebuild a trained baseline SVNet from its run's model.pt (CPU)."""
    from .models import SVNet

    run = tracker.get_run(run_id)
    if run.params.get("kind") != "baseline":
        raise ConfigError(f"run {run_id} is not a baseline run (kind={run.params.get('kind')})")
    if run.status != "FINISHED":
        raise ConfigError(f"baseline run {run_id} did not finish (status {run.status})")
    net = SVNet()
    net.load_state_dict(tracker.load_state_dict(run_id))
    net.eval()
    return net


def find_baselines(tracker, grid, seeds: int, data_id: str, tuned=None) -> tuple[dict[int, dict[str, object]], list[str]]:
    """{seed: {robot: RunRecord}} of the full-data baselines (``tuned``: those of a ``--tuned`` grid, see
    ``sv.grids.Grid.stage1``); and notes on the missing ones."""
    found: dict[int, dict[str, object]] = {}
    missing = []
    for task in grid.stage1(seeds, data_id, tuned):
        if task.kind != "baseline" or task.datasize != grid.full_size:
            continue
        run = tracker.find_run(task.key)
        if run is None:
            missing.append(task.key)
        else:
            found.setdefault(task.seed, {})[task.target] = run
    return found, missing


def _dataset_info(tracker, grid, data_id: str, robots_dir) -> dict:
    """h, sampling ranges, approximate robots, dataset path/hash: from meta.json of the data run (or the grid)."""
    from .datasets.generate import plan
    from .datasets.store import read_meta

    task = grid.data_task(data_id)
    run = tracker.find_run(task.key)
    info = {"data_key": task.key, "data_run_id": run.run_id if run else "", "source": "grid spec"}
    meta = None
    if run is not None and run.tags.get("dataset_path"):
        try:
            meta = read_meta(Path(run.tags["dataset_path"]))
        except Exception:  # noqa: BLE001 - the folder may live on another host: fall back to the grid's plan
            meta = None
    if meta is not None:
        info.update(source=f"{run.tags['dataset_path']}/meta.json", h=float(meta["config"]["h"]),
                    step_fraction=float(meta["config"].get("step_fraction", 0.5)),
                    ranges=np.array(meta["sampling_ranges_rad"], dtype=float),
                    robots=list(meta["config"]["robots"]), approximate=list(meta.get("approximate_robots", [])),
                    dataset_hash=meta.get("content_hash", ""), robot_info=meta.get("robot_info", {}))
    else:
        p = plan(grid.data, grid.robots_source(robots_dir))
        info.update(h=float(grid.data.h), step_fraction=float(grid.data.step_fraction), ranges=p.ranges,
                    robots=list(grid.robots), approximate=[r.name for r in p.robots if r.approximate],
                    dataset_hash=run.tags.get("dataset_hash", "") if run else "", robot_info={})
    return info


def true_sv_sequences(robots: Sequence[str], pairs: np.ndarray, *, h: float, step_fraction: float, robots_dir=None,
                      device: str | None = "cpu", robot_info: Mapping | None = None) -> tuple[dict, list[str]]:
    """{robot: SV litres per row of ``pairs``} from the engine, and notes (source-file mismatches)."""
    from . import settings
    from .robots.catalogue import resolve
    from .sweep import SweepConfig, SweptVolumeEngine

    out, notes = {}, []
    cfg = SweepConfig(h=h, step_fraction=step_fraction, device=device)
    for name in robots:
        robot = resolve(name, robots_dir=robots_dir)
        recorded = (robot_info or {}).get(name, {}).get("sources")
        if recorded and recorded != dict(robot.sources):
            notes.append(f"{name}: the robot files resolved now differ from the dataset's (sha256); the SV "
                         "sequences use the files resolved now")
        out[name] = SweptVolumeEngine(robot, cfg, settings.cache_dir()).volumes(pairs)
    return out, notes


def _fmt_p(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    if p == 0:
        return "0"
    if p >= 0.01:
        return f"{p:.2f}"
    return f"{p:.0e}"


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def _csv(df) -> str:
    return df.to_csv(index=False, lineterminator="\n", float_format="%.10g")


def run_analysis(grid, *, seeds: int = 1, tracking_uri=None, experiment: str | None = None, robots_dir=None,
                 out=None, increments: int = DEFAULT_INCREMENTS, fixed: str = "zero", sequence: str = "consecutive",
                 device: str | None = "cpu", log: bool = True, data=None, tuned=(), tune_storage: str | None = None) -> Path:
    """Analyse the full-data baselines of ``grid`` and write the analysis folder (see the module doc).

    ``data``: the dataset folder the grid was run with ``--data`` (the true-SV sequences still need the robots).
    ``tuned``/``tune_storage``: the grid was run with ``--tuned``; a tuned full-data baseline is analysed in
    place of the paper-protocol one (default folder reports/<grid>-tuned/analysis)."""
    import pandas as pd
    import torch

    from .grids import check_seeds
    from .tracking import DEFAULT_EXPERIMENT, Tracker
    from .tune import resolve_tuned, tuned_tag

    t_start = time.perf_counter()
    check_seeds(seeds)
    fixed_configuration(np.zeros((1, 2)), fixed)  # validate early
    tracker = Tracker(tracking_uri, experiment or DEFAULT_EXPERIMENT, create=False)
    rdir = grid.robots_source(robots_dir)
    data_id = grid.data_id(rdir, data)
    tuning = resolve_tuned(grid, tuned, tune_storage, tracker, data_id, robots_dir=rdir, data=data)
    found, missing = find_baselines(tracker, grid, seeds, data_id, tuning)
    if not found:
        raise ConfigError(f"grid {grid.name}: no finished full-data baseline run at {tracker.uri} "
                          f"(run `sv-bench run --grid {grid.name}` first)")
    info = _dataset_info(tracker, grid, data_id, rdir)
    seeds_used = sorted(found)
    robots = robot_order([r for r in grid.robots if all(r in found[s] for s in seeds_used)])
    if len(robots) < 2:
        raise ConfigError(f"grid {grid.name}: fewer than two robots have a full-data baseline in every seed")
    folder = Path(out) if out else Path("reports") / (grid.name + ("-tuned" if tuning else "")) / "analysis"
    folder.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    timings = {}
    try:
        # ---- weights and Table V
        t0 = time.perf_counter()
        nets = {s: {r: load_baseline_net(tracker, found[s][r].run_id) for r in robots} for s in seeds_used}
        weights = {s: {r: layer_weights(nets[s][r]) for r in robots} for s in seeds_used}
        ks = {s: {l: ks_matrix({r: weights[s][r][l] for r in robots}, robots) for l in HIDDEN_LAYERS}
              for s in seeds_used}
        timings["weights + KS tests"] = time.perf_counter() - t0

        # ---- Eq. 5 on true SVs (seed-independent) and on the nets' predictions
        t0 = time.perf_counter()
        pairs, joints, angles = sweep_pairs(info["ranges"], increments, fixed, sequence)
        sv_true, sv_notes = true_sv_sequences(robots, pairs, h=info["h"], step_fraction=info["step_fraction"],
                                              robots_dir=rdir, device=device, robot_info=info.get("robot_info"))
        timings[f"engine: {len(pairs) * len(robots)} SVs"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        x = torch.as_tensor(pairs.astype(np.float32))
        sv_pred = {}
        for s in seeds_used:
            for r in robots:
                scale = float(found[s][r].params.get("normaliser_litres", "nan"))
                with torch.no_grad():
                    sv_pred[s, r] = nets[s][r](x).numpy().astype(np.float64) * scale
        # ---- Fig. 6: neuron-wise proxy
        cum = {s: {r: cumulative_activations(nets[s][r], pairs, joints) for r in robots} for s in seeds_used}
        neuron = {s: {f"Phi{k + 1}": {r: neuronwise_proxy(cum[s][REFERENCE][k], cum[s][r][k])
                                      for r in robots if r != REFERENCE}
                      for k in range(3)} for s in seeds_used} if REFERENCE in robots else {}
        timings["predictions + activations"] = time.perf_counter() - t0

        # ---- tables
        t5_rows, stats_rows = [], []
        for s in seeds_used:
            for l in HIDDEN_LAYERS:
                p, d = ks[s][l]
                for i, a in enumerate(robots):
                    for j, b in enumerate(robots):
                        if j > i:
                            t5_rows.append({"seed": s, "layer": l, "robot_a": a, "robot_b": b, "p_value": p[i, j],
                                            "ks_statistic": d[i, j], "n_a": len(weights[s][a][l]),
                                            "n_b": len(weights[s][b][l]), "paper_p_value": paper_p(l, a, b)})
            for r in robots:
                for l in LAYERS:
                    w = weights[s][r][l]
                    q = np.quantile(w, [0.01, 0.25, 0.5, 0.75, 0.99])
                    stats_rows.append({"seed": s, "robot": r, "layer": l, "run_id": found[s][r].run_id, "n": len(w),
                                       "mean": w.mean(), "std": w.std(), "q01": q[0], "q25": q[1], "median": q[2],
                                       "q75": q[3], "q99": q[4]})
        t5 = pd.DataFrame(t5_rows)
        (folder / "table5.csv").write_text(_csv(t5))
        (folder / "weight_stats.csv").write_text(_csv(pd.DataFrame(stats_rows)))
        median_ks = {l: (np.median([ks[s][l][0] for s in seeds_used], axis=0),
                         np.median([ks[s][l][1] for s in seeds_used], axis=0)) for l in HIDDEN_LAYERS}
        for l in HIDDEN_LAYERS:
            m = pd.DataFrame(median_ks[l][0], columns=robots)
            m.insert(0, "robot", robots)
            (folder / f"table5_{l}.csv").write_text(_csv(m))

        proxy_true = {r: distance_proxy(sv_true[REFERENCE], sv_true[r]) for r in robots} if REFERENCE in robots else {}
        prox_rows = []
        for r in robots:
            if r == REFERENCE or REFERENCE not in robots:
                continue
            row = {"robot": r, "reference": REFERENCE, "proxy_true_litres": proxy_true[r],
                   "paper_litres": PAPER_PROXY_LITRES.get(r, math.nan),
                   "rms_step_diff_litres": proxy_true[r] / math.sqrt(len(pairs)),
                   "noise_floor_litres": float(np.sqrt(sum(noise_floor(sv_true[REFERENCE][joints == j],
                                                                       sv_true[r][joints == j]) ** 2
                                                           for j in sorted(set(joints.tolist())))))}
            for j in sorted(set(joints.tolist())):
                sel = joints == j
                row[f"proxy_true_J{j}"] = distance_proxy(sv_true[REFERENCE][sel], sv_true[r][sel])
            for s in seeds_used:
                row[f"proxy_pred_seed{s}"] = distance_proxy(sv_pred[s, REFERENCE], sv_pred[s, r])
            prox_rows.append(row)
        prox = pd.DataFrame(prox_rows)
        (folder / "distance_proxy.csv").write_text(_csv(prox))
        seq = pd.DataFrame({"joint": joints, "step": np.concatenate([np.arange((joints == j).sum())
                                                                      for j in sorted(set(joints.tolist()))]),
                            "q_end_rad": angles, **{f"sv_{r}": sv_true[r] for r in robots},
                            **{f"pred_{r}_seed{s}": sv_pred[s, r] for s in seeds_used for r in robots}})
        (folder / "sv_sequences.csv").write_text(_csv(seq))
        nrows = [{"seed": s, "layer": l, "robot": r, "rank": k + 1, "distance": float(v)}
                 for s in neuron for l, per in neuron[s].items() for r, d in per.items() for k, v in enumerate(d)]
        (folder / "neuron_proxy.csv").write_text(_csv(pd.DataFrame(nrows, columns=["seed", "layer", "robot", "rank",
                                                                                   "distance"])))
        top = {l: {r: float(np.mean([top_summary(neuron[s][l][r]) for s in seeds_used])) for r in neuron[seeds_used[0]][l]}
               for l in neuron[seeds_used[0]]} if neuron else {}
        total = {l: {r: float(np.mean([distance_proxy(neuron[s][l][r], 0 * neuron[s][l][r]) for s in seeds_used]))
                     for r in neuron[seeds_used[0]][l]} for l in neuron[seeds_used[0]]} if neuron else {}

        mean_ks = {l: (np.mean([ks[s][l][0] for s in seeds_used], axis=0),
                       np.mean([ks[s][l][1] for s in seeds_used], axis=0)) for l in HIDDEN_LAYERS}
        claims = evaluate_claims(robots, mean_ks, proxy_true, top)
        per_seed_claims = {s: {c["claim"]: c["verdict"] for c in evaluate_claims(robots, ks[s], proxy_true,
                               {l: {r: top_summary(neuron[s][l][r]) for r in neuron[s][l]} for l in neuron[s]}
                               if neuron else {})} for s in seeds_used}
        for c in claims:
            c["seeds_holding"] = f"{sum(per_seed_claims[s].get(c['claim']) == 'holds' for s in seeds_used)}/{len(seeds_used)}"
        (folder / "claims.csv").write_text(_csv(pd.DataFrame(claims, columns=["claim", "verdict", "evidence", "rule",
                                                                              "paper", "seeds_holding"])))

        # ---- figures (seed 0, or the first seed found)
        s0 = seeds_used[0]
        figs = {"fig5": figure5(weights[s0], robots, folder / FIG5),
                "fig6": figure6(neuron[s0], folder / FIG6) if neuron else "no Kuka baseline: not drawn",
                "sv": figure_sv(joints, angles, sv_true, folder / FIG_SV)}
        timings["total"] = time.perf_counter() - t_start

        # ---- README and MLflow
        params = {"kind": "analysis", "grid": grid.name, "seeds": seeds, "increments": increments, "fixed": fixed,
                  "sequence": sequence, "h": repr(info["h"]), "dataset_hash": info.get("dataset_hash", ""),
                  "robots": ",".join(robots), "device": device or "auto", "tuned": tuned_tag(tuning)}
        run = tracker.start_run(params, tags={"kind": "analysis", "grid": grid.name, "sv_grid": grid.name},
                                run_name=f"analysis-{grid.name}") if log else None
        readme = _markdown(grid, seeds, seeds_used, tracker, run.run_id if run else None, robots, found, missing, info,
                           fixed, sequence, increments, len(pairs), median_ks, t5, prox, top, total, claims, figs,
                           timings, sv_notes, (tuned, tune_storage) if tuning else None)
        (folder / "README.md").write_text(readme + "\n")
        if run is not None:
            with run:
                metrics = {f"proxy_true_{r}": v for r, v in proxy_true.items() if r != REFERENCE}
                metrics.update({f"mean_offdiag_p_{l}": offdiag_mean(mean_ks[l][0]) for l in HIDDEN_LAYERS})
                run.log_metrics(0, metrics)
                run.set_tags({f"claim_{c['claim'][1:c['claim'].index(')')]}": c["verdict"] for c in claims})
                for f in sorted(folder.iterdir()):
                    if f.is_file():
                        tracker.client.log_artifact(run.run_id, str(f))
    finally:
        torch.set_num_threads(threads)
    return folder


def _tuned_note(run) -> str:
    study = run.tags.get("sv_tuned_study")
    if not study:
        return ""
    p = run.params
    return f" (tuned by study `{study}`: lr {p.get('lr')}, batch {p.get('batch_size')}, init {p.get('adagrad_init')})"


def _markdown(grid, seeds, seeds_used, tracker, run_id, robots, found, missing, info, fixed, sequence, increments,
              n_pairs, median_ks, t5, prox, top, total, claims, figs, timings, sv_notes, tuned_options=None) -> str:
    approx = [r for r in info.get("approximate", []) if r in robots]
    from .tune import tuned_cli

    tuned_args = "" if tuned_options is None else tuned_cli(*tuned_options)
    lines = [f"# Network analysis (paper Sec. V-D): grid `{grid.name}`"
             + (" with tuned baselines" if tuned_options is not None else ""), "",
             f"Written by `sv-bench analyze --grid {grid.name} --seeds {seeds} --increments {increments}{tuned_args}` "
             f"(sv-bench {__version__}, `sv/analysis.py`) from the MLflow runs at `{tracker.uri}` (experiment "
             f"`{tracker.experiment}`)" + (f"; logged as MLflow run `{run_id}` (tags kind=analysis, grid={grid.name})"
                                          if run_id else "") + ". Every number is computed; nothing is hand-written.", ""]
    if approx:
        lines += [f"> **The robots are built-in approximations** ({', '.join(approx)}; dataset metadata "
                  "`approximate_robots`): primitive shapes sized from the arms' published kinematics, not the "
                  "paper's CAD models. Swept volumes, nets and every number here differ from the paper's.", ""]
    for note in grid.notes:
        lines += [f"> Note (grid): {note}.", ""]
    lines += ["> Note: every baseline of one seed starts from the same initial weights (sv.train seeds the build), so "
              "differences between robots' weight distributions are produced by training alone.", ""]
    if missing:
        lines += ["Missing full-data baselines (not analysed): " + ", ".join(f"`{k}`" for k in missing), ""]
    for note in sv_notes:
        lines += [f"> Warning: {note}.", ""]
    ranges_deg = ", ".join(f"J{j} [{np.rad2deg(a):.1f}, {np.rad2deg(b):.1f}]" for j, (a, b) in enumerate(info["ranges"]))
    fixed_text = ("0 clipped into each range (every range holds 0: the URDF zero configuration)" if fixed == "zero"
                  else "the midpoint of each range")
    seq_text = ("SV(q_n, q_{n+1}), n = 0 .. increments - 1: the SV of each successive motion step" if sequence == "consecutive"
                else "SV(q_0, q_n), n = 1 .. increments: the running SV from the sweep's start")
    lines += ["## Setup", "", _md_table(["item", "value"], [
        ["baselines", f"full data (n = {grid.full_size}), seeds {', '.join(map(str, seeds_used))}; robots "
                      f"{', '.join(robots)}; runs: " + "; ".join(
                          f"{r} `{found[seeds_used[0]][r].run_id[:8]}`" + _tuned_note(found[seeds_used[0]][r])
                          for r in robots) + f" (seed {seeds_used[0]})"],
        ["dataset", f"`{info['data_key']}`; h = {info['h']} m; ranges and h from {info['source']}"],
        ["sweeps (Eq. 5)", f"each joint over its sampling range ({ranges_deg} deg) in {increments} increments; "
                           f"other joints at {fixed_text}"],
        ["SV sequence", f"{seq_text}; {n_pairs} motions per robot; true SVs from the engine at the dataset's h"],
        ["net inputs (Fig. 6)", "x0 = (q_n, q_{n+1}) of the same motions (radians, as in training)"],
    ]), ""]
    # Table V
    lines += ["## Table V: two-sample KS p-values of the hidden-layer weights", "",
              "Cells: ours (paper). " + ("Median over seeds. " if len(seeds_used) > 1 else "")
              + "p = 0 means the p-value underflows double precision. Long form with KS statistics and sample sizes: "
                "[`table5.csv`](table5.csv); matrices: " + ", ".join(f"[`table5_{l}.csv`](table5_{l}.csv)"
                                                                      for l in HIDDEN_LAYERS) + ".", ""]
    short = {"kuka": "K", "baxter": "B", "wam": "W", "sawyer": "S"}
    for l, name in zip(HIDDEN_LAYERS, ("first", "second", "third")):
        p = median_ks[l][0]
        rows = [[f"**{short.get(a, a)}**"] + [f"{_fmt_p(p[i, j])} ({_fmt_p(paper_p(l, a, b))})"
                                              for j, b in enumerate(robots)] for i, a in enumerate(robots)]
        lines += [f"{LAYER_TITLES[l].strip('$')} ({name} hidden layer)", "",
                  _md_table([""] + [short.get(r, r) for r in robots], rows), ""]
    means = [[l, f"{offdiag_mean(median_ks[l][0]):.3g}", f"{offdiag_mean(median_ks[l][1]):.3g}",
              _fmt_p(offdiag_mean(np.array([[paper_p(l, a, b) for b in robots] for a in robots])))]
             for l in HIDDEN_LAYERS]
    lines += [_md_table(["layer", "mean off-diagonal p (ours)", "mean KS D (ours)", "mean off-diagonal p (paper)"],
                        means), ""]
    # Eq. 5
    lines += ["## Eq. 5: SV distance proxy to Kuka (litres)", "",
              "`true`: on the engine's SVs; `pred seed s`: on the seed-s baseline nets' predictions of the same "
              "motions; `rms step`: true / sqrt(number of motions); `noise floor`: the proxy that the step-to-step "
              "scatter of the two sequences alone would give (upper bound, `sv.analysis.noise_floor`). Per-joint parts in "
              "[`distance_proxy.csv`](distance_proxy.csv), sequences in [`sv_sequences.csv`](sv_sequences.csv).", ""]
    if len(prox):
        pred_cols = [c for c in prox.columns if c.startswith("proxy_pred_seed")]
        lines += [_md_table(["robot", "true (ours)", "paper", "rms step diff", "noise floor"]
                            + [c.replace("proxy_pred_seed", "pred seed ") for c in pred_cols],
                            [[r["robot"], f"{r['proxy_true_litres']:.1f}", _fmt_l(r["paper_litres"]),
                              f"{r['rms_step_diff_litres']:.2f}", f"{r['noise_floor_litres']:.1f}"]
                             + [f"{r[c]:.1f}" for c in pred_cols]
                             for _, r in prox.iterrows()]), ""]
    else:
        lines += ["No Kuka baseline: not computed.", ""]
    # Fig. 6 summary
    if top:
        lines += ["## Fig. 6: neuron-wise proxy of the feature layers (Kuka vs each robot)", "",
                  f"Per layer: mean d_r over the top {TOP_FRACTION:.0%} ranks (highest activation) and the 2-norm "
                  "over all ranks" + (", averaged over seeds" if len(seeds_used) > 1 else "")
                  + ". Every d_r: [`neuron_proxy.csv`](neuron_proxy.csv).", "",
                  _md_table(["layer"] + [f"{r}: top / all" for r in next(iter(top.values()))],
                            [[l.replace("Phi", "Φ")] + [f"{top[l][r]:.3g} / {total[l][r]:.3g}" for r in top[l]]
                             for l in top]), ""]
    lines += ["## The paper's observations on these numbers", "",
              "Computed by `sv.analysis.evaluate_claims` on the seed-averaged KS matrices and proxies "
              "([`claims.csv`](claims.csv)); `seeds` counts the seeds on which the claim holds alone.", "",
              _md_table(["claim", "verdict", "our numbers", "rule", "paper", "seeds"],
                        [[c["claim"], f"**{c['verdict']}**", c["evidence"], c["rule"], c["paper"], c["seeds_holding"]]
                         for c in claims]) if claims else "No claim applies to these robots.", ""]
    lines += ["## Figures", "", f"![Fig. 5]({FIG5})", "", f"Fig. 5: {figs['fig5']}.", "",
              f"![Fig. 6]({FIG6})", "", f"Fig. 6: {figs['fig6']}.", "",
              f"![SV sequences]({FIG_SV})", "", f"SV sequences: {figs['sv']}.", ""]
    lines += ["## Timings", "", _md_table(["step", "seconds"], [[k, f"{v:.1f}"] for k, v in timings.items()]), ""]
    return "\n".join(lines)


def _fmt_l(v) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "–"
    return "–" if not math.isfinite(v) else f"{v:.1f}"


__all__ = ["PAPER_TABLE_V", "PAPER_PROXY_LITRES", "layer_weights", "ks_matrix", "distance_proxy", "sweep_pairs",
           "cumulative_activations", "neuronwise_proxy", "evaluate_claims", "load_baseline_net", "run_analysis"]
