"""Recorded (or live) traffic + lane graph -> ego-centric scene arrays (:class:`types.Scene`).

Two inputs, each indexed once and then sliced per scene:

- :class:`Tracks`: vehicle states on the step grid, sorted by step, with per-step row offsets, so a
  scene's window [t0 - H dt, t0 + F dt] is one contiguous slice found by binary search. Built from a
  recorded ``vehicles.parquet`` (:meth:`Tracks.from_frame`) or from states polled live
  (:meth:`Tracks.from_arrays`, :func:`tracks_from_polls`); :func:`build_scene` has one code path for all.
- :class:`LaneGraph`: every vehicle lane of the net resampled once into centreline segments (the map
  nodes), with successor and left / right edges between nodes in world coordinates. A scene keeps the
  segments that come within the radius of the ego (lanes are clipped to the disc, so a long edge does not
  bring hundreds of far nodes) and computes the dilated successor scales on that subgraph.

Agents: every vehicle with a row at t0 (SUMO's vehicles present then, a teleporting one included, its
invalid steps masked) within the radius, chosen by :func:`types.select_agents` after ordering the
candidates by vehicle id, so ties in distance do not depend on row order.

The dataset on disk is :mod:`attnimp_sumo.scenes.shards`; building it from run folders, :mod:`attnimp_sumo.scenes.dataset`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common import scene as types
from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.geometry import wrap_angle
from attnimp_sumo.common.scene import VCLASS_CODES, VCLASS_OTHER, Scene
from attnimp_sumo.common.schemas import LANE_COLUMNS, VEHICLE_COLUMNS

# The columns of schemas.VEHICLE_COLUMNS a scene uses (accel, lane_pos, signals are not read).
TRACK_COLUMNS = ("t", "vehicle_id", "x", "y", "yaw", "speed", "length", "width", "vclass", "lane_id", "valid")


class SceneError(ValueError):
    """A scene that cannot be built; ``reason`` is a short key counted in ``build_report.json``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# ============================================================================================ tracks


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Vehicle states on the step grid, sorted by step. Shapes: M rows.

    step (M,) int64: round(t / step_length); vid (M,) int32: index into ``vehicle_names``;
    x, y [m], yaw [rad] (M,) float64 (vehicle centre, world frame); speed [m/s], length, width [m]
    (M,) float32; vclass (M,) int64: VCLASS_CODES; lane (M,) int32: index into ``lane_names``
    (-1 = unknown); valid (M,) bool. ``step_values`` (S,) the distinct steps present and
    ``step_offsets`` (S + 1,) their row ranges.
    """

    step_length: float
    step: np.ndarray
    vid: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    vclass: np.ndarray
    lane: np.ndarray
    valid: np.ndarray
    vehicle_names: np.ndarray
    lane_names: np.ndarray
    step_values: np.ndarray
    step_offsets: np.ndarray

    @property
    def num_rows(self) -> int:
        return int(self.step.shape[0])

    @classmethod
    def from_arrays(cls, *, t: np.ndarray, vehicle_id: Sequence[str] | np.ndarray, x: np.ndarray,
                    y: np.ndarray, yaw: np.ndarray, speed: np.ndarray, length: np.ndarray,
                    width: np.ndarray, vclass: Sequence[str] | np.ndarray,
                    lane_id: Sequence[str] | np.ndarray, valid: np.ndarray,
                    step_length: float) -> Tracks:
        """Tracks from flat per-row arrays (any order): the live co-simulation's entry point.

        t [s] (M,), vehicle_id (M,) str, x, y [m] centre, yaw [rad], speed [m/s], length, width [m],
        vclass (M,) SUMO vClass str, lane_id (M,) str, valid (M,) bool.
        """
        vid_codes, vnames = pd.factorize(np.asarray(vehicle_id, dtype=object), sort=True)
        lane_codes, lnames = pd.factorize(np.asarray(lane_id, dtype=object), sort=True)
        vc_codes, vc_names = pd.factorize(np.asarray(vclass, dtype=object))
        return cls._build(step_length, np.asarray(t, dtype=np.float64), vid_codes, np.asarray(vnames, dtype=object),
                          x, y, yaw, speed, length, width, vc_codes, np.asarray(vc_names, dtype=object),
                          lane_codes, np.asarray(lnames, dtype=object), valid)

    @classmethod
    def from_frame(cls, df: pd.DataFrame, step_length: float) -> Tracks:
        """Tracks from a vehicles table (columns :data:`schemas.VEHICLE_COLUMNS`; categorical string
        columns, as :func:`read_vehicles` gives, are used without decoding)."""
        missing = [c for c in TRACK_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"vehicles table: missing column(s) {missing}; expected {list(VEHICLE_COLUMNS)}")

        def codes(col: str) -> tuple[np.ndarray, np.ndarray]:
            s = df[col]
            if isinstance(s.dtype, pd.CategoricalDtype):
                return s.cat.codes.to_numpy(), np.asarray(s.cat.categories, dtype=object)
            c, names = pd.factorize(s.to_numpy(dtype=object), sort=True)
            return c, np.asarray(names, dtype=object)

        vid_codes, vnames = codes("vehicle_id")
        lane_codes, lnames = codes("lane_id")
        vc_codes, vc_names = codes("vclass")
        return cls._build(step_length, df["t"].to_numpy(np.float64), vid_codes, vnames,
                          df["x"].to_numpy(), df["y"].to_numpy(), df["yaw"].to_numpy(), df["speed"].to_numpy(),
                          df["length"].to_numpy(), df["width"].to_numpy(), vc_codes, vc_names,
                          lane_codes, lnames, df["valid"].to_numpy(bool))

    @classmethod
    def _build(cls, step_length: float, t: np.ndarray, vid: np.ndarray, vnames: np.ndarray, x: Any, y: Any,
               yaw: Any, speed: Any, length: Any, width: Any, vc_codes: np.ndarray, vc_names: np.ndarray,
               lane_codes: np.ndarray, lnames: np.ndarray, valid: Any) -> Tracks:
        if not step_length > 0:
            raise ValueError(f"step_length: expected > 0 s, got {step_length}")
        step = np.rint(t / step_length).astype(np.int64)
        vid = np.asarray(vid, dtype=np.int32)
        # Sort once by step (stable); a recording is usually in step order already, then nothing moves.
        order = slice(None) if step.size < 2 or bool(np.all(np.diff(step) >= 0)) else np.argsort(step, kind="stable")
        step = step[order]
        vid = vid[order]
        key = np.sort(step * (int(vid.max()) + 1 if vid.size else 1) + vid)
        if key.size > 1 and np.any(key[1:] == key[:-1]):
            raise ValueError("vehicles table: a vehicle has two rows at one time step")
        vclass_map = np.array([VCLASS_CODES.get(str(n), VCLASS_OTHER) for n in vc_names] + [VCLASS_OTHER],
                              dtype=np.int64)
        # An empty lane id ("" = unknown) is code -1, like a missing value.
        lane_codes = np.asarray(lane_codes, dtype=np.int32)
        if lnames.size and "" in set(lnames.tolist()):
            empty = int(np.flatnonzero(lnames == "")[0])
            lane_codes = np.where(lane_codes == empty, -1, lane_codes).astype(np.int32)
        step_values, first = np.unique(step, return_index=True)
        step_offsets = np.append(first, step.size).astype(np.int64)

        def f64(a: Any) -> np.ndarray:
            return np.asarray(a, dtype=np.float64)[order]

        def f32(a: Any) -> np.ndarray:
            return np.asarray(a, dtype=np.float32)[order]

        return cls(
            step_length=float(step_length), step=step, vid=vid, x=f64(x), y=f64(y), yaw=f64(yaw),
            speed=f32(speed), length=f32(length), width=f32(width),
            vclass=vclass_map[np.asarray(vc_codes, dtype=np.int64)[order]],
            lane=lane_codes[order], valid=np.asarray(valid, dtype=bool)[order],
            vehicle_names=vnames, lane_names=lnames, step_values=step_values, step_offsets=step_offsets,
        )

    def rows_between(self, k_lo: int, k_hi: int) -> slice:
        """Row slice of steps k_lo..k_hi (inclusive)."""
        i = int(np.searchsorted(self.step_values, k_lo, side="left"))
        j = int(np.searchsorted(self.step_values, k_hi, side="right"))
        return slice(int(self.step_offsets[i]), int(self.step_offsets[j]))

    @functools.cached_property
    def name_rank(self) -> np.ndarray:
        """(V,) int64: the rank of each vehicle code's name in sorted order (a row-order-free tie-break)."""
        rank = np.empty(self.vehicle_names.size, dtype=np.int64)
        rank[np.argsort(self.vehicle_names.astype(str), kind="stable")] = np.arange(self.vehicle_names.size)
        return rank

    @functools.cached_property
    def _code_of(self) -> dict[str, int]:
        return {str(n): i for i, n in enumerate(self.vehicle_names)}

    def vehicle_code(self, vehicle_id: str) -> int:
        """Code of ``vehicle_id`` (-1 when the tracks never saw it)."""
        return self._code_of.get(vehicle_id, -1)


def read_vehicles(path: str | Path) -> pd.DataFrame:
    """Read the :data:`TRACK_COLUMNS` of ``vehicles.parquet``, string columns as categoricals (a run of
    millions of rows stays a few hundred MB); refuses a file without the contract's columns."""
    import pyarrow.parquet as pq

    p = Path(path)
    try:
        schema = pq.read_schema(p)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one user-facing line
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    missing = [c for c in VEHICLE_COLUMNS if c not in schema.names]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; expected {list(VEHICLE_COLUMNS)}")
    table = pq.read_table(p, columns=list(TRACK_COLUMNS), read_dictionary=["vehicle_id", "vclass", "lane_id"])
    return table.to_pandas()


def tracks_from_polls(polls: Sequence[tuple[float, Sequence[str], dict[str, np.ndarray]]],
                      static: dict[str, tuple[float, float, str]], step_length: float) -> Tracks:
    """Tracks from states polled live, step by step (the co-simulation's path to :func:`build_scene`).

    ``polls``: one (t [s], ids, state) per step, ``state`` as :meth:`sim.SumoSession.poll` returns it
    (x, y [m] centre, yaw [rad], speed [m/s], lane_id, valid; a vehicle not in the simulation has
    valid False and is left out, as a recording has no row for it). An optional boolean ``invalid``
    entry marks steps around a teleport (the recorder's ``valid = False``). ``static``: vehicle id ->
    (length [m], width [m], vClass), e.g. :meth:`sim.SumoSession.static_of`.
    """
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "id", "x", "y", "yaw", "speed", "lane", "valid")}
    for t, ids, st in polls:
        present = np.asarray(st["valid"], dtype=bool)
        ids_p = np.asarray(ids, dtype=object)[present]
        cols["t"].append(np.full(ids_p.size, float(t)))
        cols["id"].append(ids_p)
        for k in ("x", "y", "yaw", "speed"):
            cols[k].append(np.asarray(st[k], dtype=np.float64)[present])
        cols["lane"].append(np.asarray(st["lane_id"], dtype=object)[present])
        bad = np.asarray(st.get("invalid", np.zeros(present.size, bool)), dtype=bool)[present]
        cols["valid"].append(~bad)
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    ids_all = cat["id"].astype(object)
    try:
        stat = [static[str(v)] for v in ids_all]
    except KeyError as e:
        raise ValueError(f"tracks_from_polls: no static values (length, width, vClass) for vehicle {e}") from None
    return Tracks.from_arrays(
        t=cat["t"], vehicle_id=ids_all, x=cat["x"], y=cat["y"], yaw=cat["yaw"], speed=cat["speed"],
        length=np.array([s[0] for s in stat], dtype=np.float32), width=np.array([s[1] for s in stat], dtype=np.float32),
        vclass=np.array([s[2] for s in stat], dtype=object), lane_id=cat["lane"].astype(object),
        valid=cat["valid"].astype(bool), step_length=step_length)


# ======================================================================================== lane graph


@dataclasses.dataclass(frozen=True)
class LaneGraph:
    """The net's vehicle lanes as centreline segments (world frame). Shapes: N nodes, L lanes.

    node_lane (N,) int32 index into ``lane_names``; node_start, node_end (N, 2) float64 [m];
    node_width, node_speed_limit (N,) float32 [m], [m/s]; node_is_junction, node_tl_controlled (N,) bool;
    suc (E, 2) int64 one-hop successor pairs (consecutive segments of a lane, and the last segment of a
    lane -> the first of each successor lane); left, right (E, 2) int64 (node -> nearest node of the
    left / right neighbour lane).
    """

    segment_length: float
    lane_names: np.ndarray
    node_lane: np.ndarray
    node_start: np.ndarray
    node_end: np.ndarray
    node_width: np.ndarray
    node_speed_limit: np.ndarray
    node_is_junction: np.ndarray
    node_tl_controlled: np.ndarray
    suc: np.ndarray
    left: np.ndarray
    right: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.node_lane.shape[0])

    @classmethod
    def from_frame(cls, lanes: pd.DataFrame, segment_length: float) -> LaneGraph:
        """Resample every lane that allows vehicles (columns :data:`schemas.LANE_COLUMNS`) into segments
        of about ``segment_length`` [m] (at least one per lane)."""
        missing = [c for c in LANE_COLUMNS if c not in lanes.columns]
        if missing:
            raise ValueError(f"lanes table: missing column(s) {missing}; expected {list(LANE_COLUMNS)}")
        if not segment_length > 0:
            raise ValueError(f"scene.lane_segment_length: expected > 0 m, got {segment_length}")
        use = lanes[lanes["allows_vehicles"].to_numpy(bool)]
        names = use["lane_id"].astype(str).to_numpy(dtype=object)
        lane_index = {n: i for i, n in enumerate(names)}
        starts, ends, lane_of = [], [], []
        first = np.zeros(len(names), dtype=np.int64)
        last = np.zeros(len(names), dtype=np.int64)
        n = 0
        for i, (sx, sy) in enumerate(zip(use["shape_x"], use["shape_y"], strict=True)):
            pts = np.column_stack([np.asarray(sx, dtype=np.float64), np.asarray(sy, dtype=np.float64)])
            if pts.shape[0] == 0:
                raise ValueError(f"lanes table: lane {names[i]!r} has an empty shape")
            seg = _resample(pts, segment_length)
            k = seg.shape[0] - 1
            starts.append(seg[:-1])
            ends.append(seg[1:])
            lane_of.append(np.full(k, i, dtype=np.int32))
            first[i], last[i] = n, n + k - 1
            n += k
        node_lane = np.concatenate(lane_of) if lane_of else np.zeros(0, np.int32)
        node_start = np.concatenate(starts) if starts else np.zeros((0, 2))
        node_end = np.concatenate(ends) if ends else np.zeros((0, 2))

        def per_node(col: str, dtype: Any) -> np.ndarray:
            return use[col].to_numpy(dtype)[node_lane]

        # Successors: consecutive segments of one lane, then lane ends -> successor lane starts.
        same = node_lane[1:] == node_lane[:-1]
        within = np.flatnonzero(same)
        pairs = [np.column_stack([within, within + 1])]
        for i, succs in enumerate(use["successors"]):
            for s in (succs if succs is not None else ()):
                j = lane_index.get(str(s))
                if j is not None:
                    pairs.append(np.array([[last[i], first[j]]]))
        suc = np.unique(np.concatenate(pairs).astype(np.int64), axis=0) if n else np.zeros((0, 2), np.int64)

        mids = 0.5 * (node_start + node_end)

        def neighbour_edges(col: str) -> np.ndarray:
            out = []
            for i, nb in enumerate(use[col]):
                j = lane_index.get(str(nb)) if nb else None
                if j is None or j == i:
                    continue
                a = np.arange(first[i], last[i] + 1)
                b = np.arange(first[j], last[j] + 1)
                d = ((mids[a, None, :] - mids[None, b, :]) ** 2).sum(-1)
                out.append(np.column_stack([a, b[np.argmin(d, axis=1)]]))
            return np.concatenate(out).astype(np.int64) if out else np.zeros((0, 2), np.int64)

        return cls(
            segment_length=float(segment_length), lane_names=names, node_lane=node_lane,
            node_start=node_start, node_end=node_end,
            node_width=per_node("width", np.float32), node_speed_limit=per_node("speed_limit", np.float32),
            node_is_junction=per_node("is_internal", bool), node_tl_controlled=per_node("tl_controlled", bool),
            suc=suc, left=neighbour_edges("left"), right=neighbour_edges("right"),
        )

    @functools.cached_property
    def _geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        ab = self.node_end - self.node_start
        half = 0.5 * float(np.hypot(*ab.T).max()) if self.num_nodes else 0.0
        return 0.5 * (self.node_start + self.node_end), ab, np.maximum((ab ** 2).sum(1), 1e-12), half

    def nodes_within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the segments that come within ``radius`` [m] of point ``xy`` (2,), ascending."""
        mid, ab, denom, half = self._geometry
        r = radius + half  # a segment within radius has its middle within radius + half its length
        near = np.flatnonzero((np.abs(mid[:, 0] - xy[0]) <= r) & (np.abs(mid[:, 1] - xy[1]) <= r))
        a = self.node_start[near]
        u = np.clip(((xy - a) * ab[near]).sum(1) / denom[near], 0.0, 1.0)
        d2 = ((a + u[:, None] * ab[near] - xy) ** 2).sum(1)
        return near[d2 <= radius * radius]


def _resample(pts: np.ndarray, segment_length: float) -> np.ndarray:
    """A polyline (P, 2) [m] -> K + 1 equally spaced points along it, K = max(1, round(len / seg))."""
    step = np.hypot(*np.diff(pts, axis=0).T) if pts.shape[0] > 1 else np.zeros(0)
    keep = np.concatenate([[True], step > 1e-9])
    pts = pts[keep]
    if pts.shape[0] == 1:
        return np.vstack([pts, pts])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    k = max(1, int(round(cum[-1] / segment_length)))
    s = np.linspace(0.0, cum[-1], k + 1)
    return np.column_stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])])


def read_lanes(path: str | Path) -> pd.DataFrame:
    """Read ``lanes.parquet``, refusing a file without the contract's columns."""
    p = Path(path)
    try:
        df = pd.read_parquet(p)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    missing = [c for c in LANE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; expected {list(LANE_COLUMNS)}")
    return df


def _compose(p: np.ndarray, q: np.ndarray, n: int) -> np.ndarray:
    """Pairs (u, w) with (u, v) in ``p`` and (v, w) in ``q``: a relational join, unique, sorted."""
    if p.shape[0] == 0 or q.shape[0] == 0:
        return np.zeros((0, 2), np.int64)
    qs = q[np.argsort(q[:, 0], kind="stable")]
    lo = np.searchsorted(qs[:, 0], p[:, 1], side="left")
    cnt = np.searchsorted(qs[:, 0], p[:, 1], side="right") - lo
    total = int(cnt.sum())
    rep = np.repeat(np.arange(p.shape[0]), cnt)
    idx = np.repeat(lo, cnt) + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    key = np.unique(p[rep, 0] * n + qs[idx, 1])
    return np.column_stack([key // n, key % n]).astype(np.int64)


def dilated_successors(suc: np.ndarray, n: int, scales: Sequence[int]) -> dict[int, np.ndarray]:
    """{scale: (E, 2) int64} pairs (u, v) with v reachable from u in exactly ``scale`` successor hops.

    ``suc`` (E, 2) one-hop pairs among ``n`` nodes. Boolean powers of the adjacency by repeated squaring,
    done as joins of edge lists (the graph is a few chains per lane: far sparser than a sparse-matrix
    product needs). Pairs sorted by (u, v).
    """
    one = np.unique(np.asarray(suc, dtype=np.int64).reshape(-1, 2) @ np.array([n, 1]))
    squares = [np.column_stack([one // n, one % n]).astype(np.int64)]  # squares[i]: 2^i hops
    out: dict[int, np.ndarray] = {}
    for s in sorted({int(s) for s in scales}):
        while (1 << (len(squares) - 1)) < s:
            squares.append(_compose(squares[-1], squares[-1], n))
        acc = None
        for bit in range(s.bit_length()):
            if s >> bit & 1:
                acc = squares[bit] if acc is None else _compose(acc, squares[bit], n)
        out[s] = acc
    return {int(s): out[int(s)] for s in scales}


# ============================================================================================ scenes


def build_scene(tracks: Tracks | pd.DataFrame, lanes: LaneGraph | pd.DataFrame, ego_id: str, t0: float, *,
                scenario: str, seed: int, horizon: HorizonConfig, scene_cfg: SceneConfig,
                step_length: float) -> Scene:
    """The ego-centric scene of ``ego_id`` at ``t0`` [s] (docs/DESIGN.md, Scene), validated.

    ``tracks`` covers at least the window [t0 - H dt, t0 + F dt] (more is fine: the window is sliced by
    step); a DataFrame is indexed on the fly (index a whole run once with :meth:`Tracks.from_frame`).
    ``lanes`` is the lane graph (a DataFrame of :data:`schemas.LANE_COLUMNS` is resampled on the fly).
    Raises :class:`SceneError` (a ValueError with a ``reason``) when the ego is unknown, absent at t0 or
    not valid over the whole window.
    """
    if isinstance(tracks, pd.DataFrame):
        tracks = Tracks.from_frame(tracks, step_length)
    if isinstance(lanes, pd.DataFrame):
        lanes = LaneGraph.from_frame(lanes, scene_cfg.lane_segment_length)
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
    ok = tracks.valid[rows]
    ai, si = ai[ok], si[ok]
    valid[ai, si] = True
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
    scene = Scene(
        scene_id=scene_id, scenario=scenario, seed=int(seed), t0=float(t0), ego_id=ego_id,
        origin=origin, heading=heading,
        agent_ids=np.asarray(tracks.vehicle_names[agent_codes], dtype=object),
        hist_xy=past(xy), hist_yaw=past(yaw), hist_speed=past(speed), hist_valid=past(valid),
        fut_xy=future(xy), fut_yaw=future(yaw), fut_valid=future(valid),
        agent_size=np.column_stack([tracks.length[agent_rows], tracks.width[agent_rows]]).astype(np.float32),
        agent_type=tracks.vclass[agent_rows].astype(np.int64), agent_lane=agent_lane,
        **graph,
    )
    return scene.validate()


def _scene_lane_graph(lanes: LaneGraph, origin: np.ndarray, heading: float,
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
