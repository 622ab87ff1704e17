"""The ego-centric scene, the hand-off type between the dataset, the model and the scorers; the scene id;
the agent-selection rule the scene builder and the counterfactual harness share; vClass codes.

Numpy only (no torch, no libsumo). The files the stages exchange are in :mod:`attnimp_sumo.common.schemas`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Agent type codes of a scene (from SUMO's vClass); anything else is OTHER.
VCLASS_CODES: dict[str, int] = {"passenger": 0, "delivery": 1, "truck": 2, "bus": 3, "coach": 3, "trailer": 2,
                                "motorcycle": 4, "moped": 4, "bicycle": 5, "taxi": 0, "evehicle": 0}
VCLASS_OTHER = 6
NUM_VCLASS_CODES = 7


# Traffic-light state codes of a lane node (``Scene.node_tl_state``), from SUMO's signal letters
# (``schemas.TLS_LETTERS``): 0 no signal (the lane is not controlled), 1 red, 2 yellow or red+yellow,
# 3 green without priority (g) or the right-turn arrow (s), 4 green with priority (G), 5 off (o, O).
TL_NONE, TL_RED, TL_YELLOW, TL_GREEN_MINOR, TL_GREEN_MAJOR, TL_OFF = 0, 1, 2, 3, 4, 5
TL_LETTER_CODES: dict[str, int] = {"r": TL_RED, "y": TL_YELLOW, "u": TL_YELLOW, "g": TL_GREEN_MINOR,
                                   "s": TL_GREEN_MINOR, "G": TL_GREEN_MAJOR, "o": TL_OFF, "O": TL_OFF}
#: How permissive a code is, for the "most permissive link" rule of an incoming lane (higher = more):
#: no signal < red < yellow < off (junction rules) < green minor < green major.
TL_PERMISSIVENESS = (0, 1, 2, 4, 5, 3)
#: ``node_tl_since`` looks back at most this far [s] (and no further than the first recorded step).
TL_SINCE_MAX = 60.0

# SUMO's signal bits (``vehicle.getSignals``, the ``signals`` column of vehicles.parquet) a scene's
# ``hist_signals`` keeps as they are; the model reads these three.
SIGNAL_BLINKER_RIGHT, SIGNAL_BLINKER_LEFT, SIGNAL_BRAKELIGHT = 1, 2, 8

#: The inputs a scene carries beyond positions, sizes, types and the static lane graph, by name: a
#: dataset lists those it was built with (``[dataset] features`` of its config.toml) and a checkpoint
#: those its model reads (``[model] inputs``); a model is refused a dataset that lacks one of its inputs.
#: ``tl_state``: node_tl_state / node_tl_since; ``signals``: hist_signals; ``lanes``: hist_node.
SCENE_FEATURES = ("tl_state", "signals", "lanes")

#: The per-agent fields of a :class:`Scene` (first axis A): what dropping an agent slices, what a shard
#: concatenates. The per-node fields (first axis N) likewise.
AGENT_FIELDS = ("agent_ids", "hist_xy", "hist_yaw", "hist_speed", "hist_valid", "fut_xy", "fut_yaw",
                "fut_valid", "agent_size", "agent_type", "agent_lane", "hist_signals", "hist_node")
NODE_FIELDS = ("node_lane", "node_ctr", "node_vec", "node_width", "node_speed_limit", "node_is_junction",
               "node_tl_controlled", "node_tl_state", "node_tl_since")


def family_of(scenario: str) -> str:
    """Scenario family from its name: ``grid-s3`` -> ``grid`` (a family of ``sumo_scenarios``); a name of no
    generated family is ``imported``."""
    from sumo_scenarios.families import FAMILIES

    head = str(scenario).split("-", 1)[0].split("_", 1)[0]
    return head if head in FAMILIES else "imported"


def make_scene_id(scenario: str, seed: int, t0: float, ego_id: str) -> str:
    """The one scene key every stage uses: ``scenario/seed/t0 in deciseconds/ego``."""
    return f"{scenario}/s{seed}/t{round(t0 * 10):07d}/{ego_id}"


@dataclasses.dataclass(frozen=True)
class Scene:
    """One ego-centric scene: agents and lane graph in the ego frame at t0.

    Frame: origin at the ego's centre at t0, +x along the ego's heading at t0 (``origin``, ``heading``
    give the world pose, so ``world = R(heading) @ local + origin``). Agent 0 is always the ego.
    Shapes: A agents, H = history_steps + 1 (the last history step is t0), F = future_steps,
    N lane nodes (centreline segments), E_* edges (pairs of node indices, int64).

    Agents
      agent_ids (A,) str: SUMO vehicle ids.
      hist_xy (A, H, 2) float32 [m]; hist_yaw (A, H) float32 [rad]; hist_speed (A, H) float32 [m/s];
      hist_valid (A, H) bool. Invalid steps hold zeros, never NaN.
      fut_xy (A, F, 2) float32 [m]; fut_yaw (A, F) float32 [rad]; fut_valid (A, F) bool.
      agent_size (A, 2) float32 [m] (length, width); agent_type (A,) int64 (VCLASS_CODES).
      agent_lane (A,) str: SUMO lane id at t0 ("" if unknown).
      hist_signals (A, H) int32: SUMO's signal bit set at each history step (blinker right 1, left 2,
      brake light 8, ...; 0 on invalid steps).
      hist_node (A, H) int64: the lane node the agent is on at each history step: among the nodes of its
      SUMO lane at that step (internal junction lanes included), the one whose centre is nearest to the
      agent's centre; -1 when the step is invalid, the lane unknown or none of its nodes in the scene.
    Lane graph
      node_lane (N,) str: the SUMO lane each segment belongs to.
      node_ctr (N, 2) float32 [m]: segment centre; node_vec (N, 2) float32 [m]: segment end - start.
      node_width (N,) float32 [m]; node_speed_limit (N,) float32 [m/s];
      node_is_junction (N,) bool; node_tl_controlled (N,) bool.
      node_tl_state (N, H) int8: the node's traffic-light code at each history step (TL_* codes: 0 no
      signal, 1 red, 2 yellow / red+yellow, 3 green minor (g, s), 4 green major (G), 5 off (o, O)).
      A junction lane takes the state of its link (the connection whose via lane it is, or continues);
      an incoming lane of links the most permissive state of its links (TL_PERMISSIVENESS).
      node_tl_since (N,) float32 [s]: at t0, the time since the node's code last changed (the first
      step of its current run, looked back at most TL_SINCE_MAX s and not before the first recorded
      step: so the value is capped); 0 for a node without a signal. Both are zeros in scenes built
      without traffic-light input (and in shards written before these fields existed; likewise
      hist_signals is zeros and hist_node -1 there).
      suc_edges {scale: (E, 2)} int64: (u, v) where v is ``scale`` successor hops from u along lanes
      (predecessor edges are the same pairs reversed). left_edges, right_edges (E, 2) int64:
      (u, v) where v is the nearest node of the left / right neighbour lane of u's lane.
    """

    scene_id: str
    scenario: str
    seed: int
    t0: float
    ego_id: str
    origin: np.ndarray
    heading: float
    agent_ids: np.ndarray
    hist_xy: np.ndarray
    hist_yaw: np.ndarray
    hist_speed: np.ndarray
    hist_valid: np.ndarray
    fut_xy: np.ndarray
    fut_yaw: np.ndarray
    fut_valid: np.ndarray
    agent_size: np.ndarray
    agent_type: np.ndarray
    agent_lane: np.ndarray
    node_lane: np.ndarray
    node_ctr: np.ndarray
    node_vec: np.ndarray
    node_width: np.ndarray
    node_speed_limit: np.ndarray
    node_is_junction: np.ndarray
    node_tl_controlled: np.ndarray
    suc_edges: dict[int, np.ndarray]
    left_edges: np.ndarray
    right_edges: np.ndarray
    node_tl_state: np.ndarray | None = None
    node_tl_since: np.ndarray | None = None
    hist_signals: np.ndarray | None = None
    hist_node: np.ndarray | None = None

    def __post_init__(self) -> None:
        n, h = self.node_ctr.shape[0], self.hist_xy.shape[1]
        a = self.hist_xy.shape[0]
        if self.hist_signals is None:
            object.__setattr__(self, "hist_signals", np.zeros((a, h), dtype=np.int32))
        if self.hist_node is None:
            object.__setattr__(self, "hist_node", np.full((a, h), -1, dtype=np.int64))
        if self.node_tl_state is None:
            object.__setattr__(self, "node_tl_state", np.zeros((n, h), dtype=np.int8))
        if self.node_tl_since is None:
            object.__setattr__(self, "node_tl_since", np.zeros(n, dtype=np.float32))

    @property
    def num_agents(self) -> int:
        return int(self.agent_ids.shape[0])

    @property
    def num_nodes(self) -> int:
        return int(self.node_ctr.shape[0])

    @property
    def history_len(self) -> int:
        return int(self.hist_xy.shape[1])

    @property
    def future_len(self) -> int:
        return int(self.fut_xy.shape[1])

    def validate(self) -> Scene:
        """Check shapes, dtypes and the ego-at-origin invariant; raise ValueError naming the field."""
        a, h, f, n = self.num_agents, self.history_len, self.future_len, self.num_nodes
        expect = {
            "agent_ids": (a,), "hist_xy": (a, h, 2), "hist_yaw": (a, h), "hist_speed": (a, h),
            "hist_valid": (a, h), "fut_xy": (a, f, 2), "fut_yaw": (a, f), "fut_valid": (a, f),
            "agent_size": (a, 2), "agent_type": (a,), "agent_lane": (a,), "node_lane": (n,),
            "node_ctr": (n, 2), "node_vec": (n, 2), "node_width": (n,), "node_speed_limit": (n,),
            "node_is_junction": (n,), "node_tl_controlled": (n,), "origin": (2,),
            "node_tl_state": (n, h), "node_tl_since": (n,), "hist_signals": (a, h), "hist_node": (a, h),
        }
        for name, shape in expect.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"scene {self.scene_id}: {name} has shape {got}, expected {shape}")
        for name in ("hist_valid", "fut_valid", "node_is_junction", "node_tl_controlled"):
            if getattr(self, name).dtype != np.bool_:
                raise ValueError(f"scene {self.scene_id}: {name} must be bool")
        if self.node_tl_state.dtype != np.int8 or (n and not (
                (self.node_tl_state >= TL_NONE) & (self.node_tl_state <= TL_OFF)).all()):
            raise ValueError(f"scene {self.scene_id}: node_tl_state must be int8 codes in [{TL_NONE}, {TL_OFF}]")
        if self.node_tl_since.dtype != np.float32 or not (
                np.isfinite(self.node_tl_since).all() and (self.node_tl_since >= 0).all()):
            raise ValueError(f"scene {self.scene_id}: node_tl_since must be finite float32 >= 0 [s]")
        if self.hist_signals.dtype != np.int32:
            raise ValueError(f"scene {self.scene_id}: hist_signals must be int32 (SUMO's signal bits)")
        if self.hist_node.dtype != np.int64 or (self.hist_node.size and (
                self.hist_node.min() < -1 or self.hist_node.max() >= n)):
            raise ValueError(f"scene {self.scene_id}: hist_node must be int64 node indices in [-1, {n})")
        for name in ("hist_xy", "hist_yaw", "hist_speed", "fut_xy", "fut_yaw", "agent_size", "node_ctr", "node_vec"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"scene {self.scene_id}: {name} holds NaN or inf (invalid steps must be zeros)")
        if a < 1 or self.agent_ids[0] != self.ego_id:
            raise ValueError(f"scene {self.scene_id}: agent 0 must be the ego {self.ego_id!r}")
        if not (self.hist_valid[0].all() and self.fut_valid[0].all()):
            raise ValueError(f"scene {self.scene_id}: the ego must be valid over the whole window")
        if np.abs(self.hist_xy[0, -1]).max() > 1e-3 or abs(float(self.hist_yaw[0, -1])) > 1e-4:
            raise ValueError(f"scene {self.scene_id}: the ego is not at the origin heading +x at t0")
        for name, e in [("left_edges", self.left_edges), ("right_edges", self.right_edges),
                        *[(f"suc_edges[{k}]", v) for k, v in self.suc_edges.items()]]:
            if e.ndim != 2 or e.shape[1] != 2 or (e.size and (e.min() < 0 or e.max() >= n)):
                raise ValueError(f"scene {self.scene_id}: {name} must be (E, 2) node indices in [0, {n})")
        return self


def select_agents(ego_xy: np.ndarray, xy: np.ndarray, radius: float, max_agents: int) -> np.ndarray:
    """Indices of the scene's other agents: within ``radius`` [m] of the ego, nearest first, at most
    ``max_agents - 1`` of them (the ego is agent 0 and not among these).

    ``ego_xy`` (2,), ``xy`` (M, 2) centres of the candidates at t0 (the ego excluded by the caller).
    The one rule both the scene builder and the counterfactual harness use, so their agent sets agree.
    Ties in distance are broken by index, so the order is deterministic.
    """
    if xy.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    d = np.hypot(xy[:, 0] - ego_xy[0], xy[:, 1] - ego_xy[1])
    inside = np.flatnonzero(d <= radius)
    order = inside[np.lexsort((inside, d[inside]))]
    return order[: max(0, max_agents - 1)].astype(np.int64)
