"""Values of the report's tables on small hand-made inputs: Table 1's k = 1, 2, 3 and remove-all rows
(model- and sim-side), ``kth``, the derived ``nearest_ahead`` baseline and its ``scorers_vs_sim`` row.

Every expected number is worked out by hand in the comments. Pearson is invariant to an affine change of
either side, so each pair below is (a + b i for scene i, a pattern of 0s and 1s), and over four scenes:
    [0, 0, 1, 1] -> r = 2/sqrt(5);  [1, 1, 0, 0] -> -2/sqrt(5);  [0, 1, 0, 1] -> 1/sqrt(5);
    [0, 0, 0, 1] -> sqrt(3/5);      [1, 0, 0, 0] -> -sqrt(3/5)
(x centred = [-1.5, -0.5, 0.5, 1.5], Sxx = 5; e.g. [0, 0, 1, 1] centred = [-.5, -.5, .5, .5], Syy = 1,
Sxy = 2; [0, 0, 0, 1] centred = [-.25, -.25, -.25, .75], Syy = 0.75, Sxy = 1.5).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis import tables as T
from analysis.load import load_inputs
from analysis.synthetic import make_synthetic

R2 = 2 / math.sqrt(5)
R1 = 1 / math.sqrt(5)
R3 = math.sqrt(3 / 5)
PATTERN = {"up": [0, 0, 1, 1], "down": [1, 1, 0, 0], "alt": [0, 1, 0, 1], "last": [0, 0, 0, 1], "first": [1, 0, 0, 0]}
R_OF = {"up": R2, "down": -R2, "alt": R1, "last": R3, "first": -R3}
SCENES = [f"s{i}" for i in range(4)]


def _ctx() -> T.Ctx:
    return T.Ctx(n_boot=50, rng=np.random.default_rng(0), attention="attention_last", floor=0.001, relevant=0.1)


def _col(pattern: str, base: float = 0.2, scale: float = 0.5) -> list[float]:
    return [base + scale * v for v in PATTERN[pattern]]


# per attention rank k (1 = most attended): the pattern of each delta over the four scenes
AGENT_PATTERNS = {
    1: {"pred_traj_delta": "up", "pred_error_delta": "alt", "sim_traj_delta": "down", "cf_error_delta": "last"},
    2: {"pred_traj_delta": "down", "pred_error_delta": "up", "sim_traj_delta": "alt", "cf_error_delta": "first"},
    3: {"pred_traj_delta": "alt", "pred_error_delta": "down", "sim_traj_delta": "up", "cf_error_delta": "alt"},
}
REMOVE_ALL_PATTERNS = {"pred_traj_delta": "last", "pred_error_delta": "first", "sim_traj_delta": "alt",
                       "cf_error_delta": "down"}
# the counterfactual ADEs [m] of the k-th agent's deletion and of the factual prediction, per scene
CF_ADE = {1: [1.0, 2.0, 3.0, 4.0], 2: [2.0, 2.0, 2.0, 2.0], 3: [0.0, 1.0, 1.0, 0.0]}
CF_ADE_BEFORE = {1: [1.0, 1.0, 1.0, 1.0], 2: [0.5, 0.5, 1.5, 1.5], 3: [3.0, 3.0, 3.0, 0.0]}


def hand_agents() -> pd.DataFrame:
    """Four scenes of three agents; the k-th most attended agent of scene i has attention 0.7 - 0.2 k +
    0.02 i (so the ranks never tie) and the deltas of AGENT_PATTERNS[k]. Rows are not in rank order."""
    rows = []
    for i, sid in enumerate(SCENES):
        for k in (2, 3, 1):  # row order is not the rank order
            r = {"scene_id": sid, "agent_id": f"{sid}_k{k}", "attention_last": 0.7 - 0.2 * k + 0.02 * i,
                 "rank_attention_last": k, "distance": 10.0 * k,
                 "cf_ade": CF_ADE[k][i], "cf_ade_before": CF_ADE_BEFORE[k][i]}
            for c, p in AGENT_PATTERNS[k].items():
                r[c] = _col(p)[i]
            rows.append(r)
    return pd.DataFrame(rows)


def hand_remove_all() -> pd.DataFrame:
    rows = []
    for i, sid in enumerate(SCENES):
        r = {"scene_id": sid, "attention_last": 0.6 + 0.1 * i, "cf_ade": 1.0 + i, "cf_ade_before": 1.0}
        for c, p in REMOVE_ALL_PATTERNS.items():
            r[c] = _col(p, base=1.0, scale=2.0)[i]
        rows.append(r)
    return pd.DataFrame(rows)


def _check(stat, expected: float, n: int = 4) -> None:
    assert stat.value == pytest.approx(expected, abs=1e-12), stat.fmt()
    assert stat.n == n


def test_kth_is_the_agent_of_rank_k_of_each_scene_with_or_without_the_rank_column() -> None:
    agents = hand_agents()
    for k in (1, 2, 3):
        got = T.kth(agents, "attention_last", k)
        assert sorted(got.agent_id) == [f"{s}_k{k}" for s in SCENES]
        fallback = T.kth(agents.drop(columns="rank_attention_last"), "attention_last", k)
        assert sorted(fallback.agent_id) == sorted(got.agent_id)
    assert T.kth(agents, "attention_last", 4).empty  # no scene has a 4th agent


def test_kth_follows_the_rank_column_where_the_scores_tie() -> None:
    # equal attention: the scores file's rank (ties broken by distance) decides, not the row order
    agents = pd.DataFrame({"scene_id": ["a", "a"], "agent_id": ["far", "near"], "attention_last": [0.3, 0.3],
                           "rank_attention_last": [2, 1]})
    assert T.kth(agents, "attention_last", 1).agent_id.tolist() == ["near"]
    assert T.kth(agents, "attention_last", 2).agent_id.tolist() == ["far"]


def test_table1_model_rows_k1_k2_k3_and_remove_all_on_hand_computed_values() -> None:
    agents = hand_agents()
    rows = T.table1_model(agents, hand_remove_all(), _ctx())
    assert len(rows) == 5
    assert [r["removal"].split(" (")[0] for r in rows] == ["k = 1", "k = 2", "k = 3", "All: remove every other agent",
                                                           "All: every single removal pooled"]
    expected = [AGENT_PATTERNS[1], AGENT_PATTERNS[2], AGENT_PATTERNS[3], REMOVE_ALL_PATTERNS]
    for row, pat in zip(rows, expected, strict=False):
        assert row["scenes"] == 4, row["removal"]
        _check(row["Pearson vs pred traj delta (top mode)"], R_OF[pat["pred_traj_delta"]])
        _check(row["r² (top mode)"], R_OF[pat["pred_traj_delta"]] ** 2)
        _check(row["Pearson vs pred error delta"], R_OF[pat["pred_error_delta"]])
        _check(row["r² (error)"], R_OF[pat["pred_error_delta"]] ** 2)
    # spelled out: k = 2 is anti-correlated with the model's trajectory change, k = 3 by 1/sqrt(5)
    assert rows[1]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(-0.894427191, abs=1e-9)
    assert rows[2]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(0.447213595, abs=1e-9)
    assert rows[3]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(0.774596669, abs=1e-9)
    # every single removal pooled: the plain Pearson over every agent row
    pooled = np.corrcoef(agents["attention_last"], agents["pred_traj_delta"])[0, 1]
    assert rows[4]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(pooled, abs=1e-9)
    # the paper's Table 1 as printed beside ours; the pooled row has no paper counterpart
    assert rows[0]["paper Pearson (traj)"] == ".477" and rows[0]["paper R² (traj, as printed)"] == ".128"
    assert rows[3]["paper Pearson (error)"] == ".040" and rows[2]["paper R² (error, as printed)"] == ".0008"
    assert rows[4]["paper Pearson (traj)"] == T.PAPER_NA


def test_table1_sim_rows_k1_k2_k3_and_remove_all_on_hand_computed_values() -> None:
    agents = hand_agents()
    # a fifth scene whose deletions were not re-simulated (sim delta NaN): out of every sim-side row
    extra = agents[agents.scene_id == "s0"].assign(scene_id="s4", sim_traj_delta=np.nan, cf_error_delta=99.0,
                                                   cf_ade=99.0, cf_ade_before=99.0)
    ra = hand_remove_all()
    ra_extra = ra.iloc[:1].assign(scene_id="s4", sim_traj_delta=np.nan, cf_error_delta=99.0, cf_ade=99.0)
    rows = T.table1_sim(pd.concat([agents, extra]), pd.concat([ra, ra_extra]), _ctx())[:4]
    assert [r["removal"].split(" (")[0] for r in rows] == ["k = 1", "k = 2", "k = 3", "All: remove every other agent"]
    expected = [AGENT_PATTERNS[1], AGENT_PATTERNS[2], AGENT_PATTERNS[3], REMOVE_ALL_PATTERNS]
    for row, pat in zip(rows, expected, strict=True):
        assert row["scenes"] == 4, row["removal"]
        _check(row["Pearson vs sim traj delta"], R_OF[pat["sim_traj_delta"]])
        _check(row["R² vs sim traj delta"], R_OF[pat["sim_traj_delta"]] ** 2)
        _check(row["Pearson vs counterfactual error delta"], R_OF[pat["cf_error_delta"]])
        _check(row["R² vs counterfactual error delta"], R_OF[pat["cf_error_delta"]] ** 2)
    # mean ADEs over the scenes, by hand: k = 1 (1+2+3+4)/4, k = 2 2, k = 3 (0+1+1+0)/4, remove-all (1+2+3+4)/4
    for row, ade, before in zip(rows, (2.5, 2.0, 0.5, 2.5), (1.0, 1.0, 2.25, 1.0), strict=True):
        _check(row["mean counterfactual ADE [m]"], ade)
        _check(row["mean factual ADE [m]"], before)


# --------------------------------------------------------------------------- nearest_ahead

# (x [m] ego frame, distance [m], score_nearest_ahead by hand): ahead (x > 0) scores -distance, every
# vehicle not ahead (x <= 0) -1e6 - distance: ahead nearest first, then the others, nearer first
NEAREST_AHEAD = [(10.0, 10.5, -10.5), (25.0, 25.0, -25.0), (-5.0, 5.2, -1e6 - 5.2), (0.0, 3.0, -1e6 - 3.0),
                 (-30.0, 30.0, -1e6 - 30.0)]


def test_nearest_ahead_is_derived_from_x_and_distance_as_documented(tmp_path) -> None:
    scores, cfs, _ = make_synthetic(n_scenes=3, seed=0, agents=(5, 6))
    first = scores.scene_id.iloc[0]
    rows = scores.index[(scores.scene_id == first) & (scores.row_kind == "agent")]
    assert len(rows) == len(NEAREST_AHEAD)
    scores.loc[rows, "x"] = [x for x, _, _ in NEAREST_AHEAD]
    scores.loc[rows, "distance"] = [d for _, d, _ in NEAREST_AHEAD]
    sp = tmp_path / "scores.parquet"
    scores.to_parquet(sp, index=False)
    (tmp_path / "cf").mkdir()
    cfs.to_parquet(tmp_path / "cf" / "counterfactuals.parquet", index=False)
    agents = load_inputs([sp], [tmp_path / "cf"]).agents
    got = agents[agents.scene_id == first].set_index("agent_id").loc[scores.loc[rows, "agent_id"]]
    np.testing.assert_allclose(got["score_nearest_ahead"], [s for _, _, s in NEAREST_AHEAD], rtol=0, atol=1e-9)
    # the other scenes follow the same rule
    rest = agents[agents.scene_id != first]
    np.testing.assert_allclose(rest["score_nearest_ahead"],
                               np.where(rest["x"] > 0, -rest["distance"], -1e6 - rest["distance"]))
    assert "nearest_ahead" in {c.removeprefix("score_") for c in T.scorer_columns(agents)}


def test_scorers_vs_sim_row_of_nearest_ahead_on_hand_made_scenes() -> None:
    ahead = lambda d: -d  # noqa: E731
    behind = lambda d: -1e6 - d  # noqa: E731
    agents = pd.DataFrame({
        "scene_id": ["A"] * 3 + ["B"] * 3 + ["C"] * 3 + ["D"] * 3,
        "score_nearest_ahead": [ahead(10), ahead(20), behind(5), ahead(30), behind(3), behind(40),
                                ahead(15), ahead(12), behind(1), ahead(5), ahead(9), behind(2)],
        # scene D: no deletion moved the ego above the floor (1 mm): nothing to find there
        "sim_traj_delta": [2.0, 0.5, 0.0, 0.0, 1.0, 0.2, 0.1, 0.3, 0.0, 0.0004, 0.0, 0.0],
    })
    ctx = _ctx()
    metrics = T.per_scene_metrics(agents, ["score_nearest_ahead"], ctx.floor)
    row, rnd = T.scorers_vs_sim(agents, ctx, metrics)
    assert row["scorer"] == "nearest_ahead" and rnd["scorer"] == T.RANDOM
    # precision@1: A the top-scored moved the ego most (1), B the top-scored moved it not at all (0), C the
    # nearest ahead (12 m) moved it most (1), D undefined (every delta at or below the floor): 2/3 over 3
    _check(row["precision@1"], 2 / 3, n=3)
    # Spearman: A and C rank the deltas exactly (1); B scores ranks [3, 2, 1], deltas [1, 3, 2]: d = [2, -1, -1],
    # 1 - 6 * 6 / (3 * 8) = -0.5; D undefined (the deltas below the floor count as 0: constant); (1 - 0.5 + 1) / 3
    _check(row["Spearman"], 0.5, n=3)
    # Kendall: A, C 1; B pairs (0,1) -, (0,2) -, (1,2) + -> -1/3; mean (1 - 1/3 + 1) / 3 = 5/9
    _check(row["Kendall"], 5 / 9, n=3)
    # AUROC, pooled over the four scenes: positives (delta > floor) A0 -10, A1 -20, B1 -1e6-3, B2 -1e6-40,
    # C0 -15, C1 -12; negatives A2 -1e6-5 (below 5 positives), B0 -30 (below 4), C2 -1e6-1 (4), D0 -5 (0),
    # D1 -9 (0), D2 -1e6-2 (4): 17 of 6 * 6 pairs
    _check(row["pooled AUROC (delta > floor)"], 17 / 36, n=4)
    # per-scene AUROC: A both positives above the negative (1), B the negative above both (0), C 1; D has no
    # positive: (1 + 0 + 1) / 3
    _check(row["per-scene AUROC"], 2 / 3, n=3)
    # the random scorer: three agents and one largest delta per judged scene, so precision@1 1/3 in expectation,
    # Spearman and Kendall 0, per-scene AUROC 1/2; its interval is where random scorers land
    for key, expected in (("precision@1", 1 / 3), ("Spearman", 0.0), ("Kendall", 0.0), ("per-scene AUROC", 0.5),
                          ("pooled AUROC (delta > floor)", 0.5)):
        assert rnd[key].value == pytest.approx(expected, abs=0.08), key
        assert rnd[key].lo <= expected <= rnd[key].hi, key
    assert rnd["precision@1"].n == 3
