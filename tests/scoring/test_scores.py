"""Importance scores without a model (attnimp_sumo.scoring): normalisation and Table 2, rollout, removal
deltas, the model-free rules; on a hand-built junction scene (:func:`junction_scene`, shared with the model
tests)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from attnimp_sumo.common.geometry import angle_between
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.scenes.segments import dilated_successors
from attnimp_sumo.scoring import attention as att
from attnimp_sumo.scoring import baselines as bl

H, F = 21, 80

# A four-way junction J at x in [30, 40]: the ego drives +x on e_in_0 at the origin; e_in_1 is its left
# neighbour; a road from the south crosses the ego's connection; far_0 is an unrelated road 60 m away.
LANES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "e_in_0": ((-60.0, 0.0), (30.0, 0.0)),
    "e_in_1": ((-60.0, 3.2), (30.0, 3.2)),
    ":J_0_0": ((30.0, 0.0), (40.0, 0.0)),
    ":J_1_0": ((30.0, 3.2), (40.0, 3.2)),
    "e_out_0": ((40.0, 0.0), (100.0, 0.0)),
    "e_out_1": ((40.0, 3.2), (100.0, 3.2)),
    "s_in_0": ((35.0, -40.0), (35.0, -8.0)),
    ":J_2_0": ((35.0, -8.0), (35.0, 8.0)),
    "s_out_0": ((35.0, 8.0), (35.0, 60.0)),
    "far_0": ((-50.0, 60.0), (50.0, 60.0)),
}
SUCCESSORS = {"e_in_0": [":J_0_0"], "e_in_1": [":J_1_0"], ":J_0_0": ["e_out_0"], ":J_1_0": ["e_out_1"],
              "s_in_0": [":J_2_0"], ":J_2_0": ["s_out_0"]}
LEFT = {"e_in_0": "e_in_1", "e_out_0": "e_out_1"}


def make_scene(agents: list[tuple[str, float, float, float, float, str]], scene_id: str = "synthetic/s0/t0/ego",
               seg: float = 2.0) -> Scene:
    """A scene on the junction map; agents = (id, x, y, yaw [rad], speed [m/s], lane) at t0, the ego first.

    Histories and futures are constant velocity; the ego must be at the origin heading +x.
    """
    node_lane, starts, ends, first, last, order = [], [], [], {}, {}, []
    for name, (a, b) in LANES.items():
        a, b = np.array(a), np.array(b)
        n = max(1, round(np.linalg.norm(b - a) / seg))
        first[name] = len(node_lane)
        for k in range(n):
            node_lane.append(name)
            starts.append(a + (b - a) * k / n)
            ends.append(a + (b - a) * (k + 1) / n)
            if k:
                order.append((len(node_lane) - 2, len(node_lane) - 1))
        last[name] = len(node_lane) - 1
    for u, vs in SUCCESSORS.items():
        order += [(last[u], first[v]) for v in vs]
    starts, ends = np.array(starts), np.array(ends)
    ctr = (starts + ends) / 2
    left, right = [], []
    for u, v in LEFT.items():
        for k in range(first[u], last[u] + 1):
            cand = np.arange(first[v], last[v] + 1)
            j = int(cand[np.argmin(np.linalg.norm(ctr[cand] - ctr[k], axis=1))])
            left.append((k, j))
            right.append((j, k))
    nn = len(node_lane)
    a = len(agents)
    t_hist = np.arange(-(H - 1), 1) * 0.1
    t_fut = np.arange(1, F + 1) * 0.1
    p0 = np.array([[x, y] for _, x, y, *_ in agents])
    yaw = np.array([g[3] for g in agents])
    spd = np.array([g[4] for g in agents])
    vel = spd[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    return Scene(
        scene_id=scene_id, scenario="synthetic", seed=0, t0=100.0, ego_id=agents[0][0],
        origin=np.zeros(2), heading=0.0, agent_ids=np.array([g[0] for g in agents], dtype=object),
        hist_xy=(p0[:, None] + vel[:, None] * t_hist[None, :, None]).astype(np.float32),
        hist_yaw=np.repeat(yaw[:, None], H, 1).astype(np.float32),
        hist_speed=np.repeat(spd[:, None], H, 1).astype(np.float32), hist_valid=np.ones((a, H), bool),
        fut_xy=(p0[:, None] + vel[:, None] * t_fut[None, :, None]).astype(np.float32),
        fut_yaw=np.repeat(yaw[:, None], F, 1).astype(np.float32), fut_valid=np.ones((a, F), bool),
        agent_size=np.tile(np.array([[5.0, 1.8]], np.float32), (a, 1)), agent_type=np.zeros(a, np.int64),
        agent_lane=np.array([g[5] for g in agents], dtype=object),
        node_lane=np.array(node_lane, dtype=object), node_ctr=ctr.astype(np.float32),
        node_vec=(ends - starts).astype(np.float32), node_width=np.full(nn, 3.2, np.float32),
        node_speed_limit=np.full(nn, 13.9, np.float32),
        node_is_junction=np.array([n.startswith(":") for n in node_lane]), node_tl_controlled=np.zeros(nn, bool),
        suc_edges=dilated_successors(np.array(order, np.int64), nn, (1, 2, 4, 8, 16, 32)),
        left_edges=np.array(left, np.int64).reshape(-1, 2), right_edges=np.array(right, np.int64).reshape(-1, 2),
    ).validate()


EGO = ("ego", 0.0, 0.0, 0.0, 10.0, "e_in_0")


def junction_scene() -> Scene:
    """The ego approaching J with one vehicle of each lane relation around it (levels in the comment)."""
    return make_scene([
        EGO,
        ("far_ahead", 50.0, 0.0, 0.0, 10.0, "e_out_0"),        # 2 on the path, behind the leader
        ("beside", 10.0, 3.2, 0.0, 10.0, "e_in_1"),            # 3 adjacent lane ahead
        ("crossing", 35.0, -20.0, math.pi / 2, 8.0, "s_in_0"),  # 4 approaches a crossing connection
        ("follower", -15.0, 0.0, 0.0, 10.0, "e_in_0"),         # 1 behind on the ego's lane
        ("unrelated", 0.0, 60.0, 0.0, 10.0, "far_0"),          # 0
        ("leader", 20.0, 0.0, 0.0, 8.0, "e_in_0"),             # 5 nearest ahead on the path
    ])


# ------------------------------------------------------------------------------ normalisation, Table 2


def test_normalised_scores_plus_self_share_sum_to_one() -> None:
    rng = np.random.default_rng(0)
    gamma = rng.random((2, 7))
    hat, self_share = att.normalise_gamma(gamma)
    assert hat.shape == (2, 6) and self_share.shape == (2,)
    np.testing.assert_allclose(hat.sum(axis=1) + self_share, 1.0, atol=1e-12)
    np.testing.assert_allclose(self_share, gamma[:, 0] / gamma.sum(axis=1))


def test_ego_only_scene_has_no_scores_and_whole_self_share() -> None:
    hat, self_share = att.normalise_gamma(np.array([[3.0], [0.5]]))
    assert hat.shape == (2, 0)
    np.testing.assert_allclose(self_share, 1.0)


def test_layer_with_no_attention_into_ego_is_undefined_not_a_division_by_zero() -> None:
    hat, self_share = att.normalise_gamma(np.array([[0.0, 0.0], [1.0, 1.0]]))
    assert np.isnan(hat[0]).all() and np.isnan(self_share[0])
    np.testing.assert_allclose(hat[1], [0.5])


def test_aggregations_and_the_reports_table2_on_hand_computed_values() -> None:
    import pandas as pd

    from analysis import tables

    hat = np.array([[0.5, 0.05, 0.2], [0.1, 0.3, 0.15]])
    np.testing.assert_allclose(att.aggregate(hat, "last"), [0.1, 0.3, 0.15])
    np.testing.assert_allclose(att.aggregate(hat, "max"), [0.5, 0.3, 0.2])
    np.testing.assert_allclose(att.aggregate(hat, "mean"), [0.3, 0.175, 0.175])
    # the same scene as the report's agents table reads it: Table 2's median over one scene is its value
    agents = pd.DataFrame({"scene_id": "s", "gamma_l1": hat[0], "gamma_l2": hat[1],
                           "attention_last": att.aggregate(hat, "last"), "pred_angular_delta": 0.0})
    ctx = tables.Ctx(n_boot=10, rng=np.random.default_rng(0), attention="attention_last", floor=0.0, relevant=0.1)
    rows = tables.table2(agents, ctx)
    q = {r["quantity"].split(" ")[0] + r["quantity"].split(" ")[1]: r["q50"] for r in rows if r["source"] == "ours"}
    paper = {r["quantity"].split(" ")[0]: r["q50"] for r in rows if r["source"] != "ours"}
    assert paper == {"highest": ".165", "relevant": "2", "max": ".371", "traj": ".002"}  # the paper's medians
    assert q["highestattention"] == pytest.approx(0.3)
    assert q["relevantagents"] == 3
    assert q["maxattention"] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="aggregation"):
        att.aggregate(hat, "median")


def test_ranks_exclude_ego_and_break_ties_by_distance() -> None:
    score = np.array([0.2, 0.5, 0.2, np.nan])
    dist = np.array([30.0, 10.0, 5.0, 1.0])
    rank = att.rank_scores(score, dist)
    assert rank.tolist() == [3, 1, 2, 0]  # 0 = null (undefined score)


def test_ego_gamma_from_edges_sums_edges_into_each_copys_ego() -> None:
    # two copies: agents 0..2 (ego 0) and 3..4 (ego 3); edges j -> i
    dst = np.array([0, 0, 0, 1, 3, 3, 4])
    src = np.array([0, 1, 2, 0, 3, 4, 3])
    val = np.array([1.0, 2.0, 3.0, 9.0, 4.0, 5.0, 9.0])
    out = att.ego_gamma_from_edges(dst, src, val, np.array([0, 3, 5]))
    np.testing.assert_allclose(out[0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(out[1], [4.0, 5.0])


# ------------------------------------------------------------------------------ rollout


def test_rollout_on_hand_written_attention_equals_the_formula() -> None:
    a1 = np.array([[0.6, 0.4, 0.0], [0.2, 0.8, 0.0], [0.1, 0.1, 0.8]])
    a2 = np.array([[0.5, 0.0, 0.5], [0.0, 1.0, 0.0], [0.3, 0.3, 0.4]])
    h1 = 0.5 * a1 + 0.5 * np.eye(3)
    h2 = 0.5 * a2 + 0.5 * np.eye(3)
    expected = h2 @ h1  # rows already sum to 1
    # by hand, row 0 (the ego): h2[0] = [.75, 0, .25]; h1 rows 0 and 2 = [.8,.2,0], [.05,.05,.9]
    np.testing.assert_allclose(expected[0], [0.75 * 0.8 + 0.25 * 0.05, 0.75 * 0.2 + 0.25 * 0.05, 0.25 * 0.9])
    np.testing.assert_allclose(att.rollout(np.stack([a1, a2])), expected, atol=1e-12)


def test_rollout_renormalises_rows_that_do_not_sum_to_one() -> None:
    a = np.array([[[2.0, 2.0], [0.0, 0.0]]])
    r = att.rollout(a)
    # 0.5 [2, 2] + 0.5 [1, 0] = [1.5, 1] -> / 2.5; the empty row keeps only the residual
    np.testing.assert_allclose(r, [[0.6, 0.4], [0.0, 1.0]])


# ------------------------------------------------------------------------------ deltas


def test_removal_deltas_on_hand_computed_trajectories() -> None:
    t = np.arange(1, F + 1)[:, None]
    before = np.hstack([t * 1.0, np.zeros_like(t)])  # straight +x
    after = np.stack([before + [0.0, 2.0], np.hstack([np.zeros_like(t), t * 1.0])])  # shifted; turned to +y
    gt = before + [0.0, 1.0]
    traj, err, ang = att.removal_deltas(before, after, gt, np.ones(F, bool))
    assert traj[0] == pytest.approx(2.0)
    assert err[0] == pytest.approx(0.0)  # 1 m off either way
    assert ang[0] == pytest.approx(math.atan2(2.0, F), abs=1e-9)
    assert ang[1] == pytest.approx(math.pi / 2)


def test_angular_delta_wraps_to_pi_and_is_null_for_a_standing_ego() -> None:
    assert angle_between(np.array([3 * math.pi / 2]))[0] == pytest.approx(math.pi / 2)
    assert angle_between(np.array([-math.pi]))[0] == pytest.approx(math.pi)
    still = np.full((F, 2), 0.01)
    _, _, ang = att.removal_deltas(still, still[None] * -1, still, np.ones(F, bool), min_disp=0.5)
    assert np.isnan(ang[0])


# ------------------------------------------------------------------------------ baselines


def test_lane_relation_rule_ranks_the_same_lane_leader_first() -> None:
    scene = junction_scene()
    levels = bl.lane_relation_levels(scene)
    by_id = dict(zip(scene.agent_ids[1:], levels.tolist(), strict=True))
    assert by_id == {"leader": 5, "crossing": 4, "beside": 3, "far_ahead": 2, "follower": 1, "unrelated": 0}
    score = bl.score_lane_relation(scene)
    rank = att.rank_scores(score, np.hypot(*bl.agent_xy(scene).T))
    assert scene.agent_ids[1:][rank == 1][0] == "leader"


def test_vehicle_on_a_non_crossing_connection_of_the_junction_is_not_conflicting() -> None:
    scene = make_scene([EGO, ("left_lane_in_junction", 35.0, 3.2, 0.0, 10.0, ":J_1_0")])
    assert bl.lane_relation_levels(scene).tolist() == [0]  # a parallel connection: not a conflict (4)


def test_ttc_of_a_stopped_car_ahead_is_the_gap_over_the_speed() -> None:
    # centre distance 20 m, boxes touch at 5 m: 15 m gap closed at 10 m/s -> 1.5 s
    scene = make_scene([EGO, ("stopped", 20.0, 0.0, 0.0, 0.0, "e_in_0"), ("beside", 20.0, 3.2, 0.0, 0.0, "e_in_1")])
    ttc = bl.time_to_collision(scene, horizon=8.0, dt=0.1)
    assert ttc[0] == pytest.approx(1.5, abs=0.1 + 1e-9)
    assert np.isinf(ttc[1])  # passes 3.2 m to the side, boxes 1.8 m wide
    np.testing.assert_allclose(bl.closest_approach(scene)[1], 3.2, atol=1e-6)
    s = bl.score_ttc(scene)
    assert s[0] > s[1]


def test_closest_approach_of_a_crossing_car_is_reached_mid_horizon() -> None:
    # arrives at (35, 0) at t = 2.5 s when the ego (10 m/s) is at x = 25: the distance is 10 m then
    scene = make_scene([EGO, ("crossing", 35.0, -20.0, math.pi / 2, 8.0, "s_in_0")])
    dp, dv = np.array([35.0, -20.0]), np.array([-10.0, 8.0])
    t = -(dp @ dv) / (dv @ dv)
    np.testing.assert_allclose(bl.closest_approach(scene), np.linalg.norm(dp + dv * t), rtol=1e-5)


def test_model_free_scorers_give_one_finite_score_per_non_ego_agent() -> None:
    for scene in (junction_scene(), make_scene([EGO]), make_scene([EGO, ("one", 8.0, 0.0, 0.0, 5.0, "e_in_0")])):
        for name, fn in bl.MODEL_FREE_SCORERS.items():
            s = fn(scene)
            assert s.shape == (scene.num_agents - 1,), name
            assert np.isfinite(s).all(), name


def test_distance_score_is_minus_the_distance() -> None:
    scene = junction_scene()
    np.testing.assert_allclose(bl.score_distance(scene)[5], -20.0, atol=1e-5)


def test_drop_agents_keeps_the_ego_and_the_map() -> None:
    scene = junction_scene()
    sub = att.drop_agents(scene, [0, 2, 5])
    assert sub.agent_ids.tolist() == ["ego", "beside", "unrelated"]
    assert sub.num_nodes == scene.num_nodes
    sub.validate()
    with pytest.raises(ValueError, match="ego"):
        att.drop_agents(scene, [1, 2])
