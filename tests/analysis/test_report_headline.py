"""The report's first screen (analysis.tables.headline, analysis.sentences.headline_sentences) on synthetic inputs:
its numbers are tables.per_scene_metrics' per population, the random floor's expectation is mean(1 / #agents),
a population without scenes says so, and the sentences name the best scorer from the numbers."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis import headline as H
from analysis import tables as T
from analysis.load import load_inputs
from analysis.report import build_report, headline_sentences, noise_floor
from analysis.synthetic import make_synthetic
from attnimp_sumo.common.config import ReportConfig

CFG = ReportConfig(bootstrap=200, gallery=0)


def _write(tmp: Path, scores: pd.DataFrame, cfs: pd.DataFrame) -> tuple[Path, Path]:
    sp = tmp / "scores.parquet"
    scores.to_parquet(sp, index=False)
    cd = tmp / "cf"
    cd.mkdir(exist_ok=True)
    cfs.to_parquet(cd / "counterfactuals.parquet", index=False)
    return sp, cd


def _inputs(tmp: Path, **kw):
    scores, cfs, _ = make_synthetic(**kw)
    return load_inputs(*[[p] for p in _write(tmp, scores, cfs)])


def _headline(inputs, n_draws: int = 200) -> tuple[H.Headline, dict[str, pd.DataFrame], float]:
    floor, _ = noise_floor(inputs.placebo, ReportConfig())
    ctx = T.Ctx(200, np.random.default_rng(0), "attention_last", floor, 0.1)
    a = inputs.agents
    sim = a[np.isfinite(a["sim_traj_delta"].to_numpy(float))]
    metrics = T.per_scene_metrics(sim, T.scorer_columns(a), floor)
    return H.headline(a, {"lanegcn": metrics}, ctx, n_draws, 0), metrics, floor


def _scenes_of(agents: pd.DataFrame, population: str) -> set:
    if population == H.ALL_SCENES:
        return set(agents["scene_id"])
    return set(agents.loc[agents["scenario"].map(H.population_of) == population, "scene_id"])


def test_populations_are_the_families_and_each_imported_scenario():
    assert H.population_of("grid-s3") == "grid"
    assert H.population_of("arterial-s0") == "arterial"
    assert H.population_of("bologna-pasubio") == "bologna-pasubio"
    agents = pd.DataFrame({"scene_id": ["a", "b", "c"], "scenario": ["grid-s1", "bologna-pasubio", "turin-x"]})
    names = [p for p, _ in H.populations(agents)]
    assert names == [H.ALL_SCENES, "grid", "spider", "rand", "arterial", "bologna-pasubio", "turin-x"]


def test_the_headline_numbers_are_per_scene_metrics_per_population(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=60, seed=4)
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", CFG)
    table = pd.read_csv(tmp_path / "rep" / "tables" / "headline.csv")
    # the reference: tables.per_scene_metrics on the joined agents, averaged over each population's scenes
    inputs = load_inputs([sp], [cd])
    floor, _ = noise_floor(inputs.placebo, CFG)
    a = inputs.agents
    sim = a[np.isfinite(a["sim_traj_delta"].to_numpy(float))]
    metrics = T.per_scene_metrics(sim, T.scorer_columns(a), floor)
    pops = {p for p, _ in H.populations(a)}
    assert pops == {H.ALL_SCENES, "grid", "spider", "rand", "arterial", "bologna-pasubio"}
    checked = 0
    for pop in pops:
        scenes = _scenes_of(a, pop)
        for col in T.scorer_columns(a):
            m = metrics[col][metrics[col].index.isin(scenes)]
            row = table[(table["population"] == pop) & (table["scorer"] == col.removeprefix("score_"))]
            assert len(row) == 1, (pop, col)
            for metric, key in (("precision@1", "p_at_1"), ("Spearman", "spearman")):
                v = m[key].dropna()
                assert row[metric].iloc[0] == pytest.approx(v.mean(), abs=1e-12), (pop, col, metric)
                assert int(row[f"{metric} n_scenes"].iloc[0]) == v.size
                assert row[f"{metric} lo"].iloc[0] <= row[metric].iloc[0] <= row[f"{metric} hi"].iloc[0]
                checked += 1
    assert checked == len(pops) * len(T.scorer_columns(a)) * 2
    # the all-scenes row is section 7's number, interval included (one resampler, the same draws)
    sv = pd.read_csv(tmp_path / "rep" / "tables" / "scorers_vs_sim.csv").set_index("scorer")
    allrow = table[table["population"] == H.ALL_SCENES].set_index("scorer")
    for name in ("lane_relation", "attention_last", "distance"):
        for c in ("precision@1", "precision@1 lo", "precision@1 hi", "Spearman"):
            assert allrow.loc[name, c] == pytest.approx(sv.loc[name, c], abs=1e-12), (name, c)


def test_the_random_floor_expects_one_over_the_number_of_agents(tmp_path):
    inputs = _inputs(tmp_path, n_scenes=60, seed=9)
    h, _, floor = _headline(inputs, n_draws=400)
    a = inputs.agents
    sim = a[np.isfinite(a["sim_traj_delta"].to_numpy(float))]
    per = sim.groupby("scene_id").agg(n=("agent_id", "size"), top=("sim_traj_delta", "max"))
    judged = per[per["top"] > floor]
    for pop, _ in h.populations:
        scenes = _scenes_of(a, pop)
        j = judged[judged.index.isin(scenes)]
        r = h.get(pop, T.RANDOM)
        assert r["role"] == "random"
        p1, rho = r["precision@1"], r["Spearman"]
        assert p1.value == pytest.approx((1.0 / j["n"]).mean(), abs=1e-12), pop
        assert p1.n == len(j) == h.judged[pop]
        assert rho.value == 0.0
        # the interval: where the mean of a random scorer over these scenes falls (random permutations)
        assert p1.lo < p1.value < p1.hi and rho.lo < 0 < rho.hi
        assert p1.hi - p1.lo < 0.5
    # a fixed seed: the same floor again
    h2, _, _ = _headline(inputs, n_draws=400)
    assert h2.get(H.ALL_SCENES, T.RANDOM)["precision@1"] == h.get(H.ALL_SCENES, T.RANDOM)["precision@1"]
    # the interval matches a brute-force simulation of random scorers (mean over all scenes)
    rng = np.random.default_rng(1)
    n = judged["n"].to_numpy()
    sims = np.array([(rng.random((len(n),)) < 1.0 / n).mean() for _ in range(4000)])
    lo, hi = np.percentile(sims, [2.5, 97.5])
    r = h.get(H.ALL_SCENES, T.RANDOM)["precision@1"]
    assert abs(r.lo - lo) < 0.03 and abs(r.hi - hi) < 0.03


def test_a_population_without_scenes_says_so(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=30, seed=2, scenarios=("grid-s1", "rand-s1", "arterial-s1", "bologna-pasubio"))
    # and in rand no deletion moves the ego: scenes, but none to judge
    rand = set(cfs.loc[cfs["scenario"] == "rand-s1", "scene_id"])
    loo = cfs["scene_id"].isin(rand) & (cfs["branch"] == "loo")
    cfs.loc[loo, "sim_traj_delta"] = 0.0
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=1))
    inputs = load_inputs([sp], [cd])
    h, _, floor = _headline(inputs)
    assert dict(h.populations)["spider"] == 0
    for r in h.rows:
        if r["population"] == "spider":
            assert not r["precision@1"].ok and r["precision@1"].reason == T.NO_SCENES
            assert r["precision@1"].fmt() == f"n/a ({T.NO_SCENES})"
    assert h.judged["rand"] == 0 and dict(h.populations)["rand"] > 0
    s3 = headline_sentences(h, "attention_last", floor)[2]
    assert "spider has no scenes in these inputs" in s3
    assert "rand has no scene where a deletion moved the ego above the noise floor" in s3
    page = (tmp_path / "rep" / "index.html").read_text(encoding="utf-8")
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    assert "spider has no scenes in these inputs" in text
    assert f"n/a ({T.NO_SCENES})" in text  # the table's cells for spider
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "spider has no scenes in these inputs" in md and not re.search(r"\bnan\b", md, re.IGNORECASE)
    table = pd.read_csv(tmp_path / "rep" / "tables" / "headline.csv")
    spider = table[table["population"] == "spider"]
    assert len(spider) and spider["precision@1"].isna().all() and (spider["precision@1 note"] == T.NO_SCENES).all()


def _best(h: H.Headline) -> str:
    rows = [r for r in h.rows if r["population"] == H.ALL_SCENES and r["role"] != "random" and r["precision@1"].ok]
    return max(rows, key=lambda r: r["precision@1"].value)["scorer"]


def test_the_sentences_name_the_best_scorer_from_the_numbers(tmp_path):
    inputs = _inputs(tmp_path, n_scenes=120, seed=5)
    h, _, floor = _headline(inputs)
    s1, s2, s3 = headline_sentences(h, "attention_last", floor)
    best = _best(h)
    assert best in ("lane_relation", "closest_approach")  # the rules the synthetic leader is built to favour
    assert f"{best} is best at finding the vehicle that matters" in s1
    att = h.get(H.ALL_SCENES, "attention_last")["precision@1"]
    assert f"Attention (attention_last) reaches precision@1 {att.value:.2f} [{att.lo:.2f}, {att.hi:.2f}]" in s2
    assert "below the best rule" in s2 and "above the random floor" in s2
    assert s3.startswith(f"Across populations, {best} is also best in")
    # make the distance rule perfect: the sentences follow the numbers, not a text written in advance
    scores, cfs, _ = make_synthetic(n_scenes=120, seed=5)
    sim = cfs[cfs["branch"] == "loo"].assign(agent_id=lambda d: d["removed_ids"].map(lambda v: v[0]))
    delta = dict(zip(zip(sim["scene_id"], sim["agent_id"], strict=True), sim["sim_traj_delta"], strict=True))
    agent = scores["row_kind"] == "agent"
    scores.loc[agent, "score_distance"] = [delta[(s, a)] for s, a in zip(scores.loc[agent, "scene_id"],
                                                                           scores.loc[agent, "agent_id"], strict=True)]
    (tmp_path / "b").mkdir()
    inputs = load_inputs(*[[p] for p in _write(tmp_path / "b", scores, cfs)])
    h, _, floor = _headline(inputs)
    s1, s2, _ = headline_sentences(h, "attention_last", floor)
    assert _best(h) == "distance"
    assert "distance is best at finding the vehicle that matters" in s1 and "precision@1 1.00" in s1
    assert "the best rule is distance at 1.00" in s2


def test_no_deletion_above_the_floor_gives_sentences_not_nan(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=12, seed=0)
    cfs.loc[cfs["branch"] != "placebo", "sim_traj_delta"] = 0.0
    inputs = load_inputs(*[[p] for p in _write(tmp_path, scores, cfs)])
    h, _, floor = _headline(inputs)
    sentences = headline_sentences(h, "attention_last", floor)
    assert len(sentences) == 3
    assert sentences[0].startswith("No scorer can be judged against the simulation yet")
    for s in sentences:
        assert not re.search(r"\bnan\b", s, re.IGNORECASE)
    assert not any(r["precision@1"].ok or r["Spearman"].ok for r in h.rows)


def test_the_headline_figure_draws_more_kinds_than_it_has_distinct_markers():
    # nine seed-study checkpoints are nine A2A kinds in the paper's-protocol panel (it had five markers)
    from analysis import figures
    from analysis.stats import Stat

    kinds = [f"{arm}-seed{s}" for arm in ("transformer", "transformer-no-lanes", "lanegcn") for s in range(3)]
    protocol = [{"population": "all scenes", "A2A": k, "Pearson vs pred traj delta (the paper's protocol)": Stat(0.1, 0.0, 0.2, 30),
                 "Pearson vs sim traj delta": Stat(0.2, 0.1, 0.3, 30)} for k in kinds]
    rows = [{"population": "all scenes", "scorer": "random", "A2A": "any", "role": "random", "scenes": 30,
             "precision@1": Stat(0.2, 0.1, 0.3, 30), "Spearman": Stat(0.0, -0.1, 0.1, 30)}]
    h = H.Headline(populations=[("all scenes", 30)], judged={"all scenes": 30}, rows=rows, scorers=["random"],
                   protocol=protocol)
    png = figures.headline(h)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
