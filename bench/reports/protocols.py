"""The paper and the modern protocol (``sv.protocols``), side by side (``sv-bench compare-protocols``).

Input: two report folders of one grid and dataset, one trained under each protocol (e.g.
``reports/full`` and ``reports/full-modern``); every number is recomputed from their
``raw_runs.csv`` and ``spec.json`` alone, by the functions of ``sv_bench.tables``.

* **Sizes.** Each reduced size is compared at equal data size (both grids have the same
  ``small_sizes``); "full" pairs each spec's own ``full_size`` (the modern protocol's is the
  training file less its validation rows, e.g. 98,000 against the paper's 100,000).
* **Rows** (``protocols.csv``): Table IV's rows of each report (``sv_bench.tables.compute_table4``:
  the baseline over all robots, the selected-triplet transfers per number of source robots, stage 2
  at the reduced sizes and stage 1 at full data, and the best reference), each report with its own
  Table II selection and its own best reference; mean over seeds of the per-seed mean over robots,
  the 95 % CI half-width over seeds and the number of seeds, per protocol.
* **Claims** (``protocol_claims.csv``): verdicts of ``sv_bench.significance.paired_verdict`` on the
  paired differences over (seed, target): the modern baseline against the paper baseline, the modern
  transfer against the paper transfer (each protocol's selected triplet; pairs where both have a
  run), and, within the modern report, the rows of its own tested claims
  (``sv_bench.tables.compute_tested_claims``) "transfer beats baseline" and "baseline beats the best
  reference".
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from sv.errors import ConfigError

from ..significance import ALPHA, TEST_NAME, paired_verdict
from ..tables import (
    RAW_FILE,
    SPEC_FILE,
    _by_seed_target,
    _match,
    compute_table2,
    compute_table4,
    compute_tested_claims,
    format_table,
    read_raw,
    select_triplets,
    to_csv_text,
)
from .markdown import number
from .markdown import table as md_table

PROTOCOLS_FILE, CLAIMS_FILE = "protocols.csv", "protocol_claims.csv"
FULL = "full"
# spec.json keys two reports must share to be one grid on one dataset (full_size, epochs, seeds, protocol,
# precision and the batch rule belong to the protocol or the run; "grid" is compared without its -<protocol>)
SAME_KEYS = ("robots", "small_sizes", "sls", "n_sources", "thresholds", "data")
ROW_COLUMNS = ("model", "n_src", "size", "paper_datasize", "paper_detail", "paper_mean", "paper_ci95",
               "paper_n_seeds", "modern_datasize", "modern_detail", "modern_mean", "modern_ci95", "modern_n_seeds",
               "modern_minus_paper")
CLAIM_COLUMNS = ("id", "claim", "size", "paper_datasize", "modern_datasize", "n_src", "opponent", "verdict",
                 "mean_diff", "ci_low", "ci_high", "p_value", "n_pairs", "test", "pairs")
MODERN_CLAIMS = {"transfer_beats_baseline": "modern_transfer_beats_modern_baseline",
                 "baseline_beats_best_reference": "modern_baseline_beats_modern_best_reference"}


@dataclass(frozen=True)
class Side:
    """One protocol's report: its raw frame, its spec and its Table II selection of triplets."""

    raw: pd.DataFrame
    spec: Mapping
    selection: Mapping[int, tuple[int, int]]

    @classmethod
    def of(cls, raw: pd.DataFrame, spec: Mapping) -> Side:
        return cls(raw, spec, select_triplets(compute_table2(raw, spec)))

    @property
    def protocol(self) -> str:
        return protocol_of(self.spec)


def protocol_of(spec: Mapping) -> str:
    """A spec's protocol; spec.json files written before the key existed are the paper's."""
    return spec.get("protocol") or "paper"


def sizes(spec: Mapping) -> list[tuple[str, int]]:
    """(label, data size) of a grid: each reduced size, then ``full`` at the spec's own full size."""
    return [*((str(s), int(s)) for s in sorted(spec["small_sizes"])), (FULL, int(spec["full_size"]))]


def _triplet(sel: Mapping[int, tuple[int, int]], n: int) -> str:
    return f"SL{sel[n][0]} HL{sel[n][1]}" if n in sel else ""


def _grid_base(spec: Mapping) -> str:
    return str(spec.get("grid", "")).removesuffix(f"-{protocol_of(spec)}")


# ---------------------------------------------------------------- checks
def check_comparable(paper: Side, modern: Side, paper_dir=".", modern_dir=".") -> None:
    """ConfigError (one line, naming the file) unless ``paper`` is a paper-protocol report, ``modern`` a
    modern-protocol one, and both are reports of one grid on one dataset."""
    p_spec, m_spec = Path(paper_dir) / SPEC_FILE, Path(modern_dir) / SPEC_FILE
    for side, file, want, which in ((paper, p_spec, "paper", "first"), (modern, m_spec, "modern", "second")):
        if side.protocol != want:
            raise ConfigError(f"{file}: a report of the {side.protocol} protocol (grid {side.spec.get('grid')!r}); "
                              f"the {which} folder must be a {want}-protocol report")
        got = sorted(set(side.raw["protocol"][side.raw["protocol"] != ""]) - {want})
        if got:
            raise ConfigError(f"{file.parent / RAW_FILE}: runs of the {', '.join(got)} protocol in a report whose "
                              f"spec.json says {want}")
    pairs = [("grid", _grid_base(paper.spec), _grid_base(modern.spec)),
             *((k, paper.spec.get(k), modern.spec.get(k)) for k in SAME_KEYS)]
    for key, a, b in pairs:
        if a != b:
            raise ConfigError(f"{p_spec} and {m_spec} are not reports of one grid and dataset: {key} is {a!r} vs {b!r}")
    hashes = [set(s.raw["dataset_hash"]) - {""} for s in (paper, modern)]
    if all(hashes) and not hashes[0] & hashes[1]:
        raise ConfigError(f"{Path(paper_dir) / RAW_FILE} and {Path(modern_dir) / RAW_FILE} are runs on different "
                          f"datasets: dataset_hash {', '.join(sorted(h[:10] for h in hashes[0]))} vs "
                          f"{', '.join(sorted(h[:10] for h in hashes[1]))}")


# ---------------------------------------------------------------- protocols.csv
def compare_frame(paper: Side, modern: Side) -> pd.DataFrame:
    """Table IV's rows of both reports side by side, one row per model and size label (numeric, floats)."""
    t4 = {s.protocol: compute_table4(s.raw, s.spec, s.selection) for s in (paper, modern)}
    sz = {s.protocol: dict(sizes(s.spec)) for s in (paper, modern)}
    labels = [label for label, _ in sizes(paper.spec)]

    def cell(proto: str, model: str, label: str, n_src=""):
        df = t4[proto]
        df = df[df["datasize"].astype(str) == str(sz[proto][label])]
        if model == "reference":
            df = df[df["model"].astype(str).str.startswith("reference:")]
        else:
            df = df[(df["model"] == model) & (df["n_src"].astype(str) == str(n_src))]
        if not len(df):
            return {"datasize": sz[proto][label], "detail": "", "mean": math.nan, "ci95": math.nan, "n_seeds": 0}
        r = df.iloc[0]
        detail = r["model"].removeprefix("reference:") if model == "reference" else (
            f"SL{r['sl']} HL{r['hl']}" if model == "transfer" else "")
        return {"datasize": sz[proto][label], "detail": detail, "mean": float(r["value"]), "ci95": float(r["ci95"]),
                "n_seeds": int(r["n_seeds"])}

    models = [("baseline", ""), *(("transfer", n) for n in paper.spec["n_sources"]), ("reference", "")]
    rows = []
    for model, n in models:
        for label in labels:
            p, m = cell("paper", model, label, n), cell("modern", model, label, n)
            if model != "baseline" and not (p["detail"] or m["detail"]):
                continue  # no selected triplet / no reference in either report
            rows.append({"model": "best reference" if model == "reference" else model, "n_src": n, "size": label,
                         **{f"paper_{k}": v for k, v in p.items()}, **{f"modern_{k}": v for k, v in m.items()},
                         "modern_minus_paper": m["mean"] - p["mean"]})
    return pd.DataFrame(rows, columns=list(ROW_COLUMNS))


# ---------------------------------------------------------------- protocol_claims.csv
def compare_claims(paper: Side, modern: Side) -> pd.DataFrame:
    """The claims of the module docstring, each a paired verdict over (seed, target) (numeric, floats)."""
    rows = []
    p_sz, m_sz = dict(sizes(paper.spec)), dict(sizes(modern.spec))

    def add(cid, claim, label, n_src, opponent, ours, theirs):
        keys = sorted(set(ours) & set(theirs))
        v = paired_verdict([ours[k] - theirs[k] for k in keys])
        rows.append({"id": cid, "claim": claim, "size": label, "paper_datasize": p_sz[label],
                     "modern_datasize": m_sz[label], "n_src": n_src, "opponent": opponent,
                     **{k: val for k, val in v.row().items() if k != "n_pairs"}, "n_pairs": v.n,
                     "pairs": "(seed, target)"})

    def at(label: str) -> str:
        return f"n = {p_sz[label]}" if label != FULL else f"full data (n = {m_sz[label]} vs {p_sz[label]})"

    for label, _ in sizes(paper.spec):
        add("modern_baseline_beats_paper_baseline", f"The modern baseline beats the paper baseline at {at(label)}",
            label, "", "paper baseline",
            _by_seed_target(_match(modern.raw, kind="baseline", datasize=m_sz[label])),
            _by_seed_target(_match(paper.raw, kind="baseline", datasize=p_sz[label])))
    for n in paper.spec["n_sources"]:
        if n not in paper.selection or n not in modern.selection:
            continue
        (psl, phl), (msl, mhl) = paper.selection[n], modern.selection[n]
        for label, _ in sizes(paper.spec):
            add("modern_transfer_beats_paper_transfer",
                f"The modern transfer ({n} src, {_triplet(modern.selection, n)}) beats the paper transfer "
                f"({_triplet(paper.selection, n)}) at {at(label)}", label, n,
                f"paper transfer ({_triplet(paper.selection, n)})",
                _by_seed_target(_match(modern.raw, kind="transfer", datasize=m_sz[label], n_src=n, sl=msl, hl=mhl)),
                _by_seed_target(_match(paper.raw, kind="transfer", datasize=p_sz[label], n_src=n, sl=psl, hl=phl)))
    by_size = {size: label for label, size in m_sz.items()}
    tested = compute_tested_claims(modern.raw, modern.spec, modern.selection)
    for cid in MODERN_CLAIMS:  # the modern report's own tested claims, as its claims_tested.csv has them
        for _, r in tested[tested["id"] == cid].iterrows():
            label = by_size[int(r["datasize"])]
            rows.append({**{k: r[k] for k in ("verdict", "mean_diff", "ci_low", "ci_high", "p_value", "n_pairs",
                                              "test", "pairs", "n_src")},
                         "id": MODERN_CLAIMS[cid], "claim": f"Modern protocol: {r['claim']}", "size": label,
                         "paper_datasize": "", "modern_datasize": m_sz[label],
                         "opponent": f"modern {r['opponent']}"})
    return pd.DataFrame(rows, columns=list(CLAIM_COLUMNS))


# ---------------------------------------------------------------- reading and writing
def _read_side(folder: Path, which: str) -> tuple[Side, str]:
    """A report folder's Side and the sha256 of its raw_runs.csv; a one-line ConfigError naming the file."""
    for name in (RAW_FILE, SPEC_FILE):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder / name}: no such file; the {which} folder must be a report folder "
                              f"({RAW_FILE} and {SPEC_FILE}, written by `sv-bench report`)")
    try:
        spec = json.loads((folder / SPEC_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{folder / SPEC_FILE}: not valid JSON ({exc})") from None
    missing = [k for k in ("full_size", "small_sizes", "n_sources", "sls", "thresholds") if k not in spec] \
        if isinstance(spec, dict) else ["(not a JSON object)"]
    if missing:
        raise ConfigError(f"{folder / SPEC_FILE}: not a report spec (no {', '.join(missing)})")
    data = (folder / RAW_FILE).read_bytes()
    try:
        raw = read_raw(folder / RAW_FILE)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{folder / RAW_FILE}: not a raw runs table ({' '.join(str(exc).split())})") from None
    return Side(raw, spec, {}), hashlib.sha256(data).hexdigest()


def compare(paper_dir, modern_dir, out_dir="reports/protocols") -> Path:
    """Write ``protocols.csv``, ``protocol_claims.csv`` and README.md into ``out_dir`` (created) from the two
    report folders (module docstring); returns ``out_dir``. Bad input: a one-line ConfigError, nothing written."""
    from sv.settings import check_output_folder

    check_output_folder(out_dir, "--out")  # before any table is computed
    paper_dir, modern_dir, out = Path(paper_dir), Path(modern_dir), Path(out_dir)
    (p, p_sha), (m, m_sha) = _read_side(paper_dir, "first"), _read_side(modern_dir, "second")
    check_comparable(p, m, paper_dir, modern_dir)  # before the (slow) Table II of either report
    paper, modern = Side.of(p.raw, p.spec), Side.of(m.raw, m.spec)
    frame, claims = compare_frame(paper, modern), compare_claims(paper, modern)
    out.mkdir(parents=True, exist_ok=True)
    (out / PROTOCOLS_FILE).write_text(to_csv_text(format_table(frame)))
    (out / CLAIMS_FILE).write_text(to_csv_text(format_table(claims)))
    (out / "README.md").write_text(readme(frame, claims, paper, modern, {"paper": (paper_dir, p_sha),
                                                                         "modern": (modern_dir, m_sha)}, out))
    return out


def readme(frame: pd.DataFrame, claims: pd.DataFrame, paper: Side, modern: Side, sources: Mapping, out) -> str:
    """The README text: both tables in Markdown, the test named, the raw files with their sha256 prefix."""

    def acc(mean, ci, n):
        if not math.isfinite(float(mean)):
            return "–"
        return number(mean, 2) + (f" ± {number(ci, 2)}" if math.isfinite(float(ci)) else "") + f" ({n})"

    def pp(x):
        return "–" if not math.isfinite(float(x)) else f"{float(x):+.2f}"

    def name(r):
        if r["model"] == "transfer":
            return f"transfer, {r['n_src']} src"
        return r["model"]

    def detail(a, b):
        return a if a == b else f"{a or '–'} / {b or '–'}"

    rows = [[name(r), r["size"] if r["size"] != FULL else f"full ({r['paper_datasize']} / {r['modern_datasize']})",
             detail(r["paper_detail"], r["modern_detail"]),
             acc(r["paper_mean"], r["paper_ci95"], r["paper_n_seeds"]),
             acc(r["modern_mean"], r["modern_ci95"], r["modern_n_seeds"]), pp(r["modern_minus_paper"])]
            for _, r in frame.iterrows()]
    crow = [[r["claim"], r["verdict"], pp(r["mean_diff"]),
             "–" if not math.isfinite(float(r["ci_low"])) else f"[{float(r['ci_low']):+.2f}, {float(r['ci_high']):+.2f}]",
             "–" if not math.isfinite(float(r["p_value"])) else f"{float(r['p_value']):.3g}", str(r["n_pairs"])]
            for _, r in claims.iterrows()]
    files = "\n".join(f"* {proto}: `{folder}/` (grid `{side.spec.get('grid')}`, {side.spec.get('seeds')} seed(s), "
                      f"precision {side.spec.get('precision') or 'fp32'}, full size {side.spec['full_size']}): "
                      f"`{folder / RAW_FILE}` (sha256 `{sha[:16]}`) and `{folder / SPEC_FILE}`; selected triplets "
                      + (", ".join(f"{n} src {_triplet(side.selection, n)}" for n in sorted(side.selection)) or "none")
                      for proto, side, (folder, sha) in (("paper", paper, sources["paper"]),
                                                          ("modern", modern, sources["modern"])))
    (pdir, _), (mdir, _) = sources["paper"], sources["modern"]
    counts = claims["verdict"].value_counts().to_dict() if len(claims) else {}
    summary = ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "no claims"
    return f"""# The paper protocol and the modern protocol, side by side (grid `{_grid_base(paper.spec)}`)

Written by `sv-bench compare-protocols {pdir} {mdir} --out {out}` (`sv_bench.reports.protocols.compare`). Every
number below is **computed, not typed**: recomputed by `bench/reports/protocols.py` with the functions of
`bench/tables.py` from these files alone:

{files}

The protocols are described in `sv/protocols.py`. Reduced sizes are compared at equal data size; "full" pairs each
report's own full size (the modern protocol holds the validation rows out of the training file).

## Mean final eval accuracy (%), Table IV's rows of each report

Mean over seeds of the per-seed mean over robots (baseline, best reference) or over unseen targets (transfers),
± the half-width of the Student-t 95 % CI over seeds, (number of seeds). Transfers: each report's own selected
triplet (Table II), stage-2 runs at the reduced sizes and stage-1 runs at full data, as in Table IV. Best
reference: each report's best reference estimator at that size. Triplet / estimator: paper / modern where they
differ. [`{PROTOCOLS_FILE}`]({PROTOCOLS_FILE})

{md_table(["model", "n", "triplet / estimator", "paper", "modern", "modern - paper (pp)"], rows, compact=True)}

## Claims, with a test

Test: {TEST_NAME} (`sv_bench.significance.paired_verdict`, alpha = {ALPHA}) on the paired differences in accuracy
points over (seed, target) units (transfers from several source sets to one target averaged first); a verdict is
`holds` if the mean difference is > 0 and p < alpha, `fails` if < 0 and p < alpha, else `not significant`. Across
protocols the units pair by seed number and target (only those both reports have); the within-modern rows are the
modern report's own `claims_tested.csv` rows. {summary}. [`{CLAIMS_FILE}`]({CLAIMS_FILE})

{md_table(["claim", "verdict", "mean diff (pp)", "95 % CI", "p", "pairs"], crow, compact=True)}
"""
