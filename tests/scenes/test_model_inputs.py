"""The inputs beyond positions: turn signals and lane membership in scenes, shards and batches; the model
reading them (``[model] inputs``); a dataset without a feature the model reads is refused; the trainer's
plateau stop and cross-entropy mode loss."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch

from attnimp_sumo.bench.model import synthetic_scene
from attnimp_sumo.common.config import HorizonConfig, ModelConfig, SceneConfig, TrainConfig
from attnimp_sumo.common.scene import AGENT_FIELDS, SCENE_FEATURES, SIGNAL_BLINKER_LEFT, SIGNAL_BRAKELIGHT
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.checkpoints import check_inputs
from attnimp_sumo.model.network import build_model
from attnimp_sumo.model.train import fit, prediction_loss
from attnimp_sumo.scenes.build import build_scene, nodes_of_agents
from attnimp_sumo.scenes.shards import load_shard, shard_bytes
from tests import scene_fixtures as fx

SMALL = dict(hidden=16, actor_channels=(8, 16), num_modes=3, history_steps=21, future_steps=80,
             dilation_scales=(1, 2), mapnet_blocks=1, m2m_blocks=1, heads=2)
ALL = tuple(SCENE_FEATURES)


def _scene(df: pd.DataFrame, ego: str = "ego"):
    return build_scene(df, fx.straight_two_lane_road_with_junction(), ego, fx.T0, scenario="road", seed=1,
                       horizon=HorizonConfig(), scene_cfg=SceneConfig(dilation_scales=(1, 2)), step_length=fx.DT)


def test_nodes_of_agents_picks_the_nearest_node_of_the_agents_own_lane():
    node_lane = np.array(["a", "a", "a", "b", "b"], dtype=object)
    ctr = np.array([[0, 0], [6, 0], [12, 0], [0, 3], [6, 3]], dtype=np.float32)
    lane_names = np.array(["b", "a", "zz"], dtype=object)  # codes: 0 = b, 1 = a, 2 = a lane not in the scene
    code = np.array([[1, 1, 0, 2, -1]])
    xy = np.array([[[5.0, 0.5], [11.0, 2.9], [5.0, 2.0], [6.0, 0.0], [6.0, 0.0]]])
    got = nodes_of_agents(code, lane_names, xy, node_lane, ctr, max_dist=8.0)
    # (11, 2.9) is nearer to b's node (6, 3)... but its lane is a: node 2; unknown / absent lanes -> -1
    assert got.tolist() == [[1, 2, 4, -1, -1]]
    far = nodes_of_agents(np.array([[1]]), lane_names, np.array([[[40.0, 0.0]]]), node_lane, ctr, max_dist=8.0)
    assert far.tolist() == [[-1]]  # its lane's nearest node is 28 m away: not on a node of this scene


def test_scene_carries_the_recorded_signals_and_the_lane_node_of_every_history_step():
    df = fx.leader_ahead_of_ego()
    k = np.round(df["t"].to_numpy() / fx.DT).astype(int)
    blink = (df["vehicle_id"] == "leader") & (k % 3 == 0)
    df.loc[blink, "signals"] = SIGNAL_BLINKER_LEFT | SIGNAL_BRAKELIGHT
    s = _scene(df)
    lead = list(s.agent_ids).index("leader")
    steps = np.arange(int(round(fx.T0 / fx.DT)) - 20, int(round(fx.T0 / fx.DT)) + 1)
    assert s.hist_signals.dtype == np.int32
    assert s.hist_signals[lead].tolist() == [10 if j % 3 == 0 else 0 for j in steps]
    assert (s.hist_signals[0] == 0).all()
    # every agent is on a node of its own lane, the one nearest its centre
    for i in range(s.num_agents):
        nodes = s.hist_node[i]
        assert (nodes >= 0).all()
        assert (s.node_lane[nodes] == s.agent_lane[i]).all()
        d = np.linalg.norm(s.node_ctr[nodes] - s.hist_xy[i], axis=1)
        same = s.node_lane == s.agent_lane[i]
        best = np.linalg.norm(s.node_ctr[same][None] - s.hist_xy[i][:, None], axis=2).min(1)
        assert np.allclose(d, best)


def test_shards_keep_the_new_fields_and_old_shards_load_with_unknowns(tmp_path):
    df = fx.leader_ahead_of_ego()
    df.loc[df["vehicle_id"] == "leader", "signals"] = SIGNAL_BRAKELIGHT
    s = _scene(df)
    (tmp_path / "new.npz").write_bytes(shard_bytes([s]))
    back = load_shard(tmp_path / "new.npz")[0]
    assert np.array_equal(back.hist_signals, s.hist_signals) and np.array_equal(back.hist_node, s.hist_node)
    assert back.hist_node.dtype == np.int64 and back.hist_signals.dtype == np.int32
    z = dict(np.load(tmp_path / "new.npz"))
    del z["hist_signals"], z["hist_node"]
    np.savez(tmp_path / "old.npz", **z)
    old = load_shard(tmp_path / "old.npz")[0]
    assert (old.hist_signals == 0).all() and (old.hist_node == -1).all()


def test_validate_refuses_a_node_index_outside_the_scene():
    s = synthetic_scene(0, num_agents=3)
    bad = s.hist_node.copy()
    bad[1, 3] = s.num_nodes
    with pytest.raises(ValueError, match="hist_node"):
        dataclasses.replace(s, hist_node=bad).validate()


def _with_inputs(seed: int = 0):
    """A synthetic scene with blinkers on agent 1 and every agent's node filled from its lane."""
    s = synthetic_scene(seed, num_agents=6)
    node = np.full(s.hist_node.shape, -1, dtype=np.int64)
    for i in range(s.num_agents):
        same = np.flatnonzero(s.node_lane == s.node_lane[np.argmin(np.linalg.norm(s.node_ctr - s.hist_xy[i, -1], axis=1))])
        d = np.linalg.norm(s.node_ctr[same][None] - s.hist_xy[i][:, None], axis=2)
        node[i] = same[d.argmin(1)]
    agent_lane = s.node_lane[node[:, -1]]
    return dataclasses.replace(s, hist_node=node, agent_lane=agent_lane).validate()


def test_batch_features_by_hand():
    s = _with_inputs()
    sig = s.hist_signals.copy()
    sig[1, -3:] = SIGNAL_BLINKER_LEFT
    tl = s.node_tl_state.copy()
    tl[:5, -4:] = 1  # red for the last 4 steps, green major before
    tl[:5, :-4] = 4
    since = s.node_tl_since.copy()
    since[:5] = 0.3
    s = dataclasses.replace(s, hist_signals=sig, node_tl_state=tl, node_tl_since=since).validate()
    b = collate([s])
    assert b.actor_signals.shape == (6, 3, 21)
    assert b.actor_signals[1, 1, -3:].tolist() == [1.0, 1.0, 1.0] and b.actor_signals[1, 1, :-3].sum() == 0
    assert b.actor_signals[:, 0].sum() == 0 and b.actor_signals[:, 2].sum() == 0  # no right blinker, no brake
    assert b.node_tl[:5, 1].tolist() == [1.0] * 5 and b.node_tl[5:, 0].eq(1).all()
    assert torch.allclose(b.node_tl[:5, 6], torch.full((5,), 0.3 / 60.0)) and b.node_tl[:5, 7].eq(1).all()
    assert (b.agent_node == torch.from_numpy(s.hist_node[:, -1])).all()
    lanes = b.node_lane[b.agent_node]
    assert (lanes == b.agent_lane).all()


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
@pytest.mark.parametrize("feature", ALL)
def test_a_model_reads_a_feature_only_when_it_is_among_its_inputs(kind, feature):
    s = _with_inputs(1)
    if feature == "signals":
        changed = dataclasses.replace(s, hist_signals=np.full_like(s.hist_signals, SIGNAL_BLINKER_LEFT))
    elif feature == "tl_state":
        changed = dataclasses.replace(s, node_tl_state=np.ones_like(s.node_tl_state),
                                      node_tl_since=np.full_like(s.node_tl_since, 5.0))
    else:
        changed = dataclasses.replace(s, hist_node=np.full_like(s.hist_node, -1))
    with torch.no_grad():
        for inputs, differs in (((), False), ((feature,), True)):
            m = build_model(ModelConfig(a2a_kind=kind, inputs=inputs, **SMALL), seed=3).eval()
            a, b = m(collate([s])).traj, m(collate([changed])).traj
            assert (not torch.allclose(a, b, atol=1e-6)) == differs, (inputs, feature)


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_masking_an_agent_equals_building_the_scene_without_it_with_every_input(kind):
    s = _with_inputs(2)
    m = build_model(ModelConfig(a2a_kind=kind, inputs=ALL, **SMALL), seed=4).eval()
    keep = [0, 1, 2, 4, 5]
    without = dataclasses.replace(s, **{n: getattr(s, n)[keep] for n in AGENT_FIELDS}).validate()
    mask = torch.ones(s.num_agents, dtype=torch.bool)
    mask[3] = False
    with torch.no_grad():
        masked = m(collate([s]), agent_mask=mask).traj[mask]
        rebuilt = m(collate([without])).traj
    assert torch.allclose(masked, rebuilt, atol=1e-4)


def test_a_dataset_without_a_feature_the_model_reads_is_refused_naming_it(tmp_path):
    (tmp_path / "config.toml").write_text('[dataset]\nshard_size = 256\nfeatures = ["tl_state"]\n')
    check_inputs(ModelConfig(inputs=("tl_state",)), tmp_path)
    with pytest.raises(ValueError, match="'signals'") as e:
        check_inputs(ModelConfig(inputs=("tl_state", "signals")), tmp_path)
    assert "\n" not in str(e.value) and "attnimp dataset build" in str(e.value)
    (tmp_path / "config.toml").write_text("[dataset]\nshard_size = 256\n")  # built before features were listed
    with pytest.raises(ValueError, match="'tl_state'.*none of them"):
        check_inputs(ModelConfig(inputs=("tl_state",)), tmp_path)
    check_inputs(ModelConfig(), tmp_path)  # a model without extra inputs reads any dataset


def test_model_inputs_are_checked():
    with pytest.raises(ValueError, match="model.inputs"):
        ModelConfig(inputs=("turn_signals",))
    with pytest.raises(ValueError, match="model.inputs"):
        ModelConfig(inputs=("lanes", "lanes"))


def test_cross_entropy_mode_loss_trains_the_best_mode_of_every_agent():
    s = _with_inputs(3)
    b = collate([s])
    m = build_model(ModelConfig(inputs=ALL, **SMALL), seed=0)
    out = m(b)
    far = TrainConfig(cls_loss="cross_entropy", cls_threshold=0.0)  # max-margin would train no agent here
    loss, stats = prediction_loss(out, b, far)
    assert stats["cls"] > 0
    (g,) = torch.autograd.grad(loss, [out.mode_logits], retain_graph=True)
    assert (g.abs().sum(1) > 0).sum() == s.num_agents  # every agent with a future pulls on its mode scores
    mm = prediction_loss(out, b, dataclasses.replace(far, cls_loss="max_margin"))[1]
    assert mm["cls"] == 0.0


def test_training_stops_on_a_plateau_and_resuming_it_trains_no_further(tmp_path):
    scenes = [_with_inputs(i) for i in range(4)]
    mcfg = ModelConfig(inputs=ALL, **SMALL)
    tcfg = TrainConfig(epochs=6, batch_size=2, patience=1, min_improvement=1e6, precision="bfloat16")
    out = fit(mcfg, tcfg, scenes[:3], scenes[3:], tmp_path, progress=False)
    # epoch 1 sets the best; epoch 2 cannot improve by 1e6 m: a plateau of one epoch stops the run
    assert out["epochs_done"] == 2 and out["stopped_early"]
    assert [h["plateau_epochs"] for h in out["history"]] == [0, 1]
    assert out["history"][-1]["stop_reason"] == "plateau"
    again = fit(mcfg, tcfg, scenes[:3], scenes[3:], tmp_path, resume=True, progress=False)
    assert again["epochs_done"] == 2
    assert json.loads((tmp_path / "metrics.json").read_text())["epochs_done"] == 2


def test_a_run_killed_inside_an_epoch_resumes_from_its_last_save_to_the_same_weights(tmp_path, monkeypatch):
    import attnimp_sumo.model.train as train_mod

    scenes = [_with_inputs(i) for i in range(5)]
    mcfg = ModelConfig(inputs=ALL, **SMALL)
    tcfg = TrainConfig(epochs=2, batch_size=2, checkpoint_every=1e-9)  # a save after every step
    whole = fit(mcfg, tcfg, scenes[:4], scenes[4:], tmp_path / "whole", progress=False)
    real, calls = train_mod.train_step, {"n": 0}

    def dies_at_the_third_step(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:  # the first step of epoch 2 dies: the last save is the end of epoch 1
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "train_step", dies_at_the_third_step)
    with pytest.raises(KeyboardInterrupt):
        fit(mcfg, tcfg, scenes[:4], scenes[4:], tmp_path / "killed", progress=False)
    ck = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and ck["partial"] is None  # epoch 1 (2 steps) completed, nothing of epoch 2
    calls["n"] = 0

    def dies_at_the_second_step_after_resuming(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "train_step", dies_at_the_second_step_after_resuming)
    with pytest.raises(KeyboardInterrupt):
        fit(mcfg, tcfg, scenes[:4], scenes[4:], tmp_path / "killed", resume=True, progress=False)
    ck = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and ck["partial"]["step"] == 1  # one step of epoch 2 saved mid-epoch
    monkeypatch.setattr(train_mod, "train_step", real)
    done = fit(mcfg, tcfg, scenes[:4], scenes[4:], tmp_path / "killed", resume=True, progress=False)
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "killed" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert done["history"][-1]["train_loss"] == pytest.approx(whole["history"][-1]["train_loss"], rel=1e-6)
