"""Why a vehicle matters: the mechanism by which each agent can act on the ego, and the ego's state at t0
(numpy only: neither torch nor libsumo).

Both are analysis labels of a scene. ``attnimp score`` writes them into scores.parquet (columns ``relation``
and ``ego_state``, :mod:`attnimp_sumo.scoring.table`) so that the report can say which classes of deletion
carry the simulated effects and where each scorer succeeds or fails (:mod:`analysis.mechanisms`).

Relation of agent j to the ego (:func:`relation_classes`, one label per non-ego agent), from the levels of
the lane-relation rule (:func:`attnimp_sumo.scoring.baselines.lane_relation_levels`, whose docstring defines
the ego's path, its next junction and the conflicting lanes):

  ``leader``        level 5: the nearest vehicle ahead on the ego's path (its lane with x > 0, or a lane reachable
                    through successors within 60 m of lane length, every branch: the route is unknown);
  ``queued_ahead``  level 2: further ahead on that path, beyond the leader. Kept apart from ``leader``: such a
                    vehicle can reach the ego only through the vehicles between them (a queue shortens by one
                    vehicle, so the ego advances by about one spacing), a second-order mechanism that the rule
                    ranks below adjacent and conflicting vehicles; merging it would hide whether that ranking is
                    right (on the held-out pilot this class carries as much of the effect mass as the leaders);
  ``junction_foe``  level 4: on an internal lane of the ego's next junction that crosses or merges with one of the
                    ego's connections there, or on a lane leading into one;
  ``adjacent``      level 3 (on the left / right neighbour of a lane of the ego's path, ahead, x > 0), and also a
                    vehicle beside or behind the ego on the neighbour of its lane or of a predecessor of its lane
                    (level 0 in the rule): both act through lane changes (a cut-in ahead of the ego, or a gap the
                    ego's own lane change needs), which is the mechanism this class names;
  ``follower``      level 1: behind the ego (x <= 0) on its lane or on a predecessor of it;
  ``other``         everything else (oncoming traffic, other roads, lanes beyond the look-ahead).

One class comes from the counterfactual branches, not from the map (:func:`chain_relations`; the sim side
records when the ego and its leader first differ from the control, ``common.schemas.COUNTERFACTUAL_TIMING_COLUMNS``):

  ``through_vehicle`` through another vehicle: the deleted vehicle is not the ego's leader (neither the rule's,
                    class ``leader``, nor SUMO's leader of the ego at t0, ``leader_id``) and its deletion changes that
                    leader's future first: the leader's track differs from the control's at an earlier step than the
                    ego's does (``0 < leader_diverge_step < ego_diverge_step``). It replaces the map class of a
                    junction foe, an adjacent, a following or an other vehicle; ``queued_ahead`` is kept (such a
                    vehicle acts through the vehicles between it and the ego by definition: its own mechanism).
                    Scores files carry the map classes; the report applies this one where the counterfactuals
                    have the divergence steps.

Ego state at t0 (:func:`ego_state`, one label per scene), first match in this order (precedence):

  ``stopped_at_light``  speed < ``STOP_SPEED`` (0.5 m/s) and the signal for the ego is red or yellow at t0
                        (:func:`ego_signal`): a stopped vehicle in a queue at a red light is here, not ``queued``;
  ``queued``            speed < ``QUEUE_SPEED`` (2 m/s) and the rule's leader is at most ``QUEUE_GAP`` (15 m) ahead,
                        bumper to bumper (centre distance minus half of each length);
  ``turning``           the connection the ego takes through its next junction turns by more than ``TURN_ANGLE``
                        (30 degrees), or, when the one it takes is unknown, every connection there does
                        (:func:`next_connections`, :func:`taken_connection`); the junction counts when the ego's
                        lane ends within max(60 m, speed x 8 s) ahead, or when the ego is inside it (on an
                        internal lane: the connection it is on);
  ``free``              otherwise.

A stopped ego with no red light and no leader near (yielding at a priority junction, waiting to turn) is
``turning`` or ``free``: there is no fifth state.

What they read: the relation classes only what the rule reads (the agents' SUMO lanes and positions at t0 and
the lane graph). The ego state reads the ego's speed at t0, the signal codes at t0 (``node_tl_state[:, -1]``),
the lane graph, and, to tell which connection of its next junction the ego takes (the route is not in a scene),
the ego's factual future track: an analysis label may look ahead; no scorer reads these labels. The
lane-relation rule's look-ahead is taken at its default (60 m, ``ImportanceConfig.lane_lookahead``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from attnimp_sumo.common.scene import TL_PERMISSIVENESS, TL_RED, TL_YELLOW, Scene
from attnimp_sumo.scoring.baselines import LaneTopology, lane_relation_levels

LEADER, QUEUED_AHEAD, JUNCTION_FOE, ADJACENT, FOLLOWER, OTHER = (
    "leader", "queued_ahead", "junction_foe", "adjacent", "follower", "other")
THROUGH_VEHICLE = "through_vehicle"
#: The relation classes read from the map (:func:`relation_classes`), in table order.
MAP_RELATIONS = (LEADER, QUEUED_AHEAD, JUNCTION_FOE, ADJACENT, FOLLOWER, OTHER)
#: Every relation class, in the order tables and figures show them (``through_vehicle``: :func:`chain_relations`).
RELATIONS = (LEADER, QUEUED_AHEAD, THROUGH_VEHICLE, JUNCTION_FOE, ADJACENT, FOLLOWER, OTHER)
#: The map classes that ``through_vehicle`` replaces.
CHAIN_REPLACES = (JUNCTION_FOE, ADJACENT, FOLLOWER, OTHER)
#: The lane-relation rule's level -> relation class (level 0 is ``other`` or ``adjacent``, see the docstring).
LEVEL_RELATION = {5: LEADER, 4: JUNCTION_FOE, 3: ADJACENT, 2: QUEUED_AHEAD, 1: FOLLOWER, 0: OTHER}

STOPPED_AT_LIGHT, QUEUED, TURNING, FREE = "stopped_at_light", "queued", "turning", "free"
#: The ego states, in precedence order (the first that applies is the scene's).
EGO_STATES = (STOPPED_AT_LIGHT, QUEUED, TURNING, FREE)
#: What the report reads for a scores file written before these columns existed.
UNKNOWN = "unknown"

STOP_SPEED = 0.5  # [m/s] below this the ego is stopped
QUEUE_SPEED = 2.0  # [m/s] below this the ego is stopped or crawling
QUEUE_GAP = 15.0  # [m] bumper-to-bumper gap to the leader within which a slow ego is queued
TURN_ANGLE = math.radians(30.0)  # [rad] heading change through a connection above which it is a turn
JUNCTION_LOOKAHEAD = 60.0  # [m] of the ego's lane ahead within which its next junction counts (the rule's)
TURN_HORIZON = 8.0  # [s] a junction the ego reaches at its speed within this counts for turning, beyond 60 m
ROUTE_MATCH = 3.0  # [m] every node of the taken connection lies this close to the ego's factual future track


def relation_classes(scene: Scene, lookahead: float = JUNCTION_LOOKAHEAD, *, levels: np.ndarray | None = None,
                     topo: LaneTopology | None = None) -> list[str]:
    """(A-1,) the relation class of every non-ego agent (module docstring), in agent order; ``levels`` (the
    rule's levels) and ``topo`` (the scene's lane topology): when already computed."""
    n = scene.num_agents - 1
    if n <= 0:
        return []
    levels = lane_relation_levels(scene, lookahead) if levels is None else levels
    out = [LEVEL_RELATION[int(v)] for v in levels]
    ego_lane = str(scene.agent_lane[0])
    g = LaneTopology.of(scene) if topo is None else topo
    if ego_lane in g.side:
        beside = {s for ln in {ego_lane} | g.pre[ego_lane] for s in g.side[ln]} - {ego_lane}
        for k in range(n):
            if out[k] == OTHER and str(scene.agent_lane[k + 1]) in beside:
                out[k] = ADJACENT
    return out


def chain_relations(relations, agent_ids, leader_ids, ego_steps, leader_steps) -> np.ndarray:
    """The relation class of each deletion with ``through_vehicle`` applied (module docstring): arrays of one
    value per deletion: its map class, the deleted vehicle, the ego's leader at t0 ("" none), the first step at
    which the ego / that leader differs from the control (1-based, 0 never; NaN unknown, e.g. an older
    counterfactuals file: the map class is kept)."""
    rel = np.asarray(relations, dtype=object)
    ego = np.asarray(ego_steps, dtype=np.float64)
    lead = np.asarray(leader_steps, dtype=np.float64)
    leader = np.asarray(leader_ids, dtype=object)
    with np.errstate(invalid="ignore"):
        chain = ((lead > 0) & (ego > lead) & np.isin(rel, CHAIN_REPLACES)
                 & (leader != "") & (leader != np.asarray(agent_ids, dtype=object)))
    out = rel.copy()
    out[chain] = THROUGH_VEHICLE
    return out


@dataclasses.dataclass(frozen=True)
class Connection:
    """One way through the ego's next junction: ``lanes`` the internal lanes in driving order, ``turn``
    [rad] the signed heading change from the lane feeding it to the lane it leads to (left positive),
    ``nodes`` the indices of its lane nodes."""

    lanes: tuple[str, ...]
    turn: float
    nodes: np.ndarray


def _wrap(a: float) -> float:
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def _heading(v: np.ndarray) -> float:
    return float(math.atan2(float(v[1]), float(v[0])))


def next_connections(scene: Scene, lookahead: float = JUNCTION_LOOKAHEAD, *,
                     topo: LaneTopology | None = None) -> list[Connection]:
    """The connections of the ego's next junction: from the ego's lane when it ends within ``lookahead`` [m]
    (its nodes with x > 0) into internal lanes, or the rest of the connection the ego is on when its lane is
    internal. Empty when no junction is in reach or in the scene.

    A connection's turn is the heading of the first node of the lane it leads to minus that of the last node
    of the lane feeding it; when the lane it leads to has no node in the scene, twice the angle between the
    feeding direction and the chord of the connection (exact for a circular arc)."""
    g = LaneTopology.of(scene) if topo is None else topo
    ego_lane = str(scene.agent_lane[0])
    if ego_lane not in g.suc:
        return []
    lanes = scene.node_lane.astype(str)
    pairs = scene.suc_edges[min(scene.suc_edges)] if scene.suc_edges else np.zeros((0, 2), np.int64)
    cross = pairs[lanes[pairs[:, 0]] != lanes[pairs[:, 1]]] if len(pairs) else pairs

    def link(a: str, b: str) -> tuple[int, int] | None:  # (last node of a, first node of b)
        m = cross[(lanes[cross[:, 0]] == a) & (lanes[cross[:, 1]] == b)] if len(cross) else cross
        return (int(m[0, 0]), int(m[0, 1])) if len(m) else None

    if g.internal[ego_lane]:
        first = ego_lane  # walk back to the first piece of a split via lane, then to the lane feeding it
        while True:
            back = [p for p in g.pre[first] if g.internal[p]]
            if not back:
                break
            first = sorted(back)[0]
        starts, feeders = [first], sorted(p for p in g.pre[first] if not g.internal[p])
        feeder = feeders[0] if feeders else ""
    else:
        ahead = (lanes == ego_lane) & (scene.node_ctr[:, 0] > 0)
        if float(np.hypot(*scene.node_vec[ahead].astype(np.float64).T).sum()) > lookahead:
            return []
        starts, feeder = sorted(s for s in g.suc[ego_lane] if g.internal[s]), ego_lane
    out = []
    for s in starts:
        chain = [s]
        while True:
            nxt = sorted(x for x in g.suc[chain[-1]] if g.internal[x] and x not in chain)
            if not nxt:
                break
            chain.append(nxt[0])
        seq = np.concatenate([np.flatnonzero(lanes == ln) for ln in chain])  # its nodes lane by lane, in driving order
        fl = link(feeder, chain[0]) if feeder else None
        in_dir = scene.node_vec[fl[0]] if fl else scene.node_vec[seq[0]]
        exits = sorted(x for x in g.suc[chain[-1]] if not g.internal[x])
        ol = next((lk for x in exits if (lk := link(chain[-1], x)) is not None), None)
        if ol is not None:
            turn = _wrap(_heading(scene.node_vec[ol[1]]) - _heading(in_dir))
        else:
            a = scene.node_ctr[seq[0]] - scene.node_vec[seq[0]] / 2
            b = scene.node_ctr[seq[-1]] + scene.node_vec[seq[-1]] / 2
            turn = _wrap(2.0 * (_heading(b - a) - _heading(in_dir)))
        out.append(Connection(tuple(chain), turn, seq))
    return out


def taken_connection(scene: Scene, conns: list[Connection]) -> Connection | None:
    """The connection the ego drives through: the only one; or the one every node of which lies within
    ``ROUTE_MATCH`` [m] of the ego's factual future track (the nearest such); None when the track does not
    pass through one (e.g. the ego stays before the junction for the whole horizon)."""
    if len(conns) == 1:
        return conns[0]
    track = np.concatenate([scene.hist_xy[0, -1:], scene.fut_xy[0]]).astype(np.float64)
    best, best_d = None, ROUTE_MATCH
    for c in conns:
        ctr = scene.node_ctr[c.nodes].astype(np.float64)
        d = float(np.hypot(*(ctr[:, None] - track[None]).transpose(2, 0, 1)).min(axis=1).max())
        if d <= best_d:
            best, best_d = c, d
    return best


def _most_permissive(codes: np.ndarray) -> int:
    codes = np.asarray(codes, dtype=np.int64)
    return int(max(codes, key=lambda c: TL_PERMISSIVENESS[c])) if codes.size else 0


def ego_signal(scene: Scene, conns: list[Connection] | None = None) -> int:
    """The traffic-light code (``TL_*``) for the ego at t0: that of its lane when the lane is internal (its
    link's); else that of the connection it takes (:func:`taken_connection`) when known and signalled; else,
    when its next connections are signalled, red or yellow if any of them is (a stopped ego whose own
    connection is unknown is most likely held by a red one), else the most permissive of them; else its
    lane's code (the most permissive of the lane's links, 0 without a signal)."""
    on = scene.node_lane.astype(str) == str(scene.agent_lane[0])
    state = scene.node_tl_state[:, -1]
    own = _most_permissive(state[on])
    if bool(scene.node_is_junction[on].any()):
        return own
    conns = next_connections(scene) if conns is None else conns
    taken = taken_connection(scene, conns) if conns else None
    if taken is not None and (code := _most_permissive(state[taken.nodes])) != 0:
        return code
    codes = [c for c in (_most_permissive(state[c.nodes]) for c in conns) if c != 0]
    if codes:
        held = [c for c in codes if c in (TL_RED, TL_YELLOW)]
        return held[0] if held else _most_permissive(np.array(codes))
    return own


def leader_gap(scene: Scene, levels: np.ndarray) -> float:
    """[m] bumper-to-bumper gap at t0 from the ego to the agent of level 5 in ``levels`` (the rule's leader):
    centre distance minus half of each length; inf without a leader."""
    idx = np.flatnonzero(np.asarray(levels) == 5)
    if not idx.size:
        return math.inf
    k = int(idx[0]) + 1
    d = float(np.hypot(*scene.hist_xy[k, -1].astype(np.float64)))
    return d - 0.5 * float(scene.agent_size[0, 0] + scene.agent_size[k, 0])


def ego_state(scene: Scene, lookahead: float = JUNCTION_LOOKAHEAD, *, levels: np.ndarray | None = None,
              topo: LaneTopology | None = None) -> str:
    """The ego's state at t0 (module docstring: thresholds and precedence); ``levels`` (the rule's levels)
    and ``topo`` (the scene's lane topology): when already computed."""
    if levels is None:
        levels = lane_relation_levels(scene, lookahead) if scene.num_agents > 1 else np.zeros(0, np.int64)
    g = LaneTopology.of(scene) if topo is None else topo
    v = float(scene.hist_speed[0, -1])
    if v < STOP_SPEED and ego_signal(scene, next_connections(scene, lookahead, topo=g)) in (TL_RED, TL_YELLOW):
        return STOPPED_AT_LIGHT
    if v < QUEUE_SPEED and leader_gap(scene, levels) <= QUEUE_GAP:
        return QUEUED
    conns = next_connections(scene, max(lookahead, v * TURN_HORIZON), topo=g)
    taken = taken_connection(scene, conns) if conns else None
    turns = [abs(c.turn) > TURN_ANGLE for c in ([taken] if taken is not None else conns)]
    if turns and all(turns):
        return TURNING
    return FREE


def scene_labels(scene: Scene, lookahead: float = JUNCTION_LOOKAHEAD) -> tuple[list[str], str]:
    """(relation classes (A-1,), ego state) of a scene, the rule's levels computed once."""
    levels = lane_relation_levels(scene, lookahead) if scene.num_agents > 1 else np.zeros(0, np.int64)
    g = LaneTopology.of(scene)
    return (relation_classes(scene, lookahead, levels=levels, topo=g),
            ego_state(scene, lookahead, levels=levels, topo=g))
