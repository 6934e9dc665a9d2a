"""Every committed analysis folder (reports/*/analysis, written by ``sv-bench analyze``) is recomputed from its own
CSVs: the claims from table5.csv, distance_proxy.csv and neuron_proxy.csv by ``sv.analysis.claims_from_frames``
(the function analyze itself uses), the Eq. 5 proxies from the SV sequences, the median p-value matrices from the
long table. No MLflow and no nets: the nets' outputs are in the CSVs."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sv.analysis import HIDDEN_LAYERS, REFERENCE, claims_from_frames, distance_proxy, noise_floor

ROOT = Path(__file__).resolve().parents[3]
FOLDERS = sorted(p for p in (ROOT / "reports").glob("*/analysis") if (p / "claims.csv").is_file())


def _read(folder: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(folder / name, keep_default_na=False, na_values=[""])


def _claims(folder: Path) -> pd.DataFrame:
    got = claims_from_frames(_read(folder, "table5.csv"), _read(folder, "distance_proxy.csv"),
                             _read(folder, "neuron_proxy.csv"))
    return pd.DataFrame(got, columns=["claim", "verdict", "evidence", "rule", "paper", "seeds_holding"])


def test_there_is_a_committed_analysis():
    assert FOLDERS, "no reports/*/analysis/claims.csv (sv-bench analyze writes one)"


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.parent.name)
def test_claims_are_recomputed_from_the_folders_tables(folder):
    pd.testing.assert_frame_equal(_claims(folder), _read(folder, "claims.csv"), check_dtype=False)
    readme = (folder / "README.md").read_text()
    for c in _read(folder, "claims.csv").itertuples():  # the README shows the same verdicts
        assert f"| {c.claim} | **{c.verdict}** | {c.evidence} |" in readme


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.parent.name)
def test_proxies_and_median_tables_follow_from_the_sequences_and_the_long_table(folder):
    seq, prox, t5 = _read(folder, "sv_sequences.csv"), _read(folder, "distance_proxy.csv"), _read(folder, "table5.csv")
    joints = sorted(seq["joint"].unique())
    for row in prox.itertuples():
        ref, other = seq[f"sv_{REFERENCE}"].to_numpy(), seq[f"sv_{row.robot}"].to_numpy()
        assert row.proxy_true_litres == pytest.approx(distance_proxy(ref, other), rel=1e-8)
        assert row.rms_step_diff_litres == pytest.approx(row.proxy_true_litres / np.sqrt(len(seq)), rel=1e-8)
        sel = [seq["joint"].to_numpy() == j for j in joints]
        assert row.noise_floor_litres == pytest.approx(
            np.sqrt(sum(noise_floor(ref[s], other[s]) ** 2 for s in sel)), rel=1e-8)
        for j, s in zip(joints, sel):
            assert getattr(row, f"proxy_true_J{j}") == pytest.approx(distance_proxy(ref[s], other[s]), rel=1e-8)
        for col in [c for c in prox.columns if c.startswith("proxy_pred_seed")]:
            seed = col.removeprefix("proxy_pred_seed")
            pred = distance_proxy(seq[f"pred_{REFERENCE}_seed{seed}"], seq[f"pred_{row.robot}_seed{seed}"])
            assert getattr(row, col) == pytest.approx(pred, rel=1e-8)
    for layer in HIDDEN_LAYERS:
        m = _read(folder, f"table5_{layer}.csv").set_index("robot")
        med = t5[t5["layer"] == layer].groupby(["robot_a", "robot_b"])["p_value"].median()
        for (a, b), p in med.items():
            assert m.loc[a, b] == pytest.approx(p, rel=1e-8, abs=1e-300)
            assert m.loc[b, a] == m.loc[a, b]


def test_a_changed_table_changes_the_verdicts():
    """The recomputation can fail: Baxter's KS p-values raised to 1 and WAM's proxy above the others' flip
    claims (a)/(b1) and (b2) of the committed folder."""
    folder = FOLDERS[0]
    t5, prox, neuron = _read(folder, "table5.csv"), _read(folder, "distance_proxy.csv"), _read(folder, "neuron_proxy.csv")
    before = {c["claim"][:4]: c["verdict"] for c in claims_from_frames(t5, prox, neuron)}
    baxter = (t5["robot_a"] == "baxter") | (t5["robot_b"] == "baxter")
    t5.loc[baxter, "p_value"] = 1.0
    prox.loc[prox["robot"] == "wam", "proxy_true_litres"] = 1e6
    after = {c["claim"][:4]: c["verdict"] for c in claims_from_frames(t5, prox, neuron)}
    assert before["(b1)"] == "holds" and after["(b1)"] == "does not hold"
    assert after["(b2)"] == "does not hold" and "wam" in next(c["evidence"] for c in claims_from_frames(t5, prox, neuron)
                                                             if c["claim"].startswith("(b2)")).split(",")[-1]
