"""The map of the scenes: every vehicle lane of the net resampled once into centreline segments (numpy only).

:class:`LaneSegments` holds the segments (the lane nodes of the LaneGCN encoder) with successor and left /
right edges between them in world coordinates; a scene keeps the segments that come within the radius of
its ego (:mod:`attnimp_sumo.scenes.build`) and computes the dilated successor scales on that subgraph
(:func:`dilated_successors`). The lanes table it is built from is ``lanes.parquet``
(:mod:`attnimp_sumo.scenes.lanegraph`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common.schemas import LANE_COLUMNS


@dataclasses.dataclass(frozen=True)
class LaneSegments:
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
    def from_frame(cls, lanes: pd.DataFrame, segment_length: float) -> LaneSegments:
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
