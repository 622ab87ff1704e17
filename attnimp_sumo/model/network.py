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

import torch
import torch.nn.functional as F
from torch import nn

from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.common.scene import NUM_VCLASS_CODES
from attnimp_sumo.model.batch import (
    EDGE_DIM,
    LANE_CHANNELS,
    LANE_EDGE_DIM,
    NODE_META_DIM,
    NODE_TL_DIM,
    SIGNAL_CHANNELS,
    Batch,
)
from attnimp_sumo.model.layers import Att, Edges, LaneConv, LinearGN, LinearRes, Res1d, TransformerA2A

# ----------------------------------------------------------------------------------------------- blocks


def actor_channels_in(cfg: ModelConfig) -> int:
    """Input channels of ActorNet: (dx, dy, valid), then the blinkers and brake light (``signals``),
    then on-junction and lane-moved (``lanes``)."""
    return 3 + SIGNAL_CHANNELS * ("signals" in cfg.inputs) + LANE_CHANNELS * ("lanes" in cfg.inputs)


def actor_input(batch: Batch, cfg: ModelConfig) -> torch.Tensor:
    """(A, actor_channels_in, H): the history channels this model reads."""
    parts = [batch.actor_input]
    if "signals" in cfg.inputs:
        parts.append(batch.actor_signals)
    if "lanes" in cfg.inputs:
        parts.append(batch.actor_lanes)
    return parts[0] if len(parts) == 1 else torch.cat(parts, 1)


class ActorNet(nn.Module):
    """History encoder: Res1d groups (strides 1, 2, 2, ...) + FPN; (A, 3, H) -> (A, hidden) at t0."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n = cfg.hidden
        groups, n_in = [], actor_channels_in(cfg)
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




class MapNet(nn.Module):
    """Lane-node encoder: centre, direction and meta features, then :class:`LaneConv` blocks."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        n = cfg.hidden
        self.input = nn.Sequential(nn.Linear(2, n), nn.ReLU(), LinearGN(n, n, act=False))
        self.seg = nn.Sequential(nn.Linear(2, n), nn.ReLU(), LinearGN(n, n, act=False))
        self.tl_state = "tl_state" in cfg.inputs
        self.meta = nn.Linear(NODE_META_DIM + NODE_TL_DIM * self.tl_state, n, bias=False)
        self.conv = LaneConv(n, cfg.dilation_scales, cfg.mapnet_blocks)

    def forward(self, batch: Batch) -> torch.Tensor:
        meta = torch.cat([batch.node_meta, batch.node_tl], 1) if self.tl_state else batch.node_meta
        feat = F.relu(self.input(batch.node_ctr) + self.seg(batch.node_vec) + self.meta(meta))
        return self.conv(feat, batch)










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


def _lane_pair_in(a: torch.Tensor, b: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """(E,) bool: (a[e], b[e]) is one of ``pairs`` (2, P) (non-negative lane codes)."""
    if pairs.shape[1] == 0 or a.numel() == 0:
        return torch.zeros(a.shape, dtype=torch.bool)
    m = int(max(int(pairs.max()), int(a.max()), int(b.max()))) + 1
    keys = torch.sort(pairs[0] * m + pairs[1]).values
    q = a.clamp_min(0) * m + b.clamp_min(0)
    pos = torch.searchsorted(keys, q).clamp_max(keys.numel() - 1)
    return keys[pos] == q


class Predictor(nn.Module):
    """The whole network; see the module docstring. ``forward(batch, agent_mask, return_attention)``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n = cfg.hidden
        self.lanes = "lanes" in cfg.inputs
        ed = EDGE_DIM + LANE_EDGE_DIM * self.lanes
        self.actor_net = ActorNet(cfg)
        self.map_net = MapNet(cfg)
        self.a2m = nn.ModuleList([Att(n, n, ed) for _ in range(cfg.a2m_layers)])
        self.m2m = LaneConv(n, cfg.dilation_scales, cfg.m2m_blocks)
        self.m2a = nn.ModuleList([Att(n, n, ed) for _ in range(cfg.m2a_layers)])
        if cfg.a2a_kind == "lanegcn":
            self.a2a = nn.ModuleList([Att(n, n, ed) for _ in range(cfg.a2a_layers)])
        else:
            self.a2a = nn.ModuleList([TransformerA2A(n, cfg.heads, ed) for _ in range(cfg.a2a_layers)])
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

        def on_lane(ag: torch.Tensor, nd: torch.Tensor) -> list[torch.Tensor]:
            """[the node is on the agent's lane at t0, the node is the agent's node at t0] (lanes input)."""
            if not self.lanes:
                return []
            la = batch.agent_lane[ag]
            same = ((la >= 0) & (la == batch.node_lane[nd])).float()[:, None]
            return [same, (batch.agent_node[ag] == nd).float()[:, None]]

        # A2M: scene-frame offset of the node from the agent and the agent's heading
        ag, nd = _pairs_within(ap, ao, asc, npos, no, nsc, self.cfg.a2m_dist)
        ag, nd = sel(ag, nd, k=drop(ag))
        a2m = Edges(nd, ag, torch.cat([npos[nd] - ap[ag], cos[ag, None], sin[ag, None], *on_lane(ag, nd)], 1))
        # M2A: the node's offset and direction in the receiving agent's frame
        ag, nd = _pairs_within(ap, ao, asc, npos, no, nsc, self.cfg.m2a_dist)
        ag, nd = sel(ag, nd, k=drop(ag))
        c, s = cos[ag], sin[ag]
        rel = _rotate(npos[nd] - ap[ag], c, -s)
        vec = batch.node_vec[nd]
        vec = _rotate(vec / vec.norm(dim=1, keepdim=True).clamp_min(1e-6), c, -s)
        m2a = Edges(ag, nd, torch.cat([rel, vec, *on_lane(ag, nd)], 1))
        # A2A: j's offset and heading in i's frame (i = dst); the self-edge is (0, 0, 1, 0)
        i, j = _pairs_within(ap, ao, asc, ap, ao, asc, self.cfg.a2a_dist)
        i, j = sel(i, j, k=drop(i, j))
        c, s = cos[i], sin[i]
        rel = _rotate(ap[j] - ap[i], c, -s)
        dyaw = batch.agent_yaw[j] - batch.agent_yaw[i]
        lane_feat: list[torch.Tensor] = []
        if self.lanes:  # j on i's lane at t0; j's lane a successor of i's (one lane hop)
            li, lj = batch.agent_lane[i], batch.agent_lane[j]
            known = (li >= 0) & (lj >= 0)
            lane_feat.append((known & (li == lj)).float()[:, None])
            lane_feat.append((known & _lane_pair_in(li, lj, batch.lane_succ)).float()[:, None])
        a2a = Edges(i, j, torch.cat([rel, torch.cos(dyaw)[:, None], torch.sin(dyaw)[:, None], *lane_feat], 1))
        return {"a2m": a2m, "m2a": m2a, "a2a": a2a}

    def encode(self, batch: Batch, agent_mask: torch.Tensor | None = None, return_attention: bool = False
               ) -> tuple[torch.Tensor, torch.Tensor, list[AttentionRecord], dict[str, Edges]]:
        """The trunk (everything before the head): (agent features (A, n) after A2A, lane node features
        (N, n) after M2M, one AttentionRecord per A2A layer if ``return_attention`` else [], the edges).
        Reads the history length only (the future length is the head's); ``agent_mask`` as in forward."""
        if batch.actor_input.shape[2] != self.cfg.history_steps:
            raise ValueError(f"batch: {batch.actor_input.shape[2]} history steps, the model expects "
                             f"{self.cfg.history_steps}")
        if agent_mask is not None and agent_mask.shape != (batch.num_agents,):
            raise ValueError(f"agent_mask: expected shape ({batch.num_agents},), got {tuple(agent_mask.shape)}")
        edges = self.edges(batch, agent_mask)
        actors = self.actor_net(actor_input(batch, self.cfg), batch.agent_size, batch.agent_type)  # (A, n)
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
        return actors, nodes, records, edges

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
        actors, _, records, _ = self.encode(batch, agent_mask, return_attention)
        anchor = None
        if cfg.cv_anchor:  # constant velocity in the agent's own frame: (v t, 0)
            valid = batch.hist_valid
            h = valid.shape[1]
            last = h - 1 - valid.flip(1).float().argmax(1)  # last valid step (t0 if none is valid)
            speed = batch.hist_speed[torch.arange(batch.num_agents), last] * valid.any(1)
            t = cfg.step_length * torch.arange(1, cfg.future_steps + 1, dtype=torch.float32)
            anchor = torch.stack([speed[:, None] * t, torch.zeros(batch.num_agents, cfg.future_steps)], -1)
        with torch.autocast("cpu", enabled=False):  # the head in float32 even when training in bfloat16
            local, logits = self.pred_net(actors.float(), anchor)  # (A, K, F, 2), (A, K)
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
