"""The planner-facing benchmark: how well an SV estimate ranks a roadmap's neighbours, what the paper's ref. [9]
uses a learned SV for.

A sampling-based planner links a configuration to its nearest roadmap nodes under some distance; with SV as
that distance, the nodes reached by the smallest swept volume come first. For Q query configurations and C
roadmap (candidate) configurations drawn uniformly in the dataset's sampling ranges (stream ``planner`` of
``sv.trajectories.sample_pairs``: no training or eval pair), every motion query -> candidate gets

* its exact SV from the engine, with the dataset's h, step rule and estimator, on the dataset's own robots
  (checked by the dataset key, so the labels the nets learned and the truth here come from the same solids);
* a score from each ranker: ``net`` (a trained net's predicted SV), ``euclidean`` (|c - q| in radians, what a
  planner uses without SV) and ``metric`` (the weighted Euclidean joint-space metric of [9],
  ``sv.references.fit_metric``, fitted on the dataset's training rows).

Per query and ranker: recall@k = |top k by the ranker & top k by the exact SV| / k, and Spearman's rho between the
ranker's scores and the exact SVs over the C candidates. Queries per second: scoring and ordering the C
candidates of one query, one query at a time (for ``exact``, the engine's time). Claims "the net ranks better
than <ranker>" are judged per robot by the paired test of ``bench.significance`` over the queries, on rho.

Exact SVs are the slow part (the CPU engine: 4-10 SV/s an arm), so they are kept in the output folder
(``exact_sv.npz``) after every query: an interrupted run resumes, and a rerun with other nets recomputes none.
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sv.errors import ConfigError

from .significance import paired_verdict
from .tables import mean_ci

EXACT_FILE = "exact_sv.npz"
RANKERS = ("net", "metric", "euclidean")  # "exact" is the truth; it is timed, not scored


@dataclass(frozen=True)
class PlannerConfig:
    queries: int = 20
    candidates: int = 50
    ks: tuple[int, ...] = (1, 5, 10)
    seed: int = 0  # of the roadmap (stream "planner"), not of any net
    repeats: int = 3  # timing passes of the learned and closed-form rankers (median)

    def __post_init__(self):
        for name in ("queries", "candidates", "repeats"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"--{name} must be a positive integer, got {v!r}")
        if self.queries < 2:
            raise ConfigError(f"--queries must be >= 2 (the claims pair over queries), got {self.queries}")
        ks = tuple(sorted({int(k) for k in self.ks}))
        if not ks or ks[0] < 1 or ks[-1] > self.candidates:
            raise ConfigError(f"--ks must be in 1..{self.candidates} (the candidates), got {self.ks}")
        object.__setattr__(self, "ks", ks)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"--seed must be a non-negative integer, got {self.seed!r}")


# ------------------------------------------------------------------ the roadmap (plain functions on arrays)
def roadmap(ranges: np.ndarray, cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(queries (Q, dof), candidates (C, dof)) in radians: the c1 of pairs 0..Q-1 and the c2 of pairs Q..Q+C-1
    of the stream ``planner`` (uniform in ``ranges``, like every dataset pair, but never one of them)."""
    from sv.trajectories import sample_pairs

    dof = len(ranges)
    queries = sample_pairs(cfg.queries, ranges, cfg.seed, "planner")[:, :dof]
    candidates = sample_pairs(cfg.candidates, ranges, cfg.seed, "planner", start=cfg.queries)[:, dof:]
    return queries, candidates


def motion_pairs(queries: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(Q * C, 2 dof): row i * C + j is the motion from query i to candidate j."""
    q, c = len(queries), len(candidates)
    return np.hstack([np.repeat(queries, c, axis=0), np.tile(candidates, (q, 1))])


def recall_at_k(scores: np.ndarray, truth: np.ndarray, k: int) -> np.ndarray:
    """(Q,): the share of each query's k smallest-truth candidates among its k smallest-score ones."""
    top_s = np.argsort(scores, axis=1, kind="stable")[:, :k]
    top_t = np.argsort(truth, axis=1, kind="stable")[:, :k]
    return np.array([len(np.intersect1d(a, b)) / k for a, b in zip(top_s, top_t)])


def spearman_rows(scores: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(Q,): Spearman's rho of each query's scores against its truth (ties: average ranks; NaN if constant)."""
    from scipy.stats import spearmanr

    out = []
    for s, t in zip(scores, truth):
        out.append(np.nan if np.ptp(s) == 0 or np.ptp(t) == 0 else float(spearmanr(s, t).statistic))
    return np.array(out)


def per_query(scores: Mapping[str, np.ndarray], truth: np.ndarray, ks) -> pd.DataFrame:
    """One row per (ranker, query): rho and recall@k for each k."""
    frames = []
    for name, s in scores.items():
        df = pd.DataFrame({"ranker": name, "query": np.arange(len(truth)), "rho": spearman_rows(s, truth)})
        for k in ks:
            df[f"recall@{k}"] = recall_at_k(s, truth, k)
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def queries_per_second(score: Callable[[np.ndarray], np.ndarray], pairs_of: list[np.ndarray], repeats: int) -> float:
    """Queries ranked per second: score one query's candidates and order them, query after query (median pass)."""
    times = []
    for _ in range(repeats + 1):  # the first pass warms up (allocations, caches) and is not counted
        t0 = time.perf_counter()
        for x in pairs_of:
            np.argsort(score(x))
        times.append(time.perf_counter() - t0)
    return len(pairs_of) / float(np.median(times[1:]))


def claims(rows: pd.DataFrame, robot: str) -> list[dict]:
    """ "the net ranks better than R" for each other ranker R: paired over the queries on Spearman's rho."""
    net = rows[rows["ranker"] == "net"].set_index("query")["rho"]
    out = []
    for other in [r for r in rows["ranker"].unique() if r != "net"]:
        theirs = rows[rows["ranker"] == other].set_index("query")["rho"]
        v = paired_verdict((net - theirs.reindex(net.index)).tolist())
        out.append({"robot": robot, "claim": f"the net ranks better than {other} (Spearman's rho)", **v.row()})
    return out


# ------------------------------------------------------------------ exact SVs, kept after every query
def _pairs_digest(pairs: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(pairs, dtype=np.float64).tobytes()).hexdigest()


def _read_exact(path: Path, digest: str, robot: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(svs, seconds per query) of ``robot`` kept at ``path`` for these pairs (NaN where not yet computed)."""
    svs, secs = np.full(n, np.nan), None
    if path.is_file():
        with np.load(path) as z:
            if str(z["pairs_sha256"]) != digest:
                raise ConfigError(f"{path}: made for another roadmap or dataset (its pairs differ); "
                                  f"give another --out or delete the file")
            if f"sv_{robot}" in z:
                svs, secs = z[f"sv_{robot}"].copy(), z[f"seconds_{robot}"].copy()
    return svs, secs


def _write_exact(path: Path, digest: str, extra: dict) -> None:
    from sv.datasets.store import atomic_write_bytes

    arrays = {}
    if path.is_file():
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    arrays.update(extra, pairs_sha256=np.array(digest))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())  # a kill mid-write leaves the previous file


def exact_svs(engine, pairs: np.ndarray, n_queries: int, path: Path, robot: str, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """The engine's SV of every motion and the engine seconds of each query, resumed from and kept in ``path``."""
    digest = _pairs_digest(pairs)
    svs, secs = _read_exact(path, digest, robot, len(pairs))
    secs = np.full(n_queries, np.nan) if secs is None else secs
    c = len(pairs) // n_queries
    for i in range(n_queries):
        rows = slice(i * c, (i + 1) * c)
        if np.isfinite(svs[rows]).all():
            if progress:
                progress(1)
            continue
        t0 = time.perf_counter()
        svs[rows] = engine.volumes(pairs[rows])
        secs[i] = time.perf_counter() - t0
        _write_exact(path, digest, {f"sv_{robot}": svs, f"seconds_{robot}": secs})
        if progress:
            progress(1)
    return svs, secs


# ------------------------------------------------------------------ which nets
def parse_models(values) -> dict[str, str]:
    """``--model ROBOT=URI`` (repeatable) as {robot: uri}."""
    out = {}
    for v in values or ():
        robot, sep, uri = v.partition("=")
        if not sep or not robot.strip() or not uri.strip():
            raise ConfigError(f"--model must be ROBOT=URI (e.g. kuka=runs:/<run id>/model), got {v!r}")
        if robot in out:
            raise ConfigError(f"--model: robot {robot!r} is given twice")
        out[robot.strip()] = uri.strip()
    return out


def find_baselines(tracker, dataset, protocol: str = "paper", seed: int = 0) -> tuple[dict[str, str], dict[str, dict]]:
    """Per robot of ``dataset``: the newest finished baseline run on it (same content hash, ``protocol``,
    ``seed``) at its largest data size, as ``runs:/ID/model``; and what was chosen (run id, data size)."""
    from sv.predict import MODEL_PATH

    models, chosen = {}, {}
    runs = tracker.find_runs({"sv_kind": "baseline"})
    for robot in dataset.robots:
        mine = [r for r in runs if r.params.get("target") == robot and r.params.get("dataset_hash") == dataset.content_hash
                and r.params.get("protocol") == protocol and r.params.get("seed") == str(seed)]
        if not mine:
            continue
        best = max(mine, key=lambda r: (int(r.params["datasize"]), r.start_time or 0))
        models[robot] = f"runs:/{best.run_id}/{MODEL_PATH}"
        chosen[robot] = {"run_id": best.run_id, "datasize": int(best.params["datasize"]),
                         "task_key": best.tags.get("task_key", "")}
    return models, chosen


# ------------------------------------------------------------------ the benchmark
@dataclass
class PlannerResult:
    config: PlannerConfig
    per_query: pd.DataFrame  # robot, ranker, query, rho, recall@k...
    summary: pd.DataFrame  # robot, ranker: means (and rho's 95 % CI), queries/s
    claims: pd.DataFrame
    recall_curves: dict  # {robot: {ranker: [recall@1..K]}}
    info: dict


def _summary(rows: pd.DataFrame, qps: Mapping[str, float], robot: str, ks) -> list[dict]:
    out = []
    for name in list(rows["ranker"].unique()) + ["exact"]:
        r = rows[rows["ranker"] == name]
        rec = {"robot": robot, "ranker": name, "queries_per_s": qps.get(name, np.nan)}
        if name == "exact":
            rec.update(rho=1.0, rho_ci_low=1.0, rho_ci_high=1.0, **{f"recall@{k}": 1.0 for k in ks})
        else:
            m, half = mean_ci(r["rho"].tolist())
            rec.update(rho=m, rho_ci_low=m - half, rho_ci_high=m + half,
                       **{f"recall@{k}": float(r[f"recall@{k}"].mean()) for k in ks})
        out.append(rec)
    return out


def run(dataset_dir, models: Mapping[str, str], out, cfg: PlannerConfig = PlannerConfig(), *, robots_dir=None,
        tracking_uri=None, device: str = "cpu", engine_device: str | None = "cpu", cache_dir=None,
        chosen: Mapping[str, dict] | None = None, progress: bool = True) -> PlannerResult:
    """Rank every robot's roadmap (module docstring) and return the tables; exact SVs kept in ``out``."""
    from sv import settings
    from sv.datasets import load
    from sv.datasets.generate import DataConfig, plan
    from sv.predict import load as load_model
    from sv.references import fit_metric
    from sv.sweep import SweptVolumeEngine, resolve_device, robot_shapes

    ds = load(dataset_dir)
    unknown = sorted(set(models) - set(ds.robots))
    if unknown:
        raise ConfigError(f"--model {unknown[0]}: not a robot of {dataset_dir} (it has {', '.join(ds.robots)})")
    if not models:
        raise ConfigError(f"no net to rank with for any robot of {dataset_dir}: give --model ROBOT=URI or a store "
                          f"with its finished baselines")
    predictors = {r: load_model(uri, device=device, tracking_uri=tracking_uri) for r, uri in models.items()}
    for r, pred in predictors.items():
        pred.column(r)  # a net that does not predict its robot fails before the engine runs
    if ds.meta.get("synthetic", True) or "key" not in ds.meta:  # nothing to compare with: no engine made it
        raise ConfigError(f"{dataset_dir}: not made by the engine (a synthetic dataset has no exact SVs); give a "
                          f"dataset made by `sv-bench data`")
    data_cfg = DataConfig.from_record(ds.meta["config"])
    p = plan(data_cfg, robots_dir)
    if p.key != ds.meta.get("key"):
        where = robots_dir or "the built-in robots"
        raise ConfigError(f"{dataset_dir}: made from other robots or engine than {where} give (dataset key "
                          f"{str(ds.meta.get('key'))[:12]} vs {p.key[:12]}); give --robots-dir with the robots it "
                          f"was made from")
    out = Path(out)
    settings.check_output_folder(out, "--out")
    out.mkdir(parents=True, exist_ok=True)
    queries, candidates = roadmap(p.ranges, cfg)
    pairs = motion_pairs(queries, candidates)
    pairs_of = [pairs[i * cfg.candidates:(i + 1) * cfg.candidates] for i in range(cfg.queries)]
    sweep_cfg = data_cfg.sweep_config(resolve_device(engine_device))
    x_train = ds.inputs("train").astype(np.float64)
    rows, summary, verdicts, curves = [], [], [], {}
    k_curve = range(1, min(cfg.candidates, 20) + 1)
    for robot in [r for r in ds.robots if r in models]:
        arm = next(a for a in p.robots if a.name == robot)
        engine = SweptVolumeEngine(arm, sweep_cfg, settings.cache_dir(cache_dir), shapes=robot_shapes(arm))
        bar = _bar(cfg.queries, f"{robot} exact SV (queries)", progress)
        try:
            truth, secs = exact_svs(engine, pairs, cfg.queries, out / EXACT_FILE, robot, bar.update if bar else None)
        finally:
            if bar:
                bar.close()
        metric = fit_metric(x_train, ds.labels("train", robot))
        rankers = {"net": lambda x, r=robot: predictors[r](x, r), "metric": metric,
                   "euclidean": lambda x: np.linalg.norm(x[:, x.shape[1] // 2:] - x[:, :x.shape[1] // 2], axis=1)}
        scores = {name: f(pairs).reshape(cfg.queries, cfg.candidates) for name, f in rankers.items()}
        t = truth.reshape(cfg.queries, cfg.candidates)
        q = per_query(scores, t, cfg.ks)
        q.insert(0, "robot", robot)
        qps = {name: queries_per_second(f, pairs_of, cfg.repeats) for name, f in rankers.items()}
        qps["exact"] = cfg.queries / float(np.nansum(secs)) if np.isfinite(secs).all() else np.nan
        rows.append(q)
        summary += _summary(q, qps, robot, cfg.ks)
        verdicts += claims(q, robot)
        curves[robot] = {name: [float(recall_at_k(s, t, k).mean()) for k in k_curve] for name, s in scores.items()}
    import torch

    info = {"dataset": str(dataset_dir), "content_hash": ds.content_hash, "dataset_key": ds.meta["key"],
            "h": data_cfg.h, "estimator": data_cfg.estimator, "config": asdict(cfg), "models": dict(models),
            "chosen": dict(chosen or {}), "net_device": device, "engine_device": sweep_cfg.device,
            "torch_threads": torch.get_num_threads(), "pairs_per_robot": len(pairs),
            "load_average_1min": os.getloadavg()[0],  # timings on a shared box say so
            "metric_rows": len(x_train)}
    return PlannerResult(cfg, pd.concat(rows, ignore_index=True), pd.DataFrame(summary), pd.DataFrame(verdicts),
                         curves, info)


def _bar(total: int, desc: str, on: bool):
    if not on:
        return None
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="query", file=sys.stderr, dynamic_ncols=True, leave=False)
