"""The scene scorer (attnimp_sumo.model.scene_scorer, ``attnimp train-scorer --kind scene``, ``attnimp score
--supervised``), on the synthetic scenes with planted leave-one-out effects of test_supervised_scorer."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

torch = pytest.importorskip("torch")

from attnimp_sumo.cli import main  # noqa: E402
from attnimp_sumo.common.config import ModelConfig  # noqa: E402
from attnimp_sumo.model import scene_scorer as ss  # noqa: E402
from attnimp_sumo.model import supervised as sup  # noqa: E402
from attnimp_sumo.model.batch import collate  # noqa: E402
from attnimp_sumo.model.checkpoints import save_checkpoint  # noqa: E402
from tests.model.test_importance import SMALL  # noqa: E402
from tests.model.test_supervised_scorer import (  # noqa: E402
    TRAIN_SCENARIOS,
    planted,
    predictor,
    scenes_of,
    write_counterfactuals,
    write_dataset,
)

FAST = ["--epochs", "2", "--quiet"]
TINY = ss.SceneScorerConfig(epochs=2, batch_scenes=8, head_hidden=16, save_every_steps=1, select_window=1)


@pytest.fixture(autouse=True)
def one_torch_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def scenes_for_training(per: int = 4) -> list:
    return [sc for k, name in enumerate(TRAIN_SCENARIOS) for sc in scenes_of(name, range(100 * k, 100 * k + per))]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A predictor, a train-split dataset with its counterfactuals, a scene scorer trained by the CLI."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("scene")
    save_checkpoint(root / "pred.pt", predictor(0))
    scenes = scenes_for_training()
    write_dataset(root / "ds", scenes, ["train"] * len(scenes))
    write_counterfactuals(root / "cf", scenes)
    args = ["train-scorer", "--kind", "scene", "--dataset", str(root / "ds"), "--counterfactuals", str(root / "cf"),
            "--predictor", str(root / "pred.pt"), *FAST]
    assert main([*args, "--out", str(root / "out")]) == 0
    torch.set_num_threads(n)
    return {"root": root, "args": args, "scenes": scenes}


def test_training_writes_a_weights_only_checkpoint_metrics_and_a_log(trained) -> None:
    out = trained["root"] / "out"
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json", "scene_scorer.pt", "train.log"]
    ck = torch.load(out / "scene_scorer.pt", map_location="cpu", weights_only=True)  # tensors and plain types only
    assert ck["format"] == ss.FORMAT and ck["scene"]["inputs"] == []
    m = json.loads((out / "metrics.json").read_text())
    assert m["kind"] == "scene" and m["trunk"] == "predictor" and not m["freeze_trunk"]
    assert len(m["history"]) == 2 and set(m["val"]) == {ss.NAME, "lane_relation", "distance"}
    assert m["val"]["lane_relation"]["p_at_1"] == 1.0  # the planted truth is the rule's leader
    log = (out / "train.log").read_text()
    assert "epoch 2:" in log and "val p@1" in log
    assert main([*trained["args"], "--out", str(out)]) == 0  # complete: nothing to do


def test_the_trunk_starts_from_the_predictor_and_frozen_stays_it(trained, tmp_path) -> None:
    other = predictor(1)  # not the weights an own trunk of seed 0 starts from
    theirs = {k: v for k, v in other.state_dict().items() if not k.startswith("pred_net.")}
    net = ss.build_net(other.cfg, TINY, other)
    assert all(torch.equal(net.trunk.state_dict()[k], v) for k, v in theirs.items())
    assert not any(k.startswith("trunk.pred_net") for k in net.state_dict())
    own = ss.build_net(other.cfg, dataclasses.replace(TINY, trunk="own"))
    assert not all(torch.equal(own.trunk.state_dict()[k], v) for k, v in theirs.items())
    pred = predictor(0)
    want = {k: v for k, v in pred.state_dict().items() if not k.startswith("pred_net.")}
    root = trained["root"]
    pl = sup.plan(root / "ds", [root / "cf"])
    frozen = ss.train_scene_scorer(pred, root / "pred.pt", pred.cfg, root / "ds", [root / "cf"], tmp_path / "f",
                                   dataclasses.replace(TINY, freeze_trunk=True), progress=False, planned=pl)
    scorer = ss.load_scene_scorer(tmp_path / "f" / "scene_scorer.pt")
    assert all(torch.equal(scorer.net.trunk.state_dict()[k], v) for k, v in want.items())
    assert frozen["trainable_parameters"] < frozen["parameters"]
    tuned = ss.train_scene_scorer(pred, root / "pred.pt", pred.cfg, root / "ds", [root / "cf"], tmp_path / "t", TINY,
                                  progress=False, planned=pl)
    scorer = ss.load_scene_scorer(tmp_path / "t" / "scene_scorer.pt")
    assert not all(torch.equal(scorer.net.trunk.state_dict()[k], v) for k, v in want.items())
    assert tuned["trainable_parameters"] == tuned["parameters"]
    with pytest.raises(ValueError, match="freeze_trunk"):
        ss.SceneScorerConfig(trunk="own", freeze_trunk=True)


def test_an_own_trunk_from_the_config_model_table(trained, tmp_path) -> None:
    root = trained["root"]
    import tomli_w

    cfg = tmp_path / "c.toml"
    model = {k: list(v) if isinstance(v, tuple) else v for k, v in {**SMALL, "hidden": 8}.items()}
    cfg.write_text(tomli_w.dumps({"scene_scorer": {"trunk": "own", "head_hidden": 8}, "model": model}))
    out = tmp_path / "own"
    assert main(["train-scorer", "--kind", "scene", "--dataset", str(root / "ds"), "--counterfactuals",
                 str(root / "cf"), "--config", str(cfg), "--epochs", "1", "--quiet", "--out", str(out)]) == 0
    scorer = ss.load_scene_scorer(out / "scene_scorer.pt")
    assert scorer.net.model_cfg.hidden == 8 and scorer.net.cfg.trunk == "own"
    assert scorer.meta["training"]["predictor"] is None


def test_score_adds_both_learned_columns_equal_to_the_library(trained, tmp_path) -> None:
    root = trained["root"]
    held = scenes_of("heldout", range(5000, 5006))
    write_dataset(tmp_path / "ds-test", held, ["test"] * len(held))
    mlp = tmp_path / "mlp"
    assert main(["train-scorer", "--dataset", str(root / "ds"), "--counterfactuals", str(root / "cf"), "--predictor",
                 str(root / "pred.pt"), "--epochs", "2", "--quiet", "--out", str(mlp)]) == 0
    out = tmp_path / "scores.parquet"
    assert main(["score", "--checkpoint", str(root / "pred.pt"), "--dataset", str(tmp_path / "ds-test"), "--out",
                 str(out), "--supervised", str(root / "out" / "scene_scorer.pt"), "--supervised",
                 str(mlp / "supervised.pt"), "--quiet"]) == 0
    df = pd.read_parquet(out)
    agents = df[df.row_kind == "agent"]
    assert {"score_supervised", "score_supervised_scene", "rank_supervised_scene"} <= set(df.columns)
    lib = ss.load_scene_scorer(root / "out" / "scene_scorer.pt").score_scenes(held)
    for sc, want in zip(held, lib, strict=True):
        got = agents[agents.scene_id == sc.scene_id].set_index("agent_id").loc[list(sc.agent_ids[1:])]
        np.testing.assert_allclose(got["score_supervised_scene"].to_numpy(), want, rtol=1e-5, atol=1e-6)
    assert np.isfinite(agents["score_supervised_scene"]).all()


def test_a_scene_is_scored_the_same_alone_or_batched() -> None:
    pred = predictor(0)
    net = ss.build_net(pred.cfg, TINY, pred).eval()
    scenes = scenes_of("a", range(3))
    scorer = ss.SceneScorer(net, {"scene": {}})
    together = scorer.score_scenes(scenes)
    for sc, t in zip(scenes, together, strict=True):
        np.testing.assert_allclose(scorer.score_scenes([sc])[0], t, rtol=1e-5, atol=1e-6)
        assert t.shape == (sc.num_agents - 1,)
    # the pair features are those of (ego, j) in the ego's frame: j's offset is its position at t0
    b = collate(scenes[:1])
    pf = ss.pair_features(b, b.agent_offset[b.agent_scene], lanes=False)
    rel = (b.agent_pos - b.agent_pos[0]).numpy()
    c, s = np.cos(b.agent_yaw[0].item()), np.sin(b.agent_yaw[0].item())
    np.testing.assert_allclose(pf[:, 0].numpy() * 50, c * rel[:, 0] + s * rel[:, 1], atol=1e-4)


@pytest.mark.parametrize("section,key,value", [("scene", "radius", 50.0), ("horizon", "future_steps", 50)])
def test_another_horizon_or_radius_is_refused_naming_both(trained, tmp_path, capsys, section, key, value) -> None:
    root = trained["root"]
    ds = tmp_path / "ds"
    held = scenes_of("heldout", range(7000, 7002))
    write_dataset(ds, held, ["test"] * len(held))
    trained_ck = root / "out" / "scene_scorer.pt"
    # the scorer was trained on a dataset without [scene] / [horizon]: give it one with the defaults
    ck = torch.load(trained_ck, map_location="cpu", weights_only=True)
    ck["scene"]["scene"] = {"radius": 100.0}
    ck["scene"]["horizon"] = {"history_steps": 20, "future_steps": 80}
    torch.save(ck, tmp_path / "s.pt")
    with open(ds / "config.toml", "a") as fh:
        fh.write(f"[{section}]\n{key} = {value}\n")
    rc = main(["score", "--checkpoint", str(root / "pred.pt"), "--dataset", str(ds), "--out", str(tmp_path / "x.parquet"),
               "--supervised", str(tmp_path / "s.pt"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1
    want = {"radius": "100.0", "future_steps": "80"}[key]
    assert f"{key} = {want}" in err[0] and f"{key} = {value}" in err[0] and str(ds) in err[0]
    ss.check_scene_settings(ck["scene"], root / "ds", "x")  # the training dataset itself is accepted


def test_a_dataset_without_an_input_is_refused(tmp_path, capsys) -> None:
    cfg = ModelConfig(a2a_kind="lanegcn", inputs=("tl_state",), **SMALL)
    held = scenes_of("heldout", range(7000, 7002))
    write_dataset(tmp_path / "ds", held, ["test"] * len(held), features=())
    with pytest.raises(ValueError, match="missing 'tl_state'"):
        ss.check_scene_settings({"inputs": list(cfg.inputs)}, tmp_path / "ds", "the scene scorer")


def test_noisy_placebos_warn_naming_the_folder_and_run(trained, tmp_path, capsys) -> None:
    root = trained["root"]
    cf = pd.read_parquet(root / "cf" / "counterfactuals.parquet")
    first = cf["scenario"].iloc[0]
    hit = (cf["branch"] == "placebo") & (cf["scenario"] == first)
    cf.loc[hit, "sim_traj_delta"] = 0.5  # every placebo of one run moved the ego
    (tmp_path / "cf").mkdir()
    cf.to_parquet(tmp_path / "cf" / "counterfactuals.parquet")
    rates = ss.placebo_rates([tmp_path / "cf"], 1e-3)
    assert rates[0]["rate"] == pytest.approx(hit.sum() / (cf["branch"] == "placebo").sum())
    line = ss.placebo_warning(rates, 0.01)
    assert line is not None and str(tmp_path / "cf") in line and f"{first} 100.0%" in line
    assert ss.placebo_warning(ss.placebo_rates([root / "cf"], 1e-3), 0.01) is None
    assert main(["train-scorer", "--kind", "scene", "--dataset", str(root / "ds"), "--counterfactuals",
                 str(tmp_path / "cf"), "--predictor", str(root / "pred.pt"), "--epochs", "1", "--quiet", "--floor",
                 "0.001", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert "placebo rate above 1%" in err and first in err
    assert "placebo rate above 1%" in (tmp_path / "o" / "train.log").read_text()


def test_a_killed_run_resumes_to_the_same_weights(trained, tmp_path) -> None:
    root = trained["root"]
    pred = predictor(0)
    pl = sup.plan(root / "ds", [root / "cf"])

    def run(out, on_step=None):
        return ss.train_scene_scorer(pred, root / "pred.pt", pred.cfg, root / "ds", [root / "cf"], out, TINY,
                                     progress=False, planned=pl, on_step=on_step)

    whole = run(tmp_path / "whole")

    class Killed(Exception):
        pass

    def kill(epoch, step):
        if epoch == 1 and step == 1:
            raise Killed

    with pytest.raises(Killed):
        run(tmp_path / "killed", kill)
    assert (tmp_path / "killed" / "state.pt").is_file()
    m = run(tmp_path / "killed")
    assert m["resumed_at"] == {"epoch": 1, "step": 1}
    # the interrupted epoch is continued, not replayed: its losses are those of the uninterrupted run
    keys = ("epoch", "loss", "rank_loss", "reg_loss", "val_p_at_1", "val_spearman")
    assert [[h[k] for k in keys] for h in m["history"]] == [[h[k] for k in keys] for h in whole["history"]]
    a = ss.load_scene_scorer(tmp_path / "whole" / "scene_scorer.pt").net.state_dict()
    b = ss.load_scene_scorer(tmp_path / "killed" / "scene_scorer.pt").net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not (tmp_path / "killed" / "state.pt").exists()


def test_the_loss_prefers_the_planted_order(trained) -> None:
    """The batch loss (ListNet + squared error) is lower for scores equal to the labels than reversed."""
    root = trained["root"]
    pred = predictor(0)
    pl = sup.plan(root / "ds", [root / "cf"])
    lab = ss.load_labelled(root / "ds", pl, 1e-3, 60.0, progress=False)
    assert len(lab.rows.scene_ids) == len(trained["scenes"])
    k0 = 0
    pos, loc, sl = lab.agents_of(k0)
    sc = lab.scenes[pos]
    np.testing.assert_allclose(lab.rows.delta[sl], planted(sc)[loc - 1])  # the join: agent j's own loo delta

    class Fixed(torch.nn.Module):
        def __init__(self, sign):
            super().__init__()
            self.sign = sign

        def forward(self, batch):
            out = torch.zeros(batch.num_agents)
            _, idx, rows = ss._batch(lab, [k0])
            out[idx] = self.sign * torch.from_numpy(lab.rows.y[rows].astype(np.float32))
            return out

    good = ss.batch_loss(Fixed(1.0), lab, [k0], -3.0, TINY)[0]
    bad = ss.batch_loss(Fixed(-1.0), lab, [k0], -3.0, TINY)[0]
    assert float(good) < float(bad)
    del pred


def test_a_shipped_scorer_name_resolves_to_the_packaged_checkpoint() -> None:
    from attnimp_sumo.model.scene_scorer import load_any_scorer

    scorer = load_any_scorer("supervised")  # `attnimp score --supervised supervised`
    packaged = Path(__file__).resolve().parents[2] / "attnimp_sumo" / "checkpoints" / "supervised.pt"
    assert scorer.name == "supervised" and Path(scorer.path).resolve() == packaged


def test_the_shipped_scene_scorer_loads_by_name_with_the_benchmark_scene_settings() -> None:
    from attnimp_sumo.model.scene_scorer import load_any_scorer

    scorer = load_any_scorer("scene_scorer")  # `attnimp score --supervised scene_scorer`, no training by the user
    assert scorer.name == "supervised_scene"
    assert scorer.meta["scene"]["horizon"] == {"history_steps": 20, "future_steps": 80}
    assert scorer.meta["scene"]["scene"]["radius"] == 100.0
    assert set(scorer.meta["scene"]["inputs"]) == {"tl_state", "signals", "lanes"}
    assert scorer.meta["training"]["scenes"] == 13832  # label waves 0-3 of the train tier (the model card)
