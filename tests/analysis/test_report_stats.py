"""The report's statistics for a hostile reviewer (issues 25 and 26): the hierarchical bootstrap, AP and
best-threshold F1, the leader / beyond-the-leader split with paired differences, Table 1 explained, and
several training seeds (mean over seeds, stability)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis import headline as H
from analysis import populations as P
from analysis import seeds as S
from analysis import stats as st
from analysis import table1 as X
from analysis import tables as T
from analysis.load import load_inputs
from analysis.report import build_report, noise_floor
from analysis.synthetic import write_synthetic, write_synthetic_seeds
from attnimp_sumo.common.config import ReportConfig


def _ids(runs: int, blocks: int, per_block: int = 2) -> list[str]:
    """Scene ids of ``runs`` runs with ``blocks`` 30 s blocks each."""
    return [f"grid-s{r}/s0/t{(30 * b + 5 * k) * 10}/veh{k}" for r in range(runs) for b in range(blocks)
            for k in range(per_block)]


def _width(s: st.Stat) -> float:
    return s.hi - s.lo


def test_the_hierarchical_bootstrap_carries_the_variance_between_runs():
    ids = np.array(_ids(6, 20))
    run = np.array([int(s.split("/")[0].split("-s")[1]) for s in ids], dtype=float)
    value = run + np.random.default_rng(0).normal(0, 0.1, run.size)  # the runs differ, blocks within a run barely
    order = np.argsort(ids)
    ids, value = ids[order], value[order]
    flat = st.mean_over_scenes(value, 400, st.Resampler(0, 30.0), "v", ids)
    hier = st.mean_over_scenes(value, 400, st.Resampler(0, 30.0, hierarchical=True), "v", ids)
    assert flat.value == pytest.approx(hier.value)
    # blocks pooled over runs: var(run) / 120 blocks; runs first: var(run) / 6 runs, about 4.5 times as wide
    assert _width(hier) > 3 * _width(flat)
    one = np.array(sorted(_ids(1, 40)))
    v1 = np.random.default_rng(1).normal(size=one.size)
    a = st.mean_over_scenes(v1, 400, st.Resampler(0, 30.0), "v", one)
    b = st.mean_over_scenes(v1, 400, st.Resampler(0, 30.0, hierarchical=True), "v", one)
    assert 0.7 < _width(b) / _width(a) < 1.4  # one run: the block bootstrap


def test_hierarchical_counts_draw_whole_runs_then_their_blocks():
    block_run = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2, 2])
    c = st.hierarchical_counts(block_run, 300, np.random.default_rng(3))
    sizes = np.bincount(block_run)
    per_run = np.stack([c[:, block_run == r].sum(1) for r in range(3)], 1)  # (B, R) blocks drawn from each run
    copies = per_run / sizes
    np.testing.assert_allclose(copies, np.round(copies))  # a run is drawn whole copies at a time
    np.testing.assert_allclose(copies.sum(1), 3)  # as many run draws as runs
    assert (copies == 0).any() and (copies >= 2).any()
    assert c.mean() == pytest.approx(1.0, abs=0.1)


def _ap_f1_by_thresholds(score, label):
    """AP and best F1 straight from the definition: every distinct score a threshold (score >= t)."""
    npos, ap, prev_tp, best = label.sum(), 0.0, 0, 0.0
    for t in np.unique(score)[::-1]:
        sel = score >= t
        tp, taken = int((sel & label).sum()), int(sel.sum())
        ap += (tp - prev_tp) * tp / taken
        prev_tp = tp
        best = max(best, 2 * tp / (taken + npos))
    return ap / npos, best


@pytest.mark.parametrize("ties", [False, True])
def test_average_precision_and_best_f1_are_their_definitions(ties):
    g = np.random.default_rng(5)
    score = g.integers(0, 6, 400).astype(float) if ties else g.normal(size=400)
    label = g.random(400) < 0.15 + 0.1 * (score > np.median(score))
    ap, f1 = st.ap_f1(score, label, np.arange(400) // 8, 200, np.random.default_rng(0))
    want_ap, want_f1 = _ap_f1_by_thresholds(score, label)
    assert ap.value == pytest.approx(want_ap, abs=1e-9) and f1.value == pytest.approx(want_f1, abs=1e-9)
    assert ap.lo < ap.value < ap.hi and f1.lo <= f1.value <= f1.hi
    assert st.ap_f1(score, np.zeros(400, bool), np.arange(400), 10, np.random.default_rng(0))[0].reason


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    sp, cd, _ = write_synthetic(d, n_scenes=48, seed=11)
    inputs = load_inputs([sp], [cd])
    floor, _ = noise_floor(inputs.placebo, ReportConfig())
    return sp, cd, inputs, floor


def test_the_leader_split_follows_the_relation_of_the_largest_effect(synthetic):
    _, _, inputs, floor = synthetic
    (beyond_name, beyond), (leader_name, leader), = P.leader_split(inputs.agents, floor)[0]
    assert (beyond_name, leader_name) == (P.BEYOND, P.LEADER)
    a = inputs.agents[np.isfinite(inputs.agents["sim_traj_delta"])]
    top = a.loc[a.groupby("scene_id")["sim_traj_delta"].idxmax()]
    top = top[top["sim_traj_delta"] > floor]
    assert leader == set(top.loc[top["relation"] == "leader", "scene_id"])
    assert beyond == set(top.loc[top["relation"] != "leader", "scene_id"])
    assert leader and beyond and not leader & beyond
    # a scores file without labels: no scene in either
    unlabelled = inputs.agents.assign(relation="unknown")
    pops, text = P.leader_split(unlabelled, floor)
    assert pops[0][1] == pops[1][1] == set() and "no relation label" in text


def test_paired_differences_are_means_of_per_scene_differences(synthetic):
    _, _, inputs, floor = synthetic
    a = inputs.agents
    sim = a[np.isfinite(a["sim_traj_delta"])]
    metrics = T.per_scene_metrics(sim, T.scorer_columns(a), floor)
    pops = P.leader_split(a, floor)[0]
    rows = P.paired_rows({"lanegcn": metrics}, pops, "rollout", 300, st.Resampler(0, 30.0, True))
    r = next(x for x in rows if x["population"] == P.BEYOND and x["comparison"] == "rollout − lane_relation"
             and x["metric"] == "precision@1")
    m_a, m_b = metrics["score_lane_relation"], metrics["score_rollout"]
    idx = m_a.index[m_a.index.isin(pops[0][1])]
    d = (m_b.loc[idx, "p_at_1"] - m_a.loc[idx, "p_at_1"]).dropna()
    assert r["B − A"].value == pytest.approx(d.mean()) and r["scenes"] == d.size
    assert r["B − A"].lo < r["B − A"].value < r["B − A"].hi
    same = P.paired_rows({"lanegcn": {"score_rollout": m_b, "score_lane_relation": m_b}}, pops, "rollout", 100,
                         st.Resampler(0, 30.0, True))
    assert all(x["B − A"].value == 0 and x["B − A"].lo == x["B − A"].hi == 0 for x in same if x["B − A"].ok)
    # the scene scorer, when a scores file has it, against the rule and the MLP scorer
    both = {"score_lane_relation": m_a, "score_supervised": m_a, "score_supervised_scene": m_b}
    got = {x["comparison"] for x in P.paired_rows({"lanegcn": both}, pops, "rollout", 50, st.Resampler(0, 30.0, True))}
    assert {"supervised_scene − lane_relation", "supervised_scene − supervised"} <= got


def test_the_report_leads_with_beyond_the_leader_and_refuses_an_unknown_headline_attention(synthetic, tmp_path):
    sp, cd, inputs, floor = synthetic
    cfg = ReportConfig(bootstrap=60, gallery=0, headline_attention="rollout")
    build_report([sp], [cd], tmp_path / "rep", cfg)
    md = (tmp_path / "rep" / "report.md").read_text()
    answer = md.split("\n\n")[2]
    assert answer.startswith("Beyond the leader (") and "rollout − lane_relation = " in answer
    assert answer.index("Beyond the leader") < answer.index("On the leader") < answer.index("Over the ")
    best = pd.read_csv(tmp_path / "rep" / "tables" / "headline.csv")
    head_beyond = best[(best["population"] == P.BEYOND) & (best["scorer"] != "random")]
    top = head_beyond.loc[head_beyond["precision@1"].idxmax()]
    target = "precision@1 ≥ 0.6 beyond the leader, is "
    assert target in answer and answer.index(target) < answer.index("On the leader")
    gap = top["precision@1"] - 0.6
    assert (f"met by {top['scorer']} (by {gap:+.2f})" if gap >= 0 else f"missed: the best, {top['scorer']}, "
            f"is {-gap:.2f} short") in answer
    assert "secondary" in answer and "attention_last" in answer.split("secondary")[1]
    # the all-scenes sentences compare scorers by paired differences too, not by overlapping intervals
    assert "by a paired difference of " in answer and "the best rule (paired difference " in answer
    assert "intervals overlap" not in answer and "do not overlap" not in answer
    head = pd.read_csv(tmp_path / "rep" / "tables" / "headline.csv")
    pops = P.leader_split(inputs.agents, floor)[0]
    beyond = head[head["population"] == P.BEYOND]
    assert set(beyond["scenes"]) == {len(pops[0][1])}
    n_agents = inputs.agents[inputs.agents["scene_id"].isin(pops[0][1])].groupby("scene_id").size()
    rnd = beyond[beyond["scorer"] == "random"]["precision@1"].iloc[0]
    assert rnd == pytest.approx((1 / n_agents).mean())
    ap = pd.read_csv(tmp_path / "rep" / "tables" / "scorers_ap_f1.csv")
    assert {"average precision", "best-threshold F1", "pooled AUROC (delta > floor)"} <= set(ap.columns)
    assert set(ap["population"]) == {P.BEYOND, P.LEADER, H.ALL_SCENES}
    paired = pd.read_csv(tmp_path / "rep" / "tables" / "paired.csv")
    assert {"rollout − lane_relation", "model_loo − lane_relation", "rollout − model_loo"} <= set(paired["comparison"])
    with pytest.raises(ValueError, match="report.headline_attention = 'nonesuch'"):
        build_report([sp], [cd], tmp_path / "rep2", ReportConfig(bootstrap=0, gallery=0, headline_attention="nonesuch"))


def _table1_frame(n: int = 80) -> pd.DataFrame:
    """Scenes whose deltas and attention share the scene's scale: pooled Pearson weak, per-scene strong."""
    g = np.random.default_rng(2)
    rows = []
    for s in range(n):
        scale = np.exp(g.normal(0, 1.5))  # a scene's delta scale
        k = 6
        share = g.dirichlet(np.ones(k)) * 0.8
        rel = ["leader"] + ["other"] * (k - 1)
        for j in range(k):
            rows.append({"scene_id": f"grid-s{s % 4}/s0/t{100 * s}/v", "agent_id": f"a{j}",
                         "attention_last": share[j], "gamma_l1": share[j], "gamma_l2": share[j],
                         "self_share_l1": 0.2, "self_share_l2": 0.2 + 0.5 * (s % 2),
                         "pred_traj_delta": scale * share[j] * np.exp(g.normal(0, 0.05)),
                         "distance": 10.0 + 10 * j, "relation": rel[j],
                         "sim_traj_delta": 1.0 if j == 0 else 0.0})
    return pd.DataFrame(rows)


def test_table1_explained_measures_each_factor_against_a_direct_computation():
    a = _table1_frame()
    rows = X.explain(a, "attention_last", 0.01, 0.1, 200, st.Resampler(0, 30.0, True), "lanegcn")
    by = {r["factor"].split(" (")[0]: r for r in rows}
    top = a.loc[a.groupby("scene_id")["attention_last"].idxmax()]
    mean = a.groupby("scene_id")[["attention_last", "pred_traj_delta"]].mean().loc[top["scene_id"]]
    ours = np.corrcoef(top["attention_last"], top["pred_traj_delta"])[0, 1]
    per = np.corrcoef(top["attention_last"].to_numpy() / mean["attention_last"].to_numpy(),
                      top["pred_traj_delta"].to_numpy() / mean["pred_traj_delta"].to_numpy())[0, 1]
    noself = np.corrcoef(top["gamma_l2"] / (1 - top["self_share_l2"]), top["pred_traj_delta"])[0, 1]
    logs = np.corrcoef(np.log10(top["attention_last"]), np.log10(top["pred_traj_delta"]))[0, 1]
    assert by["ours"]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(ours)
    assert by["per-scene normalisation of both sides"]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(per)
    assert by["without the self-edge in the normaliser"]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(noself)
    assert by["log scale"]["Pearson vs pred traj delta (top mode)"].value == pytest.approx(logs)
    assert by["relevant scenes"]["scenes"] == int((top["attention_last"] > 0.1).sum())
    assert by["relation of the removed agent: leader"]["scenes"] == int((top["relation"] == "leader").sum())
    gap = X.paper_value() - ours
    assert by["per-scene normalisation of both sides"]["share of the gap to the paper closed"] == pytest.approx((per - ours) / gap)
    assert ours < 0.4 < per  # the built-in cause: scale differences between scenes
    text = X.conclusion(rows)
    assert "Closing at least half of it" in text
    assert "per-scene normalisation" in text.split("Closing at least half of it")[1].split(". ")[0]


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    d = tmp_path_factory.mktemp("seeds")
    paths, cd = write_synthetic_seeds(d, seeds=(0, 1, 2), n_scenes=30, seed=4, a2a_kinds=("transformer",))
    return paths, cd


def test_seeds_of_one_kind_are_told_apart_and_their_stability_is_measured(seeded):
    paths, cd = seeded
    inputs = load_inputs(paths, [cd])
    a = inputs.agents
    assert set(a["a2a_kind"]) == {"transformer-seed0", "transformer-seed1", "transformer-seed2"}
    groups = S.seed_groups(a)
    assert groups == {"transformer": ["transformer-seed0", "transformer-seed1", "transformer-seed2"]}
    pops = [(H.ALL_SCENES, set(a["scene_id"]))]
    stab = S.stability(a, groups, ["score_rollout"], pops, 50, st.Resampler(0, 30.0, True))
    assert [r["seeds"] for r in stab] == ["seed0 vs seed1", "seed0 vs seed2", "seed1 vs seed2"]
    x, y = a[a["a2a_kind"] == "transformer-seed0"], a[a["a2a_kind"] == "transformer-seed2"]
    rho, same = [], []
    for sid, g in x.groupby("scene_id"):
        h = y[y["scene_id"] == sid].set_index("agent_id").loc[g["agent_id"]]
        rho.append(pd.Series(g["score_rollout"].to_numpy()).corr(pd.Series(h["score_rollout"].to_numpy()),
                                                                   method="spearman"))
        same.append(g["agent_id"].iloc[g["score_rollout"].to_numpy().argmax()]
                    == h.index[h["score_rollout"].to_numpy().argmax()])
    r = stab[1]
    assert r["per-scene Spearman between the seeds"].value == pytest.approx(np.nanmean(rho))
    assert r["share of scenes with the same top vehicle"].value == pytest.approx(np.mean(same))
    assert r["per-scene Spearman between the seeds"].value < 0.999  # the seeds differ


def test_the_mean_over_seeds_is_the_mean_of_the_seeds_rows():
    rows = [{"A2A": f"k-seed{i}", "population": "p", "scorer": f"rollout · k-seed{i}",
             "precision@1": st.Stat(v, v - 0.1, v + 0.1, 9)} for i, v in enumerate((0.2, 0.4, 0.9))]
    rows.append({"A2A": "any", "population": "p", "scorer": "lane_relation", "precision@1": st.Stat(0.5)})
    out = S.over_seeds(rows, {"k": ["k-seed0", "k-seed1", "k-seed2"]}, ["population", "scorer"], ["precision@1"])
    assert len(out) == 1 and out[0]["scorer"] == "rollout" and out[0]["seeds (precision@1)"] == 3
    assert out[0]["precision@1: mean over seeds"] == pytest.approx(0.5)
    assert out[0]["precision@1: sd"] == pytest.approx(np.std([0.2, 0.4, 0.9], ddof=1))
    assert (out[0]["precision@1: min"], out[0]["precision@1: max"]) == (0.2, 0.9)


def test_a_seedless_scores_file_beside_seeded_ones_of_its_kind_is_refused(seeded, tmp_path):
    paths, cd = seeded
    bare = tmp_path / "bare.parquet"
    df = pd.read_parquet(paths[0])
    df.to_parquet(bare, index=False)
    with pytest.raises(ValueError, match="bare.parquet: records no training seed"):
        load_inputs([paths[1], bare], [cd])


def test_the_mean_over_seeds_pseudo_kind_averages_each_scenes_metrics_where_every_seed_has_it():
    idx = pd.Index(["s1", "s2", "s3"], name="scene_id")
    m0 = pd.DataFrame({"p_at_1": [1.0, 0.0, np.nan], "spearman": [0.5, 0.1, 0.2]}, index=idx)
    m1 = pd.DataFrame({"p_at_1": [0.0, 0.0, 1.0], "spearman": [0.3, 0.3, 0.4]}, index=idx[:3])
    m2 = pd.DataFrame({"p_at_1": [1.0, 1.0], "spearman": [0.1, 0.2]}, index=idx[:2])
    out = S.mean_metrics({"k-seed0": {"score_x": m0}, "k-seed1": {"score_x": m1}, "k-seed2": {"score_x": m2, "score_y": m2}},
                         {"k": ["k-seed0", "k-seed1", "k-seed2"]})
    (label, frames), = out.items()
    assert label == "k (mean of 3 seeds)" and list(frames) == ["score_x"]
    np.testing.assert_allclose(frames["score_x"]["p_at_1"], [2 / 3, 1 / 3])
    np.testing.assert_allclose(frames["score_x"]["spearman"], [0.3, 0.2])


def test_an_input_ablation_of_a_kind_is_a_kind_of_its_own_with_its_seeds(seeded, tmp_path):
    paths, cd = seeded
    files = []
    for i, (inputs, seed) in enumerate([(["signals", "lanes"], 0), (["signals", "lanes"], 1), (["signals"], 0),
                                        (["signals"], 1)]):
        p = tmp_path / f"s{i}.parquet"
        pd.read_parquet(paths[seed]).to_parquet(p, index=False)
        p.with_name(f"s{i}.config.toml").write_text(f"[score]\ntrain_seed = {seed}\n[model]\n"
                                                    f"a2a_kind = \"transformer\"\ninputs = {inputs!r}\nhidden = 32\n"
                                                    .replace("'", '"'))
        files.append(p)
    a = load_inputs(files, [cd]).agents
    assert set(a["a2a_kind"]) == {"transformer-seed0", "transformer-seed1", "transformer-no-lanes-seed0",
                                  "transformer-no-lanes-seed1"}
    assert S.seed_groups(a) == {"transformer": ["transformer-seed0", "transformer-seed1"],
                                "transformer-no-lanes": ["transformer-no-lanes-seed0", "transformer-no-lanes-seed1"]}
