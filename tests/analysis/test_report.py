"""The correlation report (analysis/ and `attnimp report`) on synthetic pairs with known relationships."""

from __future__ import annotations

import base64
import io
import json
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis import stats as st
from analysis import tables as T
from analysis.load import family_of, load_inputs
from analysis.report import build_report, noise_floor
from analysis.synthetic import make_synthetic, write_synthetic
from attnimp_sumo import cli
from attnimp_sumo.common.config import ReportConfig

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FAST = ReportConfig(bootstrap=200, gallery=2)


def _ctx(inputs, n_boot=400, seed=0) -> T.Ctx:
    floor, _ = noise_floor(inputs.placebo, ReportConfig())
    return T.Ctx(n_boot, np.random.default_rng(seed), "attention_last", floor, 0.1)


def _write(tmp: Path, scores: pd.DataFrame, cfs: pd.DataFrame) -> tuple[Path, Path]:
    sp = tmp / "scores.parquet"
    scores.to_parquet(sp, index=False)
    cd = tmp / "cf"
    cd.mkdir(exist_ok=True)
    cfs.to_parquet(cd / "counterfactuals.parquet", index=False)
    (cd / "summary.json").write_text("{}")
    return sp, cd


class _Imgs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.imgs: list[str] = []
        self.external: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        for key in ("src", "href"):
            v = a.get(key) or ""
            if v and not v.startswith("data:") and not v.startswith("#"):
                self.external.append(v)


@pytest.fixture(scope="module")
def small_report(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("report")
    sp, cd, _ = write_synthetic(tmp / "in", n_scenes=40, seed=3)
    build_report([sp], [cd], tmp / "rep", FAST)
    return tmp / "rep"


# --------------------------------------------------------------------------- known relationships


def test_pearson_half_between_top_attention_and_sim_delta_comes_back_within_its_interval(tmp_path):
    scores, cfs, truth = make_synthetic(n_scenes=300, seed=11)
    inputs = load_inputs(*[[p] for p in _write(tmp_path, scores, cfs)])
    ctx = _ctx(inputs)
    rows = T.table1_sim(inputs.agents, inputs.remove_all, ctx)
    k1 = rows[0]["Pearson vs sim traj delta"]
    assert k1.n == 300
    assert k1.lo <= truth.rho_sim <= k1.hi, k1.fmt()
    assert k1.hi - k1.lo < 0.35  # an interval that could miss
    model = T.table1_model(inputs.agents, inputs.remove_all, ctx)[0]
    top = model["Pearson vs pred traj delta (top mode)"]
    assert top.lo <= truth.rho_pred <= top.hi
    assert model["Pearson vs pred error delta"].lo <= truth.rho_err <= model["Pearson vs pred error delta"].hi
    # R^2 is the square of the same correlation
    assert math.isclose(rows[0]["R² vs sim traj delta"].value, k1.value**2, rel_tol=1e-9)


def test_lane_relation_baseline_beats_attention_at_precision_at_1_as_built(tmp_path):
    scores, cfs, truth = make_synthetic(n_scenes=300, seed=5)
    inputs = load_inputs(*[[p] for p in _write(tmp_path, scores, cfs)])
    ctx = _ctx(inputs)
    sim = inputs.agents
    metrics = T.per_scene_metrics(sim, T.scorer_columns(sim) + ["pred_traj_delta"], ctx.floor)
    by = {r["scorer"]: r for r in T.scorers_vs_sim(sim, ctx, metrics)}
    att, lane = by["attention_last"]["precision@1"], by["lane_relation"]["precision@1"]
    assert att.lo <= truth.p_attention_leader <= att.hi, att.fmt()
    assert lane.lo <= truth.p_lane_leader <= lane.hi, lane.fmt()
    assert lane.lo > att.hi
    assert "softmax" not in by  # lanegcn scores have no softmax column


def test_a_wrong_correlation_falls_outside_the_interval(tmp_path):
    # the report can fail: a pair built with rho 0.9 must not look like 0.5
    scores, cfs, _ = make_synthetic(n_scenes=300, seed=2, rho_sim=0.9)
    inputs = load_inputs(*[[p] for p in _write(tmp_path, scores, cfs)])
    k1 = T.table1_sim(inputs.agents, inputs.remove_all, _ctx(inputs))[0]["Pearson vs sim traj delta"]
    assert not (k1.lo <= 0.5 <= k1.hi)


# --------------------------------------------------------------------------- the page


def test_page_parses_and_every_embedded_figure_decodes_as_a_png(small_report):
    import matplotlib.image as mpimg

    page = (small_report / "index.html").read_text(encoding="utf-8")
    p = _Imgs()
    p.feed(page)
    assert len(p.imgs) >= 7  # two figures of the issue, scorer bars, scatter, gallery
    assert p.external == []  # self-contained: no asset outside the page
    for src in p.imgs:
        assert src.startswith("data:image/png;base64,")
        raw = base64.b64decode(src.split(",", 1)[1], validate=True)
        assert raw[:8] == PNG_SIGNATURE
        img = mpimg.imread(io.BytesIO(raw), format="png")
        assert img.shape[0] > 50 and img.shape[1] > 50


def test_report_folder_holds_markdown_figures_tables_and_config(small_report):
    md = (small_report / "report.md").read_text()
    for heading in ("Table 1, model-side", "Table 1, sim-side", "Table 2", "Table 3", "Breakdown", "10. Why a vehicle matters", "11. Gallery"):
        assert heading in md
    figs = sorted(p.name for p in (small_report / "figures").glob("*.png"))
    assert "cell_maps.png" in figs and "delta_distribution.png" in figs
    for f in figs:
        assert f"figures/{f}" in md
    t1 = pd.read_csv(small_report / "tables" / "table1_sim.csv")
    assert {"Pearson vs sim traj delta", "Pearson vs sim traj delta lo", "Pearson vs sim traj delta hi",
            "Pearson vs sim traj delta n_scenes"} <= set(t1.columns)
    assert (small_report / "config.toml").read_text().count("bootstrap = 200") == 1
    # the ordering under each delta; the synthetic counterfactuals predate the arrival delay
    dl = pd.read_csv(small_report / "tables" / "delta_ordering.csv")
    assert list(dict.fromkeys(dl["delta"])) == ["mean displacement", "final displacement", "largest displacement",
                                                "arrival delay (first 50 m)"]
    late = dl[dl["delta"] == "arrival delay (first 50 m)"]
    assert len(late) == 1 and late["precision@1"].isna().all()
    assert "unavailable" in md


def test_page_says_nothing_is_nan_and_every_correlation_has_its_scene_count(small_report):
    page = (small_report / "index.html").read_text(encoding="utf-8")
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)
    assert "Pearson" in text and "(n=40)" in text
    # the paper's own numbers beside ours, cited, with the R² definitions said
    assert ".477" in text and ".524 (.275)" in text and "2204.09121" in text and "as printed" in text
    assert "not found" not in text


def test_family_is_read_from_the_scenario_name():
    assert family_of("grid-s3") == "grid"
    assert family_of("arterial-s0") == "arterial"
    assert family_of("bologna-pasubio") == "imported"


def test_breakdown_has_a_row_per_family_and_per_imported_scenario(small_report):
    b = pd.read_csv(small_report / "tables" / "breakdown.csv")
    groups = set(b["group"])
    assert {"all", "family grid", "family spider", "family rand", "family arterial", "imported bologna-pasubio"} <= groups
    assert int(b.loc[b["group"] == "all", "scenes"].iloc[0]) == 40


def test_two_a2a_kinds_are_reported_side_by_side(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=12, seed=1, a2a_kinds=("lanegcn", "transformer"))
    sp, cd = _write(tmp_path, scores[scores["a2a_kind"] == "lanegcn"], cfs)
    sp2 = tmp_path / "scores_tf.parquet"
    scores[scores["a2a_kind"] == "transformer"].to_parquet(sp2, index=False)
    build_report([sp, sp2], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=1))
    sv = pd.read_csv(tmp_path / "rep" / "tables" / "scorers_vs_sim.csv")
    assert set(sv["A2A"]) == {"lanegcn", "transformer"}
    assert set(sv.loc[sv["scorer"] == "softmax", "A2A"]) == {"transformer"}
    assert (tmp_path / "rep" / "figures" / "cell_maps_transformer.png").is_file()


# --------------------------------------------------------------------------- degenerate inputs


def _page_text(rep: Path) -> str:
    page = (rep / "index.html").read_text(encoding="utf-8")
    return re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", page)


def test_one_scene_gives_na_with_the_reason_not_a_crash(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=1, seed=0)
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=1))
    text = _page_text(tmp_path / "rep")
    assert "n/a (1 scene(s); at least 3 needed)" in text
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)


def test_scenes_with_no_other_agents_give_na_not_nan(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=5, seed=0)
    scores = scores[scores["row_kind"] == "remove_all"]  # every scene: the ego alone
    cfs = cfs[cfs["branch"] != "loo"]
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=2))
    text = _page_text(tmp_path / "rep")
    assert "n/a" in text
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)


def test_constant_scores_give_na_constant_not_a_correlation(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=20, seed=0)
    agent = scores["row_kind"] == "agent"
    for c in ("attention_last", "gamma_l2", "score_attention_last", "score_distance"):
        scores.loc[agent, c] = 0.2
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=50, gallery=1))
    t1 = pd.read_csv(tmp_path / "rep" / "tables" / "table1_sim.csv")
    assert t1.loc[0, "Pearson vs sim traj delta note"] == "the score is constant"
    sv = pd.read_csv(tmp_path / "rep" / "tables" / "scorers_vs_sim.csv").set_index("scorer")
    assert pd.isna(sv.loc["distance", "Spearman"])  # undefined in every scene, left out, said so
    assert not re.search(r"\bnan\b", _page_text(tmp_path / "rep"), re.IGNORECASE)


def _one_line_error(argv: list[str], capsys) -> str:
    code = cli.main(["report", *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1, err
    return err


def test_scores_whose_scene_ids_do_not_join_are_one_clear_line(tmp_path, capsys):
    scores, cfs, _ = make_synthetic(n_scenes=4, seed=0)
    scores["scene_id"] = "other-run/" + scores["scene_id"]
    sp, cd = _write(tmp_path, scores, cfs)
    err = _one_line_error(["--scores", str(sp), "--counterfactuals", str(cd), "--out", str(tmp_path / "r")], capsys)
    assert "none of its 4 scene ids is in the counterfactuals" in err and str(sp) in err
    assert not (tmp_path / "r").exists()


def test_missing_scores_file_is_one_clear_line(tmp_path, capsys):
    _, cd, _ = write_synthetic(tmp_path, n_scenes=3)
    err = _one_line_error(["--scores", str(tmp_path / "nope.parquet"), "--counterfactuals", str(cd),
                           "--out", str(tmp_path / "r")], capsys)
    assert "nope.parquet: scores file" in err and "not found" in err


def test_missing_counterfactuals_folder_is_one_clear_line(tmp_path, capsys):
    sp, _, _ = write_synthetic(tmp_path, n_scenes=3)
    err = _one_line_error(["--scores", str(sp), "--counterfactuals", str(tmp_path / "nocf"),
                           "--out", str(tmp_path / "r")], capsys)
    assert "nocf: counterfactuals folder not found" in err


def test_scores_missing_a_column_is_one_clear_line(tmp_path, capsys):
    scores, cfs, _ = make_synthetic(n_scenes=3)
    sp, cd = _write(tmp_path, scores.drop(columns=["gamma_l1"]), cfs)
    err = _one_line_error(["--scores", str(sp), "--counterfactuals", str(cd), "--out", str(tmp_path / "r")], capsys)
    assert "missing column(s) ['gamma_l1']" in err


def test_out_folder_holding_other_data_is_refused(tmp_path, capsys):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=3)
    out = tmp_path / "r"
    out.mkdir()
    (out / "thesis.tex").write_text("keep me")
    err = _one_line_error(["--scores", str(sp), "--counterfactuals", str(cd), "--out", str(out)], capsys)
    assert "holds other data" in err
    assert (out / "thesis.tex").read_text() == "keep me"


def test_cli_writes_the_report_and_replaces_an_old_one(tmp_path, capsys):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=6, seed=4)
    cfg = tmp_path / "r.toml"
    cfg.write_text("[report]\ngallery = 0\n")
    argv = ["report", "--scores", str(sp), "--counterfactuals", str(cd), "--out", str(tmp_path / "r"),
            "--bootstrap", "30", "--seed", "1", "--config", str(cfg)]
    assert cli.main(argv) == 0
    assert cli.main(argv) == 0  # an old report in --out is replaced
    out = capsys.readouterr().out
    assert "index.html" in out
    conf = (tmp_path / "r" / "config.toml").read_text()
    assert "bootstrap = 30" in conf and "gallery = 0" in conf and "seed = 1" in conf
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".r.")]  # no temporary left behind


# --------------------------------------------------------------------------- statistics


def test_pearson_matches_numpy_and_bootstraps_scenes_not_rows():
    rng = np.random.default_rng(0)
    x = rng.normal(size=400)
    y = 0.5 * x + rng.normal(size=400)
    one_scene = st.pearson(x, y, np.zeros(400), 100, rng)
    assert not one_scene.ok and "1 scene(s)" in one_scene.reason
    scenes = np.repeat(np.arange(100), 4)
    s = st.pearson(x, y, scenes, 300, rng)
    assert math.isclose(s.value, np.corrcoef(x, y)[0, 1], rel_tol=1e-12)
    assert s.n == 100 and s.lo < s.value < s.hi


def test_auroc_counts_ties_as_half_and_matches_pairs():
    rng = np.random.default_rng(1)
    score = rng.integers(0, 4, 60).astype(float)
    label = rng.random(60) < 0.4
    pos, neg = score[label], score[~label]
    brute = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (pos.size * neg.size)
    a = st.auroc(score, label, np.arange(60) // 3, 200, rng)
    assert math.isclose(a.value, brute, rel_tol=1e-12)
    assert a.lo <= a.value <= a.hi


def test_rank_metrics_of_one_scene():
    gain = np.array([0.0, 3.0, 1.0, 0.0])
    assert st.precision_at_1(np.array([0.1, 0.9, 0.5, 0.2]), gain) == 1.0
    assert st.precision_at_1(np.array([0.9, 0.1, 0.5, 0.2]), gain) == 0.0
    assert st.precision_at_1(np.array([0.9, 0.9, 0.5, 0.2]), gain) == 0.5  # a tie at the top shares
    assert st.ndcg_at_k(np.array([0.1, 0.9, 0.5, 0.2]), gain, 3) == pytest.approx(1.0)
    assert 0 < st.ndcg_at_k(np.array([0.9, 0.1, 0.5, 0.2]), gain, 3) < 1
    assert math.isnan(st.ndcg_at_k(np.array([1, 2, 3, 4.0]), np.zeros(4), 3))  # nothing to find
    assert math.isnan(st.spearman(np.array([1.0, 2, 3]), np.ones(3)))  # constant: undefined


def test_noise_floor_is_the_placebo_percentile_but_at_least_one_millimetre():
    cfg = ReportConfig()
    assert noise_floor(np.zeros(50), cfg)[0] == 0.001
    assert noise_floor(np.zeros(0), cfg)[0] == 0.001
    noisy = np.linspace(0, 0.1, 101)
    floor, text = noise_floor(noisy, cfg)
    assert floor == pytest.approx(0.099)
    assert "99th percentile" in text


def test_simulated_future_with_the_t0_step_is_aligned_to_the_prediction(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=3, seed=0)
    sp, cd = _write(tmp_path, scores, cfs)
    a = load_inputs([sp], [cd]).agents
    # prepend the t0 point (the origin) to every simulated future: the ADEs must not change
    cfs2 = cfs.copy()
    cfs2["ego_x"] = cfs2["ego_x"].map(lambda v: [0.0, *v] if len(v) == 80 else list(v))
    cfs2["ego_y"] = cfs2["ego_y"].map(lambda v: [0.0, *v] if len(v) == 80 else list(v))
    sp, cd = _write(tmp_path, scores, cfs2)
    b = load_inputs([sp], [cd]).agents
    assert np.allclose(a["cf_ade"], b["cf_ade"], atol=1e-5)
    assert np.isfinite(a["cf_ade"]).all() and (a["cf_ade"] >= 0).all()


def test_synthetic_fixture_files_follow_the_contracts(tmp_path):
    sp, cd, truth = write_synthetic(tmp_path, n_scenes=6, seed=1)
    s = pd.read_parquet(sp)
    c = pd.read_parquet(cd / "counterfactuals.parquet")
    assert set(s["row_kind"]) == {"agent", "remove_all"}
    assert (s.loc[s["row_kind"] == "remove_all", "score_distance"].isna()).all()
    assert {"control", "control2", "placebo", "loo", "remove_all", "set:top2_attention_last"} == set(c["branch"])
    ctrl = c[c["branch"].isin(["control", "control2"])]
    assert (ctrl["sim_traj_delta"] == 0).all()
    assert json.loads((cd / "summary.json").read_text())["scenes"] == truth.n_scenes == 6


def test_vectorised_scene_metrics_equal_the_per_scene_definitions():
    rng = np.random.default_rng(0)
    codes = np.repeat(np.arange(120), rng.integers(1, 12, 120))
    rng.shuffle(codes)
    score = rng.integers(0, 4, codes.size).astype(float)  # many ties
    gain = np.where(rng.random(codes.size) < 0.4, rng.exponential(1, codes.size), 0.0)
    score[5] = np.nan
    m = st.scene_rank_metrics(st.SceneGroups.of(codes), score, gain)
    for s in range(120):
        idx = np.flatnonzero(codes == s)
        a, b = score[idx], gain[idx]
        if not np.isfinite(a).all():
            assert all(np.isnan(m[k][s]) for k in m)
            continue
        ref = {"spearman": st.spearman(a, b), "kendall": st.kendall(a, b), "ndcg3": st.ndcg_at_k(a, b, 3),
               "p_at_1": st.precision_at_1(a, b)}
        for k, v in ref.items():
            assert (math.isnan(v) and math.isnan(m[k][s])) or m[k][s] == pytest.approx(v, abs=1e-12), (s, k)


def test_gallery_draws_lanes_from_a_dataset_when_given(tmp_path):
    from attnimp_sumo.common.config import HorizonConfig, SceneConfig
    from attnimp_sumo.scenes.build import build_scene
    from attnimp_sumo.scenes.shards import shard_bytes
    from tests import scene_fixtures as fx

    scene = build_scene(fx.leader_ahead_of_ego(), fx.straight_two_lane_road_with_junction(), "ego", fx.T0,
                        scenario="synthetic", seed=1, horizon=HorizonConfig(), scene_cfg=SceneConfig(lane_segment_length=10.0),
                        step_length=fx.DT)
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "shard-00000.npz").write_bytes(shard_bytes([scene]))
    pd.DataFrame({"scene_id": [scene.scene_id], "scenario": ["synthetic"], "split": ["test"], "shard": ["shard-00000.npz"],
                  "num_agents": [scene.num_agents], "num_nodes": [scene.num_nodes]}).to_parquet(ds / "index.parquet")
    scores, cfs, _ = make_synthetic(n_scenes=1, seed=0)
    scores["scene_id"], cfs["scene_id"] = scene.scene_id, scene.scene_id
    sp, cd = _write(tmp_path, scores, cfs)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=20, gallery=1), dataset=str(ds))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert f"Lanes from {ds} (1 of 1 gallery scenes found there)" in md
    build_report([sp], [cd], tmp_path / "rep2", ReportConfig(bootstrap=20, gallery=1), dataset=str(tmp_path / "nods"))
    assert "Lanes not drawn:" in (tmp_path / "rep2" / "report.md").read_text()  # optional input: a note, no crash


def test_scene_bootstrap_interval_covers_the_true_correlation_about_95_percent_of_the_time():
    rng = np.random.default_rng(123)
    res = st.Resampler(0)
    hits, trials = 0, 200
    for _ in range(trials):
        z1 = rng.normal(size=80)
        z2 = 0.5 * z1 + np.sqrt(0.75) * rng.normal(size=80)
        s = st.pearson(z1, z2, np.arange(80), 400, res)
        hits += s.lo <= 0.5 <= s.hi
    assert 0.88 <= hits / trials <= 0.99, hits


def test_block_key_groups_scenes_of_one_run_by_t0_window():
    assert st.block_key("grid-s6/s1/t0000600/car15", 60.0) == "grid-s6/s1/b1"
    assert st.block_key("grid-s6/s1/t0001195/car2", 60.0) == "grid-s6/s1/b1"  # 119.5 s
    assert st.block_key("grid-s6/s1/t0001200/car2", 60.0) == "grid-s6/s1/b2"
    assert st.block_key("grid-s6/s2/t0000600/car15", 60.0) == "grid-s6/s2/b1"  # another seed, another run
    assert st.block_key("my/city/s1/t0000600/veh.1", 60.0) == "my/city/s1/b1"
    assert st.block_key("not-a-scene-id", 60.0) == "scene:not-a-scene-id"
    assert st.block_key("grid-s6/s1/t0000600/car15", 0.0).startswith("scene:")


def _clustered(n_blocks: int, per_block: int, seed: int):
    """Scene ids in n_blocks windows of per_block scenes each; every scene of a block has the same value."""
    rng = np.random.default_rng(seed)
    ids = np.array([f"grid-s1/s1/t{600 * b + 10 * i:07d}/e{i}" for b in range(n_blocks) for i in range(per_block)])
    block_value = rng.normal(size=n_blocks)
    return ids, np.repeat(block_value, per_block)


def test_blocked_bootstrap_widens_intervals_of_dependent_scenes_and_keeps_the_scene_count():
    ids, v = _clustered(40, 10, 0)
    scene_level = st.mean_over_scenes(v, 2000, st.Resampler(0), "v", ids)
    blocked = st.mean_over_scenes(v, 2000, st.Resampler(0, 60.0), "v", ids)
    assert scene_level.value == blocked.value and scene_level.n == blocked.n == 400
    width = (blocked.hi - blocked.lo) / (scene_level.hi - scene_level.lo)
    assert 2.3 < width < 4.5, width  # sqrt(10) = 3.2: ten copies of each block are one draw, not ten
    # the same for a correlation and a pooled AUROC
    y = v + 0.5 * np.random.default_rng(1).normal(size=v.size)
    r_s, r_b = (st.pearson(v, y, ids, 1000, st.Resampler(0, b)) for b in (0.0, 60.0))
    assert r_b.n == r_s.n == 400 and (r_b.hi - r_b.lo) > 1.5 * (r_s.hi - r_s.lo)  # y has per-scene noise too
    a_s, a_b = (st.auroc(y, v > 0, ids, 1000, st.Resampler(0, b)) for b in (0.0, 60.0))
    assert a_s.value == a_b.value and (a_b.hi - a_b.lo) > 1.5 * (a_s.hi - a_s.lo)
    assert st.n_blocks(ids, st.Resampler(0, 60.0)) == 40 and st.n_blocks(ids, st.Resampler(0)) == 400


def test_blocked_bootstrap_covers_the_true_mean_about_95_percent_of_the_time_where_scene_level_does_not():
    hits = {0.0: 0, 60.0: 0}
    trials = 150
    for t in range(trials):
        ids, v = _clustered(30, 8, 100 + t)
        for b in hits:
            s = st.mean_over_scenes(v, 400, st.Resampler(t, b), "v", ids)
            hits[b] += s.lo <= 0.0 <= s.hi
    assert hits[60.0] / trials >= 0.86, hits
    assert hits[0.0] / trials <= 0.75, hits  # scene-level intervals of clustered scenes are far too narrow


def test_sparsity_table_counts_deletions_above_thresholds_and_control2_exactness():
    _, cfs, _ = make_synthetic(n_scenes=10, seed=0)
    rows = {r["quantity"]: r for r in T.sparsity(cfs, 0.001)}
    loo = cfs.loc[cfs["branch"] == "loo", "sim_traj_delta"]
    assert rows["share of leave-one-out deletions moving the ego > 1 m"]["value"] == pytest.approx((loo > 1).mean())
    assert rows["control vs control2: largest sim traj delta [m] (exact branching: 0)"]["value"] == 0.0


def test_agents_removed_together_are_joined_by_their_set_branch(tmp_path):
    scores, cfs, _ = make_synthetic(n_scenes=30, seed=3)
    inputs = load_inputs(*[[p] for p in _write(tmp_path, scores, cfs)])
    rows = T.joint_removals(inputs.agents, inputs.cf, _ctx(inputs, 100))
    assert [r["removal set"] for r in rows] == ["top2_attention_last"]
    assert rows[0]["scenes"] == 30 and rows[0]["Pearson, summed attention vs sim traj delta"].ok
    no_sets = inputs.cf[~inputs.cf["branch"].str.startswith("set:")]
    assert T.joint_removals(inputs.agents, no_sets, _ctx(inputs, 100)) == []


def test_second_truth_sets_both_headlines_side_by_side_and_names_each_truth(tmp_path, small_report):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=30, seed=8)
    (cd / "config.toml").write_text("[sim]\ndeterministic_drivers = true\n")
    out = tmp_path / "rep"
    build_report([sp], [cd], out, FAST, second_truth=small_report)
    md = (out / "report.md").read_text()
    assert "# Two ground truths" in md and "This report's truth: deterministic drivers" in md
    two = pd.read_csv(out / "tables" / "two_truths.csv")
    mine = pd.read_csv(out / "tables" / "headline.csv")
    theirs = pd.read_csv(small_report / "tables" / "headline.csv")
    # every (population, scorer) of both headlines, each truth's number taken from its own report
    assert set(zip(two.population, two.scorer, strict=True)) == (set(zip(mine.population, mine.scorer, strict=True))
                                                                  | set(zip(theirs.population, theirs.scorer, strict=True)))
    row = two[(two.population == "all scenes") & (two.scorer == "random")].iloc[0]
    a = mine[(mine.population == "all scenes") & (mine.scorer == "random")].iloc[0]
    b = theirs[(theirs.population == "all scenes") & (theirs.scorer == "random")].iloc[0]
    assert row["precision@1 (deterministic drivers)"] == pytest.approx(a["precision@1"])
    other = [c for c in two.columns if c.startswith("precision@1 (") and "deterministic" not in c and not c.endswith(
        (" lo", " hi", " n_scenes", " note"))]
    assert len(other) == 1 and row[other[0]] == pytest.approx(b["precision@1"])
    sparsity = pd.read_csv(out / "tables" / "two_truths_sparsity.csv")
    assert any("placebo" in q for q in sparsity.quantity)
    # not a report folder: one line, before anything is written
    with pytest.raises(ValueError, match="no report folder"):
        build_report([sp], [cd], tmp_path / "rep2", FAST, second_truth=tmp_path / "in")
    assert not (tmp_path / "rep2").exists()


def test_two_checkpoints_of_one_kind_are_reported_side_by_side_under_their_names(tmp_path):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=12, seed=2)
    sp2 = tmp_path / "in" / "scores-cf.parquet"
    df = pd.read_parquet(sp)
    df.to_parquet(sp2, index=False)  # the same A2A kind (lanegcn), another checkpoint
    for p, ck in ((sp, "lanegcn.pt"), (sp2, "lanegcn-cf.pt")):
        p.with_name(f"{p.stem}.config.toml").write_text(f'[score]\ncheckpoint = "/x/{ck}"\na2a_kind = "lanegcn"\n')
    build_report([sp, sp2], [cd], tmp_path / "rep", ReportConfig(bootstrap=20, gallery=0))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "lanegcn-cf" in md and "· lanegcn-cf" in md
    # without the configs there is nothing to tell them apart: one line before any work
    for p in (sp, sp2):
        p.with_name(f"{p.stem}.config.toml").unlink()
    with pytest.raises(ValueError, match="names no checkpoint"):
        build_report([sp, sp2], [cd], tmp_path / "rep2", ReportConfig(bootstrap=20, gallery=0))


def test_two_counterfactual_folders_holding_one_branch_must_agree_on_it(tmp_path):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=6, seed=5)
    cf = pd.read_parquet(cd / "counterfactuals.parquet")
    same = tmp_path / "same"
    same.mkdir()
    cf.to_parquet(same / "counterfactuals.parquet", index=False)
    (same / "summary.json").write_text("{}")
    build_report([sp], [cd, same], tmp_path / "rep", ReportConfig(bootstrap=20, gallery=0))  # agreeing copies
    other = tmp_path / "other"
    other.mkdir()
    i = cf.index[cf["branch"] == "loo"][0]
    cf.loc[i, "sim_traj_delta"] = cf.loc[i, "sim_traj_delta"] + 0.5
    cf.to_parquet(other / "counterfactuals.parquet", index=False)
    (other / "summary.json").write_text("{}")
    with pytest.raises(ValueError, match="with another sim_traj_delta") as e:
        build_report([sp], [cd, other], tmp_path / "rep2", ReportConfig(bootstrap=20, gallery=0))
    assert str(other) in str(e.value) and "\n" not in str(e.value)


def test_report_markdown_carries_scenario_names_as_text_not_markup(tmp_path):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=8, seed=6)
    evil = "<img src=x onerror=alert(1)>|x"
    sc, cf = pd.read_parquet(sp), pd.read_parquet(cd / "counterfactuals.parquet")
    first = sorted(sc["scenario"].unique())[0]
    for df, p in ((sc, sp), (cf, cd / "counterfactuals.parquet")):
        df["scenario"] = df["scenario"].replace(first, evil)
        df["scene_id"] = df["scene_id"].str.replace(first, evil, regex=False)
        df.to_parquet(p, index=False)
    build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=20, gallery=1))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "&lt;img src=x onerror=alert(1)&gt;" in md and "<img" not in md


def test_report_lists_the_pinned_randomness_sources_of_its_counterfactuals(tmp_path):
    from analysis.truths import pinned_note

    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=20, seed=4)
    assert pinned_note([str(cd)]) == ""  # the synthetic summary.json records none
    summary = json.loads((cd / "summary.json").read_text())
    summary["randomness"] = {"pinned": ["--threads 1 (a fixed update order)", "no random departure offset"]}
    (cd / "summary.json").write_text(json.dumps(summary))
    build_report([sp], [cd], tmp_path / "rep", FAST)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Randomness pinned in every branch" in md
    assert "--threads 1 (a fixed update order); no random departure offset." in md
    other = tmp_path / "cf2"
    other.mkdir()
    (other / "summary.json").write_text(json.dumps({"randomness": {"pinned": ["--threads 1 (a fixed update order)"]}}))
    two = pinned_note([str(cd), str(other)])
    assert two.startswith(f"Randomness pinned in {cd.name}:") and "Randomness pinned in cf2: --threads 1" in two
