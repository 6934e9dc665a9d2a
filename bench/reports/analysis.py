"""``sv-bench analyze``: the Sec. V-D analysis of a grid's full-data baselines, read back from MLflow (``sv.analysis``: the maths)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# IMPORTS
import pandas as pd
import torch

from sv import __version__
from sv.analysis import (
    DEFAULT_INCREMENTS,
    HIDDEN_LAYERS,
    LAYER_TITLES,
    LAYERS,
    PAPER_PROXY_LITRES,
    REFERENCE,
    SEQUENCES,
    TOP_FRACTION,
    claims_from_summaries,
    cumulative_activations,
    distance_proxy,
    fixed_configuration,
    ks_matrix,
    layer_weights,
    neuronwise_proxy,
    noise_floor,
    offdiag_mean,
    paper_p,
    robot_order,
    summaries_from_frames,
    sweep_pairs,
    true_sv_sequences,
)
from sv.errors import ConfigError
from sv.runs import load_baseline_net
from sv.settings import check_output_folder, folder_problem
from sv.sweep import DEFAULT_ESTIMATOR

from ..session import GridSession
from ..tuned import tuned_cli, tuned_tag
from .figures import figure5, figure6, figure_sv
from .markdown import number, table

FIG5, FIG6, FIG_SV = "fig5_weight_densities.png", "fig6_neuron_proxy.png", "fig_sv_sequences.png"


def find_baselines(tracker, grid, seeds: int, data_id: str, tuned=None) -> tuple[dict[int, dict[str, object]], list[str]]:
    """{seed: {robot: RunRecord}} of the full-data baselines (``tuned``: those of a ``--tuned`` grid, see
    ``sv_bench.grids.Grid.stage1``); and notes on the missing ones."""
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
    from sv.datasets.generate import plan
    from sv.datasets.store import read_meta
    from sv.robots.catalogue import spec_name

    task = grid.data_task(data_id)
    run = tracker.find_run(task.key)
    info = {"data_key": task.key, "data_run_id": run.run_id if run else "", "source": "grid spec"}
    meta, folder = None, run.tags.get("dataset_path") if run is not None else None
    # A dataset folder that is not here (made on another host) falls back to the grid's plan, said in the
    # README's "source"; one that is here with a damaged meta.json is an error (read_meta's one line), not a
    # silent fallback to settings the dataset may not have been made with.
    if folder and Path(folder).is_dir():
        meta = read_meta(Path(folder))
    elif folder:
        info["source"] = f"grid spec (the dataset folder {folder} is not on this host)"
    # The robots as the dataset resolved them (a URDF robot by its spec) and with its link geometry.
    specs = meta["config"]["robots"] if meta is not None else grid.data.robots
    geometry = meta["config"].get("geometry", "visual") if meta is not None else grid.data.geometry
    estimator = meta["config"].get("estimator", DEFAULT_ESTIMATOR) if meta is not None else grid.data.estimator
    division = meta["config"].get("link_division") if meta is not None else grid.data.link_division
    info.update(specs={spec_name(s) or s: s for s in specs}, geometry=geometry, estimator=estimator,
                link_division=division)
    if meta is not None:
        info.update(source=f"{folder}/meta.json", h=float(meta["config"]["h"]),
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


def _fmt_p(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    if p == 0:
        return "0"
    if p >= 0.01:
        return f"{p:.2f}"
    return f"{p:.0e}"


def _csv(df) -> str:
    return df.to_csv(index=False, lineterminator="\n", float_format="%.10g")


@dataclass(frozen=True)
class AnalysisOptions:
    """How the Eq. 5 sweeps are made (``sv-bench analyze --increments --fixed --sequence --device``)."""

    increments: int = DEFAULT_INCREMENTS
    fixed: str = "zero"
    sequence: str = "consecutive"
    device: str | None = "cpu"
    # A .npz of the true SVs of the sweeps (``save_true_svs``): read instead of running the engine, so a machine
    # without the robots or Warp (a GPU box holding the nets) can analyse; written there when absent.
    true_sv: str | None = None

    def __post_init__(self):  # checked before any store is opened or folder written
        if isinstance(self.increments, bool) or not isinstance(self.increments, int) or self.increments < 1:
            raise ConfigError(f"--increments must be a positive integer, got {self.increments!r}")
        if self.sequence not in SEQUENCES:
            raise ConfigError(f"--sequence must be one of {', '.join(SEQUENCES)}, got {self.sequence!r}")
        fixed_configuration(np.zeros((1, 2)), self.fixed)


def analysis_folder(grid, out=None, tuned=()) -> Path:
    """``--out``, else reports/<grid>/analysis (reports/<grid>-tuned/analysis with ``--tuned``)."""
    return Path(out) if out else Path("reports") / (grid.name + ("-tuned" if tuned else "")) / "analysis"


def _true_svs(robots, pairs: np.ndarray, info: dict, robots_dir, options: AnalysisOptions) -> tuple[dict, list[str]]:
    """The engine's SVs of the sweep pairs: from ``options.true_sv`` when that file exists (checked against the
    pairs, h and step fraction), else computed (and saved there if it is set)."""
    path = Path(options.true_sv) if options.true_sv else None
    if path is not None and path.is_file():
        with np.load(path) as f:
            # a file from before the estimator was recorded holds the default estimator's SVs
            made_with = str(f["estimator"]) if "estimator" in f.files else DEFAULT_ESTIMATOR
            division = int(f["link_division"]) or None if "link_division" in f.files else None  # 0 in the file: None
            same = (f["pairs"].shape == pairs.shape and np.array_equal(f["pairs"], pairs)
                    and float(f["h"]) == float(info["h"]) and float(f["step_fraction"]) == float(info["step_fraction"])
                    and made_with == info["estimator"] and division == info.get("link_division"))
            have = [str(r) for r in f["robots"]]
            if not same or any(r not in have for r in robots):
                raise ConfigError(f"--true-sv {path}: made for other sweeps, h, step fraction, estimator, link grids or robots "
                                  f"({', '.join(have)}; {made_with}); "
                                  "delete it to recompute, or give the options it was made with")
            return {r: f[f"sv_{r}"] for r in robots}, [f"true SVs read from {path.name} (sv-bench analyze --true-sv)"]
    out, notes = true_sv_sequences(robots, pairs, h=info["h"], step_fraction=info["step_fraction"],
                                   robots_dir=robots_dir, device=options.device, robot_info=info.get("robot_info"),
                                   specs=info.get("specs"), geometry=info.get("geometry", "visual"),
                                   estimator=info["estimator"], link_division=info.get("link_division"))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(tmp, pairs=pairs, h=info["h"], step_fraction=info["step_fraction"], robots=np.array(list(out)),
                 estimator=info["estimator"], link_division=info.get("link_division") or 0,
                 **{f"sv_{r}": v for r, v in out.items()})
        tmp.replace(path)  # never a half-written file under the real name
    return out, notes


def check_true_sv_file(path) -> None:
    """A --true-sv file that exists must be a .npz with the sweeps' pairs and SVs; one that does not must be
    writable, its folder creatable (one-line error otherwise, before any work: the engine part may take minutes)."""
    p = Path(path).expanduser()
    if p.is_dir():
        raise ConfigError(f"--true-sv {path}: is a folder, not a .npz file")
    if not p.is_file():
        if (problem := folder_problem(p.parent)) is not None:
            raise ConfigError(f"--true-sv {path}: cannot be written: {problem}")
        return
    try:
        with np.load(path) as f:
            missing = [k for k in ("pairs", "h", "step_fraction", "robots") if k not in f.files]
    except Exception as exc:  # noqa: BLE001 - numpy raises several types for a file that is not an archive
        raise ConfigError(f"--true-sv {path}: not a .npz of true SVs ({exc.__class__.__name__}); delete it to "
                          "recompute") from None
    if missing:
        raise ConfigError(f"--true-sv {path}: not a .npz of true SVs (no {', '.join(missing)}); delete it to recompute")


def save_true_svs(session: GridSession, options: AnalysisOptions) -> Path:
    """Only the engine part of the analysis: write ``options.true_sv`` for the grid's robots (no runs needed)."""
    if not options.true_sv:
        raise ConfigError("--engine-only needs --true-sv FILE (where the true SVs go)")
    check_true_sv_file(options.true_sv)
    grid = session.grid
    info = _dataset_info(session.tracker, grid, session.data_id, session.robots_dir)
    pairs, _, _ = sweep_pairs(info["ranges"], options.increments, options.fixed, options.sequence)
    _true_svs(robot_order(list(grid.robots)), pairs, info, session.robots_dir, options)
    return Path(options.true_sv)


def run_analysis(session: GridSession, options: AnalysisOptions = AnalysisOptions(), *, out=None,
                 log: bool = True) -> Path:
    """Analyse the full-data baselines of the session's grid and write the analysis folder (see the module doc).

    A pinned ``--data`` session still needs the robots for the true-SV sequences. A ``--tuned`` session
    analyses a tuned full-data baseline in place of the paper-protocol one (default folder
    reports/<grid>-tuned/analysis)."""
    t_start = time.perf_counter()
    grid, seeds, tracker, data_id, tuning = session.grid, session.seeds, session.tracker, session.data_id, session.tuning
    rdir, tuned, tune_storage = session.robots_dir, session.tuned, session.tune_storage
    increments, fixed, sequence, device = options.increments, options.fixed, options.sequence, options.device
    folder = analysis_folder(grid, out, tuned)
    check_output_folder(folder, "--out" if out else "analysis folder")
    if options.true_sv:
        check_true_sv_file(options.true_sv)
    if log and (problem := tracker.write_problem()) is not None:  # a read-only store is fine for a reader
        print(f"sv-bench: warning: the analysis is written to {folder} but not logged as an MLflow run: {problem}",
              file=sys.stderr)
        log = False
    found, missing = find_baselines(tracker, grid, seeds, data_id, tuning)
    if not found:
        raise ConfigError(f"grid {grid.name}: no finished full-data baseline run at {tracker.uri} "
                          f"(run `sv-bench run --grid {grid.name}` first)")
    if absent := [s for s in range(seeds) if s not in found]:  # missing, not failed: refuse, do not shrink
        hint = f"run `sv-bench run --grid {grid.name} --seeds {seeds}{tuned_cli(tuned, tune_storage)}` first"
        if absent == list(range(absent[0], seeds)) and absent[0] >= 1:
            hint += f", or analyze with --seeds {absent[0]}"
        raise ConfigError(f"grid {grid.name}: {'seed' if len(absent) == 1 else 'seeds'} {', '.join(map(str, absent))} "
                          f"of --seeds {seeds} {'has' if len(absent) == 1 else 'have'} no finished full-data "
                          f"baseline at {tracker.uri}; {hint}")
    info = _dataset_info(tracker, grid, data_id, rdir)
    seeds_used = sorted(found)
    robots = robot_order([r for r in grid.robots if all(r in found[s] for s in seeds_used)])
    if len(robots) < 2:
        raise ConfigError(f"grid {grid.name}: fewer than two robots have a full-data baseline in every seed")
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
        sv_true, sv_notes = _true_svs(robots, pairs, info, rdir, options)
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
        neuron_df = pd.DataFrame(nrows, columns=["seed", "layer", "robot", "rank", "distance"])
        (folder / "neuron_proxy.csv").write_text(_csv(neuron_df))
        summaries = summaries_from_frames(t5, neuron_df)  # the seed-averaged KS matrices and top ranks, as the claims
        top = summaries.top
        total = {l: {r: float(np.mean([distance_proxy(neuron[s][l][r], 0 * neuron[s][l][r]) for s in seeds_used]))
                     for r in neuron[seeds_used[0]][l]} for l in neuron[seeds_used[0]]} if neuron else {}

        claims = claims_from_summaries(summaries, prox)  # from the tables as written: tests recompute claims.csv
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
                metrics.update({f"mean_offdiag_p_{l}": offdiag_mean(p) for l, (p, _) in summaries.mean_ks.items()})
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

    tuned_args = "" if tuned_options is None else tuned_cli(*tuned_options)
    lines = [f"# Network analysis (paper Sec. V-D): grid `{grid.name}`"
             + (" with tuned baselines" if tuned_options is not None else ""), "",
             f"Written by `sv-bench analyze --grid {grid.name} --seeds {seeds} --increments {increments}{tuned_args}` "
             f"(sv-bench {__version__}, `bench/reports/analysis.py`, maths in `sv/analysis.py`) from the MLflow runs at `{tracker.uri}` (experiment "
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
    lines += ["## Setup", "", table(["item", "value"], [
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
                  table([""] + [short.get(r, r) for r in robots], rows), ""]
    means = [[l, f"{offdiag_mean(median_ks[l][0]):.3g}", f"{offdiag_mean(median_ks[l][1]):.3g}",
              _fmt_p(offdiag_mean(np.array([[paper_p(l, a, b) for b in robots] for a in robots])))]
             for l in HIDDEN_LAYERS]
    lines += [table(["layer", "mean off-diagonal p (ours)", "mean KS D (ours)", "mean off-diagonal p (paper)"],
                        means), ""]
    # Eq. 5
    lines += ["## Eq. 5: SV distance proxy to Kuka (litres)", "",
              "`true`: on the engine's SVs; `pred seed s`: on the seed-s baseline nets' predictions of the same "
              "motions; `rms step`: true / sqrt(number of motions); `noise floor`: the proxy that the step-to-step "
              "scatter of the two sequences alone would give (upper bound, `sv.analysis.noise_floor`). Per-joint parts in "
              "[`distance_proxy.csv`](distance_proxy.csv), sequences in [`sv_sequences.csv`](sv_sequences.csv).", ""]
    if len(prox):
        pred_cols = [c for c in prox.columns if c.startswith("proxy_pred_seed")]
        lines += [table(["robot", "true (ours)", "paper", "rms step diff", "noise floor"]
                            + [c.replace("proxy_pred_seed", "pred seed ") for c in pred_cols],
                            [[r["robot"], f"{r['proxy_true_litres']:.1f}", number(r["paper_litres"], 1),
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
                  table(["layer"] + [f"{r}: top / all" for r in next(iter(top.values()))],
                            [[l.replace("Phi", "Φ")] + [f"{top[l][r]:.3g} / {total[l][r]:.3g}" for r in top[l]]
                             for l in top]), ""]
    lines += ["## The paper's observations on these numbers", "",
              "Computed by `sv.analysis.claims_from_frames` from table5.csv, distance_proxy.csv and neuron_proxy.csv "
              "(seed-averaged KS matrices and top-rank summaries; [`claims.csv`](claims.csv)); `seeds` counts the seeds on which the claim holds alone.", "",
              table(["claim", "verdict", "our numbers", "rule", "paper", "seeds"],
                        [[c["claim"], f"**{c['verdict']}**", c["evidence"], c["rule"], c["paper"], c["seeds_holding"]]
                         for c in claims]) if claims else "No claim applies to these robots.", ""]
    lines += ["## Figures", "", f"![Fig. 5]({FIG5})", "", f"Fig. 5: {figs['fig5']}.", "",
              f"![Fig. 6]({FIG6})", "", f"Fig. 6: {figs['fig6']}.", "",
              f"![SV sequences]({FIG_SV})", "", f"SV sequences: {figs['sv']}.", ""]
    lines += ["## Timings", "", table(["step", "seconds"], [[k, f"{v:.1f}"] for k, v in timings.items()]), ""]
    return "\n".join(lines)
