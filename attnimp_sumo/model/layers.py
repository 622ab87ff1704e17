"""Generic building blocks of the predictor (torch): linear and 1-D residual blocks with GroupNorm, the
lane-graph convolution, and the two kinds of attention layer whose per-edge attention vectors g(i, j) the
importance scores are made of (``Att``: LaneGCN's summed edge messages; ``TransformerA2A``: multi-head
softmax attention with relative positions). Layer names follow uber-research/LaneGCN's ``layers.py``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from attnimp_sumo.model.batch import EDGE_DIM, Batch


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


@dataclasses.dataclass
class Edges:
    """Directed edges src -> dst (global indices, (E,) long each) with features (E, edge_dim): EDGE_DIM
    geometric ones, then LANE_EDGE_DIM lane-membership flags when the model reads ``lanes``."""

    dst: torch.Tensor
    src: torch.Tensor
    feat: torch.Tensor


class Att(nn.Module):
    """LaneGCN's ``Att``: y_i = relu(x_i W0 + sum_j m_ij) -> GN, ReLU, LinearGN, residual, ReLU with
    the edge message m_ij = phi(concat(q(x_i), d(edge_ij), c_j) W1) W2 (phi = per-row norm + ReLU).

    As an A2A layer (``lanegcn`` kind) the attention vector is g(i, j) = m_ij and
    ``sum_j g(i, j)`` is the aggregated message (the ``aggregate`` of its :class:`AttentionRecord`).
    """

    def __init__(self, n_dst: int, n_src: int, edge_dim: int = EDGE_DIM) -> None:
        super().__init__()
        self.dist = nn.Sequential(nn.Linear(edge_dim, n_src), nn.ReLU(), LinearGN(n_src, n_src))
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


def paper_vector_norms(logits: torch.Tensor, v: torch.Tensor, dst: torch.Tensor, n: int) -> torch.Tensor:
    """(E,) ||concat_h e^{l_h(i, j) - m_i} v_h(i, j)||_2: the paper's transformer attention vector
    g(x_i, x_j) = e^{Q(x_i) K(x_j)^T} V(x_j) per head, concatenated over the heads, scaled by e^{-m_i} with
    m_i = the largest logit over *every head and every edge* into i (``logits`` (E, H) = q.k / sqrt(d),
    ``v`` (E, H, d), ``dst`` (E,) the destination of each edge). One shift per destination for all heads
    keeps the heads' relative scale (a per-head shift would be the softmax's per-head normaliser) and
    cancels in the normalisation over the edges into i; no exponent exceeds 0, so nothing overflows."""
    row_max = logits.detach().max(dim=1).values
    peak = torch.full((n,), -math.inf, dtype=logits.dtype).scatter_reduce(0, dst, row_max, reduce="amax",
                                                                           include_self=True)
    w = torch.exp(logits - peak[dst][:, None])  # (E, H)
    return (w[..., None] * v).flatten(1).norm(dim=1)


class TransformerA2A(nn.Module):
    """Multi-head softmax attention over neighbours with relative position in keys and values (pre-norm).

    r_ij = MLP(edge_ij); q_i = LN(x_i) Wq; k_ij = LN(x_j) Wk + r_ij Wrk; v_ij = LN(x_j) Wv + r_ij Wrv;
    a_h(i, j) = softmax_j(q_h . k_h / sqrt(d)); g(i, j) = sum_h a_h(i, j) v_h(i, j) W_o,h;
    y_i = x_i + sum_j g(i, j); then y_i += FFN(LN(y_i)). ``aggregate`` = sum_j g(i, j), before the residual.
    """

    def __init__(self, n: int, heads: int, edge_dim: int = EDGE_DIM) -> None:
        super().__init__()
        self.heads, self.d = heads, n // heads
        self.rel = nn.Sequential(nn.Linear(edge_dim, n), nn.ReLU(), nn.Linear(n, n))
        self.q, self.k, self.v = nn.Linear(n, n), nn.Linear(n, n), nn.Linear(n, n)
        self.rk, self.rv = nn.Linear(n, n, bias=False), nn.Linear(n, n, bias=False)
        self.o = nn.Linear(n, n, bias=False)
        self.norm1, self.norm2 = nn.LayerNorm(n), nn.LayerNorm(n)
        self.ff = nn.Sequential(nn.Linear(n, 2 * n), nn.ReLU(), nn.Linear(2 * n, n))

    def forward(self, x: torch.Tensor, edges: Edges, paper: bool = False) -> tuple[torch.Tensor, ...]:
        """Returns (y (A, n), g (E, n), weights (E, heads), aggregate (A, n), paper (E,) or None): ``paper``
        asks for :func:`paper_vector_norms` of every edge (the ``attention_paper`` score)."""
        e, h, d = edges.dst.shape[0], self.heads, self.d
        xn = self.norm1(x)
        r = self.rel(edges.feat)  # (E, n)
        q = self.q(xn)[edges.dst].view(e, h, d)
        k = (self.k(xn)[edges.src] + self.rk(r)).view(e, h, d)
        v = (self.v(xn)[edges.src] + self.rv(r)).view(e, h, d)
        logits = (q * k).sum(-1) / math.sqrt(d)
        a = scatter_softmax(logits, edges.dst, x.shape[0])  # (E, heads)
        g = self.o((a[..., None] * v).reshape(e, h * d))  # (E, n): W_o is linear, so this is sum_h
        agg = torch.zeros_like(x).index_add(0, edges.dst, g)
        y = x + agg
        y = y + self.ff(self.norm2(y))
        return y, g, a, agg, (paper_vector_norms(logits, v, edges.dst, x.shape[0]) if paper else None)
