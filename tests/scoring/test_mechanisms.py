"""Why a vehicle matters: the relation classes and ego states of hand-built scenes
(attnimp_sumo.scoring.mechanisms), the columns ``attnimp score`` writes, and the report's tables on a joined
frame with answers worked out by hand (analysis.mechanisms)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from analysis import mechanisms as amx
from analysis import stats
from attnimp_sumo.common import schemas
from attnimp_sumo.common.scene import TL_GREEN_MAJOR, TL_RED, TL_YELLOW, Scene
from attnimp_sumo.scenes.segments import dilated_successors
from attnimp_sumo.scoring import baselines as bl
from attnimp_sumo.scoring import mechanisms as mx

H, F = 21, 80

# A junction J at x in [30, 40] of the map: the ego's road e_in (lanes 0 right, 1 left) goes on straight
# (:J_0_0 -> e_out_0) or turns right (:J_3_0 -> r_out_0, heading -y); s_in_0 comes from the south and crosses
# the straight connection (:J_2_0); far_0 is another road 60 m away.
LANES: dict[str, list[tuple[float, float]]] = {
    "e_in_0": [(-60.0, 0.0), (30.0, 0.0)],
    "e_in_1": [(-60.0, 3.2), (30.0, 3.2)],
    ":J_0_0": [(30.0, 0.0), (40.0, 0.0)],
    ":J_1_0": [(30.0, 3.2), (40.0, 3.2)],
    ":J_3_0": [(30.0, 0.0), (32.0, -1.0), (33.0, -3.0), (33.0, -8.0)],
    "e_out_0": [(40.0, 0.0), (100.0, 0.0)],
    "e_out_1": [(40.0, 3.2), (100.0, 3.2)],
    "r_out_0": [(33.0, -8.0), (33.0, -60.0)],
    "s_in_0": [(36.0, -40.0), (36.0, -8.0)],
    ":J_2_0": [(36.0, -8.0), (36.0, 8.0)],
    "s_out_0": [(36.0, 8.0), (36.0, 60.0)],
    "far_0": [(-50.0, 60.0), (50.0, 60.0)],
}
SUCCESSORS = {"e_in_0": [":J_0_0", ":J_3_0"], "e_in_1": [":J_1_0"], ":J_0_0": ["e_out_0"], ":J_1_0": ["e_out_1"],
              ":J_3_0": ["r_out_0"], "s_in_0": [":J_2_0"], ":J_2_0": ["s_out_0"]}
LEFT = {"e_in_0": "e_in_1", "e_out_0": "e_out_1"}


def build(agents: list[tuple[str, float, float, float, float, str]], pose: tuple[float, float, float] = (0, 0, 0),
          seg: float = 2.0, scene_id: str = "mech/s0/t0000000/ego", lanes=None, successors=None) -> Scene:
    """A scene on the map; agents = (id, x, y, yaw [rad], speed [m/s], lane) in map coordinates at t0, the
    ego first at ``pose`` = (x, y, yaw) of the map (the scene frame puts it at the origin heading +x).
    Histories and futures are constant velocity."""
    lanes = LANES if lanes is None else lanes
    successors = SUCCESSORS if successors is None else successors
    px, py, pyaw = pose
    c, s = math.cos(-pyaw), math.sin(-pyaw)

    def local(p: np.ndarray) -> np.ndarray:
        q = np.asarray(p, float) - (px, py)
        return np.stack([c * q[..., 0] - s * q[..., 1], s * q[..., 0] + c * q[..., 1]], -1)

    node_lane, starts, ends, first, last, order = [], [], [], {}, {}, []
    for name, pts in lanes.items():
        first[name] = len(node_lane)
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            a, b = np.array(a), np.array(b)
            n = max(1, round(np.linalg.norm(b - a) / seg))
            for k in range(n):
                if node_lane and node_lane[-1] == name:
                    order.append((len(node_lane) - 1, len(node_lane)))
                node_lane.append(name)
                starts.append(a + (b - a) * k / n)
                ends.append(a + (b - a) * (k + 1) / n)
        last[name] = len(node_lane) - 1
    for u, vs in successors.items():
        order += [(last[u], first[v]) for v in vs]
    starts, ends = local(np.array(starts)), local(np.array(ends))
    ctr = (starts + ends) / 2
    left, right = [], []
    for u, v in LEFT.items():
        for k in range(first[u], last[u] + 1):
            cand = np.arange(first[v], last[v] + 1)
            j = int(cand[np.argmin(np.linalg.norm(ctr[cand] - ctr[k], axis=1))])
            left.append((k, j))
            right.append((j, k))
    nn, a = len(node_lane), len(agents)
    t_hist, t_fut = np.arange(-(H - 1), 1) * 0.1, np.arange(1, F + 1) * 0.1
    p0 = local(np.array([[x, y] for _, x, y, *_ in agents]))
    yaw = np.array([g[3] for g in agents]) - pyaw
    spd = np.array([g[4] for g in agents])
    vel = spd[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    return Scene(
        scene_id=scene_id, scenario="mech", seed=0, t0=0.0, ego_id=agents[0][0], origin=np.array([px, py]),
        heading=float(pyaw), agent_ids=np.array([g[0] for g in agents], dtype=object),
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


def ego(speed: float = 10.0) -> tuple[str, float, float, float, float, str]:
    return ("ego", 0.0, 0.0, 0.0, speed, "e_in_0")


def with_lights(scene: Scene, codes: dict[str, int]) -> Scene:
    """The scene with lane -> signal code at every history step (other lanes: no signal)."""
    tl = np.zeros_like(scene.node_tl_state)
    for lane, code in codes.items():
        tl[scene.node_lane == lane] = code
    return dataclasses.replace(scene, node_tl_state=tl, node_tl_controlled=(tl[:, -1] > 0)).validate()


def with_future(scene: Scene, path: list[tuple[float, float]]) -> Scene:
    """The ego's future moved along the polyline ``path`` (scene frame) at even spacing."""
    pts = np.array(path, float)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.r_[0, np.cumsum(seg)]
    want = np.linspace(0, s[-1], F + 1)[1:]
    fut = np.stack([np.interp(want, s, pts[:, 0]), np.interp(want, s, pts[:, 1])], 1)
    xy = scene.fut_xy.copy()
    xy[0] = fut
    return dataclasses.replace(scene, fut_xy=xy.astype(np.float32)).validate()


RIGHT_TURN = [(0.0, 0.0), (30.0, 0.0), (32.0, -1.0), (33.0, -3.0), (33.0, -8.0), (33.0, -40.0)]
STRAIGHT = [(0.0, 0.0), (100.0, 0.0)]


# ------------------------------------------------------------------------------ relation classes


def every_relation_scene() -> Scene:
    return build([
        ego(),
        ("leader", 20.0, 0.0, 0.0, 8.0, "e_in_0"),
        ("far_ahead", 60.0, 0.0, 0.0, 10.0, "e_out_0"),
        ("crossing", 36.0, -20.0, math.pi / 2, 8.0, "s_in_0"),
        ("beside_ahead", 10.0, 3.2, 0.0, 10.0, "e_in_1"),
        ("beside_behind", -10.0, 3.2, 0.0, 10.0, "e_in_1"),
        ("follower", -15.0, 0.0, 0.0, 10.0, "e_in_0"),
        ("unrelated", 0.0, 60.0, 0.0, 10.0, "far_0"),
    ])


def test_every_relation_class_from_the_rules_levels_with_the_adjacent_lane_behind_added() -> None:
    scene = every_relation_scene()
    got = dict(zip(scene.agent_ids[1:], mx.relation_classes(scene), strict=True))
    assert got == {"leader": mx.LEADER, "far_ahead": mx.QUEUED_AHEAD, "crossing": mx.JUNCTION_FOE,
                   "beside_ahead": mx.ADJACENT, "beside_behind": mx.ADJACENT, "follower": mx.FOLLOWER,
                   "unrelated": mx.OTHER}
    # the rule itself leaves the vehicle behind on the adjacent lane at 0 (the refinement is the module's)
    levels = dict(zip(scene.agent_ids[1:], bl.lane_relation_levels(scene).tolist(), strict=True))
    assert levels["beside_behind"] == 0 and levels["far_ahead"] == 2 and levels["leader"] == 5
    assert set(got.values()) == set(mx.MAP_RELATIONS)
    assert set(mx.RELATIONS) == set(mx.MAP_RELATIONS) | {mx.THROUGH_VEHICLE}


def test_a_scene_with_only_the_ego_has_no_relations_and_a_state() -> None:
    scene = build([ego()])
    assert mx.relation_classes(scene) == []
    assert mx.scene_labels(scene) == ([], mx.FREE)


# ------------------------------------------------------------------------------ ego states


def test_stopped_at_a_red_light_and_the_same_scene_at_green_or_moving() -> None:
    base = build([ego(0.0), ("follower", -15.0, 0.0, 0.0, 0.0, "e_in_0")])
    red = with_lights(base, {"e_in_0": TL_RED, ":J_0_0": TL_RED, ":J_3_0": TL_RED})
    assert mx.ego_signal(red) == TL_RED
    assert mx.ego_state(red) == mx.STOPPED_AT_LIGHT
    assert mx.ego_state(with_lights(base, {"e_in_0": TL_YELLOW, ":J_0_0": TL_YELLOW})) == mx.STOPPED_AT_LIGHT
    green = with_lights(base, {"e_in_0": TL_GREEN_MAJOR, ":J_0_0": TL_GREEN_MAJOR, ":J_3_0": TL_GREEN_MAJOR})
    assert mx.ego_state(green) == mx.FREE
    moving = with_lights(build([ego(10.0)]), {"e_in_0": TL_RED, ":J_0_0": TL_RED, ":J_3_0": TL_RED})
    assert mx.ego_state(moving) == mx.FREE  # approaching a red light is not being stopped at it


def test_the_light_of_the_connection_the_ego_takes_decides() -> None:
    # stopped at t0, then drives straight on (its light turned green): only the straight connection's light counts
    base = with_future(build([ego(0.0)]), STRAIGHT)
    straight_red = with_lights(base, {"e_in_0": TL_GREEN_MAJOR, ":J_0_0": TL_RED, ":J_3_0": TL_GREEN_MAJOR})
    right_red = with_lights(base, {"e_in_0": TL_GREEN_MAJOR, ":J_0_0": TL_GREEN_MAJOR, ":J_3_0": TL_RED})
    assert mx.taken_connection(base, mx.next_connections(base)).lanes == (":J_0_0",)
    assert mx.ego_state(straight_red) == mx.STOPPED_AT_LIGHT
    assert mx.ego_state(right_red) == mx.FREE
    # the ego stays put for the whole horizon: its connection is unknown and a red one holds it
    held = with_lights(build([ego(0.0)]), {"e_in_0": TL_GREEN_MAJOR, ":J_0_0": TL_GREEN_MAJOR, ":J_3_0": TL_RED})
    assert mx.taken_connection(held, mx.next_connections(held)) is None
    assert mx.ego_state(held) == mx.STOPPED_AT_LIGHT


def test_queued_needs_a_slow_ego_and_a_leader_within_the_gap() -> None:
    def state(v: float, leader_x: float) -> str:
        return mx.ego_state(build([ego(v), ("leader", leader_x, 0.0, 0.0, v, "e_in_0")]))

    assert state(1.0, 8.0) == mx.QUEUED  # gap 8 - 5 = 3 m
    assert state(0.0, 5.0 + mx.QUEUE_GAP - 0.5) == mx.QUEUED
    assert state(0.0, 5.0 + mx.QUEUE_GAP + 0.5) == mx.FREE
    assert state(mx.QUEUE_SPEED + 0.5, 8.0) == mx.FREE
    # a red light takes precedence over the queue
    red = with_lights(build([ego(0.0), ("leader", 8.0, 0.0, 0.0, 0.0, "e_in_0")]),
                      {"e_in_0": TL_RED, ":J_0_0": TL_RED, ":J_3_0": TL_RED})
    assert mx.ego_state(red) == mx.STOPPED_AT_LIGHT


def test_turning_by_the_connection_the_ego_takes() -> None:
    conns = {c.lanes: c for c in mx.next_connections(build([ego()]))}
    assert set(conns) == {(":J_0_0",), (":J_3_0",)}
    assert abs(conns[(":J_0_0",)].turn) < 1e-6
    assert conns[(":J_3_0",)].turn == pytest.approx(-math.pi / 2, abs=1e-6)  # a right turn: negative
    assert mx.ego_state(with_future(build([ego()]), RIGHT_TURN)) == mx.TURNING
    assert mx.ego_state(with_future(build([ego()]), STRAIGHT)) == mx.FREE
    # its only connection turns: turning whatever the future says
    only_right = {**SUCCESSORS, "e_in_0": [":J_3_0"]}
    assert mx.ego_state(build([ego()], successors=only_right)) == mx.TURNING
    # the junction beyond the look-ahead and beyond reach at this speed: not turning yet
    far = build([("ego", -60.0 + 1.0, 0.0, 0.0, 5.0, "e_in_0")], pose=(-59.0, 0.0, 0.0), successors=only_right)
    assert mx.next_connections(far) == [] and mx.ego_state(far) == mx.FREE


def test_turning_inside_the_junction_on_a_turning_internal_lane() -> None:
    # the ego on the right-turn connection, heading along it (-63 degrees at its middle piece)
    yaw = math.atan2(-2.0, 1.0)
    scene = build([("ego", 32.5, -2.0, yaw, 6.0, ":J_3_0")], pose=(32.5, -2.0, yaw))
    conns = mx.next_connections(scene)
    assert [c.lanes for c in conns] == [(":J_3_0",)] and conns[0].turn == pytest.approx(-math.pi / 2, abs=1e-6)
    assert mx.ego_state(scene) == mx.TURNING
    straight = build([("ego", 35.0, 0.0, 0.0, 6.0, ":J_0_0")], pose=(35.0, 0.0, 0.0))
    assert mx.ego_state(straight) == mx.FREE


def test_every_state_constant_is_a_documented_label() -> None:
    assert mx.EGO_STATES == (mx.STOPPED_AT_LIGHT, mx.QUEUED, mx.TURNING, mx.FREE)
    for label in (*mx.EGO_STATES, *mx.RELATIONS):
        assert f"``{label}``" in mx.__doc__
    assert amx.RELATIONS == mx.RELATIONS and amx.EGO_STATES == mx.EGO_STATES and amx.UNKNOWN == mx.UNKNOWN


# ------------------------------------------------------------------------------ the scores file


def test_score_cli_writes_relation_and_ego_state_and_old_files_read_as_unknown(tmp_path) -> None:
    from analysis.load import read_scores
    from attnimp_sumo.cli import main
    from attnimp_sumo.model.checkpoints import save_checkpoint
    from tests.model.test_importance import small_model, write_dataset

    red = with_lights(build([ego(0.0), ("leader", 8.0, 0.0, 0.0, 0.0, "e_in_0")], scene_id="mech/s0/t0000010/ego"),
                      {"e_in_0": TL_RED, ":J_0_0": TL_RED, ":J_3_0": TL_RED})
    scenes = [every_relation_scene(), red, build([ego()], scene_id="mech/s0/t0000020/ego"),
              build([ego()], scene_id="mech/s0/t0000030/ego")]  # the last is the train split
    write_dataset(tmp_path / "ds", scenes)
    save_checkpoint(tmp_path / "m.pt", small_model("lanegcn"))
    out = tmp_path / "scores.parquet"
    assert main(["score", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(tmp_path / "ds"), "--out",
                 str(out), "--split", "test", "--quiet"]) == 0
    df = pd.read_parquet(out)
    assert set(schemas.MECHANISM_COLUMNS) <= set(df.columns)
    assert not set(schemas.MECHANISM_COLUMNS) & set(schemas.SCORES_REQUIRED)
    agents = df[df.row_kind == "agent"].set_index(["scene_id", "agent_id"])
    first = every_relation_scene()
    assert {a: agents.loc[(first.scene_id, a), "relation"] for a in first.agent_ids[1:]} == dict(
        zip(first.agent_ids[1:], mx.relation_classes(first), strict=True))
    assert agents.loc[(red.scene_id, "leader"), "relation"] == mx.LEADER
    ra = df[df.row_kind == "remove_all"].set_index("scene_id")
    assert (ra["relation"] == "").all()
    states = df.groupby("scene_id")["ego_state"].agg(set).to_dict()
    assert states == {first.scene_id: {mx.FREE}, red.scene_id: {mx.STOPPED_AT_LIGHT},
                      "mech/s0/t0000020/ego": {mx.FREE}}
    # a scores file written before the columns: the report reads them as "unknown"
    old = tmp_path / "old.parquet"
    df.drop(columns=list(schemas.MECHANISM_COLUMNS)).to_parquet(old)
    back = read_scores([old], set(df["scene_id"]), "test")
    assert (back["relation"] == mx.UNKNOWN).all() and (back["ego_state"] == mx.UNKNOWN).all()
    filled = amx.labels_from_dataset(back[back.row_kind == "agent"], tmp_path / "ds")
    np.testing.assert_array_equal(filled["relation"].to_numpy(), df.loc[df.row_kind == "agent", "relation"].to_numpy())


# ------------------------------------------------------------------------------ the report's tables

FLOOR = 0.01
# (scene, ego state, agent, relation, sim traj delta [m], lanegcn attention score, distance score)
ROWS = [
    ("S1", "queued", "a", "leader", 2.0, 3.0, 3.0),
    ("S1", "queued", "b", "queued_ahead", 1.0, 2.0, 2.0),
    ("S1", "queued", "c", "follower", 0.0, 1.0, 1.0),
    ("S2", "free", "d", "leader", 0.5, 2.0, 1.0),
    ("S2", "free", "e", "junction_foe", 3.0, 1.0, 3.0),
    ("S2", "free", "f", "other", 0.005, 0.0, 2.0),
    ("S3", "stopped_at_light", "g", "leader", 0.0, 1.0, 2.0),
    ("S3", "stopped_at_light", "h", "other", 0.0, 2.0, 1.0),
    ("S4", "free", "i", "adjacent", 1.5, 1.0, 1.0),
    ("S4", "free", "j", "leader", 0.5, 2.0, 2.0),
]


def joined() -> pd.DataFrame:
    """Two A2A kinds over the same deletions: lanegcn's attention as in ROWS, transformer's the truth itself."""
    df = pd.DataFrame(ROWS, columns=["scene_id", "ego_state", "agent_id", "relation", "sim_traj_delta",
                                     "score_attention_last", "score_distance"])
    lg = df.assign(a2a_kind="lanegcn")
    tf = df.assign(a2a_kind="transformer", score_attention_last=df["sim_traj_delta"])
    return pd.concat([lg, tf], ignore_index=True)


def test_mechanism_tables_match_the_hand_computed_shares_and_precision() -> None:
    m = amx.mechanism_tables(joined(), ["score_attention_last", "score_distance"], FLOOR, 200, stats.Resampler(0))

    def cls(r: str = amx.ALL, s: str = amx.ALL) -> dict:
        return m.get(r, s)

    total = cls()
    assert total["deletions"] == 10 and total["scenes"] == 4  # once per deletion, not per A2A kind
    assert total["share above floor"].value == pytest.approx(0.6)  # a b d e i j
    assert total["judged scenes with the largest effect here"] == 3  # S3 has no effect above the floor
    mass = 2.0 + 1.0 + 0.5 + 3.0 + 1.5 + 0.5
    lead = cls("leader")
    assert lead["deletions"] == 4 and lead["share above floor"].value == pytest.approx(0.75)
    assert lead["median effect above floor [m]"].value == pytest.approx(0.5)
    assert lead["p90 effect above floor [m]"].value == pytest.approx(2.0)
    assert lead["share of effect mass"].value == pytest.approx(3.0 / mass)
    assert cls("junction_foe")["share of effect mass"].value == pytest.approx(3.0 / mass)
    assert cls("adjacent")["share of effect mass"].value == pytest.approx(1.5 / mass)
    assert cls("follower")["share above floor"].value == 0.0
    assert not cls("follower")["median effect above floor [m]"].ok
    assert cls("other")["share of effect mass"].value == 0.0  # f is below the floor
    assert cls(s="free")["share above floor"].value == pytest.approx(0.8)
    assert cls(s="free")["share of effect mass"].value == pytest.approx(5.5 / mass)
    assert cls(s="queued")["share of effect mass"].value == pytest.approx(3.0 / mass)
    assert cls("leader", "queued")["share of effect mass"].value == pytest.approx(2.0 / mass)
    assert [cls(r)["judged scenes with the largest effect here"] for r in ("leader", "junction_foe", "adjacent")] == [1, 1, 1]
    assert m.relations == ["leader", "queued_ahead", "junction_foe", "adjacent", "follower", "other"]
    assert m.states == ["stopped_at_light", "queued", "free"]
    s = total["share above floor"]
    assert s.lo is not None and s.lo <= s.value <= s.hi and s.n == 4

    def sc(scorer: str, r: str = amx.ALL, s: str = amx.ALL) -> dict:
        return m.get(r, s, scorer)

    lg = "attention_last · lanegcn"
    assert {r["scorer"]: r["A2A"] for r in m.scorers} == {lg: "lanegcn", "attention_last · transformer": "transformer",
                                                          "distance": "any"}
    assert sc(lg)["precision@1"].value == pytest.approx(1 / 3)  # right in S1, wrong in S2 and S4
    assert sc(lg, "leader")["precision@1"].value == 1.0
    assert sc(lg, "junction_foe")["precision@1"].value == 0.0
    assert sc(lg, "adjacent")["precision@1"].value == 0.0
    assert sc(lg, s="queued")["precision@1"].value == 1.0 and sc(lg, s="free")["precision@1"].value == 0.0
    assert not sc(lg, s="stopped_at_light")["precision@1"].ok  # no judged scene there
    assert sc(lg, "leader")["recall@1"].value == 1.0  # a, d, j are each ranked first
    assert sc(lg, "junction_foe")["recall@1"].value == 0.0 and sc(lg, "junction_foe")["recall@3"].value == 1.0
    assert sc(lg)["recall@1"].value == pytest.approx(0.5) and sc(lg)["recall@3"].value == 1.0
    assert sc("attention_last · transformer")["precision@1"].value == 1.0
    assert sc("distance", "junction_foe")["precision@1"].value == 1.0 and sc("distance")["precision@1"].value == pytest.approx(2 / 3)


def test_the_largest_effect_tied_across_classes_counts_for_each_and_unknown_labels_are_a_class() -> None:
    df = joined()
    df = df[df["a2a_kind"] == "lanegcn"].copy()
    df.loc[df["agent_id"] == "j", "sim_traj_delta"] = 1.5  # S4: adjacent i and leader j tie at the top
    df.loc[df["scene_id"] == "S3", ["relation", "ego_state"]] = "unknown"
    m = amx.mechanism_tables(df, ["score_attention_last"], FLOOR, 0, None)
    assert m.get("leader")["judged scenes with the largest effect here"] == 2  # S1 and S4
    assert m.get("adjacent")["judged scenes with the largest effect here"] == 1
    assert m.get("leader", amx.ALL, "attention_last")["precision@1"].value == 1.0  # j is first in S4 and tied best
    assert "unknown" in m.relations and "unknown" in m.states
    assert m.get("unknown")["deletions"] == 2
    tables = amx.mechanism_report_tables(m)
    assert [t.name for t in tables] == ["mechanism_classes", "mechanism_scorers"] and "unknown" in tables[0].note
    assert amx.mechanism_figure(m)[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------ through another vehicle


def test_through_vehicle_needs_the_leader_to_change_strictly_before_the_ego() -> None:
    # (map class, deleted, ego's leader, ego diverge step, leader diverge step) -> class
    cases = [
        (mx.JUNCTION_FOE, "f", "L", 12, 5, mx.THROUGH_VEHICLE),  # the leader yields to f first, then the ego
        (mx.ADJACENT, "a", "L", 9, 3, mx.THROUGH_VEHICLE),  # a cuts in ahead of the leader
        (mx.OTHER, "o", "L", 20, 19, mx.THROUGH_VEHICLE),
        (mx.JUNCTION_FOE, "f", "L", 5, 5, mx.JUNCTION_FOE),  # both at once: not through the leader
        (mx.JUNCTION_FOE, "f", "L", 4, 9, mx.JUNCTION_FOE),  # the ego first
        (mx.ADJACENT, "a", "L", 0, 3, mx.ADJACENT),  # the ego never changes
        (mx.ADJACENT, "a", "L", 7, 0, mx.ADJACENT),  # the leader never changes
        (mx.FOLLOWER, "L", "L", 3, 1, mx.FOLLOWER),  # the deleted vehicle is SUMO's leader itself
        (mx.LEADER, "x", "L", 3, 1, mx.LEADER),  # the rule's leader stays the leader
        (mx.QUEUED_AHEAD, "q", "L", 30, 10, mx.QUEUED_AHEAD),  # queued ahead is its own chain class
        (mx.OTHER, "o", "", 7, 2, mx.OTHER),  # no leader at t0
        (mx.OTHER, "o", "L", math.nan, math.nan, mx.OTHER),  # an older counterfactuals file
    ]
    rel, agent, leader, ego, lead, want = (list(c) for c in zip(*cases, strict=True))
    assert mx.chain_relations(rel, agent, leader, ego, lead).tolist() == want


def test_the_report_classes_a_chain_through_the_leader_and_keeps_the_map_class_beside() -> None:
    df = joined()
    df = df[df["a2a_kind"] == "lanegcn"].copy()
    # S2's junction foe e changed the leader d at step 4 and the ego at step 9; the others never changed first
    df["leader_id"] = df["scene_id"].map({"S1": "a", "S2": "d", "S3": "g", "S4": "j"})
    df["ego_diverge_step"] = np.where(df["sim_traj_delta"] > 0, 9, 0)
    df["leader_diverge_step"] = np.where(df["agent_id"] == "e", 4, np.where(df["agent_id"] == "i", 12, 0))
    m = amx.mechanism_tables(df, ["score_attention_last", "score_distance"], FLOOR, 0, None)
    assert m.relations == ["leader", "queued_ahead", "through_vehicle", "adjacent", "follower", "other"]
    assert m.get("through_vehicle")["deletions"] == 1 and m.get("junction_foe") is None
    assert m.get("through_vehicle")["judged scenes with the largest effect here"] == 1  # S2
    assert m.get("through_vehicle", amx.ALL, "distance")["precision@1"].value == 1.0  # distance puts e first in S2
    assert m.get("through_vehicle", amx.ALL, "attention_last")["precision@1"].value == 0.0
    assert m.get("adjacent")["deletions"] == 1  # i: the leader changed after the ego (step 12 > 9)
    assert amx.with_chains(df).set_index("agent_id").loc["e", "relation_map"] == "junction_foe"
    old = amx.mechanism_tables(df.drop(columns=["leader_diverge_step"]), ["score_distance"], FLOOR, 0, None)
    assert "through_vehicle" not in old.relations and old.get("junction_foe")["deletions"] == 1
