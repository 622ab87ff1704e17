"""Recorded (or live) traffic + lane graph -> ego-centric scene arrays (:class:`types.Scene`).

Two inputs, each indexed once and then sliced per scene:

- :class:`Tracks`: vehicle states on the step grid, sorted by step, with per-step row offsets, so a
  scene's window [t0 - H dt, t0 + F dt] is one contiguous slice found by binary search. Built from a
  recorded ``vehicles.parquet`` (:meth:`Tracks.from_frame`) or from states polled live
  (:meth:`Tracks.from_arrays`, :func:`tracks_from_polls`); :func:`build_scene` has one code path for all.
- :class:`LaneSegments`: every vehicle lane of the net resampled once into centreline segments (the map
  nodes), with successor and left / right edges between nodes in world coordinates. A scene keeps the
  segments that come within the radius of the ego (lanes are clipped to the disc, so a long edge does not
  bring hundreds of far nodes) and computes the dilated successor scales on that subgraph.

Agents: every vehicle with a row at t0 (SUMO's vehicles present then, a teleporting one included, its
invalid steps masked) within the radius, chosen by :func:`types.select_agents` after ordering the
candidates by vehicle id, so ties in distance do not depend on row order.

Traffic lights: :class:`TlsStates` turns the recorded (or polled) signal states (``tls.parquet``) and the
link table (``tls_links.parquet``) into one code per controlled lane per step; :func:`build_scene` reads
``node_tl_state`` and ``node_tl_since`` from it (zeros without it).

The dataset on disk is :mod:`attnimp_sumo.scenes.shards`; building it from run folders, :mod:`attnimp_sumo.scenes.dataset`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common import scene as types
from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.geometry import wrap_angle
from attnimp_sumo.common.sampling import time_ms
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.scenes.segments import LaneSegments, dilated_successors
from attnimp_sumo.scenes.tracks import Tracks


class SceneError(ValueError):
    """A scene that cannot be built; ``reason`` is a short key counted in ``build_report.json``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# ==================================================================================== traffic lights


@dataclasses.dataclass(frozen=True)
class TlsStates:
    """Traffic-light codes per controlled lane per step (``common.scene`` TL_* codes).

    ``codes`` (S, L) int8: the code of lane ``lane_names[j]`` at step ``step0 + i`` (steps contiguous;
    a step without a row of a light holds 0 for its lanes). The node rule (documented on ``Scene``):
    a lane's links are the connections it is the incoming lane of, or the via (junction) lane of, or
    a later piece of a split via lane (followed through the lanes table's internal successors); its code
    at a step is the most permissive of its links' codes (``TL_PERMISSIVENESS``).
    """

    step_length: float
    step0: int
    codes: np.ndarray
    lane_names: np.ndarray
    lane_col: dict[str, int]

    @classmethod
    def empty(cls, step_length: float) -> TlsStates:
        return cls(step_length, 0, np.zeros((0, 0), np.int8), np.zeros(0, dtype=object), {})

    @classmethod
    def from_tables(cls, tls: pd.DataFrame, links: pd.DataFrame, step_length: float,
                    lanes: pd.DataFrame | None = None) -> TlsStates:
        """From a tls table (t, tls_id, state) and a link table (tls_id, link_index, incoming, outgoing,
        via); ``lanes`` (the lanes table) lets a split junction lane's later pieces inherit its links."""
        if len(tls) == 0 or len(links) == 0:
            return cls.empty(step_length)
        dt_ms = time_ms(step_length)
        k = np.round(tls["t"].to_numpy(np.float64) * 1000.0 / dt_ms).astype(np.int64)
        step0 = int(k.min())
        n_steps = int(k.max()) - step0 + 1
        link_keys = list(dict.fromkeys(zip(links["tls_id"].astype(str), links["link_index"].astype(int),
                                           strict=True)))
        link_col = {key: j for j, key in enumerate(link_keys)}
        link_codes = np.zeros((n_steps, len(link_keys)), dtype=np.int8)
        tid = np.asarray(tls["tls_id"].astype(str), dtype=object)
        states = np.asarray(tls["state"].astype(str), dtype=object)
        for light in dict.fromkeys(lk[0] for lk in link_keys):
            rows = np.flatnonzero(tid == light)
            if rows.size == 0:
                continue
            idx = [li for (t_id, li) in link_keys if t_id == light]
            cols = np.array([link_col[(light, li)] for li in idx], dtype=np.int64)
            inv, uniq = pd.factorize(states[rows])
            table = np.array([[types.TL_LETTER_CODES.get(u[li], 0) if li < len(u) else 0 for li in idx]
                              for u in uniq], dtype=np.int8).reshape(len(uniq), len(idx))
            link_codes[(k[rows] - step0)[:, None], cols[None, :]] = table[inv]
        # lane -> its link columns
        lane_links: dict[str, set[int]] = {}
        for r in links.itertuples(index=False):
            j = link_col[(str(r.tls_id), int(r.link_index))]
            lane_links.setdefault(str(r.incoming), set()).add(j)
            if r.via:
                lane_links.setdefault(str(r.via), set()).add(j)
        if lanes is not None and len(lanes):
            internal = dict(zip(lanes["lane_id"], lanes["is_internal"], strict=True))
            succ = dict(zip(lanes["lane_id"], lanes["successors"], strict=True))
            for r in links.itertuples(index=False):
                j = link_col[(str(r.tls_id), int(r.link_index))]
                nxt = [x for x in succ.get(str(r.via), ()) if internal.get(x)] if r.via else []
                seen = {str(r.via)}
                while len(nxt) == 1 and nxt[0] not in seen:  # a split junction lane: its next piece
                    seen.add(nxt[0])
                    lane_links.setdefault(nxt[0], set()).add(j)
                    nxt = [x for x in succ.get(nxt[0], ()) if internal.get(x)]
        names = sorted(lane_links)
        perm = np.asarray(types.TL_PERMISSIVENESS, dtype=np.int8)
        code_of_rank = np.argsort(perm).astype(np.int8)  # rank -> code
        ranks = perm[link_codes]
        codes = np.zeros((n_steps, len(names)), dtype=np.int8)
        for j, lane in enumerate(names):
            codes[:, j] = code_of_rank[ranks[:, sorted(lane_links[lane])].max(axis=1)]
        return cls(step_length, step0, codes, np.asarray(names, dtype=object), {n: j for j, n in enumerate(names)})

    def node_arrays(self, node_lane: np.ndarray, k0: int, hh: int) -> tuple[np.ndarray, np.ndarray]:
        """(node_tl_state (N, hh + 1) int8 over steps k0 - hh ... k0, node_tl_since (N,) float32 [s])."""
        n = node_lane.shape[0]
        state = np.zeros((n, hh + 1), dtype=np.int8)
        since = np.zeros(n, dtype=np.float32)
        if not self.lane_col or n == 0:
            return state, since
        col = np.array([self.lane_col.get(str(x), -1) for x in node_lane], dtype=np.int64)
        s_rows = np.arange(k0 - hh, k0 + 1) - self.step0
        inside = (s_rows >= 0) & (s_rows < self.codes.shape[0])
        for c in np.unique(col[col >= 0]):
            at = col == c
            series = np.zeros(hh + 1, dtype=np.int8)
            series[inside] = self.codes[s_rows[inside], c]
            state[at] = series
            r0 = k0 - self.step0
            if not 0 <= r0 < self.codes.shape[0] or self.codes[r0, c] == types.TL_NONE:
                continue
            back = int(round(types.TL_SINCE_MAX * 1000.0 / time_ms(self.step_length)))
            lo = max(0, r0 - back)
            run = self.codes[lo: r0 + 1, c]
            diff = np.flatnonzero(run != run[-1])
            start = lo + (int(diff[-1]) + 1 if diff.size else 0)
            since[at] = np.float32((r0 - start) * time_ms(self.step_length) / 1000.0)
        return state, since


# ============================================================================================ scenes


def build_scene(tracks: Tracks | pd.DataFrame, lanes: LaneSegments | pd.DataFrame, ego_id: str, t0: float, *,
                scenario: str, seed: int, horizon: HorizonConfig, scene_cfg: SceneConfig,
                step_length: float, tls: TlsStates | None = None) -> Scene:
    """The ego-centric scene of ``ego_id`` at ``t0`` [s] (docs/DESIGN.md, Scene), validated.

    ``tracks`` covers at least the window [t0 - H dt, t0 + F dt] (more is fine: the window is sliced by
    step); a DataFrame is indexed on the fly (index a whole run once with :meth:`Tracks.from_frame`).
    ``lanes`` is the lane graph (a DataFrame of :data:`schemas.LANE_COLUMNS` is resampled on the fly).
    ``tls`` gives ``node_tl_state`` / ``node_tl_since`` (zeros without it).
    Raises :class:`SceneError` (a ValueError with a ``reason``) when the ego is unknown, absent at t0 or
    not valid over the whole window.
    """
    if isinstance(tracks, pd.DataFrame):
        tracks = Tracks.from_frame(tracks, step_length)
    if isinstance(lanes, pd.DataFrame):
        lanes = LaneSegments.from_frame(lanes, scene_cfg.lane_segment_length)
    if abs(tracks.step_length - step_length) > 1e-9:
        raise ValueError(f"step_length {step_length} s differs from the tracks' {tracks.step_length} s")
    scene_id = types.make_scene_id(scenario, seed, t0, ego_id)
    hh, ff = horizon.history_steps, horizon.future_steps
    k0 = int(round(t0 / step_length))
    win = tracks.rows_between(k0 - hh, k0 + ff)
    step = tracks.step[win]
    vid = tracks.vid[win]
    ego = tracks.vehicle_code(ego_id)
    if ego < 0:
        raise SceneError("unknown_ego", f"scene {scene_id}: ego {ego_id!r} never appears in the vehicles table")
    now = np.flatnonzero(step == k0)
    ego_now = now[vid[now] == ego]
    if ego_now.size == 0:
        raise SceneError("ego_absent_at_t0", f"scene {scene_id}: ego {ego_id!r} is not present at t0 = {t0} s")
    if k0 - hh < tracks.step_values[0] or k0 + ff > tracks.step_values[-1]:
        raise SceneError("window_outside_recording",
                         f"scene {scene_id}: window [{(k0 - hh) * step_length:.1f}, {(k0 + ff) * step_length:.1f}] s "
                         f"is not inside the recording [{tracks.step_values[0] * step_length:.1f}, "
                         f"{tracks.step_values[-1] * step_length:.1f}] s")
    ego_rows = np.flatnonzero(vid == ego)
    n_ok = int(tracks.valid[win][ego_rows].sum())
    if n_ok != hh + ff + 1:
        raise SceneError("ego_invalid_in_window",
                         f"scene {scene_id}: ego {ego_id!r} valid on {n_ok} of {hh + ff + 1} steps of the window")

    # Pose at t0 and the agents (types.select_agents: the rule the live harness uses too).
    e = win.start + int(ego_now[0])
    origin = np.array([tracks.x[e], tracks.y[e]])
    heading = float(tracks.yaw[e])
    others = now[vid[now] != ego]
    others = others[np.argsort(tracks.name_rank[vid[others]], kind="stable")]  # ties broken by vehicle id
    rows_now = win.start + others
    pick = types.select_agents(origin, np.column_stack([tracks.x[rows_now], tracks.y[rows_now]]),
                               scene_cfg.radius, scene_cfg.max_agents)
    agent_rows = np.concatenate([[e], rows_now[pick]])  # rows at t0, agent 0 = ego
    agent_codes = tracks.vid[agent_rows]
    a = agent_rows.size

    # Scatter the window's rows of the chosen agents into (A, H + 1 + F) arrays.
    lut = np.full(tracks.vehicle_names.size, -1, dtype=np.int32)
    lut[agent_codes] = np.arange(a, dtype=np.int32)
    agent_of_row = lut[vid]
    sel = np.flatnonzero(agent_of_row >= 0)
    ai = agent_of_row[sel]
    si = step[sel] - (k0 - hh)
    rows = win.start + sel
    total = hh + 1 + ff
    cos, sin = math.cos(heading), math.sin(heading)
    dx = tracks.x[rows] - origin[0]
    dy = tracks.y[rows] - origin[1]
    valid = np.zeros((a, total), dtype=bool)
    xy = np.zeros((a, total, 2), dtype=np.float32)
    yaw = np.zeros((a, total), dtype=np.float32)
    speed = np.zeros((a, total), dtype=np.float32)
    signals = np.zeros((a, total), dtype=np.int32)
    lane_at = np.full((a, total), -1, dtype=np.int32)  # codes into tracks.lane_names
    ok = tracks.valid[rows]
    ai, si = ai[ok], si[ok]
    valid[ai, si] = True
    signals[ai, si] = tracks.signals[rows][ok]
    lane_at[ai, si] = tracks.lane[rows][ok]
    xy[ai, si, 0] = (cos * dx + sin * dy)[ok]
    xy[ai, si, 1] = (-sin * dx + cos * dy)[ok]
    yaw[ai, si] = wrap_angle(tracks.yaw[rows] - heading)[ok]
    speed[ai, si] = tracks.speed[rows][ok]
    # The ego is exactly at the origin heading +x at t0 (no round-off from the subtraction).
    xy[0, hh] = 0.0
    yaw[0, hh] = 0.0

    def past(arr: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(arr[:, : hh + 1])

    def future(arr: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(arr[:, hh + 1:])

    lane_codes = tracks.lane[agent_rows]
    agent_lane = np.array([tracks.lane_names[c] if c >= 0 else "" for c in lane_codes], dtype=object)
    graph = _scene_lane_graph(lanes, origin, heading, scene_cfg)
    agent_length = tracks.length[agent_rows].astype(np.float64)
    hist_node = nodes_of_agents(lane_at[:, : hh + 1], tracks.lane_names, xy[:, : hh + 1], graph["node_lane"],
                                graph["node_ctr"], scene_cfg.lane_segment_length + 0.5 * agent_length + 2.0)
    if tls is not None:
        if abs(tls.step_length - step_length) > 1e-9:
            raise ValueError(f"step_length {step_length} s differs from the traffic lights' {tls.step_length} s")
        graph["node_tl_state"], graph["node_tl_since"] = tls.node_arrays(graph["node_lane"], k0, hh)
    scene = Scene(
        scene_id=scene_id, scenario=scenario, seed=int(seed), t0=float(t0), ego_id=ego_id,
        origin=origin, heading=heading,
        agent_ids=np.asarray(tracks.vehicle_names[agent_codes], dtype=object),
        hist_xy=past(xy), hist_yaw=past(yaw), hist_speed=past(speed), hist_valid=past(valid),
        fut_xy=future(xy), fut_yaw=future(yaw), fut_valid=future(valid),
        agent_size=np.column_stack([tracks.length[agent_rows], tracks.width[agent_rows]]).astype(np.float32),
        agent_type=tracks.vclass[agent_rows].astype(np.int64), agent_lane=agent_lane,
        hist_signals=past(signals), hist_node=hist_node,
        **graph,
    )
    return scene.validate()


def nodes_of_agents(lane_code: np.ndarray, lane_names: np.ndarray, xy: np.ndarray, node_lane: np.ndarray,
                    node_ctr: np.ndarray, max_dist: np.ndarray | float) -> np.ndarray:
    """(A, T) int64: at each step the node of the agent's lane nearest to its centre (``Scene.hist_node``).

    lane_code (A, T) codes into ``lane_names`` (-1 unknown or invalid step); xy (A, T, 2) [m] centres in the
    scene frame; node_lane (N,) / node_ctr (N, 2) the scene's nodes. -1 where the lane has no node in the
    scene or its nearest node is farther than ``max_dist`` [m] (per agent (A,) or one value): the lane of a
    SUMO vehicle is its front bumper's, so at a lane boundary the centre can be a few metres behind it.
    """
    a, t = lane_code.shape
    out = np.full((a, t), -1, dtype=np.int64)
    n = node_lane.shape[0]
    if n == 0 or a == 0:
        return out
    scene_code, scene_lanes = pd.factorize(np.asarray(node_lane, dtype=object))
    code_of = {str(name): i for i, name in enumerate(scene_lanes)}
    used = np.unique(lane_code[lane_code >= 0])
    to_scene = np.full(int(lane_code.max()) + 2 if used.size else 1, -1, dtype=np.int64)
    for c in used:
        to_scene[c] = code_of.get(str(lane_names[c]), -1)
    q = to_scene[lane_code]  # -1 -> to_scene[-1] = -1 (the spare last slot)
    ai, ti = np.nonzero(q >= 0)
    if ai.size == 0:
        return out
    order = np.argsort(scene_code, kind="stable")
    counts = np.bincount(scene_code, minlength=len(scene_lanes))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    width = int(counts.max())
    table = np.full((len(scene_lanes), width), -1, dtype=np.int64)  # nodes of each lane, padded
    slot = np.arange(n) - starts[scene_code[order]]
    table[scene_code[order], slot] = order
    cand = table[q[ai, ti]]  # (Q, width)
    d2 = ((node_ctr[np.maximum(cand, 0)] - xy[ai, ti][:, None, :]) ** 2).sum(-1)
    d2 = np.where(cand >= 0, d2, np.inf)
    k = d2.argmin(1)
    best = cand[np.arange(cand.shape[0]), k]
    limit = np.broadcast_to(np.asarray(max_dist, dtype=np.float64), (a,))[ai]
    near = d2[np.arange(cand.shape[0]), k] <= limit * limit
    out[ai[near], ti[near]] = best[near]
    return out


def _scene_lane_graph(lanes: LaneSegments, origin: np.ndarray, heading: float,
                      cfg: SceneConfig) -> dict[str, Any]:
    """The segments within ``cfg.radius`` of ``origin``, their edges and dilated scales, ego frame."""
    keep = lanes.nodes_within(origin, cfg.radius)
    n = keep.size
    local = np.full(lanes.num_nodes, -1, dtype=np.int64)
    local[keep] = np.arange(n)

    def restrict(e: np.ndarray) -> np.ndarray:
        m = local[e]
        m = m[(m >= 0).all(1)] if m.size else np.zeros((0, 2), np.int64)
        return np.ascontiguousarray(m, dtype=np.int64)

    cos, sin = math.cos(heading), math.sin(heading)
    rot = np.array([[cos, -sin], [sin, cos]])  # world = rot @ local; local = world @ rot
    start = (lanes.node_start[keep] - origin) @ rot
    end = (lanes.node_end[keep] - origin) @ rot
    return dict(
        node_lane=np.asarray(lanes.lane_names[lanes.node_lane[keep]], dtype=object),
        node_ctr=(0.5 * (start + end)).astype(np.float32),
        node_vec=(end - start).astype(np.float32),
        node_width=lanes.node_width[keep], node_speed_limit=lanes.node_speed_limit[keep],
        node_is_junction=lanes.node_is_junction[keep], node_tl_controlled=lanes.node_tl_controlled[keep],
        suc_edges=dilated_successors(restrict(lanes.suc), n, cfg.dilation_scales),
        left_edges=restrict(lanes.left), right_edges=restrict(lanes.right),
    )
