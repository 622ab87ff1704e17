"""The map-matched lane-relation rule (attnimp_sumo.scoring.baselines: infer_agent_lanes,
score_lane_relation_mapped): lanes inferred from the history agree with SUMO's on hand-built scenes and on
real ones, and the rule never reads SUMO's lane of an agent.

The hand-built scenes go through the project's own scene builder (``scenes.build.build_scene``) from a lanes
table and SUMO-like tracks: a vehicle's front bumper runs along its route's centreline, its centre is half a
length behind it and its yaw points from the back bumper to the front one (how SUMO places a vehicle), and
its lane is the front bumper's lane.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.common.schemas import LANE_COLUMNS, VEHICLE_COLUMNS
from attnimp_sumo.scenes import build as sc
from attnimp_sumo.scenes import shards as sh
from attnimp_sumo.scoring import attention as att
from attnimp_sumo.scoring import baselines as bl

REPO = Path(__file__).resolve().parents[2]
DT = 0.1
T_ALL = np.round(np.arange(0, 151) * DT, 10)  # 0 .. 15 s
T0 = 5.0
W = 3.2  # lane width [m]
HALF = 6.0  # the junction J is the box [-6, 6]^2; lane centres at +-W / 2


def _arc(centre: tuple[float, float], radius: float, a0: float, a1: float, n: int = 12) -> np.ndarray:
    a = np.linspace(math.radians(a0), math.radians(a1), n)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)])


def _line(*pts: tuple[float, float]) -> np.ndarray:
    return np.array(pts, dtype=np.float64)


r_right = HALF - W / 2  # 4.4 m: the right turn is 6.9 m long, one 6 m node (a chord 1.3 m off the curve)
r_left = HALF + W / 2  # 7.6 m: the left turn ends north of the box, at y = W / 2 + r_left
NORTH_Y = W / 2 + r_left
#: A four-way junction J (right-hand traffic). West approach w_in (2 lanes, heading +x) with a straight
#: connection from each lane, a right turn from lane 0 and a left turn from lane 1; a south approach s_in
#: crossing J northwards; exits east (2 lanes), south and north; an unrelated road far_0.
SHAPES: dict[str, np.ndarray] = {
    "w_in_0": _line((-150, -W / 2), (-HALF, -W / 2)),
    "w_in_1": _line((-150, W / 2), (-HALF, W / 2)),
    ":J_0_0": _line((-HALF, -W / 2), (HALF, -W / 2)),
    ":J_1_0": _line((-HALF, W / 2), (HALF, W / 2)),
    ":J_2_0": _arc((-HALF, -HALF), r_right, 90, 0),  # right turn w_in_0 -> s_out_0
    ":J_3_0": _arc((-HALF, NORTH_Y), r_left, -90, 0),  # left turn w_in_1 -> n_out_0
    ":J_4_0": _line((W / 2, -HALF), (W / 2, NORTH_Y)),  # south -> north, crosses :J_0_0 and :J_1_0
    "e_out_0": _line((HALF, -W / 2), (150, -W / 2)),
    "e_out_1": _line((HALF, W / 2), (150, W / 2)),
    "s_out_0": _line((-W / 2, -HALF), (-W / 2, -150)),
    "s_in_0": _line((W / 2, -150), (W / 2, -HALF)),
    "n_out_0": _line((W / 2, NORTH_Y), (W / 2, 150)),
    "far_0": _line((-80, 60), (80, 60)),
}
SUCCESSORS = {"w_in_0": (":J_0_0", ":J_2_0"), "w_in_1": (":J_1_0", ":J_3_0"), ":J_0_0": ("e_out_0",),
              ":J_1_0": ("e_out_1",), ":J_2_0": ("s_out_0",), ":J_3_0": ("n_out_0",), "s_in_0": (":J_4_0",),
              ":J_4_0": ("n_out_0",)}
LEFT = {"w_in_0": "w_in_1", "e_out_0": "e_out_1"}


def lanes_table() -> pd.DataFrame:
    pred: dict[str, list[str]] = collections.defaultdict(list)
    for u, vs in SUCCESSORS.items():
        for v in vs:
            pred[v].append(u)
    right = {v: u for u, v in LEFT.items()}
    rows = []
    for lane, pts in SHAPES.items():
        edge, index = lane.rsplit("_", 1)
        rows.append(dict(lane_id=lane, edge_id=edge, index=int(index), shape_x=list(pts[:, 0]),
                         shape_y=list(pts[:, 1]), width=W, speed_limit=13.89,
                         length=float(np.hypot(*np.diff(pts, axis=0).T).sum()), is_internal=lane.startswith(":"),
                         tl_controlled=False, allows_vehicles=True, successors=list(SUCCESSORS.get(lane, ())),
                         predecessors=pred[lane], left=LEFT.get(lane, ""), right=right.get(lane, "")))
    return pd.DataFrame(rows, columns=list(LANE_COLUMNS))


@dataclasses.dataclass(frozen=True)
class Route:
    """Lanes driven in order, as one polyline with the arc length at which each lane starts."""

    lanes: tuple[str, ...]

    @property
    def pts(self) -> np.ndarray:
        parts = [SHAPES[ln] if i == 0 else SHAPES[ln][1:] for i, ln in enumerate(self.lanes)]
        return np.concatenate(parts)

    @property
    def cum(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(self.pts, axis=0).T))])

    def lane_start(self, lane: str) -> float:
        return float(sum(np.hypot(*np.diff(SHAPES[ln], axis=0).T).sum() for ln in self.lanes[:self.lanes.index(lane)]))

    def at(self, s: np.ndarray) -> np.ndarray:
        cum, pts = self.cum, self.pts
        return np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])])

    def lane_at(self, s: np.ndarray) -> np.ndarray:
        starts = np.array([self.lane_start(ln) for ln in self.lanes])
        return np.array(self.lanes, dtype=object)[np.clip(np.searchsorted(starts, s, side="right") - 1, 0, None)]


def drive(vid: str, route: Route, front_t0: float, speed: float, *, length: float = 5.0,
          change: tuple[float, Route] | None = None, lane_id: str | None = None) -> pd.DataFrame:
    """SUMO-like rows of one vehicle: its front bumper at arc length ``front_t0`` [m] of ``route`` at t0,
    moving at ``speed`` [m/s]; ``change`` = (t, other route at the same arc lengths): an instantaneous
    lane change at t [s]; ``lane_id`` overrides the lane written (to give an off-map vehicle a lane)."""
    s = front_t0 + speed * (T_ALL - T0)
    keep = (s - length >= 0) & (s <= route.cum[-1])
    t, s = T_ALL[keep], s[keep]
    front, back, lane = route.at(s), route.at(s - length), route.lane_at(s)
    if change is not None:
        later = t >= change[0] - 1e-9
        front[later], back[later], lane[later] = change[1].at(s[later]), change[1].at(s[later] - length), change[1].lane_at(s[later])
    centre = (front + back) / 2
    yaw = np.arctan2(*(front - back).T[::-1])
    return pd.DataFrame(dict(
        t=t, vehicle_id=vid, x=centre[:, 0], y=centre[:, 1], yaw=yaw, speed=np.float32(speed),
        accel=np.float32(0.0), length=np.float32(length), width=np.float32(1.8), vclass="passenger",
        lane_id=lane if lane_id is None else lane_id, lane_pos=s.astype(np.float32), signals=np.int32(0),
        valid=np.ones(t.size, bool)), columns=list(VEHICLE_COLUMNS))


def parked(vid: str, centre: tuple[float, float], yaw: float, lane_id: str) -> pd.DataFrame:
    """A standing vehicle at ``centre`` [m] with ``yaw`` [rad] whose recorded lane is ``lane_id``."""
    n = T_ALL.size
    return pd.DataFrame(dict(
        t=T_ALL, vehicle_id=vid, x=np.full(n, centre[0]), y=np.full(n, centre[1]), yaw=np.full(n, yaw),
        speed=np.float32(0.0), accel=np.float32(0.0), length=np.float32(5.0), width=np.float32(1.8),
        vclass="passenger", lane_id=lane_id, lane_pos=np.float32(0.0), signals=np.int32(0),
        valid=np.ones(n, bool)), columns=list(VEHICLE_COLUMNS))


STRAIGHT_0 = Route(("w_in_0", ":J_0_0", "e_out_0"))
STRAIGHT_1 = Route(("w_in_1", ":J_1_0", "e_out_1"))
RIGHT = Route(("w_in_0", ":J_2_0", "s_out_0"))
LEFT_TURN = Route(("w_in_1", ":J_3_0", "n_out_0"))
NORTH = Route(("s_in_0", ":J_4_0", "n_out_0"))
IN_LEN = 150.0 - HALF  # length of every approach lane [m]


def ego(front_x: float = -40.0) -> pd.DataFrame:
    """The ego on w_in_0 at 10 m/s, its front bumper at x = ``front_x`` at t0."""
    return drive("ego", STRAIGHT_0, 150.0 + front_x, 10.0)


def scene_of(*vehicles: pd.DataFrame) -> Scene:
    return sc.build_scene(pd.concat(vehicles, ignore_index=True), lanes_table(), "ego", T0, scenario="synthetic",
                          seed=1, horizon=HorizonConfig(), scene_cfg=SceneConfig(), step_length=DT)


def by_id(scene: Scene, values: np.ndarray) -> dict[str, str]:
    return {str(k): str(v) for k, v in zip(scene.agent_ids, values, strict=True)}


# ------------------------------------------------------------------------------ hand-built scenes


def test_straight_road_with_two_lanes_matches_every_vehicle_to_its_own_lane() -> None:
    scene = scene_of(ego(), drive("leader", STRAIGHT_0, 150.0 - 20.0, 8.0), drive("beside", STRAIGHT_1, 150.0 - 35.0, 10.0),
                     drive("follower", STRAIGHT_0, 150.0 - 60.0, 10.0), drive("truck", STRAIGHT_1, 150.0 - 70.0, 9.0, length=12.0))
    inferred = bl.infer_agent_lanes(scene)
    assert by_id(scene, inferred) == {"ego": "w_in_0", "leader": "w_in_0", "beside": "w_in_1", "follower": "w_in_0",
                                      "truck": "w_in_1"}
    assert by_id(scene, inferred) == by_id(scene, scene.agent_lane)
    np.testing.assert_array_equal(bl.score_lane_relation_mapped(scene), bl.score_lane_relation(scene))
    levels = dict(zip(scene.agent_ids[1:], bl.lane_relation_levels(scene, agent_lane=inferred).tolist(), strict=True))
    assert levels == {"leader": 5, "beside": 3, "follower": 1, "truck": 0}
    # every valid step is matched, and to a node of the vehicle's lane
    nodes = bl.map_match_nodes(scene)
    assert (nodes[scene.hist_valid] >= 0).all()
    for k, lane in enumerate(scene.agent_lane):
        assert set(scene.node_lane[nodes[k][scene.hist_valid[k]]]) == {lane}


def test_an_instantaneous_lane_change_is_followed_along_the_history() -> None:
    scene = scene_of(ego(), drive("changer", STRAIGHT_1, 150.0 - 30.0, 10.0, change=(T0 - 0.8, STRAIGHT_0)))
    k = 1
    assert scene.agent_lane[k] == "w_in_0"
    nodes = bl.map_match_nodes(scene)[k]
    lanes = scene.node_lane[nodes]
    assert set(lanes[:10]) == {"w_in_1"} and set(lanes[-8:]) == {"w_in_0"}  # the change is 0.8 s before t0
    assert bl.infer_agent_lanes(scene)[k] == "w_in_0"
    assert bl.lane_relation_levels(scene, agent_lane=bl.infer_agent_lanes(scene)).tolist() == [5]


def test_a_step_nearer_the_neighbour_lane_does_not_flip_the_lane_of_a_history_on_its_own() -> None:
    scene = scene_of(ego(), drive("drifter", STRAIGHT_0, IN_LEN - 20.0, 8.0))
    xy = scene.hist_xy.copy()
    xy[1, -1, 1] += 1.7  # at t0 only, 0.1 m past the lane boundary towards w_in_1 (a swerve, or noise)
    drifted = dataclasses.replace(scene, hist_xy=xy)
    assert bl.infer_agent_lanes(drifted)[1] == "w_in_0"  # one step does not outweigh the lane-change cost
    xy[1, -6:, 1] += 1.5  # half a second on w_in_1 (3.2 m over): a lane change
    changed = dataclasses.replace(scene, hist_xy=xy)
    assert bl.infer_agent_lanes(changed)[1] == "w_in_1"


def test_a_long_vehicle_leaving_the_disc_is_matched_to_the_lane_cut_at_the_border() -> None:
    # the ego's centre at x = -34.2: the disc ends 0.2 m before a node boundary of e_out_0 (x = 66), so the
    # kept lane ends there; the truck's centre is 99.5 m away, its front bumper 5.5 m beyond the lane's end
    scene = scene_of(ego(-31.7), drive("truck", STRAIGHT_0, 150.0 + 71.3, 10.0, length=12.0))
    k = 1
    assert scene.agent_lane[k] == "e_out_0" and np.hypot(*scene.hist_xy[k, -1]) == pytest.approx(99.5, abs=0.05)
    on = scene.node_lane == "e_out_0"
    assert (scene.node_ctr[on, 0] + scene.node_vec[on, 0] / 2).max() == pytest.approx(100.0, abs=0.25)
    assert bl.infer_agent_lanes(scene)[k] == "e_out_0"


def test_the_lane_transition_costs_follow_the_graph() -> None:
    scene = scene_of(ego())
    names, code = np.unique(np.asarray(scene.node_lane, dtype=str), return_inverse=True)
    p = bl.MapMatchParams()
    cost = bl._lane_transition_costs(scene, code, len(names), p)
    ix = {str(n): i for i, n in enumerate(names)}

    def c(a: str, b: str) -> float:
        return float(cost[ix[a], ix[b]])

    assert c("w_in_0", "w_in_0") == 0 and c("w_in_0", ":J_2_0") == 0 and c("w_in_0", "s_out_0") == 0
    assert c(":J_2_0", "w_in_0") == p.cost_back
    assert c("w_in_0", "w_in_1") == p.cost_side and c("w_in_0", ":J_1_0") == p.cost_side
    assert c("w_in_0", ":J_4_0") == p.cost_jump and c("s_in_0", ":J_3_0") == p.cost_jump


def test_vehicles_inside_the_junction_are_matched_to_the_connection_they_turn_on() -> None:
    right_mid = IN_LEN + 0.6 * (RIGHT.lane_start("s_out_0") - IN_LEN)
    left_mid = IN_LEN + 0.5 * (LEFT_TURN.lane_start("n_out_0") - IN_LEN)
    scene = scene_of(
        ego(-30.0),
        drive("right_turner", RIGHT, right_mid, 5.0),  # 60 % along the one-chord right turn
        drive("left_turner", LEFT_TURN, left_mid, 6.0),  # half way round the left turn
        drive("straight_on", STRAIGHT_0, IN_LEN + 4.0, 9.0),  # 4 m into the straight connection (it overlaps
        # the right turn where both start: its heading has not changed, so it goes straight)
        drive("crossing", NORTH, IN_LEN - 10.0, 8.0),  # approaching J from the south
        drive("turned", RIGHT, RIGHT.lane_start("s_out_0") + 1.0, 5.0),  # just out of the turn, still yawing
    )
    inferred = by_id(scene, bl.infer_agent_lanes(scene))
    assert inferred == {"ego": "w_in_0", "right_turner": ":J_2_0", "left_turner": ":J_3_0", "straight_on": ":J_0_0",
                        "crossing": "s_in_0", "turned": "s_out_0"}
    assert inferred == by_id(scene, scene.agent_lane)
    np.testing.assert_array_equal(bl.score_lane_relation_mapped(scene), bl.score_lane_relation(scene))
    # the right-turner's history runs from its approach lane into the turn, never onto another connection
    k = int(np.flatnonzero(scene.agent_ids == "right_turner")[0])
    lanes = scene.node_lane[bl.map_match_nodes(scene)[k]]
    assert lanes[0] == "w_in_0" and lanes[-1] == ":J_2_0" and set(lanes) == {"w_in_0", ":J_2_0"}
    # in a turn the body's yaw (back bumper -> front bumper) lags the lane's direction at the front bumper;
    # it is the lane's direction half a length further back (what the matcher compares it with)
    curves = bl._LaneCurves.of(scene, bl.MapMatchParams().pieces)
    for name in ("right_turner", "left_turner"):
        k = int(np.flatnonzero(scene.agent_ids == name)[0])
        node = int(bl.map_match_nodes(scene)[k, -1])
        yaw = float(scene.hist_yaw[k, -1])
        head = np.array([math.cos(yaw), math.sin(yaw)])
        half = float(scene.agent_size[k, 0]) / 2
        front = scene.hist_xy[k, -1] + head * half
        m = np.flatnonzero(curves.node == node)
        v = curves.end[m] - curves.start[m]
        tau = np.clip(((front - curves.start[m]) * v).sum(1) / (v * v).sum(1), 0, 1)
        j = int(np.hypot(*(curves.start[m] + v * tau[:, None] - front).T).argmin())
        at = np.array([curves.s0[m[j]] + tau[j] * (curves.s1[m[j]] - curves.s0[m[j]])])
        body = curves.heading_error(np.array([node]), at, half, head[None])[0]
        at_front = curves.heading_error(np.array([node]), at, 0.0, head[None])[0]
        assert math.degrees(body) < 8.0 and math.degrees(at_front) > 15.0, (name, body, at_front)


def test_where_two_lanes_cross_position_alone_is_ambiguous_and_the_heading_decides() -> None:
    cross_east = IN_LEN + HALF + W / 2  # arc length of the crossing point (W/2, -W/2) on :J_0_0
    cross_north = IN_LEN + HALF - W / 2  # ... and on :J_4_0
    scene = scene_of(ego(-40.0), drive("east_goer", STRAIGHT_0, cross_east, 7.0),
                     drive("north_goer", NORTH, cross_north, 7.0))
    front = scene.hist_xy[:, -1] + scene.agent_size[:, :1] / 2 * np.stack(
        [np.cos(scene.hist_yaw[:, -1]), np.sin(scene.hist_yaw[:, -1])], axis=1)
    np.testing.assert_allclose(front[1], front[2], atol=1e-3)  # both front bumpers on the same point
    for lane in (":J_0_0", ":J_4_0"):  # which lies on both connections
        on = scene.node_lane == lane
        u = scene.node_vec[on] / np.linalg.norm(scene.node_vec[on], axis=1, keepdims=True)
        r = front[1] - (scene.node_ctr[on] - scene.node_vec[on] / 2)
        d = np.abs(u[:, 0] * r[:, 1] - u[:, 1] * r[:, 0])
        assert d.min() < 0.05, lane
    want = {"ego": "w_in_0", "east_goer": ":J_0_0", "north_goer": ":J_4_0"}
    assert by_id(scene, bl.infer_agent_lanes(scene)) == want
    # with only the t0 step (no history to say where they came from), the heading alone decides
    valid = scene.hist_valid.copy()
    valid[1:, :-1] = False
    only_now = dataclasses.replace(scene, hist_valid=valid, hist_xy=np.where(valid[..., None], scene.hist_xy, 0.0),
                                   hist_yaw=np.where(valid, scene.hist_yaw, 0.0))
    assert by_id(only_now, bl.infer_agent_lanes(only_now)) == want
    # and a heading turned by 90 degrees swaps the lanes
    yaw = only_now.hist_yaw.copy()
    yaw[1:, -1] = yaw[[2, 1], -1]
    xy = only_now.hist_xy.copy()  # keep both front bumpers on the crossing point
    head = np.stack([np.cos(yaw[1:, -1]), np.sin(yaw[1:, -1])], axis=1)
    xy[1:, -1] = front[1] - head * scene.agent_size[1:, :1] / 2
    swapped = dataclasses.replace(only_now, hist_yaw=yaw, hist_xy=xy)
    assert by_id(swapped, bl.infer_agent_lanes(swapped))["east_goer"] == ":J_4_0"


def test_a_vehicle_off_the_map_or_against_every_lane_has_no_lane_and_level_zero() -> None:
    scene = scene_of(ego(-40.0), drive("leader", STRAIGHT_0, IN_LEN - 20.0, 8.0),
                     parked("in_a_field", (-60.0, 25.0), 0.0, "w_in_0"),  # SUMO says w_in_0 (e.g. a parking area)
                     parked("wrong_way", (-20.0, -W / 2), math.pi, "w_in_0"))  # on w_in_0, facing against it
    inferred = by_id(scene, bl.infer_agent_lanes(scene))
    assert inferred == {"ego": "w_in_0", "leader": "w_in_0", "in_a_field": "", "wrong_way": ""}
    mapped = dict(zip(scene.agent_ids[1:], bl.lane_relation_levels(scene, agent_lane=bl.infer_agent_lanes(scene)).tolist(),
                      strict=True))
    sumo = dict(zip(scene.agent_ids[1:], bl.lane_relation_levels(scene).tolist(), strict=True))
    assert mapped == {"leader": 5, "in_a_field": 0, "wrong_way": 0}
    assert sumo["leader"] == 5 and sumo["in_a_field"] == 1  # SUMO's lane id puts it behind the ego
    score = bl.score_lane_relation_mapped(scene)
    assert score.shape == (3,) and np.isfinite(score).all()
    np.testing.assert_allclose(score[1:] - np.floor(score[1:]), 1.0 / (1.0 + np.hypot(*bl.agent_xy(scene)[1:].T)))


def test_the_mapped_rule_never_reads_sumos_lane_of_an_agent() -> None:
    scene = scene_of(ego(-30.0), drive("right_turner", RIGHT, IN_LEN + 3.0, 5.0), drive("beside", STRAIGHT_1, IN_LEN - 25.0, 9.0),
                     drive("crossing", NORTH, IN_LEN - 10.0, 8.0))
    assert (scene.hist_node >= 0).any()
    blind = dataclasses.replace(scene, agent_lane=np.array(["w_in_1", "far_0", "", "e_out_1"], dtype=object),
                                hist_node=np.full_like(scene.hist_node, -1))
    np.testing.assert_array_equal(bl.infer_agent_lanes(blind), bl.infer_agent_lanes(scene))
    np.testing.assert_array_equal(bl.map_match_nodes(blind), bl.map_match_nodes(scene))
    np.testing.assert_array_equal(bl.score_lane_relation_mapped(blind), bl.score_lane_relation_mapped(scene))
    assert not np.array_equal(bl.score_lane_relation(blind), bl.score_lane_relation(scene))  # the SUMO rule does


def test_the_junction_scene_of_the_rule_tests_gets_the_same_levels_from_inferred_lanes() -> None:
    # test_importance skips without torch, and so does this test then
    from tests.scoring.test_scores import EGO, junction_scene, make_scene

    scene = junction_scene()
    assert by_id(scene, bl.infer_agent_lanes(scene)) == by_id(scene, scene.agent_lane)
    np.testing.assert_array_equal(bl.score_lane_relation_mapped(scene), bl.score_lane_relation(scene))
    for s in (make_scene([EGO]), make_scene([EGO, ("one", 8.0, 0.0, 0.0, 5.0, "e_in_0")])):
        assert bl.score_lane_relation_mapped(s).shape == (s.num_agents - 1,)


def test_the_mapped_rule_is_a_registered_rule_scorer() -> None:
    from analysis.headline import rule_scorers

    assert bl.MODEL_FREE_SCORERS["lane_relation_mapped"] is bl.score_lane_relation_mapped
    assert "lane_relation_mapped" in rule_scorers() and "lane_relation" in rule_scorers()
    pytest.importorskip("torch", reason="torch is not installed (a dependency of attnimp-sumo)")
    from attnimp_sumo.model import importance as imp

    table = imp.scorers("lanegcn")
    names = list(table)
    assert names.index("lane_relation_mapped") == names.index("lane_relation") + 1
    scene = scene_of(ego(), drive("leader", STRAIGHT_0, IN_LEN - 20.0, 8.0))
    np.testing.assert_array_equal(table["lane_relation_mapped"](scene, None), bl.score_lane_relation_mapped(scene))


# ------------------------------------------------------------------------------ real scenes


def measure(scenes: list[Scene]) -> dict[str, float | int]:
    """Agreement of the map-matched rule with SUMO's: the share of agents whose inferred lane at t0 is SUMO's
    (all, on normal lanes, on junction-internal lanes by SUMO's lane), and the share of scenes with a
    non-ego agent whose top agent (rank 1, ties by distance) is the same under both rules."""
    same = collections.Counter()
    total = collections.Counter()
    top_same = top_n = 0
    for s in scenes:
        inferred = bl.infer_agent_lanes(s)
        for lane, guess in zip(s.agent_lane, inferred, strict=True):
            kind = "junction" if str(lane).startswith(":") else "normal"
            total[kind] += 1
            same[kind] += int(str(lane) == guess)
        if s.num_agents > 1:
            dist = np.hypot(*bl.agent_xy(s).T)
            sumo = att.rank_scores(bl.score_lane_relation(s), dist)
            mapped = att.rank_scores(bl._lane_relation_score(s, 60.0, inferred), dist)
            top_n += 1
            top_same += int(np.argmin(sumo) == np.argmin(mapped))
    n = total["normal"] + total["junction"]
    return {"agents": n, "lane_agreement": (same["normal"] + same["junction"]) / max(n, 1),
            "normal_agents": total["normal"], "normal_agreement": same["normal"] / max(total["normal"], 1),
            "junction_agents": total["junction"], "junction_agreement": same["junction"] / max(total["junction"], 1),
            "scenes": top_n, "top1_agreement": top_same / max(top_n, 1)}


def held_out_dataset() -> Path | None:
    for p in (Path("/work/data/exp-det/dataset"), Path("/work/data/pilot/dataset")):
        if (p / "index.parquet").is_file():
            return p
    return None


@pytest.fixture(scope="module")
def cross_dataset(tmp_path_factory) -> Path:
    """A real dataset: `attnimp simulate` of the tiny signalised cross (40 s, every turn, cars and trucks) and
    `attnimp dataset build` of it (as tests/scenes/test_scenes.py does)."""
    pytest.importorskip("libsumo", reason="libsumo is not installed (a dependency of attnimp-sumo)")
    from attnimp_sumo.cli import main as cli_main

    root = tmp_path_factory.mktemp("cross_mapped")
    cfg = root / "sim.toml"
    cfg.write_text("[sampling]\nwarmup = 5.0\nspacing = 5.0\nmin_ego_separation = 0.0\n")
    assert cli_main(["simulate", str(REPO / "sumo_scenarios" / "tiny" / "cross"), "--seed", "1", "--end", "40",
                     "--out", str(root / "run"), "--config", str(cfg), "--quiet"]) == 0
    assert cli_main(["dataset", "build", str(root / "run"), "--out", str(root / "ds"), "--quiet"]) == 0
    return root / "ds"


def test_on_a_real_tiny_cross_the_inferred_lanes_are_sumos(cross_dataset: Path) -> None:
    m = measure(sh.load_dataset(cross_dataset))
    assert m["scenes"] >= 8 and m["junction_agents"] >= 10, m  # turning vehicles inside the junction
    assert m["normal_agreement"] >= 0.98 and m["junction_agreement"] >= 0.9, m
    assert m["top1_agreement"] >= 0.9, m


@pytest.fixture(scope="module")
def dense_grid_dataset(tmp_path_factory) -> Path:
    """A dataset this test builds itself (a fresh clone has no outside data): a dense generated grid
    (seed 3), 90 s, a branch point every 5 s from 30 s on (about 6 s of CPU)."""
    pytest.importorskip("libsumo", reason="libsumo is not installed: no simulation to build the dataset from")
    from attnimp_sumo.cli import main as cli_main

    root = tmp_path_factory.mktemp("grid_mapped")
    cfg = root / "sim.toml"
    cfg.write_text("[sampling]\nwarmup = 30.0\nspacing = 5.0\nmin_ego_separation = 0.0\n")
    assert cli_main(["scenarios", "generate", "--family", "grid", "--seed", "3", "--density", "dense", "--out",
                     str(root / "grid")]) == 0
    assert cli_main(["simulate", str(root / "grid"), "--seed", "1", "--end", "90", "--out", str(root / "run"),
                     "--config", str(cfg), "--quiet"]) == 0
    assert cli_main(["dataset", "build", str(root / "run"), "--out", str(root / "ds"), "--quiet"]) == 0
    return root / "ds"


def test_on_a_dense_generated_grid_the_inferred_lanes_agree_with_sumos(dense_grid_dataset: Path) -> None:
    m = measure(sh.load_dataset(dense_grid_dataset))
    assert m["scenes"] >= 30 and m["junction_agents"] >= 20, m
    assert m["normal_agreement"] >= 0.99 and m["junction_agreement"] >= 0.93, m
    assert m["top1_agreement"] >= 0.97, m


@pytest.mark.skipif(held_out_dataset() is None, reason="no paper-scale dataset at /work/data/exp-det/dataset or "
                    "/work/data/pilot/dataset (the dense-grid test above runs instead)")
def test_on_the_held_out_dataset_the_inferred_lanes_agree_with_sumos() -> None:
    ds = held_out_dataset()
    scenes = [s for shard in sh.iter_shards(ds) for s in shard[::16]]  # a spread sample (every scenario)
    m = measure(scenes)
    assert m["junction_agents"] >= 50, m
    assert m["normal_agreement"] >= 0.99 and m["junction_agreement"] >= 0.93, m
    assert m["top1_agreement"] >= 0.97, m
