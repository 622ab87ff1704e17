"""Attention arithmetic: attention vectors -> normalised importance, aggregation, rollout, ranks; and the
model-side deltas of a removal (numpy only: neither torch nor libsumo).

Definitions (docs/DESIGN.md, "Importance" and "Model-side removal"): per A2A layer l, gamma_l(j) =
||g_l(ego, j)||_2, normalised over *all* edges into the ego, the self-edge included, so that
sum_{j != ego} gamma_hat_l(j) + self_share_l = 1; aggregations over layers ``last``, ``max``, ``mean``. The
model (:mod:`attnimp_sumo.model.importance`) supplies the per-edge values; everything computed from them is
here, so the scores table (:mod:`attnimp_sumo.scoring.table`) and the scorers share one definition.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from attnimp_sumo.common.geometry import angle_between
from attnimp_sumo.common.scene import AGENT_FIELDS, Scene
from attnimp_sumo.common.schemas import AGGREGATIONS

ALL_REMOVED = -1  # the removal index of "remove every other agent"
FACTUAL = -2  # nothing removed


def normalise_gamma(gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raw norms (L, A) into the ego (column 0 = the self-edge) -> (gamma_hat (L, A-1), self_share (L,)).

    A layer whose norms sum to 0 (nothing reached the ego) is undefined: NaN there (written as null).
    """
    gamma = np.asarray(gamma, dtype=np.float64)
    total = gamma.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        hat = np.where(total > 0, gamma / np.where(total > 0, total, 1.0), np.nan)
    return hat[:, 1:], hat[:, 0]


def aggregate(gamma_hat: np.ndarray, how: str = "last") -> np.ndarray:
    """gamma_hat (L, n) -> (n,): the last layer's, or the max / mean over layers."""
    if how == "last":
        return gamma_hat[-1]
    if how == "max":
        return gamma_hat.max(axis=0)
    if how == "mean":
        return gamma_hat.mean(axis=0)
    raise ValueError(f"aggregation: expected one of {AGGREGATIONS}, got {how!r}")


def rollout(mats: np.ndarray) -> np.ndarray:
    """Attention rollout (Abnar & Zuidema 2020) of per-layer attention matrices (L, A, A), row i = into i.

    With the residual: A_hat_l = 0.5 A_l + 0.5 I, each row renormalised to sum 1; R = A_hat_L ... A_hat_1
    (the last layer on the left: row i of R is how much of each input token reaches output i).
    """
    mats = np.asarray(mats, dtype=np.float64)
    n = mats.shape[-1]
    out = np.eye(n)
    for a in mats:
        a_hat = 0.5 * a + 0.5 * np.eye(n)
        a_hat = a_hat / a_hat.sum(axis=1, keepdims=True)
        out = a_hat @ out
    return out


def rank_scores(score: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Ranks of non-ego agents, 1 = highest score; ties by distance, then order; NaN score -> rank 0 (null)."""
    score = np.asarray(score, dtype=np.float64)
    ok = np.isfinite(score)
    idx = np.flatnonzero(ok)
    order = idx[np.lexsort((idx, np.asarray(distance)[idx], -score[idx]))]
    rank = np.zeros(score.shape[0], dtype=np.int64)
    rank[order] = np.arange(1, order.size + 1)
    return rank


def ego_gamma_from_edges(dst: np.ndarray, src: np.ndarray, values: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    """Per copy c of a batch, the per-edge value into its ego summed by local source: list of (A_c,) arrays.

    ``dst``, ``src`` (E,) global agent indices, ``values`` (E,), ``offsets`` (C+1,) agent offsets (the ego of
    copy c is ``offsets[c]``). Agents with no edge into the ego get 0.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    into_ego = np.isin(dst, offsets[:-1])
    total = np.bincount(src[into_ego], weights=values[into_ego], minlength=int(offsets[-1])).astype(np.float64)
    # an edge into copy c's ego comes from an agent of copy c, so summing by source is per copy
    return [total[offsets[c]:offsets[c + 1]] for c in range(offsets.size - 1)]


def attention_matrix(dst: np.ndarray, src: np.ndarray, values: np.ndarray, lo: int, hi: int,
                     normalise_rows: bool) -> np.ndarray:
    """The (n, n) matrix M[i, j] = value of edge j -> i among agents lo:hi (rows normalised if asked)."""
    n = hi - lo
    keep = (dst >= lo) & (dst < hi)
    flat = (dst[keep] - lo) * n + (src[keep] - lo)
    m = np.bincount(flat, weights=values[keep], minlength=n * n).reshape(n, n).astype(np.float64)
    if normalise_rows:
        s = m.sum(axis=1, keepdims=True)
        m = np.divide(m, s, out=np.zeros_like(m), where=s > 0)
    return m


def removal_deltas(before: np.ndarray, after: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray,
                   min_disp: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """docs/DESIGN.md's model-side deltas for R removals.

    before (F, 2), after (R, F, 2) ego predictions [m] in the ego frame; gt (F, 2) the factual future, gt_valid
    (F,). Returns (pred_traj_delta [m], pred_error_delta [m], pred_angular_delta [rad]), each (R,); NaN where
    undefined (no valid ground-truth step; a displacement under ``min_disp``).
    """
    before = np.asarray(before, dtype=np.float64)
    after = np.asarray(after, dtype=np.float64)
    traj = np.linalg.norm(after - before[None], axis=-1).mean(axis=-1)
    v = np.asarray(gt_valid, dtype=bool)
    if v.any():
        ade_b = np.linalg.norm(before[v] - gt[v], axis=-1).mean()
        ade_a = np.linalg.norm(after[:, v] - gt[None, v], axis=-1).mean(axis=-1)
        err = ade_a - ade_b
    else:
        err = np.full(after.shape[0], np.nan)
    d_b, d_a = before[-1], after[:, -1]  # displacement from p_0 = origin (the ego at t0)
    ang = angle_between(np.arctan2(d_b[1], d_b[0]) - np.arctan2(d_a[:, 1], d_a[:, 0]))
    ok = (np.hypot(*d_b) >= min_disp) & (np.hypot(d_a[:, 0], d_a[:, 1]) >= min_disp)
    return traj, err, np.where(ok, ang, np.nan)


def drop_agents(scene: Scene, keep: Sequence[int] | np.ndarray) -> Scene:
    """The scene rebuilt with only the agents ``keep`` (indices, the ego 0 first); the map is unchanged."""
    keep = np.asarray(keep, dtype=np.int64)
    if keep.size == 0 or keep[0] != 0:
        raise ValueError(f"scene {scene.scene_id}: drop_agents must keep the ego (index 0) first")
    return dataclasses.replace(scene, **{n: getattr(scene, n)[keep] for n in AGENT_FIELDS})


def removal_copies(num_agents: int) -> list[tuple[int, np.ndarray]]:
    """The masked copies of one scene: (removed, keep mask (A,) bool) for the factual pass, each leave-one-out
    removal j = 1..A-1, and the removal of all others (``ALL_REMOVED``)."""
    out = [(FACTUAL, np.ones(num_agents, bool))]
    for j in range(1, num_agents):
        m = np.ones(num_agents, bool)
        m[j] = False
        out.append((j, m))
    only_ego = np.zeros(num_agents, bool)
    only_ego[0] = True
    out.append((ALL_REMOVED, only_ego))
    return out
