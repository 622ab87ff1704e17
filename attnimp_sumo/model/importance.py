"""Agent importance: attention vectors -> scores, the paper's model-side removals, every scorer.

Definitions (docs/DESIGN.md "Importance" and "Model-side removal", exactly):

* Per A2A layer l, gamma_l(j) = ||g_l(ego, j)||_2, normalised over *all* edges into the ego, the self-edge
  included: gamma_hat_l(j) = gamma_l(j) / sum_k gamma_l(k). The ego's own share (the self-edge) is kept as
  ``self_share``; sum_{j != ego} gamma_hat_l(j) + self_share_l = 1. An agent with no edge into the ego (beyond
  the lanegcn distance threshold) has gamma = 0. Aggregations over layers: ``last``, ``max``, ``mean``.
* Model-side removal: agent j is deleted by masking it (all its nodes and edges); every leave-one-out of a
  scene plus the removal of all others run in one batched forward pass of masked copies of the scene. Ego
  prediction = the highest-scored mode. pred traj delta = mean over the F future steps of the pointwise L2
  between the ego predictions before and after [m]; pred error delta = ADE(after, gt) - ADE(before, gt) over
  the valid steps of the factual ego future [m]; angular delta = |angle(p_F - p_0) before - after| wrapped to
  [0, pi] [rad], p_0 = the ego's centre at t0 (the ego-frame origin), p_F = the last predicted step; null when
  either predicted displacement is below ``min_angle_displacement`` (a heading of a standing car is noise).

Every scorer has one interface: ``scorer(scene, model_view) -> (A-1,) float64``, one score per non-ego agent in
scene order, higher = more important (``model_view`` is None for the model-free ones). Ranks: 1 = highest
score, the ego excluded, ties broken by distance to the ego (nearer first) then by agent order; a null score
(undefined) gets a null rank.

Scorers (:func:`scorers`, the column order of scores.parquet): ``attention_last|max|mean`` (the paper's);
``distance`` (-distance [m] at t0); ``ttc`` (-time to collision [s] of oriented boxes at constant velocity and
heading over ``horizon``; never colliding: below every colliding agent, nearer misses first);
``closest_approach`` (-minimal centre distance [m] at constant velocity); ``lane_relation`` (below);
``softmax`` (transformer only: the last A2A layer's softmax weight of j -> ego, mean over heads);
``attention_paper`` (transformer only: the paper's e^{q.k/sqrt(d)} V vector, :func:`score_attention_paper`); ``rollout``
(Abnar & Zuidema 2020, :func:`rollout`: per layer A = the head-mean softmax weights (transformer) or the
row-normalised ||g(i, j)|| (lanegcn), A_hat = 0.5 A + 0.5 I with rows renormalised, R = A_hat_2 A_hat_1, the
score is R[ego, j]); ``saliency`` (||d ego prediction / d agent j's input||_F, :func:`saliency`);
``model_loo`` (the model's own leave-one-out pred traj delta [m]).

The model-free baselines (distance, ttc, closest_approach, lane_relation) are in :mod:`attnimp_sumo.scoring.baselines`;
the shared-prefix evaluation of removal copies in :mod:`attnimp_sumo.model.shared_removal`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import weakref
import zlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.config import ImportanceConfig
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.common.schemas import AGGREGATIONS
from attnimp_sumo.model.batch import Batch, collate
from attnimp_sumo.model.network import ModelOutput, Predictor
from attnimp_sumo.model.shared_removal import (  # noqa: F401 (shared_removals: tests, bench)
    FactualCache,
    shared_removal_modes,
    shared_removals,
)
from attnimp_sumo.scoring.attention import (
    ALL_REMOVED,
    FACTUAL,
    aggregate,
    attention_matrix,
    normalise_gamma,
    removal_copies,
    removal_deltas,
    rollout,
)
from attnimp_sumo.scoring.baselines import model_free_scorers

# ------------------------------------------------------------------------------ model side


@dataclasses.dataclass(frozen=True)
class ModelView:
    """What the model says about one scene of A agents (the ego is agent 0).

    gamma (L, A): ||g_l(ego, j)|| [feature units], column 0 = the self-edge; gamma_hat (L, A-1) and
    self_share (L,) from :func:`normalise_gamma` (NaN where undefined). mats (L, A, A): the per-layer
    attention matrices that rollout uses (row i = into i): the head-mean softmax weights (transformer) or the
    row-normalised ||g_l(i, j)|| (lanegcn, which has no softmax). softmax (A-1,): the last layer's head-mean
    softmax weight of the edge j -> ego (transformer; None for lanegcn).
    pred_before (F, 2) [m]: the ego's top-mode prediction, ego frame. pred_after (A, F, 2) [m]: the same after
    removing agent j (row j-1, j = 1..A-1) and after removing all others (last row). traj_delta, error_delta
    [m] and angular_delta [rad] (A,), rows as pred_after (NaN where undefined). saliency (A-1,) or None.
    Every mode: modes_before (K, F, 2), probs_before (K,), modes_after (A, K, F, 2), probs_after (A, K), and
    two deltas that a flip of the top mode cannot make jump (rows as pred_after, [m], :func:`mode_deltas`):
    traj_delta_matched (mode k against mode k, weighted by the factual probabilities) and
    traj_delta_weighted (between the probability-weighted mean trajectories).
    """

    gamma: np.ndarray
    gamma_hat: np.ndarray
    self_share: np.ndarray
    mats: np.ndarray
    softmax: np.ndarray | None
    pred_before: np.ndarray
    pred_after: np.ndarray
    traj_delta: np.ndarray
    error_delta: np.ndarray
    angular_delta: np.ndarray
    saliency: np.ndarray | None = None
    modes_before: np.ndarray | None = None
    probs_before: np.ndarray | None = None
    modes_after: np.ndarray | None = None
    probs_after: np.ndarray | None = None
    traj_delta_matched: np.ndarray | None = None
    traj_delta_weighted: np.ndarray | None = None
    gamma_paper: np.ndarray | None = None  # (L, A) ||paper's transformer attention vector||, column 0 the self-edge




def ego_top_mode(out: ModelOutput, batch: Batch) -> np.ndarray:
    """(C, F, 2) [m]: each copy's ego prediction of the highest-scored mode, scene (ego) frame."""
    ego = batch.ego_index
    best = out.mode_logits[ego].argmax(dim=1)
    return out.traj[ego, best].detach().cpu().numpy().astype(np.float64)


def ego_modes(out: ModelOutput, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    """Each copy's ego modes (C, K, F, 2) [m], scene frame, and their probabilities (C, K)."""
    ego = batch.ego_index
    probs = torch.softmax(out.mode_logits[ego].detach().float(), dim=1)
    return out.traj[ego].detach().cpu().numpy().astype(np.float64), probs.cpu().numpy().astype(np.float64)


def mode_deltas(modes_before: np.ndarray, probs_before: np.ndarray, modes_after: np.ndarray,
                probs_after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Model-side deltas over every mode, for R removals (docs/DESIGN.md, model-side deltas).

    modes_before (K, F, 2), probs_before (K,), modes_after (R, K, F, 2), probs_after (R, K). Returns
    (matched, weighted) [m], each (R,): matched = sum_k p_k * mean_t ||after_k(t) - before_k(t)|| with the
    factual probabilities p (each head's mode against itself: the heads are fixed outputs, so mode k before
    and after is the same hypothesis); weighted = mean_t ||sum_k q_k after_k(t) - sum_k p_k before_k(t)||
    with each pass's own probabilities (the change of the expected trajectory).
    """
    per_mode = np.linalg.norm(modes_after - modes_before[None], axis=-1).mean(axis=-1)  # (R, K)
    matched = per_mode @ probs_before
    mean_b = np.einsum("k,kfd->fd", probs_before, modes_before)
    mean_a = np.einsum("rk,rkfd->rfd", probs_after, modes_after)
    weighted = np.linalg.norm(mean_a - mean_b[None], axis=-1).mean(axis=-1)
    return matched, weighted


def _layer_arrays(rec: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    dst = rec.dst.detach().cpu().numpy()
    src = rec.src.detach().cpu().numpy()
    norm = rec.vectors.detach().norm(dim=1).cpu().numpy().astype(np.float64)
    w = None if rec.weights is None else rec.weights.detach().mean(dim=1).cpu().numpy().astype(np.float64)
    paper = getattr(rec, "paper", None)
    paper = None if paper is None else paper.detach().cpu().numpy().astype(np.float64)
    return dst, src, norm, w, paper


@contextlib.contextmanager
def _evaluating(model: Predictor) -> Iterator[None]:
    """The model in eval mode for the block, as it was afterwards. A model already in eval mode is left alone:
    ``Module.eval()`` walks every submodule (about 10 ms on lanegcn, 10 % of a 40-agent leave-one-out)."""
    was_training = model.training
    if was_training:
        model.eval()
    try:
        yield
    finally:
        if was_training:
            model.train(True)


REMOVAL_METHODS = ("shared", "masked")
Preds = dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]  # (scene, removal) -> (modes (K, F, 2), probs (K,))


def run_removals(model: Predictor, scenes: Sequence[Scene], max_copies: int = 256,
                 min_angle_displacement: float = 0.5, method: str = "shared",
                 every_removal: Sequence[bool] | None = None) -> list[ModelView]:
    """Attention and the model-side removals of ``scenes`` (each leave-one-out and the remove-all).

    ``masked``: every removal is a masked copy of its scene (collate n copies, mask one agent each), all
    copies of all scenes in as few batched forward passes as ``max_copies`` per pass allows. ``shared``
    (default, same numbers): the factual pass once per scene, then all its removal copies batched by
    :func:`shared_removals`, which recomputes only what a removal can change; checked against the factual
    pass of the model itself (a mismatch > 1e-4 m falls back to ``masked`` for that scene, with a warning).

    ``every_removal`` (per scene; default all True): False removes only the paper's top-k agents
    (:func:`attnimp_sumo.scoring.readouts.paper_removals`, chosen on the factual attention) and every other
    agent at once; the other agents' rows of pred_after, the deltas and the modes are NaN.
    """
    if method not in REMOVAL_METHODS:
        raise ValueError(f"removal method: expected one of {REMOVAL_METHODS}, got {method!r}")
    every = [True] * len(scenes) if every_removal is None else list(every_removal)
    if len(every) != len(scenes):
        raise ValueError(f"every_removal: {len(every)} flags for {len(scenes)} scenes")
    preds: Preds = {}
    attn: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
    with _evaluating(model), torch.no_grad():
        if method == "masked":
            jobs = [(s, sc, removal_copies(sc.num_agents) if every[s] else removal_copies(sc.num_agents)[:1])
                    for s, sc in enumerate(scenes)]
            _masked_passes(model, jobs, max_copies, preds, attn)
            _masked_passes(model, [(s, sc, _paper_copies(sc, attn[s][0])) for s, sc in enumerate(scenes)
                                   if not every[s]], max_copies, preds, attn)
        else:
            for s, sc in enumerate(scenes):
                _shared_scene(model, sc, s, max_copies, preds, attn, every[s])
    views = []
    for s, sc in enumerate(scenes):
        gamma, mats, soft, gpaper = attn[s]
        hat, self_share = normalise_gamma(gamma)
        modes_b, probs_b = preds[(s, FACTUAL)]
        missing = (np.full_like(modes_b, np.nan), np.full_like(probs_b, np.nan))
        rows = [preds.get((s, j), missing) for j in range(1, sc.num_agents)] + [preds[(s, ALL_REMOVED)]]
        modes_a, probs_a = np.stack([m for m, _ in rows]), np.stack([p for _, p in rows])
        before = modes_b[probs_b.argmax()]
        done = np.isfinite(probs_a).all(axis=1)
        best = np.where(done, np.nan_to_num(probs_a, nan=0.0).argmax(axis=1), 0)
        after = modes_a[np.arange(len(modes_a)), best]
        traj, err, ang = removal_deltas(before, after, sc.fut_xy[0].astype(np.float64), sc.fut_valid[0],
                                        min_angle_displacement)
        matched, weighted = mode_deltas(modes_b, probs_b, modes_a, probs_a)
        views.append(ModelView(gamma, hat, self_share, mats, soft, before, after, traj, err, ang,
                               modes_before=modes_b, probs_before=probs_b, modes_after=modes_a,
                               probs_after=probs_a, traj_delta_matched=matched, traj_delta_weighted=weighted,
                               gamma_paper=gpaper))
    return views


def _paper_copies(sc: Scene, gamma: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """The removal copies of the paper's top-k agents (by the factual ``gamma`` (L, A)) and the remove-all."""
    from attnimp_sumo.scoring.readouts import paper_removals

    xy = sc.hist_xy[1:, -1].astype(np.float64)
    chosen = set(paper_removals(normalise_gamma(gamma)[0], np.hypot(xy[:, 0], xy[:, 1])))
    return [(r, m) for r, m in removal_copies(sc.num_agents)[1:] if r in chosen or r == ALL_REMOVED]


def _masked_passes(model: Predictor, jobs: Sequence[tuple[int, Scene, list[tuple[int, np.ndarray]]]],
                   max_copies: int, preds: Preds, attn: dict[int, Any]) -> None:
    """Fill preds[(scene index, removal)] and attn[scene index] by masked copies: ``jobs`` = (scene index,
    scene, its copies (removal, keep mask))."""
    copies = [(s, sc, r, m) for s, sc, cps in jobs for r, m in cps]
    for start in range(0, len(copies), max_copies):
        chunk = copies[start:start + max_copies]
        batch = collate([sc for _, sc, _, _ in chunk])
        mask = torch.from_numpy(np.concatenate([m for _, _, _, m in chunk]))
        out = model(batch, agent_mask=mask, return_attention=True)
        modes, probs = ego_modes(out, batch)
        off = batch.agent_offset.numpy()
        layers = [_layer_arrays(rec) for rec in out.attention or []]
        for c, (s, _, r, _) in enumerate(chunk):
            preds[(s, r)] = (modes[c], probs[c])
            if r == FACTUAL:
                attn[s] = _factual_attention(layers, int(off[c]), int(off[c + 1]))


_VERIFIED: weakref.WeakSet[Any] = weakref.WeakSet()  # models whose shared-prefix pass matched their own pass
_DISAGREES: weakref.WeakSet[Any] = weakref.WeakSet()


def _shared_scene(model: Predictor, sc: Scene, s: int, max_copies: int, preds: Preds, attn: dict[int, Any],
                  every: bool = True) -> None:
    def fallback() -> None:
        _masked_passes(model, [(s, sc, removal_copies(sc.num_agents) if every else removal_copies(sc.num_agents)[:1])],
                       max_copies, preds, attn)
        if not every:
            _masked_passes(model, [(s, sc, _paper_copies(sc, attn[s][0]))], max_copies, preds, attn)

    if model in _DISAGREES:
        fallback()
        return
    copies = removal_copies(sc.num_agents)  # the first is the factual copy
    if not every:
        copies = copies[:1]
    keep = np.stack([m for _, m in copies])
    records: list[Any] = []
    cache = FactualCache()  # the factual pass once, whatever the number of chunks
    parts = [shared_removal_modes(model, sc, keep[i:i + max_copies], records if i == 0 else None, cache)
             for i in range(0, len(keep), max_copies)]
    modes, probs = np.concatenate([m for m, _ in parts]), np.concatenate([p for _, p in parts])
    got = modes[np.arange(len(modes)), probs.argmax(axis=1)]
    fact = _factual_attention([_layer_arrays(rec) for rec in records], 0, sc.num_agents)
    if model not in _VERIFIED:  # once per model (on a scene with others in it): the model's own pass agrees?
        batch = collate([sc])
        out = model(batch, return_attention=True)
        own = _factual_attention([_layer_arrays(rec) for rec in out.attention or []], 0, sc.num_agents)
        if np.abs(got[0] - ego_top_mode(out, batch)[0]).max() > 1e-4 or not np.allclose(fact[0], own[0], rtol=1e-4,
                                                                                      atol=1e-6):
            import warnings

            warnings.warn(f"scene {sc.scene_id}: the shared-prefix removal disagrees with the model's own pass "
                          "(has model.py changed?); using the masked batch", RuntimeWarning, stacklevel=3)
            _DISAGREES.add(model)
            fallback()
            return
        if sc.num_agents >= 3:
            _VERIFIED.add(model)
    attn[s] = fact
    if not every:  # the paper's top-k removals, chosen on the factual attention, from the same factual pass
        more = _paper_copies(sc, fact[0])
        keep_more = np.stack([m for _, m in more])
        parts = [shared_removal_modes(model, sc, keep_more[i:i + max_copies], None, cache)
                 for i in range(0, len(keep_more), max_copies)]
        copies = copies + more
        modes = np.concatenate([modes, *[m for m, _ in parts]])
        probs = np.concatenate([probs, *[p for _, p in parts]])
    for c, (r, _) in enumerate(copies):
        preds[(s, r)] = (modes[c], probs[c])


def _factual_attention(layers: list[tuple[np.ndarray, ...]], lo: int, hi: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """gamma (L, A), rollout matrices (L, A, A), the last layer's softmax into the ego of agents lo:hi, and
    the paper's transformer attention norms into the ego (L, A) (None for lanegcn)."""
    n = hi - lo
    gamma = np.zeros((len(layers), n))
    mats = np.zeros((len(layers), n, n))
    soft = None
    gpaper = np.zeros((len(layers), n)) if layers and all(p is not None for *_, p in layers) else None
    for li, (dst, src, norm, w, paper) in enumerate(layers):
        keep = (dst >= lo) & (dst < hi)
        d, s_, v = dst[keep] - lo, src[keep] - lo, norm[keep]
        into = d == 0
        gamma[li] = np.bincount(s_[into], weights=v[into], minlength=n)
        if gpaper is not None:
            gpaper[li] = np.bincount(s_[into], weights=paper[keep][into], minlength=n)
        if w is None:
            mats[li] = attention_matrix(d, s_, v, 0, n, normalise_rows=True)
        else:
            mats[li] = attention_matrix(d, s_, w[keep], 0, n, normalise_rows=False)
            soft = np.bincount(s_[into], weights=w[keep][into], minlength=n).astype(np.float64)
    return gamma, mats, (None if soft is None else soft[1:]), gpaper


def saliency(model: Predictor, scenes: Sequence[Scene], probes: int = 8, seed: int = 0,
             max_copies: int = 256) -> list[np.ndarray]:
    """Gradient saliency of the ego's top-mode prediction w.r.t. each other agent's input, per scene (A-1,).

    s_j = ||J_j||_F, J_j = d(ego trajectory (F*2) [m]) / d(agent j's input [m]): its history displacements
    (the two metric channels of ``actor_input``) and its position at t0 (``agent_pos``, through the relative
    positions of its edges). Estimated without bias in ||J_j||_F^2 (Hutchinson): ``probes`` vector-Jacobian
    products v_c^T J of one forward pass (a batched backward, ``is_grads_batched``; 1.6x faster than a pass
    over ``probes`` copies of the scene), v_c ~ Rademacher, s_j = sqrt(mean_c ||v_c^T J_j||^2). The
    probes of a scene are drawn from a generator seeded by (``seed``, the scene id), so a scene's saliency does
    not depend on which other scenes share its batch (the live co-simulation batches scenes differently from
    ``attnimp score``). The top mode is chosen on the unperturbed pass and held fixed (argmax has no gradient).
    """
    f = model.cfg.future_steps
    probe_v = [np.random.default_rng([seed, zlib.crc32(sc.scene_id.encode())]).choice(
        [-1.0, 1.0], size=(probes, f, 2)).astype(np.float32) for sc in scenes]
    sq = [np.zeros(sc.num_agents) for sc in scenes]
    per_pass = max(1, max_copies // max(1, probes))  # scenes per forward pass (``max_copies`` probe copies)
    with _evaluating(model):
        for start in range(0, len(scenes), per_pass):
            chunk = list(range(start, min(start + per_pass, len(scenes))))
            batch = collate([scenes[s] for s in chunk])
            batch.actor_input.requires_grad_(True)
            batch.agent_pos.requires_grad_(True)
            out = model(batch)  # one pass per scene; the probes share it (a batched backward, below)
            ego = batch.ego_index
            best = out.mode_logits[ego].argmax(dim=1)
            traj = out.traj[ego, best]  # (S, F, 2)
            v = torch.from_numpy(np.stack([probe_v[s] for s in chunk], axis=1))  # (probes, S, F, 2)
            gx, gp = torch.autograd.grad(traj, [batch.actor_input, batch.agent_pos], grad_outputs=v,
                                         is_grads_batched=True, allow_unused=True)  # (probes, A, ...) each
            g2 = torch.zeros(batch.num_agents)
            if gx is not None:
                g2 = g2 + (gx[:, :, :2] ** 2).sum(dim=(0, 2, 3))
            if gp is not None:
                g2 = g2 + (gp ** 2).sum(dim=(0, 2))
            g2n = g2.detach().numpy().astype(np.float64)
            off = batch.agent_offset.numpy()
            for i, s in enumerate(chunk):
                sq[s] += g2n[off[i]:off[i + 1]]
    return [np.sqrt(q[1:] / probes) for q in sq]


# ------------------------------------------------------------------------------ the scorers

def _attention(how: str) -> Callable[[Scene, ModelView], np.ndarray]:
    def scorer(scene: Scene, view: ModelView) -> np.ndarray:
        return aggregate(view.gamma_hat, how)
    scorer.__doc__ = f"gamma_hat aggregated over layers by {how!r} (the paper's score)."
    return scorer


def score_softmax(scene: Scene, view: ModelView) -> np.ndarray:
    """The last A2A layer's softmax weight of j -> ego, mean over heads (transformer only)."""
    if view.softmax is None:
        raise ValueError("score_softmax: the lanegcn kind has no softmax weights")
    return view.softmax


def score_attention_paper(scene: Scene, view: ModelView) -> np.ndarray:
    """The last A2A layer's ||concat_h e^{q_h.k_h/sqrt(d)} v_h|| into the ego (the paper's transformer attention
    vector, :func:`attnimp_sumo.model.layers.paper_vector_norms`), normalised over every edge into the ego,
    the self-edge included, as gamma_hat (transformer only)."""
    if view.gamma_paper is None:
        raise ValueError("score_attention_paper: the lanegcn kind has no softmax attention (its g is the paper's)")
    return normalise_gamma(view.gamma_paper)[0][-1]


def score_rollout(scene: Scene, view: ModelView) -> np.ndarray:
    """Row 'ego' of the attention rollout over the A2A layers (:func:`rollout` of ``view.mats``)."""
    return rollout(view.mats)[0, 1:]


def score_saliency(scene: Scene, view: ModelView) -> np.ndarray:
    """||d ego prediction / d agent input||_F (:func:`saliency`)."""
    if view.saliency is None:
        raise ValueError("score_saliency: the view holds no saliency (run importance.saliency)")
    return view.saliency


def score_model_loo(scene: Scene, view: ModelView) -> np.ndarray:
    """The model's own leave-one-out pred traj delta [m] (what the model knows, an upper bound)."""
    return view.traj_delta[:-1]


def scorers(a2a_kind: str, cfg: ImportanceConfig | None = None) -> dict[str, Callable[[Scene, Any], np.ndarray]]:
    """Every scorer for a model kind, by name, in the column order of scores.parquet."""
    cfg = cfg or ImportanceConfig()
    out: dict[str, Callable[[Scene, Any], np.ndarray]] = {f"attention_{h}": _attention(h) for h in AGGREGATIONS}
    out.update(model_free_scorers(cfg.horizon, cfg.dt, cfg.lane_lookahead))
    if a2a_kind == "transformer":
        out["softmax"] = score_softmax
        out["attention_paper"] = score_attention_paper
    out["rollout"] = score_rollout
    out["saliency"] = score_saliency
    out["model_loo"] = score_model_loo
    return out


def score_scenes(model: Predictor, scenes: Sequence[Scene], cfg: ImportanceConfig | None = None,
                 levels: Sequence[str] | None = None) -> list[tuple[ModelView, dict[str, np.ndarray]]]:
    """(view, {scorer name: (A-1,) scores}) of each scene: one batched removal pass + one saliency pass.

    ``levels`` (per scene, default all "all"): the read-outs of each scene
    (:mod:`attnimp_sumo.scoring.readouts`): "paper" removes only the paper's top-k agents and the rest at once
    (model_loo null), "report" every agent, "all" also saliency (else null)."""
    from attnimp_sumo.scoring.readouts import gets_everything, removes_all

    cfg = cfg or ImportanceConfig()
    levels = ["all"] * len(scenes) if levels is None else list(levels)
    views = run_removals(model, scenes, cfg.max_copies, cfg.min_angle_displacement, cfg.removal_method,
                         every_removal=[removes_all(lv) for lv in levels])
    want = [i for i, lv in enumerate(levels) if gets_everything(lv)]
    sal: list[np.ndarray | None] = [None] * len(scenes)
    if want:
        for i, v in zip(want, saliency(model, [scenes[i] for i in want], cfg.saliency_probes, cfg.seed,
                                       cfg.max_copies), strict=True):
            sal[i] = v
    table = scorers(model.cfg.a2a_kind, cfg)
    out = []
    for sc, view, s, lv in zip(scenes, views, sal, levels, strict=True):
        view = dataclasses.replace(view, saliency=np.full(sc.num_agents - 1, np.nan) if s is None else s)
        row = {name: np.asarray(fn(sc, view), dtype=np.float64) for name, fn in table.items()}
        if not removes_all(lv):  # the model's own leave-one-out is known for the top-k agents only: not a scorer
            row["model_loo"] = np.full(sc.num_agents - 1, np.nan)
        out.append((view, row))
    return out
