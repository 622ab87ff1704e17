"""Shared-prefix evaluation of a scene's removal copies (the fast path of
:func:`attnimp_sumo.model.importance.run_removals`).

The masked batch of :mod:`attnimp_sumo.model.importance` recomputes everything for every copy, although most of
it cannot depend on which agent is removed: ActorNet (per agent), MapNet (map only), the edge geometry,
every edge MLP of the edge features. Here the same network is evaluated once on the scene, and for each
removal copy only the rows whose inputs differ from the factual pass are recomputed (an "overlay" of changed
rows on the factual features), with the linear maps applied per node before the gathers (W cat(d, q, x_j)
= W_d d + W_q q + W_s x_j). A lane block's sum is linear, so a copy's is the factual sum plus the change of
its changed nodes only; the copies' attention edges go in cache-sized chunks. Same numbers to float
round-off (tested against rebuilt scenes; checked at run time against the model's own factual pass, falling
back to the masked batch if they ever differ).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import Predictor, actor_input


@dataclasses.dataclass
class _Overlay:
    """Per-copy features: ``base`` (M, n) (the factual pass) with rows ``rows`` (R, n) replacing
    (copy, index) wherever ``rowid`` (C, M) >= 0."""

    base: torch.Tensor
    rowid: torch.Tensor
    rows: torch.Tensor
    _stacked: torch.Tensor | None = dataclasses.field(default=None, repr=False, compare=False)

    @staticmethod
    def plain(base: torch.Tensor, copies: int) -> _Overlay:
        return _Overlay(base, torch.full((copies, base.shape[0]), -1, dtype=torch.long), base[:0])

    @property
    def changed(self) -> torch.Tensor:
        return self.rowid >= 0

    def gather(self, c: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(K, n): the features of (copy c[k], index u[k])."""
        if self.rows.shape[0] == 0:
            return self.base.index_select(0, u)
        if self._stacked is None:  # base and rows in one tensor, made once per overlay (gathers repeat)
            self._stacked = torch.cat([self.base, self.rows])
        ids = self.rowid[c, u]
        return self._stacked.index_select(0, torch.where(ids >= 0, ids + self.base.shape[0], u))

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> _Overlay:
        return _Overlay(fn(self.base), self.rowid, fn(self.rows) if self.rows.shape[0] else fn(self.base[:0]))


def _rows_of(affected: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    c, u = affected.nonzero(as_tuple=True)
    rowid = torch.full(affected.shape, -1, dtype=torch.long)
    rowid[c, u] = torch.arange(c.numel())
    return c, u, rowid


def _reaches(src_flag: torch.Tensor, dst: torch.Tensor, src: torch.Tensor, m_dst: int) -> torch.Tensor:
    """(C, m_dst) bool: destinations with an edge from a flagged source; src_flag (C, E) per edge."""
    hits = torch.zeros(src_flag.shape[0], m_dst).index_add(1, dst, src_flag.float())
    return hits > 0


#: Edges per chunk of the copies' attention layers (:func:`_att_rows`, :func:`_transformer_rows`): 8192 x 64
#: float32 = 2 MB per intermediate tensor, which stays in the CPU's cache. On a 70-agent Pasubio scene the
#: copies' first A2A layer has ~280k edges; unchunked, each of its passes over (edges, 64) streamed 72 MB
#: through memory: 282 ms, chunked 61 ms (lanegcn; 2,048-16,384 measured the same).
_EDGE_CHUNK = 8192


def _att_rows(layer: Any, xd: _Overlay, xs: _Overlay, e: Any, pd: torch.Tensor, affected: torch.Tensor,
              keep: torch.Tensor, record: list[Any] | None = None) -> _Overlay:
    """model.Att on the affected (copy, dst) rows only; edges with ``keep`` (C, E) False are absent.
    ``record`` (the factual pass, one copy): append the layer's attention vectors g(i, j) = m_ij."""
    c, i, rowid = _rows_of(affected)
    x_rows = xd.gather(c, i)
    ce, ee = (affected[:, e.dst] & keep).nonzero(as_tuple=True)
    row = rowid.view(-1).index_select(0, ce * rowid.shape[1] + e.dst.index_select(0, ee))
    w = layer.ctx[0].linear.weight  # (n_dst, 3 n_src): blocks for dist(edge), query(x_i), x_j
    ns = w.shape[1] // 3
    pq = _linear_gn(layer.query, x_rows) @ w[:, ns:2 * ns].T
    ps = xs.map(lambda x: x @ w[:, 2 * ns:].T)
    src = e.src.index_select(0, ee)

    def hidden(lo: int, hi: int) -> torch.Tensor:  # (hi - lo, n): the edges' hidden vectors, summed in place
        pre = pd.index_select(0, ee[lo:hi])
        pre += pq.index_select(0, row[lo:hi])
        pre += ps.gather(ce[lo:hi], src[lo:hi])
        return torch.relu_(_gn(layer.ctx[0].norm, pre))  # the message is ctx[1](hid), ctx[1] linear

    if record is not None:
        msg = layer.ctx[1](hidden(0, ee.numel()))
        record.append(SimpleNamespace(dst=e.dst[ee], src=e.src[ee], vectors=msg, weights=None))
        agg = torch.zeros(x_rows.shape[0], msg.shape[1]).index_add(0, row, msg)
    else:  # sum_j W m_ij = W sum_j m_ij: one matrix product per row instead of per edge
        agg = torch.zeros(x_rows.shape[0], w.shape[0])
        for lo in range(0, ee.numel(), _EDGE_CHUNK):  # chunks whose (edges, n) tensors stay in the CPU's cache
            agg.index_add_(0, row[lo:lo + _EDGE_CHUNK], hidden(lo, lo + _EDGE_CHUNK))
        agg = layer.ctx[1](agg)
    y = F_relu(_gn(layer.norm, layer.agt(x_rows) + agg))
    y = F_relu(_linear_gn(layer.linear, y) + x_rows)
    return _Overlay(xd.base, rowid, y)


def _att_pd(layer: Any, e: Any) -> torch.Tensor:
    w = layer.ctx[0].linear.weight
    return layer.dist(e.feat) @ w[:, : w.shape[1] // 3].T


def _transformer_rows(layer: Any, x: _Overlay, e: Any, rk: torch.Tensor, rv: torch.Tensor,
                      affected: torch.Tensor, keep: torch.Tensor, record: list[Any] | None = None) -> _Overlay:
    """model.TransformerA2A on the affected (copy, agent) rows only (``record``: as :func:`_att_rows`, with
    g(i, j) = W_o (sum_h a_h v_h) per edge and the softmax weights)."""
    from attnimp_sumo.model.layers import paper_vector_norms, scatter_softmax

    h, d = layer.heads, layer.d
    c, i, rowid = _rows_of(affected)
    x_rows = x.gather(c, i)
    xn = x.map(layer.norm1)
    q = layer.q(xn.gather(c, i))
    ce, ee = (affected[:, e.dst] & keep).nonzero(as_tuple=True)
    row = rowid.view(-1).index_select(0, ce * rowid.shape[1] + e.dst.index_select(0, ee))
    src = e.src.index_select(0, ee)
    pk, pv = xn.map(layer.k), xn.map(layer.v)

    def keys(lo: int, hi: int) -> torch.Tensor:
        return pk.gather(ce[lo:hi], src[lo:hi]) + rk.index_select(0, ee[lo:hi])

    def values(lo: int, hi: int) -> torch.Tensor:
        return pv.gather(ce[lo:hi], src[lo:hi]) + rv.index_select(0, ee[lo:hi])

    n_e = ee.numel()
    if record is not None:  # the factual pass: every edge's vectors are kept anyway
        v = values(0, n_e)
        logits = (q.index_select(0, row).view(-1, h, d) * keys(0, n_e).view(-1, h, d)).sum(-1) / math.sqrt(d)
        a = scatter_softmax(logits, row, x_rows.shape[0])
        av = (a[..., None] * v.view(-1, h, d)).reshape(-1, h * d)
        agg = layer.o(torch.zeros(x_rows.shape[0], h * d).index_add(0, row, av))  # o linear: o(sum) = sum(o)
        record.append(SimpleNamespace(dst=e.dst[ee], src=e.src[ee], vectors=layer.o(av), weights=a,
                                      paper=paper_vector_norms(logits, v.view(-1, h, d), row, x_rows.shape[0])))
    else:  # the copies: keys and values in cache-sized chunks; only the (edges, heads) logits are whole
        logits = torch.cat([(q.index_select(0, row[lo:lo + _EDGE_CHUNK]).view(-1, h, d)
                             * keys(lo, lo + _EDGE_CHUNK).view(-1, h, d)).sum(-1)
                            for lo in range(0, n_e, _EDGE_CHUNK)] or [torch.zeros(0, h)]) / math.sqrt(d)
        a = scatter_softmax(logits, row, x_rows.shape[0])
        agg = torch.zeros(x_rows.shape[0], h * d)
        for lo in range(0, n_e, _EDGE_CHUNK):
            hi = lo + _EDGE_CHUNK
            agg.index_add_(0, row[lo:hi], (a[lo:hi, :, None] * values(lo, hi).view(-1, h, d)).reshape(-1, h * d))
        agg = layer.o(agg)
    y = x_rows + agg
    y = y + layer.ff(layer.norm2(y))
    return _Overlay(x.base, rowid, y)


def _lane_block(conv: Any, b: int, x: _Overlay, pairs: list[tuple[str, torch.Tensor]],
                affected: torch.Tensor, memo: Callable[[str, Callable[[], Any]], Any]) -> _Overlay:
    """Block ``b`` of model.LaneConv on the affected (copy, node) rows only.

    Its sum ``temp(u) = W_ctr x_u + sum_key sum_{(u, v) in key} W_key x_v`` is linear (no bias), so for the
    copies it is the factual sum (``memo``'d per block) plus ``W (x_c - x_f)`` over the changed rows only:
    the edges from unchanged nodes, most of every affected row's edges, cost nothing."""
    fuse, norm, ctr2 = conv.fuse[b], conv.norm[b], conv.ctr2[b]
    c, u, rowid = _rows_of(affected)
    x_rows = x.gather(c, u)
    flat = rowid.view(-1)
    width = rowid.shape[1]
    if x.rows.shape[0] == 0:  # the factual pass (or no copy changed a node): the direct sum
        temp = fuse["ctr"](x_rows)
        for key, e in pairs:
            ce, ee = affected[:, e[0]].nonzero(as_tuple=True)
            src = e[1].index_select(0, ee)
            # fuse[key] is linear and per row: apply it to the gathered edges or every row, whichever is fewer
            msg = (fuse[key](x.gather(ce, src)) if ee.numel() < x.base.shape[0] + x.rows.shape[0]
                   else x.map(fuse[key]).gather(ce, src))
            temp.index_add_(0, flat.index_select(0, ce * width + e[0].index_select(0, ee)), msg)
    else:
        def factual_sum() -> torch.Tensor:
            t = fuse["ctr"](x.base)
            for key, e in pairs:
                t = t.index_add(0, e[0], fuse[key](x.base.index_select(0, e[1])))
            return t
        temp = memo(f"m2m-temp{b}", factual_sum).index_select(0, u)
        changed = x.changed
        xid = x.rowid.view(-1)
        c_prev, u_prev = changed.nonzero(as_tuple=True)
        node_of_row = torch.empty(x.rows.shape[0], dtype=torch.long)
        node_of_row[xid.index_select(0, c_prev * width + u_prev)] = u_prev  # the node of each row of x.rows
        delta = x.rows - x.base.index_select(0, node_of_row)  # (R, n): x_c - x_f of every changed row
        mine = changed.view(-1).index_select(0, c * width + u)  # affected rows that changed themselves
        if bool(mine.any()):
            k = mine.nonzero(as_tuple=True)[0]
            temp.index_add_(0, k, fuse["ctr"](delta.index_select(0, xid.index_select(0, c[k] * width + u[k]))))
        for key, e in pairs:
            ce, ee = (affected[:, e[0]] & changed[:, e[1]]).nonzero(as_tuple=True)
            if ee.numel() == 0:
                continue
            src_row = xid.index_select(0, ce * width + e[1].index_select(0, ee))
            temp.index_add_(0, flat.index_select(0, ce * width + e[0].index_select(0, ee)),
                            fuse[key](delta.index_select(0, src_row)))
    feat = _linear_gn(ctr2, F_relu(_gn(norm, temp)))
    return _Overlay(x.base, rowid, F_relu(feat + x_rows))


def F_relu(x: torch.Tensor) -> torch.Tensor:  # noqa: N802 - torch.nn.functional.relu
    return torch.relu(x)


def _gn(norm: Any, x: torch.Tensor) -> torch.Tensor:
    """GroupNorm(1, n) of (R, n) rows = a layer norm of each row with the group norm's affine (much faster)."""
    return torch.nn.functional.layer_norm(x, (x.shape[1],), norm.weight, norm.bias, norm.eps)


def _linear_gn(m: Any, x: torch.Tensor) -> torch.Tensor:
    """model.LinearGN via :func:`_gn`."""
    x = _gn(m.norm, m.linear(x))
    return torch.relu(x) if m.act else x


class FactualCache:
    """The factual pass of one scene's shared-prefix evaluation, kept so that later copies of the same scene
    (:func:`shared_removal_modes` with ``cache``) skip it: the first call fills it, later calls replay the
    same tensors (so their numbers are those of one call with every copy)."""

    def __init__(self) -> None:
        self.values: dict[str, Any] = {}
        self.fulls: list[_Overlay] = []
        self.filled = False
        self._i = 0

    def value(self, key: str, fn: Callable[[], Any]) -> Any:
        if key not in self.values:
            self.values[key] = fn()
        return self.values[key]

    def full(self, fn: Callable[[], _Overlay]) -> _Overlay:
        if not self.filled:
            self.fulls.append(fn())
            return self.fulls[-1]
        self._i += 1
        return self.fulls[self._i - 1]

    def rewind(self) -> None:
        self.filled, self._i = True, 0


def _step(stage: Callable[..., _Overlay], xd: _Overlay, xs: _Overlay | None, affected: torch.Tensor,
          keep: torch.Tensor, record: list[Any] | None = None, cache: FactualCache | None = None) -> _Overlay:
    """Run a stage for the factual pass (one copy, every row, every edge; its attention into ``record``) and
    for the copies (the affected rows only, the edges of ``keep`` (C, E)); the factual output becomes the
    base of the result. With ``cache`` the factual pass of a former call is replayed (``record`` then unused)."""
    m = xd.base.shape[0]

    def factual() -> _Overlay:
        return stage(_Overlay.plain(xd.base, 1), None if xs is None else _Overlay.plain(xs.base, 1),
                     torch.ones(1, m, dtype=torch.bool), torch.ones(1, keep.shape[1], dtype=torch.bool), record)
    full = factual() if cache is None else cache.full(factual)
    out = stage(xd, xs, affected, keep, None)
    return _Overlay(full.rows, out.rowid, out.rows)


@torch.no_grad()
def shared_removals(model: Predictor, scene: Scene, keep: np.ndarray, records: list[Any] | None = None) -> np.ndarray:
    """The ego's top-mode prediction (C, F, 2) [m] for each keep mask (C, A) of one scene: the model's output
    on the scene without the agents whose mask is False, by the shared-prefix evaluation (section comment).

    ``records``, if given, receives the factual pass's A2A attention, one record per layer (dst, src,
    vectors, weights as :class:`attnimp_sumo.model.network.AttentionRecord`)."""
    modes, probs = shared_removal_modes(model, scene, keep, records)
    return modes[np.arange(len(modes)), probs.argmax(axis=1)]


def shared_removal_modes(model: Predictor, scene: Scene, keep: np.ndarray, records: list[Any] | None = None,
                         cache: FactualCache | None = None) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`shared_removals`, every mode: the ego's K predicted modes (C, K, F, 2) [m], scene frame, and
    their probabilities (C, K) (softmax of the mode scores).

    ``cache`` (a :class:`FactualCache`, the same scene and model each call): the first call stores its factual
    pass, later calls reuse it, so copies chosen after seeing the factual attention (the paper's top-k
    removals) cost only their own rows; every call's numbers equal those of one call with all the copies."""
    cfg = model.cfg
    memo = cache.value if cache is not None else (lambda _key, fn: fn())
    if cache is not None and cache.fulls:
        cache.rewind()
    b = memo("batch", lambda: collate([scene]))
    keep_t = torch.from_numpy(np.asarray(keep, dtype=bool))
    removed = ~keep_t
    n_c, a, n = keep_t.shape[0], b.num_agents, b.num_nodes
    edges = memo("edges", lambda: model.edges(b))
    actors = _Overlay.plain(memo("actors", lambda: model.actor_net(actor_input(b, cfg), b.agent_size, b.agent_type)),
                            n_c)  # (A, n)
    nodes = _Overlay.plain(memo("nodes", lambda: model.map_net(b)), n_c)  # (N, n)

    e = edges["a2m"]  # dst node <- src agent; the edge goes with its agent
    for layer in model.a2m:
        pd = memo(f"a2m{id(layer)}", lambda layer=layer, e=e: _att_pd(layer, e))
        aff = nodes.changed | _reaches(actors.changed[:, e.src] | removed[:, e.src], e.dst, e.src, n)
        nodes = _step(lambda xd, xs, af, kp, rec, layer=layer, pd=pd, e=e: _att_rows(layer, xd, xs, e, pd, af, kp),
                      nodes, actors, aff, ~removed[:, e.src], cache=cache)
    pairs = [("left", b.left), ("right", b.right)]
    for s in model.m2m.scales:
        if s in b.suc:
            pairs += [(f"suc{s}", b.suc[s]), (f"pre{s}", b.suc[s].flip(0))]
    pairs = [(k, p) for k, p in pairs if p.shape[1]]
    for blk in range(len(model.m2m.fuse)):
        aff = nodes.changed.clone()
        for _, p in pairs:
            aff |= _reaches(nodes.changed[:, p[1]], p[0], p[1], n)
        nodes = _step(lambda xd, xs, af, kp, rec, blk=blk: _lane_block(model.m2m, blk, xd, pairs, af, memo),
                      nodes, None, aff, torch.ones(n_c, 1, dtype=torch.bool), cache=cache)
    e = edges["m2a"]  # dst agent <- src node; a removed agent's own output is never used again
    for layer in model.m2a:
        pd = memo(f"m2a{id(layer)}", lambda layer=layer, e=e: _att_pd(layer, e))
        aff = (actors.changed | _reaches(nodes.changed[:, e.src], e.dst, e.src, a)) & keep_t
        actors = _step(lambda xd, xs, af, kp, rec, layer=layer, pd=pd, e=e: _att_rows(layer, xd, xs, e, pd, af, kp),
                       actors, nodes, aff, torch.ones(n_c, e.dst.numel(), dtype=torch.bool), cache=cache)
    e = edges["a2a"]
    keep_e = keep_t[:, e.src] & keep_t[:, e.dst]
    for li, layer in enumerate(model.a2a):
        aff = (actors.changed | _reaches(actors.changed[:, e.src] | removed[:, e.src], e.dst, e.src, a)) & keep_t
        if li == len(model.a2a) - 1:
            aff[:, 1:] = False  # only the ego's output is needed from the last layer
        if cfg.a2a_kind == "lanegcn":
            pd = memo(f"a2a{li}", lambda layer=layer: _att_pd(layer, e))

            def stage(xd: _Overlay, xs: _Overlay, af: torch.Tensor, kp: torch.Tensor, rec: list[Any] | None,
                      layer: Any = layer, pd: torch.Tensor = pd) -> _Overlay:
                return _att_rows(layer, xd, xd, e, pd, af, kp, rec)
        else:
            rk, rv = memo(f"a2a{li}", lambda layer=layer: (lambda r: (layer.rk(r), layer.rv(r)))(layer.rel(e.feat)))

            def stage(xd: _Overlay, xs: _Overlay, af: torch.Tensor, kp: torch.Tensor, rec: list[Any] | None,
                      layer: Any = layer, rk: torch.Tensor = rk, rv: torch.Tensor = rv) -> _Overlay:
                return _transformer_rows(layer, xd, e, rk, rv, af, kp, rec)
        actors = _step(stage, actors, actors, aff, keep_e, records, cache)
    idx = torch.arange(n_c)
    x_ego = actors.gather(idx, torch.zeros(n_c, dtype=torch.long))  # (C, n)
    anchor = None
    if getattr(cfg, "cv_anchor", False):  # as Predictor.forward: constant velocity in the ego's own frame
        valid = b.hist_valid[0]
        last = valid.shape[0] - 1 - int(valid.flip(0).float().argmax())
        speed = b.hist_speed[0, last] * valid.any()
        t = cfg.step_length * torch.arange(1, cfg.future_steps + 1, dtype=torch.float32)
        anchor = torch.stack([speed * t, torch.zeros(cfg.future_steps)], -1)[None].expand(n_c, -1, -1)
    local, logits = model.pred_net(x_ego, anchor)  # (C, K, F, 2) in the ego's own frame, (C, K)
    cy, sy = torch.cos(b.agent_yaw[0]), torch.sin(b.agent_yaw[0])
    xy = torch.stack([cy * local[..., 0] - sy * local[..., 1], sy * local[..., 0] + cy * local[..., 1]], -1)
    probs = torch.softmax(logits.float(), dim=1)
    return (xy + b.agent_pos[0]).numpy().astype(np.float64), probs.numpy().astype(np.float64)
