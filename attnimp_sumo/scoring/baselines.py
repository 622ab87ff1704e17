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
"""

from __future__ import annotations

import dataclasses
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


def lane_relation_levels(scene: Scene, lookahead: float = 60.0) -> np.ndarray:
    """(A-1,) int levels of the lane-relation rule (module docstring): 5 leader ... 0 unrelated."""
    n = scene.num_agents - 1
    levels = np.zeros(n, dtype=np.int64)
    ego_lane = str(scene.agent_lane[0])
    g = LaneTopology.of(scene)
    if n == 0 or ego_lane not in g.suc:
        return levels
    xy = agent_xy(scene)
    dist = np.hypot(*xy.T)
    lanes = [str(x) for x in scene.agent_lane[1:]]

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


def score_lane_relation(scene: Scene, view: Any = None, lookahead: float = 60.0) -> np.ndarray:
    """level + 1 / (1 + distance [m]) of the lane-relation rule (nearer first within a level)."""
    if scene.num_agents <= 1:
        return np.zeros(0)
    return lane_relation_levels(scene, lookahead) + 1.0 / (1.0 + np.hypot(*agent_xy(scene).T))


MODEL_FREE_SCORERS: dict[str, Callable[..., np.ndarray]] = {
    "distance": score_distance,
    "ttc": score_ttc,
    "closest_approach": score_closest_approach,
    "lane_relation": score_lane_relation,
}
