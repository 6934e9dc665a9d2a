"""Network analysis of the baseline nets (paper Sec. V-D, Table V, Figs. 5, 6, Eqs. 4-5): the maths.

Three quantities, each a pure function on arrays; ``sv_bench.reports.analysis`` reads a
grid's runs back from MLflow, calls these and writes ``sv-bench analyze``'s folder:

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

LAYERS = ("W01", "W12", "W23", "W3out")  # W^{i,i+1} = SVNet.layers()[i]
HIDDEN_LAYERS = LAYERS[:3]  # Table V compares the three hidden layers
LAYER_TITLES = {"W01": "$W^{0,1}$", "W12": "$W^{1,2}$", "W23": "$W^{2,3}$", "W3out": "$W^{3,out}$"}
REFERENCE = "kuka"
PAPER_ORDER = ("kuka", "baxter", "wam", "sawyer")  # Table V's row order: K, B, W, S
FIXED_RULES = ("zero", "midpoint")
SEQUENCES = ("consecutive", "from-start")
DEFAULT_INCREMENTS = 200  # the paper: "200 increments for each robot"
TOP_FRACTION = 0.1  # Fig. 6 summary: the top 10 % ranks ("neurons with highest activation values")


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


@dataclass(frozen=True)
class FrameSummaries:
    """What the claims (and the report's tables) read from table5.csv and neuron_proxy.csv, per seed and averaged."""

    robots: list[str]  # K, B, W, S order (robot_order)
    seeds: list[int]
    ks: dict  # seed -> layer -> (p, D) matrices over robots, diagonal 1 and 0 as ks_matrix gives
    mean_ks: dict  # layer -> (p, D), the mean over seeds (layers every seed has)
    tops: dict  # seed -> layer -> robot -> top-rank summary (top_summary of the neuron-wise proxy)
    top: dict  # layer -> robot -> the mean over seeds of tops


def summaries_from_frames(table5, neuron) -> FrameSummaries:
    """The seed-wise and seed-averaged KS matrices and top-rank summaries, from the analysis folder's own tables
    (pandas frames of table5.csv's and neuron_proxy.csv's columns): the one place they are computed."""
    robots = robot_order(sorted(set(table5["robot_a"]) | set(table5["robot_b"])))
    idx = {r: i for i, r in enumerate(robots)}
    seeds = sorted(int(s) for s in table5["seed"].unique())
    ks = {}  # seed -> layer -> (p, D), diagonal 1 and 0 as ks_matrix gives
    for (s, layer), part in table5.groupby(["seed", "layer"]):
        p, d = np.eye(len(robots)), np.zeros((len(robots), len(robots)))
        for a, b, pv, dv in part[["robot_a", "robot_b", "p_value", "ks_statistic"]].itertuples(index=False):
            p[idx[a], idx[b]] = p[idx[b], idx[a]] = pv
            d[idx[a], idx[b]] = d[idx[b], idx[a]] = dv
        ks.setdefault(int(s), {})[layer] = (p, d)
    mean_ks = {l: (np.mean([ks[s][l][0] for s in seeds], axis=0), np.mean([ks[s][l][1] for s in seeds], axis=0))
               for l in HIDDEN_LAYERS if all(l in ks[s] for s in seeds)}
    tops = {}  # seed -> layer -> robot -> top-rank summary, ranks in order
    for (s, layer, r), part in neuron.groupby(["seed", "layer", "robot"]):
        tops.setdefault(int(s), {}).setdefault(layer, {})[r] = top_summary(part.sort_values("rank")["distance"])
    tops = {s: {l: {r: t[r] for r in robots if r in t} for l, t in per.items()} for s, per in tops.items()}  # K, B, W, S
    top = ({l: {r: float(np.mean([tops[s][l][r] for s in seeds])) for r in robots if r in tops[seeds[0]][l]}
            for l in sorted(tops[seeds[0]])} if tops else {})
    return FrameSummaries(robots, seeds, ks, mean_ks, tops, top)


def claims_from_frames(table5, proxy, neuron) -> list[dict]:
    """``evaluate_claims`` on the analysis folder's own tables, with ``seeds_holding`` (the seeds on which each
    claim holds alone): the one way the claims are computed, so claims.csv can be recomputed from
    table5.csv, distance_proxy.csv and neuron_proxy.csv (pandas frames of those files' columns).

    The claims use the seed-averaged KS matrices and top-rank summaries; the Eq. 5 proxy is on the true SVs
    (seed-independent)."""
    return claims_from_summaries(summaries_from_frames(table5, neuron), proxy)


def claims_from_summaries(sm: FrameSummaries, proxy) -> list[dict]:
    """``claims_from_frames`` for summaries already computed (``summaries_from_frames``)."""
    robots, seeds = sm.robots, sm.seeds
    proxy_true = {str(r): float(v) for r, v in zip(proxy["robot"], proxy["proxy_true_litres"])} if len(proxy) else {}
    claims = evaluate_claims(robots, sm.mean_ks, proxy_true, sm.top)
    alone = {s: {c["claim"]: c["verdict"] for c in evaluate_claims(robots, sm.ks[s], proxy_true, sm.tops.get(s, {}))}
             for s in seeds}
    for c in claims:
        c["seeds_holding"] = f"{sum(alone[s].get(c['claim']) == 'holds' for s in seeds)}/{len(seeds)}"
    return claims


# ====================================================================== figures


def true_sv_sequences(robots: Sequence[str], pairs: np.ndarray, *, h: float, step_fraction: float, robots_dir=None,
                      device: str | None = "cpu", robot_info: Mapping | None = None, specs: Mapping | None = None,
                      geometry: str = "visual", estimator: str | None = None,
                      link_division: int | None = None) -> tuple[dict, list[str]]:
    """{robot: SV litres per row of ``pairs``} from the engine, and notes (source-file mismatches).

    ``specs``: {robot name: the spec its dataset resolved, e.g. ``name=arm.urdf:root:tip``} (a URDF robot's
    name alone resolves nothing); ``geometry``: the dataset's link geometry (``DataConfig.geometry``);
    ``estimator``, ``link_division``: the dataset's SV estimator and link grids (None: the defaults), so true and
    learned SVs measure alike."""
    from . import settings
    from .robots.catalogue import resolve
    from .sweep import DEFAULT_ESTIMATOR, SweepConfig, SweptVolumeEngine

    out, notes = {}, []
    cfg = SweepConfig(h=h, step_fraction=step_fraction, device=device, estimator=estimator or DEFAULT_ESTIMATOR,
                      link_division=link_division)
    for name in robots:
        robot = resolve((specs or {}).get(name, name), robots_dir=robots_dir, geometry=geometry)
        recorded = (robot_info or {}).get(name, {}).get("sources")
        if recorded and recorded != dict(robot.sources):
            notes.append(f"{name}: the robot files resolved now differ from the dataset's (sha256); the SV "
                         "sequences use the files resolved now")
        out[name] = SweptVolumeEngine(robot, cfg, settings.cache_dir()).volumes(pairs)
    return out, notes
