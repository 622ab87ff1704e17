"""Model-free importance baselines: numpy only, one score per non-ego agent, higher = more important.

Same interface as every scorer of :mod:`attnimp_sumo.model.importance`: ``scorer(scene, view=None) -> (A-1,) float64``.

Lane-relation rule (:func:`score_lane_relation`), levels from the scene's lane graph (``node_lane``,
``agent_lane``, ``suc_edges``, ``left_edges``, ``right_edges``), score = level + 1 / (1 + distance [m]) so that
within a level nearer is more important:
  5  leader: the nearest vehicle ahead on the ego's path (its lane with x > 0, or any lane reachable through
     the successor chain within ``lane_lookahead`` metres of lane length; every branch, the route is unknown);
  4  conflicting approach: on an internal lane of the ego's next junction that crosses (centrelines
     intersect) or merges with (same successor lane) one of the ego's possible connections there, or on a
     lane leading into such a lane (one predecessor hop), the ego's own lane excluded;
  3  adjacent lane ahead: on the left / right neighbour of a lane of the ego's path, x > 0;
  2  further ahead on the ego's path (queued behind the leader);
  1  behind the ego on its lane or on a predecessor of it;
  0  anything else.

Map-matched lane-relation rule (:func:`score_lane_relation_mapped`): the same levels, but every agent's lane
(the ego's too) is inferred from its history by :func:`infer_agent_lanes`, never read from ``agent_lane``,
``hist_node`` or any other SUMO lane id of the agent. It reads ``hist_xy``, ``hist_yaw``, ``hist_valid``,
``agent_size`` (the length) and the map (node centres, directions, junction flags, lane ids, successor / left /
right edges). :func:`map_match_nodes` matches each valid history step to a lane node with a hidden-Markov model
over the lane graph, decoded by Viterbi (parameters in :class:`MapMatchParams`):
  * the map as curves: each node's end tangents are the mean of its chord and its unique predecessor's /
    successor's, except where a lane enters or leaves a junction, where the normal lane's direction is kept
    (SUMO draws internal lanes tangent to the lanes they join); a node whose end tangents differ is the
    quadratic Bezier curve with those tangents, cut into 4 pieces (a one-chord 90 deg turn is 0.29 x its
    radius off the curve at its middle). A lane end with no successor / predecessor in the scene (cut at the
    disc) goes on straight for 10 m;
  * query point: the front bumper, centre + length / 2 along the yaw (SUMO's lane of a vehicle is its front
    bumper's); the heading is compared with the lane's direction half a length behind that point (on the
    node, or on its best-fitting predecessor node), since the body's yaw, from back to front bumper, lags the
    lane's direction at the front in a turn;
  * candidates at a step: pieces within ``max_dist`` (3 m) whose heading error is below ``max_heading``
    (60 deg); the best piece of each lane is one state, with emission cost (d / 1 m)^2 + (error / 0.7 rad)^2;
  * transitions between the lanes of consecutive matched steps: 0 on the same lane or up to three successor
    lanes on, ``cost_back`` (2) one predecessor back, ``cost_side`` (4) a left / right neighbour (with
    successor hops before or after), ``cost_jump`` (12) anything else (the scene's graph may lack a link);
  * invalid steps and steps without a candidate are skipped; an agent whose t0 step is invalid or has no
    candidate has no lane (""), and the rule gives it level 0 like an agent off the map.
At a junction the internal lanes of one incoming lane overlap where they start: the positions and yaws of the
history pick the connection once they diverge, and where the agent came from rules out connections of other
incoming lanes (a jump costs ``cost_jump``). A vehicle that has just entered the junction and not yet turned is
matched to the connection it fits best, usually the straight one; its route is not in the history.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from attnimp_sumo.common.scene import Scene


def agent_xy(scene: Scene) -> np.ndarray:
    """(A-1, 2) [m] centres of the non-ego agents at t0 in the ego frame."""
    return scene.hist_xy[1:, -1].astype(np.float64)


def score_distance(scene: Scene, view: Any = None) -> np.ndarray:
    """-distance [m] to the ego at t0 (nearer = more important)."""
    return -np.hypot(*agent_xy(scene).T) if scene.num_agents > 1 else np.zeros(0)


def _cv_states(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (A, 2) [m], velocities (A, 2) [m/s] and yaw (A,) [rad] at t0 for constant-velocity rollouts."""
    p = scene.hist_xy[:, -1].astype(np.float64)
    yaw = scene.hist_yaw[:, -1].astype(np.float64)
    v = scene.hist_speed[:, -1].astype(np.float64)[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    return p, v, yaw


def closest_approach(scene: Scene, horizon: float = 8.0) -> np.ndarray:
    """(A-1,) minimal centre distance [m] to the ego over [0, horizon] [s], both at constant velocity."""
    p, v, _ = _cv_states(scene)
    dp, dv = p[1:] - p[0], v[1:] - v[0]
    vv = (dv * dv).sum(axis=1)
    t = np.clip(np.divide(-(dp * dv).sum(axis=1), vv, out=np.zeros_like(vv), where=vv > 1e-12), 0.0, horizon)
    return np.linalg.norm(dp + dv * t[:, None], axis=1)


def time_to_collision(scene: Scene, horizon: float = 8.0, dt: float = 0.1) -> np.ndarray:
    """(A-1,) first time [s] in {0, dt, ..., horizon} at which the agent's box overlaps the ego's box, both at
    constant velocity and heading (oriented rectangles of length x width, separating-axis test); inf if never.
    """
    p, v, yaw = _cv_states(scene)
    n = scene.num_agents - 1
    if n == 0:
        return np.zeros(0)
    t = np.arange(0.0, horizon + 1e-9, dt)  # (T,)
    c = p[1:, None] + v[1:, None] * t[None, :, None] - (p[0] + v[0] * t[:, None])[None]  # (n, T, 2) rel. centre
    half = scene.agent_size.astype(np.float64) / 2.0  # (A, 2) half length, half width
    u = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # (A, 2) heading axis
    w = np.stack([-u[:, 1], u[:, 0]], axis=1)  # (A, 2) lateral axis
    axes = np.stack([np.broadcast_to(u[0], (n, 2)), np.broadcast_to(w[0], (n, 2)), u[1:], w[1:]], axis=1)  # (n,4,2)

    def radius(k_half: np.ndarray, ku: np.ndarray, kw: np.ndarray) -> np.ndarray:  # (n, 4) extent on each axis
        return (k_half[:, :1] * np.abs((ku[:, None] * axes).sum(-1)) + k_half[:, 1:] * np.abs((kw[:, None] * axes).sum(-1)))

    r = radius(np.broadcast_to(half[0], (n, 2)), np.broadcast_to(u[0], (n, 2)), np.broadcast_to(w[0], (n, 2)))
    r = r + radius(half[1:], u[1:], w[1:])  # (n, 4)
    proj = np.abs(np.einsum("ntd,nkd->ntk", c, axes))  # (n, T, 4)
    overlap = (proj <= r[:, None, :]).all(axis=-1)  # (n, T)
    first = np.where(overlap.any(axis=1), overlap.argmax(axis=1), -1)
    return np.where(first >= 0, t[np.maximum(first, 0)], np.inf)


def score_closest_approach(scene: Scene, view: Any = None, horizon: float = 8.0) -> np.ndarray:
    """-closest approach [m] under constant velocity."""
    return -closest_approach(scene, horizon)


def score_ttc(scene: Scene, view: Any = None, horizon: float = 8.0, dt: float = 0.1) -> np.ndarray:
    """-TTC [s] under constant velocity; an agent that never collides within the horizon scores
    -(horizon + dt) - closest approach [m] / 1000 (below every colliding one, nearer misses first)."""
    ttc = time_to_collision(scene, horizon, dt)
    miss = -(horizon + dt) - closest_approach(scene, horizon) / 1000.0
    return np.where(np.isfinite(ttc), -ttc, miss)


@dataclasses.dataclass(frozen=True)
class LaneTopology:
    """Lane-level view of a scene's node graph: successors, predecessors, neighbours, length, internal."""

    suc: dict[str, set[str]]
    pre: dict[str, set[str]]
    side: dict[str, set[str]]
    length: dict[str, float]
    internal: dict[str, bool]
    segments: dict[str, np.ndarray]  # lane -> (n, 2, 2) segment start / end [m]

    @staticmethod
    def of(scene: Scene) -> LaneTopology:
        lanes = [str(x) for x in scene.node_lane]
        suc: dict[str, set[str]] = {ln: set() for ln in lanes}
        pre: dict[str, set[str]] = {ln: set() for ln in lanes}
        side: dict[str, set[str]] = {ln: set() for ln in lanes}
        if scene.suc_edges:
            for u, v in scene.suc_edges[min(scene.suc_edges)]:
                a, b = lanes[u], lanes[v]
                if a != b:
                    suc[a].add(b)
                    pre[b].add(a)
        for e in (scene.left_edges, scene.right_edges):
            for u, v in e:
                if lanes[u] != lanes[v]:
                    side[lanes[u]].add(lanes[v])
        length: dict[str, float] = dict.fromkeys(lanes, 0.0)
        internal: dict[str, bool] = dict.fromkeys(lanes, False)
        seg: dict[str, list[np.ndarray]] = {ln: [] for ln in lanes}
        for k, ln in enumerate(lanes):
            vec = scene.node_vec[k].astype(np.float64)
            length[ln] += float(np.hypot(*vec))
            internal[ln] = internal[ln] or bool(scene.node_is_junction[k])
            ctr = scene.node_ctr[k].astype(np.float64)
            seg[ln].append(np.stack([ctr - vec / 2, ctr + vec / 2]))
        return LaneTopology(suc, pre, side, length, internal, {k: np.stack(v) for k, v in seg.items()})


def _junction_of(lane: str) -> str:
    """SUMO internal lane ``:J_link_index`` -> junction ``J`` ("" for a normal lane)."""
    return lane[1:].rsplit("_", 2)[0] if lane.startswith(":") and lane.count("_") >= 2 else ""


def _segments_cross(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether any segment of a (n, 2, 2) intersects (or touches) any of b (m, 2, 2); parallel ones never."""
    p, r = a[:, None, 0], (a[:, 1] - a[:, 0])[:, None]
    q, s = b[None, :, 0], (b[:, 1] - b[:, 0])[None]
    den = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / den
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / den
    return bool(((np.abs(den) > 1e-9) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)).any())


def lane_relation_levels(scene: Scene, lookahead: float = 60.0, agent_lane: np.ndarray | None = None) -> np.ndarray:
    """(A-1,) int levels of the lane-relation rule (module docstring): 5 leader ... 0 unrelated.

    ``agent_lane`` (A,) str: the lane of every agent at t0 ("" for none); SUMO's (``scene.agent_lane``) when
    None, the inferred ones (:func:`infer_agent_lanes`) for the map-matched rule.
    """
    n = scene.num_agents - 1
    levels = np.zeros(n, dtype=np.int64)
    agent_lane = scene.agent_lane if agent_lane is None else agent_lane
    ego_lane = str(agent_lane[0])
    g = LaneTopology.of(scene)
    if n == 0 or ego_lane not in g.suc:
        return levels
    xy = agent_xy(scene)
    dist = np.hypot(*xy.T)
    lanes = [str(x) for x in agent_lane[1:]]

    # the ego's path: lanes reachable through successors, start of lane within `lookahead` metres of the ego
    on_ego_lane = np.array([str(x) == ego_lane for x in scene.node_lane])
    ahead_len = float(np.hypot(*scene.node_vec[on_ego_lane & (scene.node_ctr[:, 0] > 0)].T).sum())
    path = {ego_lane: 0.0}
    queue = deque([ego_lane])
    while queue:
        ln = queue.popleft()
        for nxt in g.suc[ln]:
            d = path[ln] + (ahead_len if ln == ego_lane else g.length[ln])
            if d <= lookahead and d < path.get(nxt, math.inf):
                path[nxt] = d
                queue.append(nxt)
    # the ego's next junction: its connections (internal lanes reached before leaving the first junction)
    conn: set[str] = set()
    frontier, seen = [ego_lane], {ego_lane}
    while frontier:
        ln = frontier.pop()
        if g.internal[ln]:
            conn.add(ln)
        for nxt in g.suc[ln]:
            if nxt in seen or (g.internal[ln] and not g.internal[nxt]) or nxt not in path:
                continue
            seen.add(nxt)
            frontier.append(nxt)
    juncs = {_junction_of(c) for c in conn} - {""}
    conflict: set[str] = set()
    for ln in g.suc:
        if ln in conn or not g.internal[ln] or (juncs and _junction_of(ln) not in juncs):
            continue
        merges = any(g.suc[ln] & g.suc[c] for c in conn)
        crosses = any(_segments_cross(g.segments[ln], g.segments[c]) for c in conn)
        if merges or crosses:
            conflict.add(ln)
    approach = {p for c in conflict for p in g.pre[c] if not g.internal[p]} - {ego_lane}
    adjacent = {s for ln in path if not g.internal[ln] for s in g.side[ln]} - set(path)
    behind = {ego_lane} | g.pre[ego_lane]

    on_path = np.array([(ln == ego_lane and xy[k, 0] > 0) or (ln in path and ln != ego_lane) for k, ln in enumerate(lanes)])
    levels[on_path] = 2
    levels[[ln in adjacent and xy[k, 0] > 0 for k, ln in enumerate(lanes)]] = 3
    levels[[(ln in conflict or ln in approach) and not on_path[k] for k, ln in enumerate(lanes)]] = 4
    if on_path.any():
        idx = np.flatnonzero(on_path)
        levels[idx[np.argmin(dist[idx])]] = 5
    behind_mask = np.array([ln in behind and xy[k, 0] <= 0 for k, ln in enumerate(lanes)]) & (levels == 0)
    levels[behind_mask] = 1
    return levels


def _lane_relation_score(scene: Scene, lookahead: float, agent_lane: np.ndarray | None) -> np.ndarray:
    if scene.num_agents <= 1:
        return np.zeros(0)
    return lane_relation_levels(scene, lookahead, agent_lane) + 1.0 / (1.0 + np.hypot(*agent_xy(scene).T))


def score_lane_relation(scene: Scene, view: Any = None, lookahead: float = 60.0) -> np.ndarray:
    """level + 1 / (1 + distance [m]) of the lane-relation rule (nearer first within a level), SUMO's lanes."""
    return _lane_relation_score(scene, lookahead, None)


# ------------------------------------------------------------------------------ map matching


@dataclasses.dataclass(frozen=True)
class MapMatchParams:
    """Parameters of the history map matcher (:func:`map_match_nodes`; module docstring)."""

    max_dist: float = 3.0  # [m] a candidate node's segment passes this close to the query point
    max_heading: float = math.radians(60.0)  # [rad] largest heading error of a candidate
    sigma_dist: float = 1.0  # [m]
    sigma_heading: float = 0.7  # [rad]
    cost_back: float = 2.0  # one predecessor hop back (chords and overlapping lanes jitter at lane ends)
    cost_side: float = 4.0  # a lane change to a left / right neighbour lane
    cost_jump: float = 12.0  # any other move (a link the scene's graph lacks, e.g. at its border)
    successor_hops: int = 3  # moves up to this many successor lanes on at no cost (short junction lanes)
    pieces: int = 4  # straight pieces per curved node (its Bezier curve)
    open_reach: float = 10.0  # [m] a lane end without a successor / predecessor in the scene (cut at its
    # border) goes on this far straight: a long vehicle leaving the disc has its front bumper beyond the map


@dataclasses.dataclass(frozen=True)
class _LaneCurves:
    """The lane nodes as smooth curves for map matching, and the straight pieces they are cut into.

    Per node (N): ``p0``, ``p1``, ``p2`` (N, 2) [m] the quadratic Bezier curve (start, control point, end);
    ``t0``, ``t1`` (N, 2) unit tangents at its ends; ``curved`` (N,) bool; ``length`` (N,) [m] of its chord.
    Per piece (M): ``start``, ``end`` (M, 2) [m], ``node`` (M,), node parameters ``s0``, ``s1`` (M,) in [0, 1].

    Tangents at a node's ends: at a vertex with a unique predecessor / successor node, the mean of the two
    chords, except where a lane enters or leaves a junction (an internal lane meets a normal one): there the
    normal lane's direction (SUMO draws internal lanes as curves tangent to the lanes they join). A node whose
    end tangents differ is drawn as the Bezier curve with those tangents, cut into ``pieces`` straight
    pieces (a 90 deg turn drawn as one chord is 0.29 x its radius off the curve at its middle); another node
    is its chord, with its tangent interpolated between ``t0`` and ``t1``. A piece at a lane end with no
    predecessor / successor in the scene is ``open_start`` / ``open_end`` (the lane was cut at the disc)."""

    p0: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    curved: np.ndarray
    length: np.ndarray
    pred: np.ndarray
    start: np.ndarray
    end: np.ndarray
    node: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    open_start: np.ndarray
    open_end: np.ndarray

    @staticmethod
    def of(scene: Scene, pieces: int) -> _LaneCurves:
        vec = scene.node_vec.astype(np.float64)
        length = np.hypot(vec[:, 0], vec[:, 1])
        unit = vec / np.maximum(length, 1e-9)[:, None]
        p0 = scene.node_ctr.astype(np.float64) - vec / 2.0
        p2 = p0 + vec
        n = scene.num_nodes
        junction = np.asarray(scene.node_is_junction, dtype=bool)
        t0, t1 = unit.copy(), unit.copy()
        e = scene.suc_edges[min(scene.suc_edges)] if scene.suc_edges else np.zeros((0, 2), np.int64)
        pred = np.full((n, 1), -1, dtype=np.int64)
        out_deg = in_deg = np.zeros(n, dtype=np.int64)
        if e.size:
            order = np.argsort(e[:, 1], kind="stable")
            v_sorted = e[order, 1]
            slot = np.arange(v_sorted.size) - np.searchsorted(v_sorted, v_sorted)
            pred = np.full((n, int(slot.max()) + 1), -1, dtype=np.int64)
            pred[v_sorted, slot] = e[order, 0]
            u, v = e[:, 0], e[:, 1]
            out_deg, in_deg = np.bincount(u, minlength=n), np.bincount(v, minlength=n)
            mean = unit[u] + unit[v]
            norm = np.hypot(mean[:, 0], mean[:, 1])
            mean = np.where(norm[:, None] > 1e-6, mean / np.maximum(norm, 1e-6)[:, None], unit[u])
            enters, leaves = ~junction[u] & junction[v], junction[u] & ~junction[v]
            one = (out_deg[u] == 1) & ~enters  # a normal lane's end before a junction keeps its direction
            t1[u[one]] = np.where(leaves[one, None], unit[v[one]], mean[one])
            one = (in_deg[v] == 1) & ~leaves
            t0[v[one]] = np.where(enters[one, None], unit[u[one]], mean[one])
        # the control point: where the end tangents' lines meet ahead of both ends
        cross = t0[:, 0] * t1[:, 1] - t0[:, 1] * t1[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            a_ = (vec[:, 0] * t1[:, 1] - vec[:, 1] * t1[:, 0]) / cross
            b_ = (t0[:, 0] * vec[:, 1] - t0[:, 1] * vec[:, 0]) / cross
        meet = (np.abs(cross) > 1e-3) & (a_ > 0) & (b_ > 0) & (a_ < 2 * length) & (b_ < 2 * length)
        p1 = np.where(meet[:, None], p0 + np.where(meet, a_, 0.0)[:, None] * t0, (p0 + p2) / 2.0)
        curved = meet & ((t0 * t1).sum(1) < math.cos(math.radians(2.0)))
        k = np.where(curved, max(1, pieces), 1)
        node = np.repeat(np.arange(n), k)
        s0 = (np.arange(node.size) - np.repeat(np.cumsum(k) - k, k)) / k[node]
        s1 = s0 + 1.0 / k[node]

        def point(s: np.ndarray) -> np.ndarray:
            s = s[:, None]
            return (1 - s) ** 2 * p0[node] + 2 * s * (1 - s) * p1[node] + s**2 * p2[node]

        open_start = (s0 == 0) & (in_deg[node] == 0)
        open_end = (np.arange(node.size) == np.cumsum(k)[node] - 1) & (out_deg[node] == 0)
        return _LaneCurves(p0, p1, p2, t0, t1, curved, length, pred, point(s0), point(s1), node, s0, s1,
                           open_start, open_end)

    def tangent(self, node: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(..., 2) unit tangents of nodes ``node`` at parameters ``s`` (same shapes; clipped to [0, 1])."""
        s_ = np.clip(s, 0.0, 1.0)[..., None]
        bez = 2 * (1 - s_) * (self.p1[node] - self.p0[node]) + 2 * s_ * (self.p2[node] - self.p1[node])
        lin = (1 - s_) * self.t0[node] + s_ * self.t1[node]
        d = np.where(self.curved[node][..., None], bez, lin)
        return d / np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)[..., None]

    def heading_error(self, node: np.ndarray, s: np.ndarray, back: float, heading: np.ndarray) -> np.ndarray:
        """(...) [rad] the angle between ``heading`` (..., 2) and the lane's direction ``back`` [m] behind
        parameter ``s`` of ``node``: on the node, or (behind its start) on the predecessor that fits best,
        one node back at most (the node's start beyond that)."""

        def err(d: np.ndarray) -> np.ndarray:
            return np.abs(np.arctan2(heading[..., 0] * d[..., 1] - heading[..., 1] * d[..., 0],
                                     (heading * d).sum(-1)))

        ln = np.maximum(self.length[node], 1e-9)
        shifted = s - back / ln
        best = err(self.tangent(node, np.maximum(shifted, 0.0)))
        behind = shifted < 0
        if not behind.any():
            return best
        for w in range(self.pred.shape[1]):
            prv = self.pred[node, w]
            use = behind & (prv >= 0)
            if not use.any():
                continue
            prv = np.maximum(prv, 0)
            sp = np.clip(1.0 + shifted * ln / np.maximum(self.length[prv], 1e-9), 0.0, 1.0)
            best = np.where(use, np.minimum(best, err(self.tangent(prv, sp))), best)
        return best


def _lane_transition_costs(scene: Scene, lane_code: np.ndarray, n: int, p: MapMatchParams) -> np.ndarray:
    """(L, L) cost of moving from lane i at one matched step to lane j at the next (module docstring);
    ``lane_code`` (N,) the lane of each node, codes in [0, n)."""
    suc = np.zeros((n, n), dtype=bool)
    side = np.zeros((n, n), dtype=bool)
    if scene.suc_edges:
        e = scene.suc_edges[min(scene.suc_edges)]
        suc[lane_code[e[:, 0]], lane_code[e[:, 1]]] = True
    for e in (scene.left_edges, scene.right_edges):
        side[lane_code[e[:, 0]], lane_code[e[:, 1]]] = True
    np.fill_diagonal(suc, False)
    np.fill_diagonal(side, False)
    reach = np.eye(n, dtype=bool)
    hop = np.eye(n, dtype=bool)
    for _ in range(p.successor_hops):
        hop = (hop.astype(np.int64) @ suc.astype(np.int64)) > 0
        reach |= hop
    r, s_ = reach.astype(np.int64), side.astype(np.int64)
    lane_change = (r @ s_ @ r) > 0
    cost = np.full((n, n), p.cost_jump)
    cost[lane_change] = p.cost_side
    back = suc.T & ~reach
    cost[back] = np.minimum(cost[back], p.cost_back)
    cost[reach] = 0.0
    return cost


def map_match_nodes(scene: Scene, params: MapMatchParams | None = None) -> np.ndarray:
    """(A, H) int64: the lane node each agent is matched to at each history step, inferred from its positions,
    yaws, sizes and valid flags (``hist_xy``, ``hist_yaw``, ``agent_size``, ``hist_valid``) and the map only
    (never ``agent_lane`` or ``hist_node``); -1 where the step is invalid or no node is a candidate.

    The most likely node sequence of a hidden-Markov model over the lane graph (module docstring).
    """
    p = params or MapMatchParams()
    a, h = scene.num_agents, scene.history_len
    out = np.full((a, h), -1, dtype=np.int64)
    if scene.num_nodes == 0 or a == 0:
        return out
    curves = _LaneCurves.of(scene, p.pieces)
    start, end, piece_node = curves.start, curves.end, curves.node
    vec = end - start
    length = np.maximum(np.hypot(vec[:, 0], vec[:, 1]), 1e-9)
    unit = vec / length[:, None]
    reach = p.max_dist + p.open_reach * (curves.open_start | curves.open_end)[:, None]
    lo, hi = np.minimum(start, end) - reach, np.maximum(start, end) + reach
    tau_lo = np.where(curves.open_start, -p.open_reach / length, 0.0)  # lanes cut at the border go on
    tau_hi = np.where(curves.open_end, 1.0 + p.open_reach / length, 1.0)
    lane_names, node_code = np.unique(np.asarray(scene.node_lane, dtype=str), return_inverse=True)
    piece_lane = node_code[piece_node]
    trans = _lane_transition_costs(scene, node_code, len(lane_names), p)
    yaw = scene.hist_yaw.astype(np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (A, H, 2)
    half = scene.agent_size[:, 0].astype(np.float64) / 2.0
    query = scene.hist_xy.astype(np.float64) + heading * half[:, None, None]  # front bumpers
    for k in range(a):
        steps = np.flatnonzero(scene.hist_valid[k])
        if steps.size == 0:
            continue
        q, hd = query[k, steps], heading[k, steps]  # (T, 2)
        near = np.flatnonzero(((hi >= q.min(0)) & (lo <= q.max(0))).all(1))  # pieces near the history
        if near.size == 0:
            continue
        rel = q[:, None, :] - start[near][None]  # (T, M, 2)
        tau = np.clip((rel * unit[near][None]).sum(-1) / length[near][None], tau_lo[near], tau_hi[near])  # (T, M)
        gap = rel - tau[..., None] * vec[near][None]
        dist = np.hypot(gap[..., 0], gap[..., 1])
        ti, mi = np.nonzero(dist <= p.max_dist)
        # the body's yaw is the lane's direction at its centre, half a length behind the front bumper
        tau, pc = tau[ti, mi], near[mi]
        at = curves.s0[pc] + tau * (curves.s1[pc] - curves.s0[pc])
        err = curves.heading_error(piece_node[pc], at, float(half[k]), hd[ti])
        ok = err <= p.max_heading
        ti, mi, pc = ti[ok], mi[ok], pc[ok]
        c = (dist[ti, mi] / p.sigma_dist) ** 2 + (err[ok] / p.sigma_heading) ** 2
        # the candidates: the best piece of each lane at each step, sorted by step
        lanes = piece_lane[pc]
        order = np.lexsort((c, lanes, ti))
        ti, pc, c, lanes = ti[order], pc[order], c[order], lanes[order]
        first = np.concatenate([[True], (ti[1:] != ti[:-1]) | (lanes[1:] != lanes[:-1])]) if ti.size else ti > 0
        ti, c, lanes, nodes = ti[first], c[first], lanes[first], piece_node[pc[first]]
        bounds = np.searchsorted(ti, np.arange(steps.size + 1))
        prev_cost = prev_lanes = None
        trail: list[tuple[int, np.ndarray, np.ndarray]] = []  # (step, candidate nodes, back-pointers)
        for i, t in enumerate(steps):
            lo_i, hi_i = bounds[i], bounds[i + 1]
            if lo_i == hi_i:
                continue
            ln, e = lanes[lo_i:hi_i], c[lo_i:hi_i]
            if prev_cost is None:
                total, back = e, np.full(ln.size, -1, dtype=np.int64)
            else:
                step_cost = prev_cost[:, None] + trans[prev_lanes][:, ln]
                back = step_cost.argmin(axis=0)
                total = step_cost[back, np.arange(ln.size)] + e
            trail.append((int(t), nodes[lo_i:hi_i], back))
            prev_cost, prev_lanes = total, ln
        if not trail:
            continue
        j = int(np.argmin(prev_cost))
        for t, nodes, back in reversed(trail):
            out[k, t] = nodes[j]
            j = int(back[j])
    return out


def infer_agent_lanes(scene: Scene, params: MapMatchParams | None = None) -> np.ndarray:
    """(A,) object array of str: every agent's lane at t0 as the map matcher infers it from the history (the
    representation of ``Scene.agent_lane``; "" when the t0 step is invalid or matches no node)."""
    node = map_match_nodes(scene, params)[:, -1]
    lanes = np.full(scene.num_agents, "", dtype=object)
    lanes[node >= 0] = [str(x) for x in np.asarray(scene.node_lane)[node[node >= 0]]]
    return lanes


def score_lane_relation_mapped(scene: Scene, view: Any = None, lookahead: float = 60.0) -> np.ndarray:
    """The lane-relation rule's score with every agent's lane (the ego's too) inferred from its history
    (:func:`infer_agent_lanes`) instead of SUMO's: level + 1 / (1 + distance [m])."""
    if scene.num_agents <= 1:
        return np.zeros(0)
    return _lane_relation_score(scene, lookahead, infer_agent_lanes(scene))


#: The one registry of the scorers that need no model, by name, in the column order of scores.parquet
#: (each ``fn(scene, view=None, ...)``, with its defaults; :func:`model_free_scorers` binds a config's).
MODEL_FREE_SCORERS: dict[str, Callable[..., np.ndarray]] = {
    "distance": score_distance,
    "ttc": score_ttc,
    "closest_approach": score_closest_approach,
    "lane_relation": score_lane_relation,
    "lane_relation_mapped": score_lane_relation_mapped,
}


def model_free_scorers(horizon: float = 8.0, dt: float = 0.1, lane_lookahead: float = 60.0
                       ) -> dict[str, Callable[..., np.ndarray]]:
    """:data:`MODEL_FREE_SCORERS` with the parameters they take bound: ``horizon`` [s] and ``dt`` [s] of the
    constant-velocity extrapolation, ``lane_lookahead`` [m] of the lane-relation rule (``ImportanceConfig``)."""
    given = {"horizon": horizon, "dt": dt, "lookahead": lane_lookahead}
    out: dict[str, Callable[..., np.ndarray]] = {}
    for name, fn in MODEL_FREE_SCORERS.items():
        kw = {k: v for k, v in given.items() if k in inspect.signature(fn).parameters}
        out[name] = functools.partial(fn, **kw) if kw else fn
    return out
