"""The scene scorer's network (:class:`SceneScorerNet`: a predictor's trunk and a head of its own over
agents and lanes), its pair features and its construction (:func:`build_net`)."""

from __future__ import annotations

import torch
from torch import nn

from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.model.batch import EDGE_DIM, LANE_EDGE_DIM, Batch
from attnimp_sumo.model.layers import Att, TransformerA2A
from attnimp_sumo.model.network import Predictor, _lane_pair_in
from attnimp_sumo.model.scene_scorer.config import LANE_PAIR_DIM, PAIR_DIM, SceneScorerConfig

# ---------------------------------------------------------------------------------------------- network


def _rot(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x, y) rotated by minus the angle of (c, s): into a frame with that heading."""
    return c * x + s * y, -s * x + c * y


def pair_features(batch: Batch, ego: torch.Tensor, lanes: bool) -> torch.Tensor:
    """(A, PAIR_DIM [+ LANE_PAIR_DIM]) the pair (ego of its scene, agent) from the batch tensors, in the
    ego's frame at t0: offset / 50, distance / 50, log1p distance, cos / sin of the relative heading, both
    speeds / 10, relative velocity / 10, closing speed / 10, share of valid history, both valid at t0,
    length / 5, width / 2, the agent's acceleration over the last second / 3; with ``lanes``: on the ego's
    lane, on a successor lane of the ego's, the ego on a successor of its."""
    pos, yaw = batch.agent_pos, batch.agent_yaw
    valid = batch.hist_valid
    spd = batch.hist_speed[:, -1] * valid[:, -1]
    c, s = torch.cos(yaw[ego]), torch.sin(yaw[ego])
    rx, ry = _rot(pos[:, 0] - pos[ego, 0], pos[:, 1] - pos[ego, 1], c, s)
    dist = torch.sqrt(rx * rx + ry * ry + 1e-12)
    dyaw = yaw - yaw[ego]
    vx, vy = spd * torch.cos(yaw), spd * torch.sin(yaw)
    dvx, dvy = _rot(vx - vx[ego], vy - vy[ego], c, s)
    closing = -(rx * dvx + ry * dvy) / dist.clamp_min(1e-3)
    k = min(10, valid.shape[1] - 1)
    ok = valid[:, -1] & valid[:, -1 - k]
    acc = torch.where(ok, (batch.hist_speed[:, -1] - batch.hist_speed[:, -1 - k]) / (0.1 * k), torch.zeros_like(spd))
    cols = [rx / 50, ry / 50, dist / 50, torch.log1p(dist), torch.cos(dyaw), torch.sin(dyaw), spd / 10,
            spd[ego] / 10, dvx / 10, dvy / 10, closing / 10, valid.float().mean(1),
            (valid[:, -1] & valid[ego, -1]).float(), batch.agent_size[:, 0] / 5, batch.agent_size[:, 1] / 2,
            acc / 3]
    if lanes:
        la, le = batch.agent_lane, batch.agent_lane[ego]
        known = (la >= 0) & (le >= 0)
        cols += [(known & (la == le)).float(), (known & _lane_pair_in(le, la, batch.lane_succ)).float(),
                 (known & _lane_pair_in(la, le, batch.lane_succ)).float()]
    return torch.stack(cols, 1)


class SceneScorerNet(nn.Module):
    """Trunk (the predictor's encoder, without its head) + the scorer's head; see the module docstring.
    ``forward(batch)`` -> (A,) scores, the score of agent j being that of the pair (its scene's ego, j); the
    egos' own entries are meaningless."""

    def __init__(self, model_cfg: ModelConfig, cfg: SceneScorerConfig) -> None:
        super().__init__()
        self.model_cfg, self.cfg = model_cfg, cfg
        self.trunk = Predictor(model_cfg)
        del self.trunk.pred_net  # the trajectory head is not part of the scorer
        n = model_cfg.hidden
        self.lanes = "lanes" in model_cfg.inputs
        ed = EDGE_DIM + LANE_EDGE_DIM * self.lanes
        heads = model_cfg.heads if n % model_cfg.heads == 0 else 1
        self.head_m2a = nn.ModuleList([Att(n, n, ed) for _ in range(cfg.head_layers)])
        self.head_a2a = nn.ModuleList([TransformerA2A(n, heads, ed) for _ in range(cfg.head_layers)])
        d_in = 4 * n + 1 + PAIR_DIM + LANE_PAIR_DIM * self.lanes
        h = cfg.head_hidden
        self.mlp = nn.Sequential(nn.Linear(d_in, h), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(h, h), nn.ReLU(),
                                 nn.Dropout(cfg.dropout), nn.Linear(h, 1))

    def trunk_parameters(self) -> list[nn.Parameter]:
        return list(self.trunk.parameters())

    def head_parameters(self) -> list[nn.Parameter]:
        ids = {id(p) for p in self.trunk.parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    def forward(self, batch: Batch) -> torch.Tensor:
        frozen = self.cfg.freeze_trunk
        if frozen:
            self.trunk.eval()
        with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
            actors, nodes, _, edges = self.trunk.encode(batch)
        g_last = w_last = None
        e = edges["a2a"]
        for m2a, a2a in zip(self.head_m2a, self.head_a2a, strict=True):
            actors = m2a(actors, nodes, edges["m2a"])[0]
            actors, g_last, w_last, _, _ = a2a(actors, e)
        ego = batch.agent_offset[batch.agent_scene]  # (A,) the ego of each agent's scene
        n = actors.shape[1]
        g = torch.zeros(actors.shape[0], n)
        w = torch.zeros(actors.shape[0], 1)
        if g_last is not None and e.dst.numel():
            into = e.dst == ego[e.src]  # edges j -> ego of j's scene (one per j within a2a_dist)
            g = g.index_copy(0, e.src[into], g_last[into])
            w = w.index_copy(0, e.src[into], w_last[into].mean(1, keepdim=True))
        x = torch.cat([actors, actors[ego], actors * actors[ego], g, w, pair_features(batch, ego, self.lanes)], 1)
        return self.mlp(x).squeeze(-1)


def build_net(model_cfg: ModelConfig, cfg: SceneScorerConfig, predictor: Predictor | None = None) -> SceneScorerNet:
    """A fresh net (weights seeded by ``cfg.seed``); with ``trunk = "predictor"`` its trunk is a copy of
    ``predictor``'s encoder."""
    torch.manual_seed(cfg.seed)
    net = SceneScorerNet(model_cfg, cfg)
    if cfg.trunk == "predictor":
        if predictor is None:
            raise ValueError("scene_scorer.trunk = \"predictor\" needs a predictor checkpoint (--predictor)")
        state = {k: v for k, v in predictor.state_dict().items() if not k.startswith("pred_net.")}
        net.trunk.load_state_dict(state, strict=True)
    return net


def num_parameters(net: nn.Module, trainable: bool = False) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad or not trainable)
