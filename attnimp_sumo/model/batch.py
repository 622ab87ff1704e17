"""Scenes -> a batch of tensors for the predictor (torch, never libsumo).

:func:`collate` concatenates scenes along agents and lane nodes with global indices; each agent's
history is expressed in its own frame at t0 (:func:`_agent_pose`), the input of ActorNet.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch

from attnimp_sumo.common import scene as types
from attnimp_sumo.common.scene import Scene

NODE_META_DIM = 4  # width / 4 [m], speed limit / 15 [m/s], junction flag, traffic-light flag
#: node_tl: one-hot of the signal code at t0 (TL_NONE .. TL_OFF), time since it changed / TL_SINCE_MAX,
#: and whether it changed within the history.
NODE_TL_DIM = types.TL_OFF + 3
#: actor_signals: blinker right, blinker left, brake light (SUMO's bits) per history step.
SIGNAL_CHANNELS = 3
#: actor_lanes: on a junction node, and moved to another lane since the previous step, per history step.
LANE_CHANNELS = 2


EDGE_DIM = 4  # relative position (x, y) [m] + a heading or direction (cos, sin)
#: the lane-membership features of an edge (``lanes`` input): A2M / M2A: the node is on the agent's lane
#: at t0, the node is the agent's node at t0; A2A: j is on i's lane at t0, j's lane is a successor of i's.
LANE_EDGE_DIM = 2


@dataclasses.dataclass
class Batch:
    """Scenes concatenated along agents and lane nodes (torch tensors, CPU).

    S scenes, A agents in all, N nodes in all, H history steps, F future steps. Indices are global.

    agent_offset (S+1,) long: scene s's agents are ``agent_offset[s]:agent_offset[s+1]``; its ego is
        ``agent_offset[s]``. agent_scene (A,) long. node_offset (S+1,), node_scene (N,) likewise.
    actor_input (A, 3, H) float: per step (dx, dy) [m] displacement from the previous step in the agent's
        own frame at t0, and a valid flag (both steps valid); zeros where invalid. Set
        ``requires_grad_()`` on it for input saliency.
    agent_pos (A, 2) [m] centre at t0 in the scene frame; agent_yaw (A,) [rad] heading at t0 in the scene
        frame (the last valid history step if t0 itself is invalid).
    agent_size (A, 2) [m] (length, width); agent_type (A,) long (types.VCLASS_CODES).
    hist_xy (A, H, 2), hist_speed (A, H), hist_yaw (A, H), hist_valid (A, H): the raw history (scene
        frame), for baselines. fut_xy (A, F, 2) [m] scene frame; fut_valid (A, F) bool.
    node_ctr, node_vec (N, 2) [m] scene frame; node_meta (N, 4) (width / 4, speed limit / 15, junction,
        traffic light).
    suc (dict scale -> (2, E) long): row 0 = u, row 1 = v, v is ``scale`` successor hops from u.
    left, right (2, E) long: v is the nearest node of u's left / right neighbour lane.
    scene_ids (S,) list of str; agent_ids (A,) numpy str array.

    The inputs a model may or may not read (``ModelConfig.inputs``; docs/DESIGN.md, "Model inputs"):
    node_tl (N, NODE_TL_DIM) (``tl_state``); actor_signals (A, SIGNAL_CHANNELS, H) (``signals``);
    actor_lanes (A, LANE_CHANNELS, H), agent_node (A,) long (the agent's node at t0, global, -1 none),
    agent_lane (A,) long and node_lane (N,) long (lane codes shared by the batch, -1 unknown), and
    lane_succ (2, P) long: the (lane, successor lane) pairs of the batch's graphs (``lanes``).
    """

    agent_offset: torch.Tensor
    agent_scene: torch.Tensor
    node_offset: torch.Tensor
    node_scene: torch.Tensor
    actor_input: torch.Tensor
    agent_pos: torch.Tensor
    agent_yaw: torch.Tensor
    agent_size: torch.Tensor
    agent_type: torch.Tensor
    hist_xy: torch.Tensor
    hist_speed: torch.Tensor
    hist_yaw: torch.Tensor
    hist_valid: torch.Tensor
    fut_xy: torch.Tensor
    fut_valid: torch.Tensor
    node_ctr: torch.Tensor
    node_vec: torch.Tensor
    node_meta: torch.Tensor
    suc: dict[int, torch.Tensor]
    left: torch.Tensor
    right: torch.Tensor
    scene_ids: list[str]
    agent_ids: np.ndarray
    node_tl: torch.Tensor
    actor_signals: torch.Tensor
    actor_lanes: torch.Tensor
    agent_node: torch.Tensor
    agent_lane: torch.Tensor
    node_lane: torch.Tensor
    lane_succ: torch.Tensor

    @property
    def num_scenes(self) -> int:
        return int(self.agent_offset.shape[0] - 1)

    @property
    def num_agents(self) -> int:
        return int(self.agent_pos.shape[0])

    @property
    def num_nodes(self) -> int:
        return int(self.node_ctr.shape[0])

    @property
    def ego_index(self) -> torch.Tensor:
        """(S,) long: the global index of each scene's ego."""
        return self.agent_offset[:-1]


def _agent_pose(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Centre (A, 2) [m] and heading (A,) [rad] of each agent at its last valid history step (t0 if valid)."""
    valid = scene.hist_valid
    h = valid.shape[1]
    # index of the last valid step; agents with none get t0 (their values are zeros anyway)
    last = np.where(valid.any(1), h - 1 - np.argmax(valid[:, ::-1], axis=1), h - 1)
    rows = np.arange(valid.shape[0])
    return scene.hist_xy[rows, last].astype(np.float32), scene.hist_yaw[rows, last].astype(np.float32)


def _actor_input(scene: Scene, pos: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(A, 3, H): displacement per step in the agent's frame at t0, and its valid flag."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    rel = scene.hist_xy - pos[:, None, :]
    local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)  # (A, H, 2)
    disp = np.zeros_like(local)
    disp[:, 1:] = local[:, 1:] - local[:, :-1]
    ok = np.zeros(scene.hist_valid.shape, dtype=bool)
    ok[:, 1:] = scene.hist_valid[:, 1:] & scene.hist_valid[:, :-1]
    disp[~ok] = 0.0
    return np.concatenate([disp.transpose(0, 2, 1), ok[:, None, :].astype(np.float32)], 1).astype(np.float32)


def _node_tl(scene: Scene) -> np.ndarray:
    """(N, NODE_TL_DIM): the node's signal at t0 one-hot, time since it changed, changed in the history."""
    st = scene.node_tl_state
    n = st.shape[0]
    out = np.zeros((n, NODE_TL_DIM), dtype=np.float32)
    if n == 0:
        return out
    out[np.arange(n), st[:, -1].astype(np.int64)] = 1.0
    out[:, types.TL_OFF + 1] = scene.node_tl_since / types.TL_SINCE_MAX
    out[:, types.TL_OFF + 2] = (st != st[:, -1:]).any(1)
    return out


def _actor_signals(scene: Scene) -> np.ndarray:
    """(A, 3, H): SUMO's right / left blinker and brake-light bits per history step (0 where invalid)."""
    sig = scene.hist_signals * scene.hist_valid
    bits = (types.SIGNAL_BLINKER_RIGHT, types.SIGNAL_BLINKER_LEFT, types.SIGNAL_BRAKELIGHT)
    return np.stack([(sig & b) != 0 for b in bits], 1).astype(np.float32)


def _actor_lanes(scene: Scene, lane_code: np.ndarray) -> np.ndarray:
    """(A, 2, H): on a junction node; on another lane than at the previous step (both known)."""
    node = scene.hist_node
    known = node >= 0
    safe = np.maximum(node, 0)
    junction = known & scene.node_is_junction[safe] if scene.num_nodes else np.zeros_like(known)
    lane = np.where(known, lane_code[safe] if scene.num_nodes else -1, -1)
    moved = np.zeros_like(known)
    moved[:, 1:] = known[:, 1:] & known[:, :-1] & (lane[:, 1:] != lane[:, :-1])
    return np.stack([junction, moved], 1).astype(np.float32)


def collate(scenes: Sequence[Scene]) -> Batch:
    """Concatenate scenes into one :class:`Batch` (agents and nodes stacked, edge indices shifted)."""
    if not scenes:
        raise ValueError("collate: expected at least one scene")
    h, f = scenes[0].history_len, scenes[0].future_len
    for sc in scenes:
        if sc.history_len != h or sc.future_len != f:
            raise ValueError(
                f"scene {sc.scene_id}: history/future of {sc.history_len}/{sc.future_len} steps, "
                f"expected {h}/{f} like the rest of the batch"
            )
    a_counts = np.array([sc.num_agents for sc in scenes])
    n_counts = np.array([sc.num_nodes for sc in scenes])
    a_off = np.concatenate([[0], np.cumsum(a_counts)])
    n_off = np.concatenate([[0], np.cumsum(n_counts)])
    poses = [_agent_pose(sc) for sc in scenes]
    scales = sorted({k for sc in scenes for k in sc.suc_edges})

    def cat(name: str, dtype: type) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(sc, name)) for sc in scenes]).astype(dtype)

    def edges(get) -> torch.Tensor:
        parts = [np.asarray(get(sc), dtype=np.int64).reshape(-1, 2) + n_off[i] for i, sc in enumerate(scenes)]
        return torch.from_numpy(np.concatenate(parts).T.copy())

    meta = np.stack(
        [cat("node_width", np.float32) / 4.0, cat("node_speed_limit", np.float32) / 15.0,
         cat("node_is_junction", np.float32), cat("node_tl_controlled", np.float32)], 1,
    )
    empty = np.zeros((0, 2), dtype=np.int64)
    # lane ids -> codes shared by the batch (a lane of two scenes is the same lane)
    node_names = np.concatenate([np.asarray(sc.node_lane, dtype=object) for sc in scenes])
    agent_names = np.concatenate([np.asarray(sc.agent_lane, dtype=object) for sc in scenes])
    codes, names = pd.factorize(np.concatenate([node_names, agent_names]))
    codes = codes.astype(np.int64)
    if len(names) and "" in set(names.tolist()):
        codes[codes == int(np.flatnonzero(np.asarray(names, dtype=object) == "")[0])] = -1
    node_code, agent_code = codes[: node_names.size], codes[node_names.size:]
    agent_node = np.concatenate([np.where(sc.hist_node[:, -1] >= 0, sc.hist_node[:, -1] + n_off[i], -1)
                                 for i, sc in enumerate(scenes)]).astype(np.int64)
    suc1 = np.concatenate([np.asarray(sc.suc_edges.get(1, empty), dtype=np.int64).reshape(-1, 2) + n_off[i]
                           for i, sc in enumerate(scenes)])
    pairs = np.stack([node_code[suc1[:, 0]], node_code[suc1[:, 1]]], 1) if suc1.size else empty
    pairs = np.unique(pairs[pairs[:, 0] != pairs[:, 1]], axis=0) if pairs.size else empty
    lanes_in = [_actor_lanes(sc, node_code[n_off[i]: n_off[i + 1]]) for i, sc in enumerate(scenes)]
    t = torch.from_numpy
    return Batch(
        agent_offset=t(a_off.astype(np.int64)),
        agent_scene=t(np.repeat(np.arange(len(scenes)), a_counts).astype(np.int64)),
        node_offset=t(n_off.astype(np.int64)),
        node_scene=t(np.repeat(np.arange(len(scenes)), n_counts).astype(np.int64)),
        actor_input=t(np.concatenate([_actor_input(sc, *p) for sc, p in zip(scenes, poses, strict=True)])),
        agent_pos=t(np.concatenate([p[0] for p in poses])),
        agent_yaw=t(np.concatenate([p[1] for p in poses])),
        agent_size=t(cat("agent_size", np.float32)),
        agent_type=t(cat("agent_type", np.int64)),
        hist_xy=t(cat("hist_xy", np.float32)),
        hist_speed=t(cat("hist_speed", np.float32)),
        hist_yaw=t(cat("hist_yaw", np.float32)),
        hist_valid=t(cat("hist_valid", bool)),
        fut_xy=t(cat("fut_xy", np.float32)),
        fut_valid=t(cat("fut_valid", bool)),
        node_ctr=t(cat("node_ctr", np.float32)),
        node_vec=t(cat("node_vec", np.float32)),
        node_meta=t(meta.astype(np.float32)),
        suc={k: edges(lambda sc, k=k: sc.suc_edges.get(k, empty)) for k in scales},
        left=edges(lambda sc: sc.left_edges),
        right=edges(lambda sc: sc.right_edges),
        scene_ids=[sc.scene_id for sc in scenes],
        agent_ids=np.concatenate([np.asarray(sc.agent_ids, dtype=str) for sc in scenes]),
        node_tl=t(np.concatenate([_node_tl(sc) for sc in scenes])),
        actor_signals=t(np.concatenate([_actor_signals(sc) for sc in scenes])),
        actor_lanes=t(np.concatenate(lanes_in)),
        agent_node=t(agent_node), agent_lane=t(agent_code), node_lane=t(node_code),
        lane_succ=t(np.ascontiguousarray(pairs.T)),
    )
