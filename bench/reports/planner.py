"""The planner benchmark's report (``sv-bench planner``): tables, claims and a figure of recall@k."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import numpy as np

from sv.datasets.store import atomic_write_bytes

from ..planner import PlannerResult
from ..significance import TEST_NAME
from .markdown import number, table

RANKER_TEXT = {"net": "the trained net's predicted SV", "metric": "weighted Euclidean metric of [9], fitted on the "
               "training rows", "euclidean": "Euclidean joint distance |c - q|", "exact": "the engine's exact SV"}


def _csv(df) -> bytes:
    return df.to_csv(index=False, lineterminator="\n", float_format="%.10g").encode()


def figure(result: PlannerResult, path: Path) -> None:
    """recall@k against k, one panel per robot, one line per ranker."""
    from matplotlib.figure import Figure

    robots = list(result.recall_curves)
    fig = Figure(figsize=(3.2 * len(robots) + 0.5, 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(robots), sharey=True))
    for ax, robot in zip(axes, robots):
        for i, (name, ys) in enumerate(result.recall_curves[robot].items()):
            ax.plot(range(1, len(ys) + 1), ys, marker="o", ms=3, color=f"C{i}", label=name)
        ax.set(title=robot, xlabel="k", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("recall@k (mean over queries)")
    axes[-1].legend(fontsize="small")
    cfg = result.config
    fig.suptitle(f"Ranking {cfg.candidates} roadmap candidates of {cfg.queries} queries by SV: recall@k against "
                 f"the exact SV")
    fig.savefig(path, dpi=110)


def write(result: PlannerResult, out) -> Path:
    """README.md, summary.csv, per_query.csv, claims.csv, recall.png and meta.json in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg, info = result.config, result.info
    atomic_write_bytes(out / "summary.csv", _csv(result.summary))
    atomic_write_bytes(out / "per_query.csv", _csv(result.per_query))
    atomic_write_bytes(out / "claims.csv", _csv(result.claims))
    meta = {**info, "machine": {"python": platform.python_version(), "platform": platform.platform(),
                                "processor": platform.processor() or platform.machine()},
            "test": TEST_NAME}
    atomic_write_bytes(out / "meta.json", (json.dumps(meta, indent=1, default=str) + "\n").encode())
    figure(result, out / "recall.png")
    ks = cfg.ks
    header = ["robot", "ranker", "Spearman's rho (95 % CI)"] + [f"recall@{k}" for k in ks] + ["queries/s"]
    rows = []
    for _, r in result.summary.iterrows():
        rho = (number(r["rho"], 3) if r["ranker"] == "exact" else
               f"{number(r['rho'], 3)} ({number(r['rho_ci_low'], 3)} .. {number(r['rho_ci_high'], 3)})")
        rows.append([r["robot"], r["ranker"], rho] + [number(r[f"recall@{k}"], 2) for k in ks]
                    + [f"{r['queries_per_s']:,.3g}" if np.isfinite(r["queries_per_s"]) else "–"])
    claim_rows = [[c["robot"], c["claim"], c["verdict"], number(c["mean_diff"], 3),
                   f"{number(c['ci_low'], 3)} .. {number(c['ci_high'], 3)}",
                   f"{c['p_value']:.2g}" if np.isfinite(c["p_value"]) else "–", int(c["n_pairs"])]
                  for _, c in result.claims.iterrows()]
    chosen = info.get("chosen") or {}
    nets = [[r, info["models"][r], chosen.get(r, {}).get("datasize", "–"), chosen.get(r, {}).get("task_key", "–")]
            for r in info["models"]]
    text = f"""# Planner benchmark: ranking roadmap neighbours by swept volume

What the paper's ref. [9] uses a learned SV for: a sampling-based planner links a configuration to the roadmap
nodes reached with the smallest swept volume. For {cfg.queries} query configurations and {cfg.candidates}
candidate configurations (uniform in the dataset's sampling ranges, seed {cfg.seed}, a stream no dataset pair
comes from), every motion query -> candidate is scored by each ranker and by the engine's exact SV
({info['pairs_per_robot']:,} exact SVs a robot, h = {info['h']:g} m, estimator `{info['estimator']}`, the
dataset's own robots). Per query: recall@k = share of the k smallest-SV candidates among the ranker's k first,
and Spearman's rho of the ranker's order against the exact one; means over the queries.

Rankers: {'; '.join(f'`{k}`: {v}' for k, v in RANKER_TEXT.items())}. Queries/s: scoring and ordering the
{cfg.candidates} candidates of one query at a time (nets on `{info['net_device']}`, {info['torch_threads']}
torch threads, load average {info.get('load_average_1min', float('nan')):.1f} over the last minute when timed;
`exact`: the engine on `{info['engine_device']}`, from the time it took when the exact SVs were computed, which
`exact_sv.npz` keeps with them). On a shared machine the rates are lower bounds.

Dataset `{info['dataset']}` (content hash {info['content_hash'][:12]}).

## Results

{table(header, rows)}

![recall@k](recall.png)

## Claims

Each claim is judged per robot on the per-query differences of Spearman's rho ({TEST_NAME} over the
{cfg.queries} queries; 95 % CI of the mean difference; alpha 0.05): holds / fails / not significant.

{table(["robot", "claim", "verdict", "mean diff.", "95 % CI", "p", "queries"], claim_rows)}

## Nets

{table(["robot", "model", "data size", "task key"], nets)}

Files: `summary.csv`, `per_query.csv`, `claims.csv`, `meta.json` (configuration, machine), `exact_sv.npz` (the
exact SVs, reused by a rerun with other nets). Made by `sv-bench planner` (bench/planner.py).
"""
    atomic_write_bytes(out / "README.md", text.encode())
    return out
