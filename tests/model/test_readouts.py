"""Read-outs per scene (scoring.readouts, `attnimp score --readouts / --judged / --scenes-file / --sample`)."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

torch = pytest.importorskip("torch")

from attnimp_sumo.model import importance as imp  # noqa: E402
from attnimp_sumo.model.shared_removal import FactualCache, shared_removal_modes  # noqa: E402
from attnimp_sumo.scoring import attention as att  # noqa: E402
from attnimp_sumo.scoring.readouts import paper_removals  # noqa: E402
from tests.model.test_importance import (  # noqa: E402
    random_scene,
    small_model,
    write_dataset,
)
from tests.scoring.test_scores import EGO, junction_scene, make_scene  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_paper_removals_are_the_top_k_of_each_aggregation_ties_by_distance() -> None:
    hat = np.array([[0.5, 0.1, 0.1, 0.0, 0.3], [0.0, 0.6, 0.1, 0.1, 0.2]])  # (L=2, 5 agents)
    dist = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    # last: 1 (0.6), 4 (0.2); then 2 and 3 tie at 0.1, 3 nearer -> 3; max: 1 (.6), 0 (.5), 4 (.3)
    # mean: 0 .25, 1 .35, 2 .1, 3 .05, 4 .25 -> 1, then 0 and 4 tie at .25, 4 nearer, then 0
    assert paper_removals(hat, dist, k=3) == sorted({1 + j for j in (1, 4, 3, 1, 0, 4, 1, 4, 0)})
    assert paper_removals(hat, dist, k=1) == [2]
    assert paper_removals(np.zeros((2, 0)), np.zeros(0)) == []


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_shared_removal_with_a_cached_factual_pass_is_bit_identical(kind: str) -> None:
    model = small_model(kind)
    scene = random_scene(1, 9)
    keep = np.stack([m for _, m in att.removal_copies(scene.num_agents)])
    cache = FactualCache()
    rec: list = []
    with torch.no_grad():
        modes, probs = shared_removal_modes(model, scene, keep, [])  # recording, as run_removals does
        shared_removal_modes(model, scene, keep[:1], rec, cache)  # the factual pass, stored
        again = shared_removal_modes(model, scene, keep, None, cache)  # replayed: the copies' numbers unchanged
    np.testing.assert_array_equal(again[0], modes)
    np.testing.assert_array_equal(again[1], probs)
    assert len(rec) == model.cfg.a2a_layers  # the factual attention recorded once, by the first call
    assert cache.filled


@pytest.mark.parametrize("method", imp.REMOVAL_METHODS)
@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_paper_level_computes_exactly_the_top_k_removals_with_the_full_numbers(kind: str, method: str) -> None:
    model = small_model(kind)
    scenes = [junction_scene(), random_scene(1, 9), random_scene(2, 4), make_scene([EGO])]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        full = imp.run_removals(model, scenes, max_copies=7, method=method)
        part = imp.run_removals(model, scenes, max_copies=7, method=method, every_removal=[False] * len(scenes))
    left_out = 0
    for sc, f, p in zip(scenes, full, part, strict=True):
        np.testing.assert_array_equal(p.gamma, f.gamma)
        np.testing.assert_allclose(p.pred_before, f.pred_before, atol=1e-5)
        xy = sc.hist_xy[1:, -1]
        chosen = paper_removals(f.gamma_hat, np.hypot(xy[:, 0], xy[:, 1]))
        done = np.isfinite(p.traj_delta[:-1])
        assert sorted(np.flatnonzero(done) + 1) == chosen, sc.scene_id
        left_out += int((~done).sum())
        rows = [j - 1 for j in chosen] + [sc.num_agents - 1]  # + the remove-all row
        np.testing.assert_allclose(p.pred_after[rows], f.pred_after[rows], atol=1e-5)
        np.testing.assert_allclose(p.traj_delta[rows], f.traj_delta[rows], atol=1e-5)
        np.testing.assert_allclose(p.traj_delta_matched[rows], f.traj_delta_matched[rows], atol=1e-5)
        assert np.isnan(p.pred_after[:-1][~done]).all() and np.isnan(p.traj_delta_weighted[:-1][~done]).all()
    assert left_out > 0  # the 10-agent scene: some agents rank below 3 by every aggregation


def test_score_scenes_levels_leave_out_saliency_and_model_loo_only() -> None:
    model = small_model("lanegcn")
    scenes = [junction_scene(), random_scene(1, 9)]
    every = imp.score_scenes(model, scenes)
    same = imp.score_scenes(model, scenes, levels=["all", "all"])
    report = imp.score_scenes(model, scenes, levels=["report", "all"])
    paper = imp.score_scenes(model, scenes, levels=["paper", "paper"])
    for (_, a), (_, b) in zip(every, same, strict=True):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])
    assert np.isnan(report[0][1]["saliency"]).all() and np.isfinite(report[1][1]["saliency"]).all()
    np.testing.assert_array_equal(report[0][1]["model_loo"], every[0][1]["model_loo"])
    for name in ("attention_last", "rollout", "lane_relation", "ttc"):
        np.testing.assert_array_equal(report[0][1][name], every[0][1][name])
        np.testing.assert_array_equal(paper[1][1][name], every[1][1][name])
    assert np.isnan(paper[1][1]["model_loo"]).all() and np.isnan(paper[1][1]["saliency"]).all()


def _scores(tmp_path, name: str, *extra: str) -> pd.DataFrame:
    from attnimp_sumo.cli import main

    out = tmp_path / name / "scores.parquet"
    assert main(["score", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(tmp_path / "ds"), "--out",
                 str(out), "--quiet", *extra]) == 0
    return pd.read_parquet(out)


def test_score_cli_readouts_judged_scenes_file_and_sample(tmp_path, capsys) -> None:
    from attnimp_sumo.cli import main
    from attnimp_sumo.model.checkpoints import save_checkpoint

    scenes = [junction_scene(), random_scene(1, 9), random_scene(2, 6), random_scene(3, 5), random_scene(4, 2)]
    write_dataset(tmp_path / "ds", scenes)  # the last one is in the train split
    save_checkpoint(tmp_path / "m.pt", small_model("transformer"))
    judged = tmp_path / "judged.csv"
    pd.DataFrame({"scene_id": [scenes[1].scene_id]}).to_csv(judged, index=False)
    full = _scores(tmp_path, "full").set_index(["scene_id", "agent_id"])
    part = _scores(tmp_path, "part", "--readouts", "paper", "--judged", str(judged)).set_index(["scene_id", "agent_id"])
    assert part.index.equals(full.index)
    j = scenes[1].scene_id
    pd.testing.assert_frame_equal(part.loc[j], full.loc[j])  # a judged scene: every read-out, the same numbers
    other = part.drop(index=j, level=0)
    ag = other[other.row_kind == "agent"]
    assert ag.score_saliency.isna().all() and ag.score_model_loo.isna().all()
    assert ag.score_attention_last.notna().all() and ag.score_rollout.notna().all()
    top = ag[[r <= 3 for r in ag.rank_attention_last]]
    assert top.pred_traj_delta.notna().all() and top.pred_after_x.notna().all()
    assert ag.pred_traj_delta.isna().any() and ag.pred_after_x.isna().any()
    assert other[other.row_kind == "remove_all"].pred_traj_delta.notna().all()
    # --scenes-file / --sample choose the scenes
    chosen = tmp_path / "chosen.parquet"
    pd.DataFrame({"scene_id": [scenes[2].scene_id, scenes[0].scene_id]}).to_parquet(chosen)
    assert set(_scores(tmp_path, "file", "--scenes-file", str(chosen)).scene_id) == {scenes[0].scene_id,
                                                                                      scenes[2].scene_id}
    assert _scores(tmp_path, "sample", "--sample", "2", "--split", "test").scene_id.nunique() == 2
    # bad input: one line naming the first missing id / the split's size
    bad = tmp_path / "bad.csv"
    pd.DataFrame({"scene_id": [scenes[0].scene_id, "nowhere/s1/t9/x", "nowhere/s1/t10/y"]}).to_csv(bad, index=False)
    capsys.readouterr()
    for argv, words in ((["--scenes-file", str(bad)], ["bad.csv", "'nowhere/s1/t9/x'", "2 of its 3"]),
                        (["--sample", "5", "--split", "test"], ["--sample 5", "split 'test'", "only 4"])):
        rc = main(["score", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(tmp_path / "ds"), "--out",
                   str(tmp_path / "x" / "s.parquet"), "--quiet", *argv])
        err = capsys.readouterr().err.strip()
        assert rc != 0 and len(err.splitlines()) == 1, err
        assert all(w in err for w in words), err
