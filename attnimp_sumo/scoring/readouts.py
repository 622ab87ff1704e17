"""Which read-outs ``attnimp score`` computes on a scene (numpy only; docs/DESIGN.md "Read-outs per scene").

Levels, cheapest first (each includes the one before):

* ``paper``: attention (gamma, self share, attention_last/max/mean, softmax, rollout), the model-free
  baselines, the relation / ego-state labels, and the paper's top-k removals: the factual pass, the removal
  of each agent ranked 1..``PAPER_TOP_K`` by attention_last, _max or _mean (ties by distance, as the
  scores file's ``rank_attention_*``), and the removal of every other agent (the report's Tables 1-3 read
  exactly these). The other agents' model-side columns (pred_*_delta, pred_after_*), ``model_loo`` and
  ``saliency`` are null.
* ``report``: ``paper`` + every single model-side removal (``model_loo``, Table 1's pooled row and Table 1 as
  ranks read each removal of every scene).
* ``all``: ``report`` + saliency and the supervised scorer (compared with the simulation only on the scenes
  the counterfactual stage judges).
"""

from __future__ import annotations

import numpy as np

from attnimp_sumo.common.schemas import AGGREGATIONS
from attnimp_sumo.scoring.attention import aggregate, rank_scores

READOUTS = ("paper", "report", "all")
PAPER_TOP_K = 3


def removes_all(level: str) -> bool:
    """Whether a scene of this level gets every single model-side removal."""
    return _check(level) != "paper"


def gets_everything(level: str) -> bool:
    """Whether a scene of this level gets saliency and the supervised scorer."""
    return _check(level) == "all"


def _check(level: str) -> str:
    if level not in READOUTS:
        raise ValueError(f"read-outs: expected one of {READOUTS}, got {level!r}")
    return level


def paper_removals(gamma_hat: np.ndarray, distance: np.ndarray, k: int = PAPER_TOP_K) -> list[int]:
    """Agent indices (1..A-1, sorted) ranked 1..k by any aggregation of ``gamma_hat`` (L, A-1) over layers,
    ties by ``distance`` (A-1,) [m] (:func:`rank_scores`, the ranks the scores file writes)."""
    chosen: set[int] = set()
    for how in AGGREGATIONS:
        r = rank_scores(aggregate(gamma_hat, how), distance)
        chosen |= {int(j) + 1 for j in np.flatnonzero((r >= 1) & (r <= k))}
    return sorted(chosen)
