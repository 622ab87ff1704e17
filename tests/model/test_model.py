"""The predictor: shapes, attention vectors that add up to what the layer uses, permutation, masking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from attnimp_sumo.bench.model import synthetic_scene
from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.common.scene import AGENT_FIELDS, Scene
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.layers import Att, Edges, TransformerA2A
from attnimp_sumo.model.network import build_model

# one thread: the tiny tensors here gain nothing from two, and the CPU is shared
torch.set_num_threads(1)

KINDS = ("lanegcn", "transformer")
SMALL = dict(hidden=32, actor_channels=(16, 32), mapnet_blocks=1, m2m_blocks=1, heads=4, a2a_dist=60.0)


def small_model(kind: str, **kw) -> torch.nn.Module:
    return build_model(ModelConfig(a2a_kind=kind, **{**SMALL, **kw}), seed=1).eval()


def keep_agents(scene: Scene, idx) -> Scene:
    """The scene rebuilt with only the agents ``idx`` (in that order)."""
    idx = np.asarray(idx)
    return dataclasses.replace(scene, **{n: getattr(scene, n)[idx] for n in AGENT_FIELDS}).validate()


def two_way_road_scenes(n: int = 3, agents: int = 7) -> list[Scene]:
    return [synthetic_scene(seed, num_agents=agents) for seed in range(n)]


@pytest.mark.parametrize("kind", KINDS)
def test_outputs_have_one_trajectory_set_per_agent_and_one_record_per_a2a_layer(kind):
    scenes = two_way_road_scenes(2, agents=5)
    batch = collate(scenes)
    out = small_model(kind)(batch, return_attention=True)
    a = sum(s.num_agents for s in scenes)
    assert batch.agent_offset.tolist() == [0, 5, 10]
    assert out.traj.shape == (a, 6, 80, 2) and out.mode_logits.shape == (a, 6)
    assert len(out.attention) == 2
    for rec in out.attention:
        assert rec.dst.shape == rec.src.shape and rec.vectors.shape == (rec.dst.shape[0], 32)
        assert (rec.weights is None) == (kind == "lanegcn")
        # edges stay inside a scene and every agent has its self-edge
        assert torch.equal(batch.agent_scene[rec.dst], batch.agent_scene[rec.src])
        self_edges = rec.dst[rec.dst == rec.src]
        assert sorted(self_edges.tolist()) == list(range(a))
    assert torch.isfinite(out.traj).all()


def test_scene_frame_trajectory_is_the_agent_frame_one_rotated_and_shifted():
    scene = synthetic_scene(4, num_agents=6)
    batch = collate([scene])
    out = small_model("lanegcn")(batch)
    yaw, pos = batch.agent_yaw, batch.agent_pos
    k = int(np.flatnonzero(scene.hist_yaw[:, -1] > 3)[0])  # an agent on the opposite carriageway
    assert abs(float(yaw[k]) - math.pi) < 1e-5
    local = out.traj_local[k]
    expect = torch.stack([-local[..., 0], -local[..., 1]], -1) + pos[k]
    torch.testing.assert_close(out.traj[k], expect, atol=1e-4, rtol=0)


def _capture_inputs(model, layers):
    seen = {}

    def hook(i):
        def f(mod, args, output):
            seen[i] = (args[0].detach().clone(), output[0].detach().clone())
        return f

    hs = [layer.register_forward_hook(hook(i)) for i, layer in enumerate(layers)]
    return seen, hs


def _edge_feat(batch, i: int, j: int) -> torch.Tensor:
    """Relative position of j in i's frame and the relative heading, computed from scratch."""
    yi, yj = float(batch.agent_yaw[i]), float(batch.agent_yaw[j])
    d = (batch.agent_pos[j] - batch.agent_pos[i]).double().numpy()
    rel = [math.cos(yi) * d[0] + math.sin(yi) * d[1], -math.sin(yi) * d[0] + math.cos(yi) * d[1]]
    return torch.tensor([[rel[0], rel[1], math.cos(yj - yi), math.sin(yj - yi)]], dtype=torch.float32)


def _neighbours(batch, i: int, dist: float) -> list[int]:
    s = int(batch.agent_scene[i])
    lo, hi = int(batch.agent_offset[s]), int(batch.agent_offset[s + 1])
    return [j for j in range(lo, hi) if float((batch.agent_pos[j] - batch.agent_pos[i]).norm()) <= dist]


def test_lanegcn_attention_vectors_sum_to_the_aggregated_message_of_each_layer():
    model = small_model("lanegcn")
    batch = collate(two_way_road_scenes(2))
    seen, hooks = _capture_inputs(model, model.a2a)
    out = model(batch, return_attention=True)
    for h in hooks:
        h.remove()
    for li, rec in enumerate(out.attention):
        layer: Att = model.a2a[li]
        summed = torch.zeros_like(rec.aggregate).index_add(0, rec.dst, rec.vectors)
        torch.testing.assert_close(summed, rec.aggregate, atol=1e-5, rtol=0)
        x, y = seen[li]
        with torch.no_grad():
            for i in range(batch.num_agents):  # the paper's equation, edge by edge, self-edge included
                msg = sum(layer.message(x, x, Edges(torch.tensor([i]), torch.tensor([j]), _edge_feat(batch, i, j)))[0]
                          for j in _neighbours(batch, i, model.cfg.a2a_dist))
                torch.testing.assert_close(msg, rec.aggregate[i], atol=1e-5, rtol=0)
            # and the layer's output is built from exactly that aggregate
            y2 = torch.relu(layer.norm(layer.agt(x) + rec.aggregate))
            torch.testing.assert_close(torch.relu(layer.linear(y2) + x), y, atol=1e-5, rtol=0)


def test_transformer_attention_vectors_sum_to_the_attention_output_before_the_residual():
    model = small_model("transformer")
    batch = collate(two_way_road_scenes(2))
    seen, hooks = _capture_inputs(model, model.a2a)
    out = model(batch, return_attention=True)
    for h in hooks:
        h.remove()
    for li, rec in enumerate(out.attention):
        layer: TransformerA2A = model.a2a[li]
        summed = torch.zeros_like(rec.aggregate).index_add(0, rec.dst, rec.vectors)
        torch.testing.assert_close(summed, rec.aggregate, atol=1e-5, rtol=0)
        x, y = seen[li]
        hd, d = layer.heads, layer.d
        with torch.no_grad():
            xn = layer.norm1(x)
            for i in range(batch.num_agents):  # dense multi-head attention over i's neighbours
                nb = _neighbours(batch, i, model.cfg.a2a_dist)
                r = layer.rel(torch.cat([_edge_feat(batch, i, j) for j in nb]))
                q = layer.q(xn[i]).view(hd, d)
                k = (layer.k(xn[nb]) + layer.rk(r)).view(len(nb), hd, d)
                v = (layer.v(xn[nb]) + layer.rv(r)).view(len(nb), hd, d)
                a = torch.softmax((k * q).sum(-1) / math.sqrt(d), dim=0)  # (nb, heads)
                att = layer.o((a[..., None] * v).sum(0).reshape(-1))
                torch.testing.assert_close(att, rec.aggregate[i], atol=1e-5, rtol=0)
                w = rec.weights[rec.dst == i]
                torch.testing.assert_close(w.sum(0), torch.ones(hd), atol=1e-5, rtol=0)
            y2 = x + rec.aggregate
            torch.testing.assert_close(y2 + layer.ff(layer.norm2(y2)), y, atol=1e-5, rtol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_permuting_the_other_agents_permutes_every_output(kind):
    model = small_model(kind)
    scene = synthetic_scene(7, num_agents=7)
    perm = np.array([0, 4, 2, 6, 1, 5, 3])
    out = model(collate([scene]), return_attention=True)
    outp = model(collate([keep_agents(scene, perm)]), return_attention=True)
    torch.testing.assert_close(outp.traj, out.traj[perm], atol=1e-4, rtol=0)
    torch.testing.assert_close(outp.mode_logits, out.mode_logits[perm], atol=1e-5, rtol=0)
    for rec, recp in zip(out.attention, outp.attention, strict=True):
        a = {(int(i), int(j)): v for i, j, v in zip(rec.dst, rec.src, rec.vectors, strict=True)}
        for i, j, v in zip(recp.dst, recp.src, recp.vectors, strict=True):
            torch.testing.assert_close(v, a[(perm[int(i)], perm[int(j)])], atol=1e-5, rtol=0)
        assert len(a) == recp.dst.shape[0]


@pytest.mark.parametrize("kind", KINDS)
def test_masked_agent_gives_exactly_the_outputs_of_the_scene_without_it(kind):
    model = small_model(kind)
    scene = synthetic_scene(11, num_agents=6)
    n = scene.num_agents
    # one batch: a copy of the scene per removable agent, that agent masked in it
    batch = collate([scene] * (n - 1))
    mask = torch.ones(batch.num_agents, dtype=torch.bool)
    for c, k in enumerate(range(1, n)):
        mask[c * n + k] = False
    out = model(batch, agent_mask=mask, return_attention=True)
    for c, k in enumerate(range(1, n)):
        rest = [a for a in range(n) if a != k]
        ref = model(collate([keep_agents(scene, rest)]), return_attention=True)
        glob = [c * n + a for a in rest]
        torch.testing.assert_close(out.traj[glob], ref.traj, atol=1e-5, rtol=0)
        torch.testing.assert_close(out.mode_logits[glob], ref.mode_logits, atol=1e-5, rtol=0)
        for rec, rr in zip(out.attention, ref.attention, strict=True):
            inside = (rec.dst >= c * n) & (rec.dst < (c + 1) * n)
            assert not ((rec.src == c * n + k) | (rec.dst == c * n + k)).any()
            to_local = {g: i for i, g in enumerate(glob)}
            got = {(to_local[int(i)], to_local[int(j)]): v
                   for i, j, v in zip(rec.dst[inside], rec.src[inside], rec.vectors[inside], strict=True)}
            assert len(got) == rr.dst.shape[0]
            for i, j, v in zip(rr.dst, rr.src, rr.vectors, strict=True):
                torch.testing.assert_close(got[(int(i), int(j))], v, atol=1e-5, rtol=0)


def test_no_mask_and_an_all_true_mask_agree():
    model = small_model("transformer")
    batch = collate(two_way_road_scenes(2))
    a = model(batch)
    b = model(batch, agent_mask=torch.ones(batch.num_agents, dtype=torch.bool))
    assert torch.equal(a.traj, b.traj)


def test_far_agent_beyond_the_a2a_distance_gets_no_edge_to_the_ego():
    model = small_model("lanegcn", a2a_dist=20.0)
    scene = synthetic_scene(3, num_agents=8)
    out = model(collate([scene]), return_attention=True)
    d = np.hypot(*scene.hist_xy[:, -1].T)
    rec = out.attention[-1]
    into_ego = set(rec.src[rec.dst == 0].tolist())
    assert into_ego == {int(j) for j in np.flatnonzero(d <= 20.0)}


def test_model_config_refuses_an_unknown_a2a_kind_in_one_line():
    with pytest.raises(ValueError, match="a2a_kind"):
        ModelConfig(a2a_kind="gat")
    with pytest.raises(ValueError, match="heads"):
        ModelConfig(hidden=64, heads=5)


@pytest.mark.parametrize("kind", KINDS)
def test_an_ego_alone_and_a_scene_without_lanes_still_predict(kind):
    model = small_model(kind)
    alone = synthetic_scene(0, num_agents=1)
    road = synthetic_scene(1, num_agents=3)
    e = np.zeros((0, 2), np.int64)
    no_map = dataclasses.replace(
        road, **{n: getattr(road, n)[:0] for n in ("node_lane", "node_ctr", "node_vec", "node_width",
                                                    "node_speed_limit", "node_is_junction", "node_tl_controlled",
                                                    "node_tl_state", "node_tl_since")},
        suc_edges={k: e for k in road.suc_edges}, left_edges=e, right_edges=e).validate()
    out = model(collate([alone, no_map]), return_attention=True)
    assert out.traj.shape == (4, 6, 80, 2) and torch.isfinite(out.traj).all()
    rec = out.attention[0]
    assert rec.src[rec.dst == 0].tolist() == [0]  # the lone ego attends to itself only


def test_the_paper_attention_vector_is_the_papers_equation_edge_by_edge():
    """rec.paper = ||concat_h e^{q_h.k_h / sqrt(d) - m_i} v_h||, m_i the largest logit over all heads and edges
    into i: computed here densely in float64 from the layer's own weights."""
    model = small_model("transformer")
    batch = collate(two_way_road_scenes(2))
    seen, hooks = _capture_inputs(model, model.a2a)
    out = model(batch, return_attention=True)
    for h in hooks:
        h.remove()
    for li, rec in enumerate(out.attention):
        layer: TransformerA2A = model.a2a[li]
        hd, d = layer.heads, layer.d
        x, _ = seen[li]
        with torch.no_grad():
            xn = layer.norm1(x)
            for i in range(batch.num_agents):
                nb = _neighbours(batch, i, model.cfg.a2a_dist)
                r = layer.rel(torch.cat([_edge_feat(batch, i, j) for j in nb]))
                q = layer.q(xn[i]).view(hd, d).double()
                k = (layer.k(xn[nb]) + layer.rk(r)).view(len(nb), hd, d).double()
                v = (layer.v(xn[nb]) + layer.rv(r)).view(len(nb), hd, d).double()
                logit = (k * q).sum(-1) / math.sqrt(d)  # (nb, heads)
                want = (torch.exp(logit - logit.max())[..., None] * v).reshape(len(nb), -1).norm(dim=1)
                sel = rec.dst == i
                got = dict(zip(rec.src[sel].tolist(), rec.paper[sel].double().tolist(), strict=True))
                torch.testing.assert_close(torch.tensor([got[j] for j in nb], dtype=torch.float64), want,
                                           atol=1e-5, rtol=1e-4)


def test_the_paper_attention_vector_stays_finite_when_the_logits_are_huge():
    model = small_model("transformer")
    with torch.no_grad():
        for layer in model.a2a:
            layer.q.weight.mul_(300.0)  # logits of thousands: e^l overflows float32 without the shift
    out = model(collate(two_way_road_scenes(1)), return_attention=True)
    for rec in out.attention:
        assert torch.isfinite(rec.paper).all() and (rec.paper > 0).any()
