"""The supervised importance scorer (attnimp_sumo.model.supervised, ``attnimp train-scorer``, ``attnimp score
--supervised``), on synthetic scenes of the junction map of test_importance with planted leave-one-out effects."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed (a dependency of attnimp-sumo)")

from attnimp_sumo.cli import main  # noqa: E402
from attnimp_sumo.common.config import ModelConfig  # noqa: E402
from attnimp_sumo.common.scene import Scene, make_scene_id  # noqa: E402
from attnimp_sumo.model import supervised as sup  # noqa: E402
from attnimp_sumo.model.checkpoints import save_checkpoint  # noqa: E402
from attnimp_sumo.model.importance import run_removals  # noqa: E402
from attnimp_sumo.model.network import build_model  # noqa: E402
from attnimp_sumo.scenes.shards import shard_bytes  # noqa: E402
from attnimp_sumo.scoring import baselines as bl  # noqa: E402
from tests.model.test_importance import SMALL, random_scene  # noqa: E402

#: the planted truth: deleting the lane rule's leader moves the ego 2 m, a conflicting approach 5 cm,
#: anything else 0.1 mm (below the 1 mm floor: no effect)
LEADER, CONFLICT, NONE = 2.0, 0.05, 1e-4
TRAIN_SCENARIOS = [f"syn{k}" for k in range(5)]
FAST = ["--epochs", "40", "--patience", "15", "--quiet"]




pytestmark = pytest.mark.usefixtures("one_torch_thread")


def planted(scene: Scene) -> np.ndarray:
    lv = bl.lane_relation_levels(scene)
    return np.where(lv == 5, LEADER, np.where(lv == 4, CONFLICT, NONE))


def scenes_of(scenario: str, seeds: range, n_others: int = 6) -> list[Scene]:
    out = []
    for s in seeds:
        sc = random_scene(s, n_others)
        out.append(dataclasses.replace(sc, scenario=scenario, scene_id=make_scene_id(scenario, 0, 10.0 + s, "ego")))
    return out


def write_dataset(folder, scenes: list[Scene], splits: list[str], features=("tl_state",)) -> None:
    folder.mkdir(parents=True)
    (folder / "shard-00000.npz").write_bytes(shard_bytes(scenes))
    pd.DataFrame({"scene_id": [s.scene_id for s in scenes], "scenario": [s.scenario for s in scenes],
                  "split": splits, "shard": "shard-00000.npz", "num_agents": [s.num_agents for s in scenes],
                  "num_nodes": [s.num_nodes for s in scenes]}).to_parquet(folder / "index.parquet")
    feats = ", ".join(f'"{f}"' for f in features)
    (folder / "config.toml").write_text(f"[dataset]\nfeatures = [{feats}]\n")


def write_counterfactuals(folder, scenes: list[Scene]) -> None:
    rows = []
    for sc in scenes:
        rows.append((sc.scene_id, sc.scenario, "control", [], 0.0))
        rows.append((sc.scene_id, sc.scenario, "placebo", ["far"], 0.0))
        for a, d in zip(sc.agent_ids[1:], planted(sc), strict=True):
            rows.append((sc.scene_id, sc.scenario, "loo", [str(a)], float(d)))
    folder.mkdir(parents=True)
    pd.DataFrame(rows, columns=["scene_id", "scenario", "branch", "removed_ids", "sim_traj_delta"]).to_parquet(
        folder / "counterfactuals.parquet")


def predictor(seed: int = 0):
    return build_model(ModelConfig(a2a_kind="lanegcn", **SMALL), seed=seed).eval()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A predictor, a train-split dataset of 5 scenarios with its counterfactuals, a trained scorer."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("sup")
    save_checkpoint(root / "pred.pt", predictor(0))
    scenes = [sc for k, name in enumerate(TRAIN_SCENARIOS) for sc in scenes_of(name, range(100 * k, 100 * k + 12))]
    write_dataset(root / "ds", scenes, ["train"] * len(scenes))
    write_counterfactuals(root / "cf", scenes)
    args = ["train-scorer", "--dataset", str(root / "ds"), "--counterfactuals", str(root / "cf"), "--predictor",
            str(root / "pred.pt"), *FAST]
    assert main([*args, "--out", str(root / "out")]) == 0
    torch.set_num_threads(n)
    return {"root": root, "args": args, "scenes": scenes}


def test_training_writes_a_small_checkpoint_metrics_and_config_and_cleans_up(trained) -> None:
    out = trained["root"] / "out"
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json", "supervised.pt"]
    assert (out / "supervised.pt").stat().st_size < 300_000
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenes"]["skipped_not_train"] == {}
    assert m["floor_m"] == pytest.approx(1e-3)
    assert set(m["val_scenarios"]).isdisjoint(m["fit_scenarios"]) and m["val_scenarios"]
    assert 5_000 < m["parameters"] < 60_000
    assert m["val"]["supervised"]["p_at_1"] >= 0.9
    scorer = sup.load_scorer(out / "supervised.pt")
    assert scorer.meta["predictor"]["digest"] == sup.predictor_digest(predictor(0))
    assert scorer.features == ("tl_state",)


def test_score_supervised_ranks_the_planted_leader_first_on_held_out_scenes(trained) -> None:
    root = trained["root"]
    held = scenes_of("heldout", range(5000, 5030))
    write_dataset(root / "ds-test", held, ["test"] * len(held))
    out = root / "scores" / "scores.parquet"
    assert main(["score", "--checkpoint", str(root / "pred.pt"), "--dataset", str(root / "ds-test"), "--out",
                 str(out), "--supervised", str(root / "out" / "supervised.pt"), "--quiet"]) == 0
    df = pd.read_parquet(out)
    agents = df[df.row_kind == "agent"]
    assert {"score_supervised", "rank_supervised"} <= set(df.columns)
    assert agents.score_supervised.notna().all() and np.isfinite(agents.score_supervised).all()
    assert df[df.row_kind == "remove_all"].score_supervised.isna().all()
    assert "supervised" in (root / "scores" / "scores.config.toml").read_text()
    hits, near, n = 0, 0, 0
    for sc in held:
        lv = bl.lane_relation_levels(sc)
        if not (lv == 5).any():
            continue
        leader = str(sc.agent_ids[1:][lv == 5][0])
        g = agents[agents.scene_id == sc.scene_id].set_index("agent_id")
        n += 1
        hits += int(g.loc[leader, "rank_supervised"] == 1)
        near += int(g.loc[leader, "rank_distance"] == 1)
    assert n >= 15
    assert hits / n >= 0.9, f"leader first in {hits} of {n} held-out scenes"
    assert near / n < 0.8  # the planted rule is not "the nearest vehicle": the test can fail


def test_scores_match_the_library_scorer_and_are_a_predicted_log10_delta(trained) -> None:
    scorer = sup.load_scorer(trained["root"] / "out" / "supervised.pt")
    held = scenes_of("heldout", range(6000, 6010))
    model = predictor(0)
    got = scorer.score(model, held, run_removals(model, held))
    lead = [s[bl.lane_relation_levels(sc) == 5] for sc, s in zip(held, got, strict=True)]
    other = [s[bl.lane_relation_levels(sc) < 4] for sc, s in zip(held, got, strict=True)]
    assert np.median(np.concatenate(lead)) > np.median(np.concatenate(other)) + 1.0  # log10 units


def test_scoring_with_another_predictor_is_refused_naming_both(trained, tmp_path, capsys) -> None:
    root = trained["root"]
    save_checkpoint(tmp_path / "other.pt", predictor(1))
    rc = main(["score", "--checkpoint", str(tmp_path / "other.pt"), "--dataset", str(root / "ds"), "--out",
               str(tmp_path / "s.parquet"), "--supervised", str(root / "out" / "supervised.pt"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "other.pt" in err[0] and str(root / "pred.pt") in err[0] and "sha256" in err[0]
    assert not (tmp_path / "s.parquet").exists()


def test_a_dataset_without_a_needed_feature_is_refused_by_score_and_train(trained, tmp_path, capsys) -> None:
    root = trained["root"]
    scenes = trained["scenes"][:3]
    write_dataset(tmp_path / "ds", scenes, ["train"] * 3, features=())
    rc = main(["score", "--checkpoint", str(root / "pred.pt"), "--dataset", str(tmp_path / "ds"), "--out",
               str(tmp_path / "s.parquet"), "--supervised", str(root / "out" / "supervised.pt"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'tl_state'" in err[0]
    rc = main(["train-scorer", "--dataset", str(tmp_path / "ds"), "--counterfactuals", str(root / "cf"),
               "--predictor", str(root / "pred.pt"), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'tl_state'" in err[0]
    assert not (tmp_path / "o").exists()


def test_held_out_splits_are_never_trained_on(trained, tmp_path, capsys) -> None:
    root = trained["root"]
    scenes = trained["scenes"]
    # every scene held out: refused in one line
    write_dataset(tmp_path / "test", scenes, ["test"] * len(scenes))
    rc = main(["train-scorer", "--dataset", str(tmp_path / "test"), "--counterfactuals", str(root / "cf"),
               "--predictor", str(root / "pred.pt"), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "train split" in err[0] and "test 60" in err[0]
    assert not (tmp_path / "o").exists()
    # a mixed dataset: the val / test scenes are skipped and counted, never among the training scenes
    splits = ["train" if sc.scenario in TRAIN_SCENARIOS[:3] else ("val" if sc.scenario == "syn3" else "test")
              for sc in scenes]
    write_dataset(tmp_path / "mixed", scenes, splits)
    pl = sup.plan(tmp_path / "mixed", [root / "cf"])
    assert pl["skipped"] == {"val": 12, "test": 12}
    assert {pl["scenario_of"][s] for s in pl["train_scenes"]} == set(TRAIN_SCENARIOS[:3])
    assert set(pl["labels"].scene_id) == set(pl["train_scenes"])


def test_counterfactuals_of_scenes_not_in_the_dataset_are_refused_by_id(trained, tmp_path, capsys) -> None:
    root = trained["root"]
    extra = scenes_of("elsewhere", range(900, 902))
    write_counterfactuals(tmp_path / "cf2", extra)
    rc = main(["train-scorer", "--dataset", str(root / "ds"), "--counterfactuals", str(root / "cf"),
               "--counterfactuals", str(tmp_path / "cf2"), "--predictor", str(root / "pred.pt"), "--out",
               str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and extra[0].scene_id in err[0] and "cf2" in err[0]


def test_a_killed_run_resumes_to_the_same_weights_without_recomputing_features(trained, tmp_path, monkeypatch,
                                                                               capsys) -> None:
    root = trained["root"]
    args = [*trained["args"], "--out", str(tmp_path / "o")]
    real = sup.train_scorer

    def killed(*a, **k):
        def stop(epoch, rec):
            if epoch == 6:
                raise KeyboardInterrupt
        return real(*a, **k, on_epoch=stop)

    monkeypatch.setattr(sup, "train_scorer", killed)
    assert main(args) == 130
    assert (tmp_path / "o" / "state.pt").is_file() and (tmp_path / "o" / "cache").is_dir()
    assert not (tmp_path / "o" / "supervised.pt").exists()
    monkeypatch.setattr(sup, "train_scorer", real)

    def no_features(*a, **k):
        raise AssertionError("features recomputed on resume")

    from attnimp_sumo.model.supervised import training as sup_training

    monkeypatch.setattr(sup_training, "compute_features", no_features)  # where the training reads it
    capsys.readouterr()
    assert main(args) == 0
    assert "resumed after epoch 6" in capsys.readouterr().err
    a = sup.load_scorer(tmp_path / "o" / "supervised.pt").net.state_dict()
    b = sup.load_scorer(root / "out" / "supervised.pt").net.state_dict()
    for k in b:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    # the same command once more: nothing to do; other options on the same folder: refused
    assert main(args) == 0
    assert main([*args, "--tau", "0.3"]) == 2
    assert "tau" in capsys.readouterr().err


def test_metrics_are_the_reports() -> None:
    from analysis import stats
    from attnimp_sumo.scoring import ranking

    # one definition: training's per-scene metrics are the report's
    assert sup.scene_metrics is ranking.scene_metrics and sup.ranking_summary is ranking.ranking_summary
    assert stats.spearman is ranking.spearman and stats.precision_at_1 is ranking.precision_at_1


def test_listnet_prefers_the_target_order() -> None:
    y = torch.tensor([1.0, -3.0, -3.0, 0.0, -3.0])
    seg = torch.tensor([0, 0, 0, 1, 1])
    good = torch.tensor([2.0, 0.0, 0.0, 1.0, 0.0])
    bad = torch.tensor([0.0, 2.0, 0.0, 0.0, 1.0])
    sig = torch.tensor([True, True])
    assert sup.listnet_loss(good, y, seg, 2, 0.5, sig) < sup.listnet_loss(bad, y, seg, 2, 0.5, sig)
    # a scene without signal contributes nothing
    assert float(sup.listnet_loss(bad, y, seg, 2, 0.5, torch.tensor([True, False]))) == pytest.approx(
        float(sup.listnet_loss(bad[:3], y[:3], seg[:3], 1, 0.5, torch.tensor([True]))))


def test_feature_columns_match_their_names_and_the_model_view() -> None:
    model = predictor(0)
    scenes = scenes_of("f", range(7000, 7003)) + [dataclasses.replace(random_scene(1, 0), scene_id="f/s0/t1/ego")]
    views = run_removals(model, scenes)
    for emb in (False, True):
        names = sup.feature_names(model.cfg.hidden, model.cfg.a2a_layers, emb)
        xs = sup.scene_features(model, scenes, views, embeddings=emb)
        assert [x.shape for x in xs] == [(sc.num_agents - 1, len(names)) for sc in scenes]
        for sc, view, x in zip(scenes, views, xs, strict=True):
            if sc.num_agents < 2:
                continue
            col = {n: x[:, i] for i, n in enumerate(names)}
            np.testing.assert_allclose(col["gamma_hat_l2"], view.gamma_hat[1], atol=1e-6)
            np.testing.assert_allclose(col["distance"] * 50, np.hypot(*sc.hist_xy[1:, -1].T), rtol=1e-5)
            levels = bl.lane_relation_levels(sc)
            np.testing.assert_array_equal(np.stack([col[f"level{k}"] for k in range(6)], 1).argmax(1), levels)
            if emb:  # the attention vector's norm is the layer's gamma
                g = np.stack([col[f"g_last{k}"] for k in range(model.cfg.hidden)], 1)
                np.testing.assert_allclose(np.linalg.norm(g, axis=1), view.gamma[-1, 1:], rtol=1e-4, atol=1e-6)


def test_the_auto_floor_is_the_reports_noise_floor() -> None:
    from attnimp_sumo.common.config import ReportConfig

    placebo = np.r_[np.linspace(0.0, 0.02, 101), np.nan]
    assert sup.resolve_floor(sup.SupervisedConfig(), placebo) == ReportConfig().noise_floor(placebo)
    assert sup.resolve_floor(sup.SupervisedConfig(), placebo) == pytest.approx(np.percentile(placebo[:-1], 99))
    assert sup.resolve_floor(sup.SupervisedConfig(min_floor=0.5), placebo) == 0.5
    assert sup.resolve_floor(sup.SupervisedConfig(floor=0.25), placebo) == 0.25
