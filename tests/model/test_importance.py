"""Importance on the model (attnimp_sumo.model.importance): model-side removal, attention vectors, scorers,
saliency, ``attnimp score``; the scoring arithmetic without a model is in tests/scoring/test_scores.py."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model import importance as imp
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import build_model
from attnimp_sumo.scoring import attention as att
from attnimp_sumo.scoring import baselines as bl
from tests.scoring.test_scores import EGO, LANES, F, junction_scene, make_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_model_scorers_take_the_rules_from_the_one_registry_with_the_configs_parameters() -> None:
    from attnimp_sumo.common.config import ImportanceConfig

    cfg = ImportanceConfig(horizon=3.0, dt=0.5, lane_lookahead=15.0)
    table = imp.scorers("lanegcn", cfg)
    rules = [n for n in table if n in bl.MODEL_FREE_SCORERS]
    assert rules == list(bl.MODEL_FREE_SCORERS)  # every rule, in the registry's order
    scene = junction_scene()
    bound = bl.model_free_scorers(cfg.horizon, cfg.dt, cfg.lane_lookahead)
    for name in rules:
        np.testing.assert_array_equal(table[name](scene, None), bound[name](scene), err_msg=name)
    np.testing.assert_array_equal(table["ttc"](scene, None), bl.score_ttc(scene, None, 3.0, 0.5))
    np.testing.assert_array_equal(table["lane_relation"](scene, None), bl.score_lane_relation(scene, None, 15.0))


# ------------------------------------------------------------------------------ model side

torch = pytest.importorskip("torch", reason="torch is not installed (a dependency of attnimp-sumo)")

SMALL = dict(hidden=16, actor_channels=(8, 16), num_modes=3, mapnet_blocks=1, m2m_blocks=1, heads=2,
             dilation_scales=(1, 2, 4))




def small_model(kind: str) -> torch.nn.Module:
    return build_model(ModelConfig(a2a_kind=kind, **SMALL), seed=0).eval()


def random_scene(seed: int, n_others: int) -> Scene:
    """Vehicles at random places of the junction's lanes, driving along them."""
    rng = np.random.default_rng(seed)
    names = [n for n in LANES if n != "e_in_0"] + ["e_in_0"]
    agents = [EGO]
    for k in range(n_others):
        lane = names[rng.integers(len(names))]
        (ax, ay), (bx, by) = LANES[lane]
        f = rng.uniform(0.05, 0.95)
        agents.append((f"v{k}", ax + f * (bx - ax), ay + f * (by - ay), math.atan2(by - ay, bx - ax),
                       float(rng.uniform(0, 14)), lane))
    return make_scene(agents, scene_id=f"synthetic/s{seed}/t0/ego")


def several_scenes() -> list[Scene]:
    return [junction_scene(), random_scene(1, 9), random_scene(2, 4),
            make_scene([EGO, ("only_other", 12.0, 0.0, 0.0, 9.0, "e_in_0")]), make_scene([EGO])]


def rebuilt_ego_prediction(model: torch.nn.Module, scene: Scene, keep: list[int]) -> np.ndarray:
    batch = collate([att.drop_agents(scene, keep)])
    with torch.no_grad():
        return imp.ego_top_mode(model(batch), batch)[0]


@pytest.mark.parametrize("method", imp.REMOVAL_METHODS)
@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_batched_removal_equals_rebuilding_the_scene_without_the_agent(kind: str, method: str) -> None:
    model = small_model(kind)
    scenes = several_scenes()
    # max_copies 7: several passes, the copies of a scene split among them
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shared method must never fall back here
        views = imp.run_removals(model, scenes, max_copies=7, method=method)
    for scene, view in zip(scenes, views, strict=True):
        a = scene.num_agents
        assert view.pred_after.shape == (a, F, 2)
        np.testing.assert_allclose(view.pred_before, rebuilt_ego_prediction(model, scene, list(range(a))), atol=1e-5)
        for j in range(1, a):
            expected = rebuilt_ego_prediction(model, scene, [k for k in range(a) if k != j])
            np.testing.assert_allclose(view.pred_after[j - 1], expected, atol=1e-5, err_msg=f"{scene.scene_id} -{j}")
        np.testing.assert_allclose(view.pred_after[-1], rebuilt_ego_prediction(model, scene, [0]), atol=1e-5)


def test_removal_of_nothing_in_an_ego_only_scene_changes_nothing() -> None:
    view = imp.run_removals(small_model("lanegcn"), [make_scene([EGO])])[0]
    assert view.gamma_hat.shape == (2, 0)
    np.testing.assert_allclose(view.self_share, 1.0)
    np.testing.assert_allclose(view.traj_delta, 0.0, atol=1e-6)
    np.testing.assert_allclose(view.error_delta, 0.0, atol=1e-6)


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_gamma_is_the_norm_of_each_attention_vector_into_the_ego(kind: str) -> None:
    model = small_model(kind)
    scene = random_scene(3, 6)
    view = imp.run_removals(model, [scene])[0]
    batch = collate([scene])
    with torch.no_grad():
        out = model(batch, return_attention=True)
    for li, rec in enumerate(out.attention):
        into = rec.dst == 0
        g = np.zeros(scene.num_agents)
        g[rec.src[into].numpy()] = rec.vectors[into].norm(dim=1).numpy()
        np.testing.assert_allclose(view.gamma[li], g, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(view.gamma_hat.sum(axis=1) + view.self_share, 1.0, atol=1e-9)


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_every_scorer_gives_one_finite_score_per_non_ego_agent(kind: str) -> None:
    model = small_model(kind)
    scenes = several_scenes()
    results = imp.score_scenes(model, scenes, imp.ImportanceConfig(saliency_probes=2))
    for scene, (view, scores) in zip(scenes, results, strict=True):
        assert ("softmax" in scores) == (kind == "transformer")
        for name, s in scores.items():
            assert s.shape == (scene.num_agents - 1,), name
            assert np.isfinite(s).all(), (scene.scene_id, name)
        if scene.num_agents > 1:
            assert (scores["saliency"] > 0).any()
            np.testing.assert_allclose(scores["model_loo"], view.traj_delta[:-1])


def test_transformer_softmax_weights_into_the_ego_sum_to_one_with_the_self_edge() -> None:
    model = small_model("transformer")
    scene = random_scene(4, 5)
    view = imp.run_removals(model, [scene])[0]
    np.testing.assert_allclose(view.mats[-1].sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(view.softmax, view.mats[-1][0, 1:])


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_rollout_and_softmax_scores_equal_the_formula_on_the_models_own_attention(kind: str) -> None:
    """score_rollout / score_softmax of score_scenes against the formula worked out on a 3-agent scene
    from the raw attention records of the forward pass (dense, edge by edge; no library helper)."""
    model = small_model(kind)
    scene = make_scene([EGO, ("leader", 12.0, 0.0, 0.0, 8.0, "e_in_0"), ("beside", -4.0, 3.2, 0.0, 11.0, "e_in_1")])
    ((_, scores),) = imp.score_scenes(model, [scene], imp.ImportanceConfig(saliency_probes=1))
    with torch.no_grad():
        records = model(collate([scene]), return_attention=True).attention
    assert len(records) == 2
    n = scene.num_agents
    mats = []
    for rec in records:
        a = [[0.0] * n for _ in range(n)]  # a[i][j]: edge j -> i
        for e in range(rec.dst.numel()):
            i, j = int(rec.dst[e]), int(rec.src[e])
            if kind == "transformer":
                a[i][j] += float(rec.weights[e].mean())  # the head-mean softmax weight
            else:
                a[i][j] += float(rec.vectors[e].norm())
        if kind == "lanegcn":  # no softmax: ||g(i, j)|| normalised over the edges into i
            a = [[v / sum(row) for v in row] if sum(row) > 0 else row for row in a]
        mats.append(a)
    if kind == "transformer":
        assert sum(mats[-1][0]) == pytest.approx(1.0, abs=1e-6)  # the softmax into the ego
        np.testing.assert_allclose(scores["softmax"], mats[-1][0][1:], rtol=1e-6, atol=1e-9)
    else:
        assert "softmax" not in scores
    # rollout: H_l = 0.5 A_l + 0.5 I with rows renormalised, R = H_2 H_1, the score of j is R[ego, j]
    hs = []
    for a in mats:
        h = [[0.5 * a[i][j] + (0.5 if i == j else 0.0) for j in range(n)] for i in range(n)]
        hs.append([[v / sum(row) for v in row] for row in h])
    h1, h2 = hs
    r0 = [sum(h2[0][m] * h1[m][j] for m in range(n)) for j in range(n)]
    assert sum(r0) == pytest.approx(1.0)
    np.testing.assert_allclose(scores["rollout"], r0[1:], rtol=1e-6, atol=1e-9)
    assert not np.allclose(scores["rollout"], scores["attention_last"])  # a different read-out


def test_saliency_of_an_agent_out_of_reach_is_zero() -> None:
    # A2A reaches 100 m; A2M / M2A only a few metres: an agent 200 m away cannot influence the ego at all
    model = small_model("lanegcn")
    scene = make_scene([EGO, ("near", 15.0, 0.0, 0.0, 5.0, "e_in_0"), ("away", 0.0, 60.0, 0.0, 5.0, "far_0")])
    far = dataclasses_replace_xy(scene, 2, 200.0)
    s = imp.saliency(model, [far], probes=4)[0]
    assert s[0] > 0 and s[1] == 0.0


def dataclasses_replace_xy(scene: Scene, k: int, dy: float) -> Scene:
    import dataclasses
    hist = scene.hist_xy.copy()
    hist[k, :, 1] += dy
    fut = scene.fut_xy.copy()
    fut[k, :, 1] += dy
    return dataclasses.replace(scene, hist_xy=hist, fut_xy=fut)


# ------------------------------------------------------------------------------ attnimp score


def write_dataset(folder, scenes: list[Scene]) -> None:
    import pandas as pd

    from attnimp_sumo.scenes.shards import shard_bytes

    folder.mkdir()
    (folder / "shard-00000.npz").write_bytes(shard_bytes(scenes))
    pd.DataFrame({"scene_id": [s.scene_id for s in scenes], "scenario": [s.scenario for s in scenes],
                  "split": ["test"] * (len(scenes) - 1) + ["train"], "shard": "shard-00000.npz",
                  "num_agents": [s.num_agents for s in scenes], "num_nodes": [s.num_nodes for s in scenes]}
                 ).to_parquet(folder / "index.parquet")


#: scores.parquet columns that are null on the remove_all rows and set on every agent row (and prefixes)
NULL_ON_REMOVE_ALL = ("x", "y", "distance")
NULL_ON_REMOVE_ALL_PREFIXES = ("score_", "rank_")
#: columns that may be null on any row (an angle of a standing ego's prediction is undefined)
NULLABLE = ("pred_angular_delta",)


def assert_null_never_nan(path) -> None:
    """Read a scores.parquet with pyarrow: no NaN in any floating column or inside any list (an undefined
    value is null), no null list or null list element, and nulls only where the contract allows them."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    remove_all = np.array(table.column("row_kind").to_pylist()) == "remove_all"
    for name in table.column_names:
        col = table.column(name).combine_chunks()
        values = col
        while pa.types.is_list(values.type):
            assert values.null_count == 0, f"{name}: {values.null_count} null list(s) or list element(s)"
            values = pc.list_flatten(values)
        if pa.types.is_floating(values.type):
            nan = pc.sum(pc.is_nan(values)).as_py() or 0
            assert nan == 0, f"{name}: {nan} NaN value(s) (an undefined value must be null)"
        is_null = col.is_null().to_numpy(zero_copy_only=False)
        if name in NULLABLE:
            continue
        if name in NULL_ON_REMOVE_ALL or name.startswith(NULL_ON_REMOVE_ALL_PREFIXES):
            np.testing.assert_array_equal(is_null, remove_all, err_msg=f"{name}: null exactly on remove_all rows")
        else:
            assert not is_null.any(), f"{name}: {int(is_null.sum())} null(s)"


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_score_cli_writes_the_contract_table_without_nan(tmp_path, kind: str) -> None:
    import pandas as pd

    from attnimp_sumo.cli import main
    from attnimp_sumo.model.checkpoints import save_checkpoint

    scenes = [junction_scene(), make_scene([EGO], scene_id="synthetic/s0/t1/ego"),
              make_scene([EGO, ("only_other", 12.0, 0.0, 0.0, 9.0, "e_in_0")], scene_id="synthetic/s0/t2/ego"),
              random_scene(5, 3)]
    write_dataset(tmp_path / "ds", scenes)
    save_checkpoint(tmp_path / "m.pt", small_model(kind))
    out = tmp_path / "res" / "scores.parquet"
    rc = main(["score", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(tmp_path / "ds"), "--out", str(out),
               "--split", "test", "--batch-size", "2", "--quiet"])
    assert rc == 0
    assert (tmp_path / "res" / "scores.config.toml").is_file()
    assert not [p for p in (tmp_path / "res").iterdir() if p.name.endswith(".tmp")]
    assert_null_never_nan(out)
    df = pd.read_parquet(out)
    agents = df[df.row_kind == "agent"]
    assert len(agents) == 6 + 0 + 1  # the random scene is in the train split
    assert len(df[df.row_kind == "remove_all"]) == 3
    assert "ego" not in set(agents.agent_id)
    assert ("score_softmax" in df.columns) == (kind == "transformer")
    for _, g in agents.groupby("scene_id"):
        np.testing.assert_allclose(g.gamma_l2.sum() + g.self_share_l2.iloc[0], 1.0, atol=1e-9)
        assert sorted(g.rank_attention_last) == list(range(1, len(g) + 1))
        assert sorted(g.rank_lane_relation) == list(range(1, len(g) + 1))
    junction = agents[agents.scene_id == scenes[0].scene_id].set_index("agent_id")
    assert junction.loc["leader", "rank_lane_relation"] == 1
    assert junction.loc["leader", "distance"] == pytest.approx(20.0, abs=1e-4)
    ra = df[df.row_kind == "remove_all"].set_index("scene_id")
    empty = ra.loc["synthetic/s0/t1/ego"]
    assert empty.pred_traj_delta == pytest.approx(0.0, abs=1e-6) and empty.gamma_l1 == pytest.approx(0.0)
    assert empty.pred_traj_delta_matched == pytest.approx(0.0, abs=1e-5)
    assert empty.pred_traj_delta_weighted == pytest.approx(0.0, abs=1e-5)
    assert df.pred_traj_delta_matched.notna().all() and (df.pred_traj_delta_matched >= 0).all()
    assert empty.score_distance is None or pd.isna(empty.score_distance)
    assert len(empty.pred_after_x) == F
    np.testing.assert_allclose(ra.loc[scenes[0].scene_id, "gamma_l2"], 1 - ra.loc[scenes[0].scene_id, "self_share_l2"])
    # every angular delta undefined (no predicted displacement reaches 1 km): written as null, never NaN
    cfg = tmp_path / "no-angles.toml"
    cfg.write_text("[importance]\nmin_angle_displacement = 1000.0\n")
    out2 = tmp_path / "res2" / "scores.parquet"
    assert main(["score", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(tmp_path / "ds"), "--out",
                 str(out2), "--split", "test", "--config", str(cfg), "--quiet"]) == 0
    assert_null_never_nan(out2)
    assert pd.read_parquet(out2).pred_angular_delta.isna().all()


def with_signals_and_lanes(scene: Scene, seed: int) -> Scene:
    """The scene with random signal bits and every agent on its nearest node at each history step."""
    rng = np.random.default_rng(seed)
    d = np.linalg.norm(scene.hist_xy[:, :, None, :] - scene.node_ctr[None, None], axis=-1)  # (A, H, N)
    node = d.argmin(-1).astype(np.int64)
    sig = (rng.integers(0, 16, scene.hist_signals.shape) * scene.hist_valid).astype(np.int32)
    tl = rng.integers(0, 6, scene.node_tl_state.shape).astype(np.int8)
    return dataclasses.replace(scene, hist_node=node, hist_signals=sig, agent_lane=scene.node_lane[node[:, -1]],
                               node_tl_state=tl).validate()


@pytest.mark.parametrize("chunk", [None, 5])
@pytest.mark.parametrize("inputs", [(), ("tl_state", "signals", "lanes")])
@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_shared_removal_is_exact_through_several_a2m_m2m_and_m2a_layers(kind: str, inputs, chunk,
                                                                         monkeypatch) -> None:
    if chunk:  # the copies' edges in many chunks (a real scene's dense A2A layer has ~280k of them)
        from attnimp_sumo.model import shared_removal

        monkeypatch.setattr(shared_removal, "_EDGE_CHUNK", chunk)
    cfg = dict(SMALL, m2m_blocks=2, a2m_layers=2, m2a_layers=2, a2a_layers=3, inputs=inputs)
    model = build_model(ModelConfig(a2a_kind=kind, **cfg), seed=1).eval()
    scene = with_signals_and_lanes(random_scene(7, 6), 7)
    keep = np.stack([m for _, m in att.removal_copies(scene.num_agents)])
    got = imp.shared_removals(model, scene, keep)
    for c, m in enumerate(keep):
        expected = rebuilt_ego_prediction(model, scene, np.flatnonzero(m).tolist())
        np.testing.assert_allclose(got[c], expected, atol=1e-5, rtol=1e-6, err_msg=f"copy {c}")


def test_bench_importance_runs_every_case_on_a_small_scene(capsys) -> None:
    from attnimp_sumo.bench.importance import _bench_one

    m = _bench_one(small_model("transformer"), random_scene(8, 3), repeats=1)
    assert set(m) == {"loop", "masked", "shared", "ext1", "plain1", "extL", "plainL"}
    assert "leave-one-out of 3 agents" in capsys.readouterr().out


def test_shared_removal_that_disagrees_with_the_model_falls_back_to_the_masked_batch(monkeypatch) -> None:
    model = small_model("lanegcn")
    scene = random_scene(9, 4)
    expected = imp.run_removals(model, [scene], method="masked")[0]
    real = imp.shared_removal_modes

    def broken(*a, **k):  # a broken fast path
        modes, probs = real(*a, **k)
        return modes + 1.0, probs

    monkeypatch.setattr(imp, "shared_removal_modes", broken)
    with pytest.warns(RuntimeWarning, match="masked batch"):
        got = imp.run_removals(model, [scene], method="shared")[0]
    np.testing.assert_allclose(got.pred_after, expected.pred_after, atol=1e-5)
    np.testing.assert_allclose(got.gamma, expected.gamma, rtol=1e-5)


def test_saliency_estimate_matches_the_exact_jacobian_norm() -> None:
    model = small_model("lanegcn")
    scene = make_scene([EGO, ("leader", 12.0, 0.0, 0.0, 6.0, "e_in_0"), ("beside", 4.0, 3.2, 0.0, 9.0, "e_in_1")])
    batch = collate([scene])
    with torch.no_grad():
        top = int(model(batch).mode_logits[0].argmax())

    def ego_traj(actor_input: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        batch.actor_input, batch.agent_pos = actor_input, agent_pos
        return model(batch).traj[0, top].reshape(-1)

    ai, ap = batch.actor_input.clone(), batch.agent_pos.clone()
    j_in, j_pos = torch.autograd.functional.jacobian(ego_traj, (ai, ap))  # (2F, A, 3, H), (2F, A, 2)
    exact = np.sqrt((j_in[:, :, :2] ** 2).sum(dim=(0, 2, 3)).numpy() + (j_pos ** 2).sum(dim=(0, 2)).numpy())[1:]
    est = imp.saliency(model, [scene], probes=200, seed=3)[0]
    np.testing.assert_allclose(est, exact, rtol=0.15)


def test_score_cli_refuses_an_unknown_importance_key_in_one_line(tmp_path, capsys) -> None:
    from attnimp_sumo.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text("[importance]\nrelevant_treshold = 0.2\n")
    rc = main(["score", "--checkpoint", "x.pt", "--dataset", "ds", "--out", str(tmp_path / "s.parquet"),
               "--config", str(cfg)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "relevant_treshold" in err and len(err.splitlines()) == 1


def test_saliency_of_a_scene_does_not_depend_on_the_other_scenes_of_its_batch() -> None:
    # The live co-simulation batches scenes by branch point, `attnimp score` by file order: a scene's
    # saliency must be the same either way.
    from attnimp_sumo.model.importance import saliency

    model = small_model("lanegcn")
    a, b, c = random_scene(1, 4), random_scene(2, 3), random_scene(3, 5)
    alone = saliency(model, [a])[0]
    with_others = saliency(model, [b, a, c])[1]
    np.testing.assert_allclose(alone, with_others, rtol=1e-5, atol=1e-7)


def test_mode_deltas_do_not_jump_when_the_top_mode_flips() -> None:
    # Two hypotheses 10 m apart; a removal that changes nothing but their order flips the top mode.
    f = 5
    straight = np.stack([np.linspace(1, 5, f), np.zeros(f)], -1)
    turn = straight + np.array([0.0, 10.0])
    modes = np.stack([straight, turn])
    before_p, after_p = np.array([0.51, 0.49]), np.array([[0.49, 0.51]])
    matched, weighted = imp.mode_deltas(modes, before_p, modes[None], after_p)
    top_b, top_a = modes[before_p.argmax()], modes[after_p[0].argmax()]
    top = att.removal_deltas(top_b, top_a[None], straight, np.ones(f, bool))[0]
    assert top[0] == pytest.approx(10.0)  # the paper's top-mode delta sees 10 m
    assert matched[0] == 0.0  # each mode against itself: nothing moved
    assert weighted[0] == pytest.approx(0.2)  # the expected trajectory moved by 0.02 * 10 m
    # a real change of mode 0 by 1 m shows in both, weighted by its probability in the matched one
    moved = modes.copy()
    moved[0, :, 1] += 1.0
    matched, weighted = imp.mode_deltas(modes, before_p, moved[None], before_p[None])
    assert matched[0] == pytest.approx(0.51) and weighted[0] == pytest.approx(0.51)


@pytest.mark.parametrize("kind", ["lanegcn", "transformer"])
def test_every_mode_of_every_removal_matches_the_masked_batch(kind: str) -> None:
    model = small_model(kind)
    scene = random_scene(11, 5)
    fast = imp.run_removals(model, [scene], method="shared")[0]
    slow = imp.run_removals(model, [scene], method="masked")[0]
    np.testing.assert_allclose(fast.modes_after, slow.modes_after, atol=1e-5)
    np.testing.assert_allclose(fast.probs_after, slow.probs_after, atol=1e-5)
    np.testing.assert_allclose(fast.traj_delta_matched, slow.traj_delta_matched, atol=1e-5)
    np.testing.assert_allclose(fast.traj_delta_weighted, slow.traj_delta_weighted, atol=1e-5)
    k = slow.probs_before.shape[0]
    assert slow.modes_after.shape == (scene.num_agents, k, scene.fut_xy.shape[1], 2)
    np.testing.assert_allclose(slow.probs_after.sum(axis=1), 1.0, rtol=1e-6)
    # the top mode of the stored modes is the pred_after the top-mode delta uses
    top = slow.modes_after[np.arange(scene.num_agents), slow.probs_after.argmax(axis=1)]
    np.testing.assert_allclose(top, slow.pred_after)


def test_attention_paper_is_the_last_layers_paper_norm_normalised_with_the_self_edge_both_removal_methods() -> None:
    """score_attention_paper of score_scenes (the shared-prefix pass) and of the masked batch against the raw
    records of the model's own forward pass: rec.paper into the ego, summed by source, over their total."""
    import torch

    from attnimp_sumo.model.batch import collate

    model = small_model("transformer")
    scene = make_scene([EGO, ("leader", 12.0, 0.0, 0.0, 8.0, "e_in_0"), ("beside", -4.0, 3.2, 0.0, 11.0, "e_in_1")])
    with torch.no_grad():
        rec = model(collate([scene]), return_attention=True).attention[-1]
    into = rec.dst == 0
    g = np.zeros(scene.num_agents)
    np.add.at(g, rec.src[into].numpy(), rec.paper[into].double().numpy())
    want = g[1:] / g.sum()
    for method in ("shared", "masked"):
        cfg = imp.ImportanceConfig(saliency_probes=1, removal_method=method)
        ((_, scores),) = imp.score_scenes(model, [scene], cfg)
        np.testing.assert_allclose(scores["attention_paper"], want, rtol=1e-5, atol=1e-8)
    assert "attention_paper" not in imp.scorers("lanegcn")
