"""Ranking metrics of one scene's agents: the one definition used by training (``model.supervised``), the
counterfactual evaluation (``model.cf_eval``) and the report (``analysis.stats``, whose vectorised
``scene_rank_metrics`` computes exactly these for all scenes at once). numpy only.

``score`` ranks the agents (higher = more important); ``gain`` >= 0 is what the simulation says they matter
(the sim traj delta above the noise floor, else 0). Every function returns NaN where its metric is not
defined (no gain to find, fewer than three agents, a constant side).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def avg_rank(a: np.ndarray) -> np.ndarray:
    """Average ranks (1-based, ties share their mean rank), as scipy.stats.rankdata, without overhead."""
    sorter = np.argsort(a, kind="mergesort")
    inv = np.empty(a.size, dtype=np.int64)
    inv[sorter] = np.arange(a.size)
    s = a[sorter]
    obs = np.r_[True, s[1:] != s[:-1]]
    dense = obs.cumsum()[inv]
    count = np.r_[np.flatnonzero(obs), a.size]
    return 0.5 * (count[dense] + count[dense - 1] + 1)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rho (Pearson of average ranks) of one scene's agents; NaN when fewer than 3 agents or
    either side is constant."""
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    ra, rb = avg_rank(a), avg_rank(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float(np.clip((ra * rb).sum() / math.sqrt((ra * ra).sum() * (rb * rb).sum()), -1.0, 1.0))


def kendall(a: np.ndarray, b: np.ndarray) -> float:
    """Kendall tau-b of one scene's agents (O(n^2) pairs, fine for scene sizes); NaN when fewer than
    3 agents or either side is constant."""
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    iu = np.triu_indices(a.size, 1)
    dx = np.sign(a[:, None] - a[None, :])[iu]
    dy = np.sign(b[:, None] - b[None, :])[iu]
    n0 = dx.size
    n1, n2 = int((dx == 0).sum()), int((dy == 0).sum())
    return float(np.clip((dx * dy).sum() / math.sqrt((n0 - n1) * (n0 - n2)), -1.0, 1.0))


def ndcg_at_k(score: np.ndarray, gain: np.ndarray, k: int = 3) -> float:
    """NDCG@k of ranking by ``score`` (descending; ties broken pessimistically) with ``gain`` >= 0.

    NaN when every gain is 0 (nothing to find in this scene).
    """
    gain = np.clip(np.asarray(gain, dtype=np.float64), 0.0, None)
    if gain.size == 0 or gain.max() <= 0:
        return math.nan
    disc = 1.0 / np.log2(np.arange(2, k + 2))
    # pessimistic ties: among equal scores the lowest gain comes first
    order = np.lexsort((gain, -np.asarray(score, dtype=np.float64)))[:k]
    ideal = np.sort(gain)[::-1][:k]
    return float((gain[order] * disc[: order.size]).sum() / (ideal * disc[: ideal.size]).sum())


def precision_at_1(score: np.ndarray, gain: np.ndarray) -> float:
    """1 if the top-scored agent is the one whose deletion moved the ego most, else 0.

    Ties in score count as a fraction (1 / number tied at the top if the right one is among them).
    NaN when every gain is 0.
    """
    if gain.size == 0 or gain.max() <= 0:
        return math.nan
    top = np.flatnonzero(score == score.max())
    best = np.flatnonzero(gain == gain.max())
    return float(np.isin(top, best).sum() / top.size)


def scene_metrics(score: np.ndarray, gain: np.ndarray) -> tuple[float, float]:
    """(:func:`precision_at_1`, :func:`spearman`) of one scene, gains clipped at 0."""
    score, gain = np.asarray(score, np.float64), np.clip(np.asarray(gain, np.float64), 0.0, None)
    return precision_at_1(score, gain), spearman(score, gain)


def ranking_summary(score: np.ndarray, delta: np.ndarray, starts: np.ndarray, floor: float) -> dict[str, Any]:
    """Mean precision@1 and Spearman over scenes (rows of scene k are ``starts[k]:starts[k+1]``), gains =
    delta above ``floor`` else 0, with the number of scenes each is defined on."""
    gain = np.where(delta > floor, delta, 0.0)
    p1s, rhos = [], []
    for k in range(len(starts) - 1):
        a, b = int(starts[k]), int(starts[k + 1])
        p1, rho = scene_metrics(score[a:b], gain[a:b])
        p1s.append(p1)
        rhos.append(rho)
    p1a, rhoa = np.array(p1s), np.array(rhos)

    def mean(v: np.ndarray) -> float | None:
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else None

    return {"p_at_1": mean(p1a), "spearman": mean(rhoa), "scenes_p_at_1": int(np.isfinite(p1a).sum()),
            "scenes_spearman": int(np.isfinite(rhoa).sum()), "scenes": len(starts) - 1}
