"""The trajectory predictor: LaneGCN-style (Liang et al. 2020) with inspectable agent-to-agent attention.

Network (each a small module, names as in uber-research/LaneGCN ``lanegcn.py``):
``ActorNet`` (1-D CNN + FPN over the history) -> ``MapNet`` (lane-graph convolution, dilated
successor / predecessor, left / right) -> ``A2M`` -> ``M2M`` -> ``M2A`` -> ``A2A`` (two attention
layers, kind ``lanegcn`` or ``transformer``) -> ``PredNet`` (K modes of full F-step trajectories +
mode scores) for every agent, the ego included.

Frames. The map lives in the scene frame (the ego's frame at t0, see :class:`attnimp_sumo.common.scene.Scene`).
Each agent is encoded and predicted in *its own* frame at t0 (origin = its centre, +x = its heading),
which makes the actor features invariant to where and which way an agent drives; relative positions on
the agent side (M2A, A2A) are rotated into the receiving agent's frame. :class:`ModelOutput` ``traj``
is rotated back: it is in the scene (ego) frame, in metres.

Masking. ``model(batch, agent_mask=m)`` removes every agent with ``m == False`` from the computation
(its A2M, M2A and A2A edges, the self-edge included), so the outputs of every other agent are those of
a batch built without it (to float round-off). The outputs *of* a masked agent are meaningless. This
lets leave-one-out removals of a scene run in one forward pass: collate n copies, mask one agent each.
No layer mixes rows of different agents except through those edges (GroupNorm with one group over an
agent's (channels, time) and LayerNorm are per row; there is no BatchNorm).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.common.scene import NUM_VCLASS_CODES, Scene

NODE_META_DIM = 4  # width / 4 [m], speed limit / 15 [m/s], junction flag, traffic-light flag
EDGE_DIM = 4  # relative position (x, y) [m] + a heading or direction (cos, sin)




# ------------------------------------------------------------------------------------------------ batch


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
    )


# ----------------------------------------------------------------------------------------------- layers


class LinearGN(nn.Module):
    """Linear -> per-row normalisation (LaneGCN's GroupNorm with one group; on (rows, C) that is exactly
    LayerNorm, which is 2-3x faster here) -> optional ReLU."""

    def __init__(self, n_in: int, n_out: int, act: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in, n_out, bias=False)
        self.norm = nn.LayerNorm(n_out)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(self.linear(x))
        return F.relu(x) if self.act else x


class LinearRes(nn.Module):
    """Two LinearGN with a residual connection (LaneGCN's ``LinearRes``)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.a = LinearGN(n, n)
        self.b = LinearGN(n, n, act=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.b(self.a(x)) + x)


class Res1d(nn.Module):
    """1-D residual block over time with per-agent GroupNorm: (A, C_in, T) -> (A, C_out, T / stride)."""

    def __init__(self, n_in: int, n_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(n_in, n_out, 3, stride=stride, padding=1, bias=False)
        self.conv2 = nn.Conv1d(n_out, n_out, 3, padding=1, bias=False)
        self.bn1, self.bn2 = nn.GroupNorm(1, n_out), nn.GroupNorm(1, n_out)
        self.down = None
        if stride != 1 or n_in != n_out:
            self.down = nn.Sequential(nn.Conv1d(n_in, n_out, 1, stride=stride, bias=False), nn.GroupNorm(1, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(out + (x if self.down is None else self.down(x)))


class ActorNet(nn.Module):
    """History encoder: Res1d groups (strides 1, 2, 2, ...) + FPN; (A, 3, H) -> (A, hidden) at t0."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n = cfg.hidden
        groups, n_in = [], 3
        for i, c in enumerate(cfg.actor_channels):
            groups.append(nn.Sequential(Res1d(n_in, c, stride=1 if i == 0 else 2), Res1d(c, c)))
            n_in = c
        self.groups = nn.ModuleList(groups)
        self.lateral = nn.ModuleList(
            [nn.Sequential(nn.Conv1d(c, n, 3, padding=1, bias=False), nn.GroupNorm(1, n)) for c in cfg.actor_channels]
        )
        self.output = Res1d(n, n)
        self.meta = nn.Sequential(nn.Linear(2 + NUM_VCLASS_CODES, n), nn.ReLU(), nn.Linear(n, n))

    def forward(self, actor_input: torch.Tensor, size: torch.Tensor, vtype: torch.Tensor) -> torch.Tensor:
        outs, x = [], actor_input
        for g in self.groups:
            x = g(x)
            outs.append(x)  # (A, C_i, T_i)
        x = self.lateral[-1](outs[-1])
        for i in range(len(outs) - 2, -1, -1):
            x = F.interpolate(x, size=outs[i].shape[-1], mode="linear", align_corners=False)
            x = x + self.lateral[i](outs[i])
        x = self.output(x)[:, :, -1]  # (A, hidden): the feature at t0
        onehot = F.one_hot(vtype.clamp(0, NUM_VCLASS_CODES - 1), NUM_VCLASS_CODES).float()
        return x + self.meta(torch.cat([size / 5.0, onehot], 1))


class LaneConv(nn.Module):
    """LaneGCN's lane-graph convolution blocks: per block, node i sums W_key x_j over its key-neighbours
    (pre / suc at every dilation scale, left, right), then norm, ReLU, LinearGN, residual, ReLU."""

    def __init__(self, n: int, scales: Sequence[int], blocks: int) -> None:
        super().__init__()
        self.scales = tuple(scales)
        keys = ["ctr", "left", "right"] + [f"pre{s}" for s in scales] + [f"suc{s}" for s in scales]
        self.fuse = nn.ModuleList(
            [nn.ModuleDict({k: nn.Linear(n, n, bias=False) for k in keys}) for _ in range(blocks)]
        )
        self.norm = nn.ModuleList([nn.LayerNorm(n) for _ in range(blocks)])
        self.ctr2 = nn.ModuleList([LinearGN(n, n, act=False) for _ in range(blocks)])

    def forward(self, feat: torch.Tensor, batch: Batch) -> torch.Tensor:
        res = feat
        for fuse, norm, ctr2 in zip(self.fuse, self.norm, self.ctr2, strict=True):
            temp = fuse["ctr"](feat)
            pairs = [("left", batch.left), ("right", batch.right)]
            for s in self.scales:
                e = batch.suc.get(s)
                if e is not None:
                    pairs += [(f"suc{s}", e), (f"pre{s}", e.flip(0))]
            for key, e in pairs:
                if e.shape[1]:
                    temp = temp.index_add(0, e[0], fuse[key](feat[e[1]]))  # u gathers from v
            feat = ctr2(F.relu(norm(temp)))
            feat = F.relu(feat + res)
            res = feat
        return feat


class MapNet(nn.Module):
    """Lane-node encoder: centre, direction and meta features, then :class:`LaneConv` blocks."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n = cfg.hidden
        self.input = nn.Sequential(nn.Linear(2, n), nn.ReLU(), LinearGN(n, n, act=False))
        self.seg = nn.Sequential(nn.Linear(2, n), nn.ReLU(), LinearGN(n, n, act=False))
        self.meta = nn.Linear(NODE_META_DIM, n, bias=False)
        self.conv = LaneConv(n, cfg.dilation_scales, cfg.mapnet_blocks)

    def forward(self, batch: Batch) -> torch.Tensor:
        feat = F.relu(self.input(batch.node_ctr) + self.seg(batch.node_vec) + self.meta(batch.node_meta))
        return self.conv(feat, batch)


@dataclasses.dataclass
class Edges:
    """Directed edges src -> dst (global indices, (E,) long each) with features (E, EDGE_DIM)."""

    dst: torch.Tensor
    src: torch.Tensor
    feat: torch.Tensor


class Att(nn.Module):
    """LaneGCN's ``Att``: y_i = relu(x_i W0 + sum_j m_ij) -> GN, ReLU, LinearGN, residual, ReLU with
    the edge message m_ij = phi(concat(q(x_i), d(edge_ij), c_j) W1) W2 (phi = per-row norm + ReLU).

    As an A2A layer (``lanegcn`` kind) the attention vector is g(i, j) = m_ij and
    ``sum_j g(i, j)`` is the aggregated message (the ``aggregate`` of its :class:`AttentionRecord`).
    """

    def __init__(self, n_dst: int, n_src: int) -> None:
        super().__init__()
        self.dist = nn.Sequential(nn.Linear(EDGE_DIM, n_src), nn.ReLU(), LinearGN(n_src, n_src))
        self.query = LinearGN(n_dst, n_src)
        self.ctx = nn.Sequential(LinearGN(3 * n_src, n_dst), nn.Linear(n_dst, n_dst, bias=False))
        self.agt = nn.Linear(n_dst, n_dst, bias=False)
        self.norm = nn.LayerNorm(n_dst)
        self.linear = LinearGN(n_dst, n_dst, act=False)

    def message(self, x_dst: torch.Tensor, x_src: torch.Tensor, edges: Edges) -> torch.Tensor:
        """(E, n_dst): m_ij for every edge."""
        q = self.query(x_dst)[edges.dst]  # (E, n_src)
        return self.ctx(torch.cat([self.dist(edges.feat), q, x_src[edges.src]], 1))

    def forward(self, x_dst: torch.Tensor, x_src: torch.Tensor, edges: Edges) -> tuple[torch.Tensor, ...]:
        """Returns (y (N_dst, n), messages (E, n), aggregate (N_dst, n))."""
        msg = self.message(x_dst, x_src, edges)
        agg = torch.zeros_like(x_dst).index_add(0, edges.dst, msg)
        y = F.relu(self.norm(self.agt(x_dst) + agg))
        y = F.relu(self.linear(y) + x_dst)
        return y, msg, agg


def scatter_softmax(logits: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """Softmax of ``logits`` (E, H) over the edges that share ``index`` (E,) (a group per destination)."""
    idx = index[:, None].expand_as(logits)
    peak = torch.full((n, logits.shape[1]), -math.inf, dtype=logits.dtype).scatter_reduce(
        0, idx, logits.detach(), reduce="amax", include_self=True
    )
    e = torch.exp(logits - peak[index])
    total = torch.zeros((n, logits.shape[1]), dtype=logits.dtype).index_add(0, index, e)
    return e / total[index]


class TransformerA2A(nn.Module):
    """Multi-head softmax attention over neighbours with relative position in keys and values (pre-norm).

    r_ij = MLP(edge_ij); q_i = LN(x_i) Wq; k_ij = LN(x_j) Wk + r_ij Wrk; v_ij = LN(x_j) Wv + r_ij Wrv;
    a_h(i, j) = softmax_j(q_h . k_h / sqrt(d)); g(i, j) = sum_h a_h(i, j) v_h(i, j) W_o,h;
    y_i = x_i + sum_j g(i, j); then y_i += FFN(LN(y_i)). ``aggregate`` = sum_j g(i, j), before the residual.
    """

    def __init__(self, n: int, heads: int) -> None:
        super().__init__()
        self.heads, self.d = heads, n // heads
        self.rel = nn.Sequential(nn.Linear(EDGE_DIM, n), nn.ReLU(), nn.Linear(n, n))
        self.q, self.k, self.v = nn.Linear(n, n), nn.Linear(n, n), nn.Linear(n, n)
        self.rk, self.rv = nn.Linear(n, n, bias=False), nn.Linear(n, n, bias=False)
        self.o = nn.Linear(n, n, bias=False)
        self.norm1, self.norm2 = nn.LayerNorm(n), nn.LayerNorm(n)
        self.ff = nn.Sequential(nn.Linear(n, 2 * n), nn.ReLU(), nn.Linear(2 * n, n))

    def forward(self, x: torch.Tensor, edges: Edges) -> tuple[torch.Tensor, ...]:
        """Returns (y (A, n), g (E, n), weights (E, heads), aggregate (A, n))."""
        e, h, d = edges.dst.shape[0], self.heads, self.d
        xn = self.norm1(x)
        r = self.rel(edges.feat)  # (E, n)
        q = self.q(xn)[edges.dst].view(e, h, d)
        k = (self.k(xn)[edges.src] + self.rk(r)).view(e, h, d)
        v = (self.v(xn)[edges.src] + self.rv(r)).view(e, h, d)
        a = scatter_softmax((q * k).sum(-1) / math.sqrt(d), edges.dst, x.shape[0])  # (E, heads)
        g = self.o((a[..., None] * v).reshape(e, h * d))  # (E, n): W_o is linear, so this is sum_h
        agg = torch.zeros_like(x).index_add(0, edges.dst, g)
        y = x + agg
        y = y + self.ff(self.norm2(y))
        return y, g, a, agg


class PredNet(nn.Module):
    """K regression heads (trajectories in the agent's frame) + a mode classifier on (feature, endpoint)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n, self.k, self.f = cfg.hidden, cfg.num_modes, cfg.future_steps
        self.reg = nn.ModuleList([nn.Sequential(LinearRes(n), nn.Linear(n, 2 * self.f)) for _ in range(self.k)])
        self.dest = nn.Sequential(nn.Linear(2, n), nn.ReLU(), LinearGN(n, n))
        self.cls = nn.Sequential(LinearGN(2 * n, n), LinearRes(n), nn.Linear(n, 1))

    def forward(self, x: torch.Tensor, anchor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(A, n) -> trajectories (A, K, F, 2) [m] in each agent's frame, logits (A, K). ``anchor``
        (A, F, 2), if given, is added to every mode."""
        a = x.shape[0]
        traj = torch.stack([r(x) for r in self.reg], 1).view(a, self.k, self.f, 2)
        if anchor is not None:
            traj = traj + anchor[:, None]
        dest = self.dest(traj[:, :, -1].reshape(a * self.k, 2) / 10.0)  # (A*K, n)
        logits = self.cls(torch.cat([x.repeat_interleave(self.k, 0), dest], 1)).view(a, self.k)
        return traj, logits


# ------------------------------------------------------------------------------------------------ model


@dataclasses.dataclass
class AttentionRecord:
    """One A2A layer's attention, edges j -> i (i = dst), global agent indices.

    dst, src (E,) long; vectors (E, hidden) = g(i, j) as docs/DESIGN.md defines it; weights (E, heads)
    softmax weights (transformer) or None (lanegcn); aggregate (A, hidden) = sum_j g(i, j), the layer's
    aggregated message (lanegcn) / attention output before the residual (transformer).
    """

    dst: torch.Tensor
    src: torch.Tensor
    vectors: torch.Tensor
    weights: torch.Tensor | None
    aggregate: torch.Tensor


@dataclasses.dataclass
class ModelOutput:
    """traj (A, K, F, 2) [m] in the scene (ego) frame; traj_local (A, K, F, 2) [m] in each agent's own
    frame at t0 (origin its centre, +x its heading); mode_logits (A, K); attention: one record per A2A
    layer when asked for, else None; features (A, hidden): the agent features fed to the head."""

    traj: torch.Tensor
    traj_local: torch.Tensor
    mode_logits: torch.Tensor
    attention: list[AttentionRecord] | None
    features: torch.Tensor


def _rotate(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) by the angle whose cos/sin broadcast against xy[..., 0]."""
    return torch.stack([cos * xy[..., 0] - sin * xy[..., 1], sin * xy[..., 0] + cos * xy[..., 1]], -1)


def _pairs_within(pos_a: torch.Tensor, off_a: torch.Tensor, scene_a: torch.Tensor, pos_b: torch.Tensor,
                  off_b: torch.Tensor, scene_b: torch.Tensor, dist: float) -> tuple[torch.Tensor, torch.Tensor]:
    """All (a, b) of the same scene with |pos_a - pos_b| <= dist, sorted by (a, b); global indices."""
    s = off_a.shape[0] - 1
    ca, cb = off_a[1:] - off_a[:-1], off_b[1:] - off_b[:-1]
    if s == 0 or int(ca.max()) == 0 or int(cb.max()) == 0:
        z = torch.zeros(0, dtype=torch.long)
        return z, z
    la = torch.arange(pos_a.shape[0]) - off_a[scene_a]  # local index within the scene
    lb = torch.arange(pos_b.shape[0]) - off_b[scene_b]
    pa = torch.full((s, int(ca.max()), 2), math.inf)
    pb = torch.full((s, int(cb.max()), 2), -math.inf)
    pa[scene_a, la] = pos_a
    pb[scene_b, lb] = pos_b
    d2 = ((pa[:, :, None, :] - pb[:, None, :, :]) ** 2).sum(-1)  # (S, Amax, Bmax); padding -> inf
    si, ia, ib = torch.nonzero(d2 <= dist * dist, as_tuple=True)
    return off_a[si] + ia, off_b[si] + ib


class Predictor(nn.Module):
    """The whole network; see the module docstring. ``forward(batch, agent_mask, return_attention)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n = cfg.hidden
        self.actor_net = ActorNet(cfg)
        self.map_net = MapNet(cfg)
        self.a2m = nn.ModuleList([Att(n, n) for _ in range(cfg.a2m_layers)])
        self.m2m = LaneConv(n, cfg.dilation_scales, cfg.m2m_blocks)
        self.m2a = nn.ModuleList([Att(n, n) for _ in range(cfg.m2a_layers)])
        if cfg.a2a_kind == "lanegcn":
            self.a2a = nn.ModuleList([Att(n, n) for _ in range(cfg.a2a_layers)])
        else:
            self.a2a = nn.ModuleList([TransformerA2A(n, cfg.heads) for _ in range(cfg.a2a_layers)])
        self.pred_net = PredNet(cfg)

    def edges(self, batch: Batch, agent_mask: torch.Tensor | None = None) -> dict[str, Edges]:
        """A2M (agent -> node), M2A (node -> agent) and A2A (agent -> agent, self-edges included) edges,
        without any agent whose ``agent_mask`` is False. Features: relative position [m] and a heading."""
        cos, sin = torch.cos(batch.agent_yaw), torch.sin(batch.agent_yaw)
        ap, ao, asc = batch.agent_pos, batch.agent_offset, batch.agent_scene
        npos, no, nsc = batch.node_ctr, batch.node_offset, batch.node_scene
        keep = None if agent_mask is None else agent_mask.bool()

        def drop(*agent_idx: torch.Tensor) -> torch.Tensor | None:
            if keep is None:
                return None
            k = keep[agent_idx[0]]
            for a in agent_idx[1:]:
                k = k & keep[a]
            return k

        def sel(*t: torch.Tensor, k: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
            return t if k is None else tuple(x[k] for x in t)

        # A2M: scene-frame offset of the node from the agent and the agent's heading
        ag, nd = _pairs_within(ap, ao, asc, npos, no, nsc, self.cfg.a2m_dist)
        ag, nd = sel(ag, nd, k=drop(ag))
        a2m = Edges(nd, ag, torch.cat([npos[nd] - ap[ag], cos[ag, None], sin[ag, None]], 1))
        # M2A: the node's offset and direction in the receiving agent's frame
        ag, nd = _pairs_within(ap, ao, asc, npos, no, nsc, self.cfg.m2a_dist)
        ag, nd = sel(ag, nd, k=drop(ag))
        c, s = cos[ag], sin[ag]
        rel = _rotate(npos[nd] - ap[ag], c, -s)
        vec = batch.node_vec[nd]
        vec = _rotate(vec / vec.norm(dim=1, keepdim=True).clamp_min(1e-6), c, -s)
        m2a = Edges(ag, nd, torch.cat([rel, vec], 1))
        # A2A: j's offset and heading in i's frame (i = dst); the self-edge is (0, 0, 1, 0)
        i, j = _pairs_within(ap, ao, asc, ap, ao, asc, self.cfg.a2a_dist)
        i, j = sel(i, j, k=drop(i, j))
        c, s = cos[i], sin[i]
        rel = _rotate(ap[j] - ap[i], c, -s)
        dyaw = batch.agent_yaw[j] - batch.agent_yaw[i]
        a2a = Edges(i, j, torch.cat([rel, torch.cos(dyaw)[:, None], torch.sin(dyaw)[:, None]], 1))
        return {"a2m": a2m, "m2a": m2a, "a2a": a2a}

    def forward(self, batch: Batch, agent_mask: torch.Tensor | None = None,
                return_attention: bool = False) -> ModelOutput:
        """Predict K trajectories for every agent of the batch.

        agent_mask (A,) bool, True = present. A masked agent is removed from the computation (see the
        module docstring); the ego of a scene should never be masked.
        """
        cfg = self.cfg
        if batch.actor_input.shape[2] != cfg.history_steps or batch.fut_xy.shape[1] != cfg.future_steps:
            raise ValueError(
                f"batch: {batch.actor_input.shape[2]} history / {batch.fut_xy.shape[1]} future steps, the model "
                f"expects {cfg.history_steps} / {cfg.future_steps}"
            )
        if agent_mask is not None and agent_mask.shape != (batch.num_agents,):
            raise ValueError(f"agent_mask: expected shape ({batch.num_agents},), got {tuple(agent_mask.shape)}")
        edges = self.edges(batch, agent_mask)
        actors = self.actor_net(batch.actor_input, batch.agent_size, batch.agent_type)  # (A, n)
        nodes = self.map_net(batch)  # (N, n)
        for layer in self.a2m:
            nodes = layer(nodes, actors, edges["a2m"])[0]
        nodes = self.m2m(nodes, batch)
        for layer in self.m2a:
            actors = layer(actors, nodes, edges["m2a"])[0]
        records: list[AttentionRecord] = []
        e = edges["a2a"]
        for layer in self.a2a:
            if isinstance(layer, Att):
                actors, g, agg = layer(actors, actors, e)
                w = None
            else:
                actors, g, w, agg = layer(actors, e)
            if return_attention:
                records.append(AttentionRecord(e.dst, e.src, g, w, agg))
        anchor = None
        if cfg.cv_anchor:  # constant velocity in the agent's own frame: (v t, 0)
            valid = batch.hist_valid
            h = valid.shape[1]
            last = h - 1 - valid.flip(1).float().argmax(1)  # last valid step (t0 if none is valid)
            speed = batch.hist_speed[torch.arange(batch.num_agents), last] * valid.any(1)
            t = cfg.step_length * torch.arange(1, cfg.future_steps + 1, dtype=torch.float32)
            anchor = torch.stack([speed[:, None] * t, torch.zeros(batch.num_agents, cfg.future_steps)], -1)
        local, logits = self.pred_net(actors, anchor)  # (A, K, F, 2), (A, K)
        c = torch.cos(batch.agent_yaw)[:, None, None]
        s = torch.sin(batch.agent_yaw)[:, None, None]
        traj = _rotate(local, c, s) + batch.agent_pos[:, None, None, :]
        return ModelOutput(traj, local, logits, records if return_attention else None, actors)


def build_model(cfg: ModelConfig, seed: int | None = None) -> Predictor:
    """A freshly initialised :class:`Predictor` (``seed`` fixes the initial weights)."""
    if seed is not None:
        torch.manual_seed(seed)
    return Predictor(cfg)


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
