"""The rows of scores.parquet from scored scenes: the one writer of the scores contract
(:func:`attnimp_sumo.common.schemas.scores`), used by ``attnimp score`` and by the co-simulation's scorer
process (numpy and pyarrow: neither torch nor libsumo).

A scored scene is ``(view, scores)``: ``view`` the model's view of it (``model.importance.ModelView``: gamma_hat,
self_share, the ego's prediction before and after each removal and the deltas), ``scores`` the per-agent
score arrays of every scorer. NaN becomes null. Each row also carries the agent's relation class and the
ego's state at t0 (:mod:`attnimp_sumo.scoring.mechanisms`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from attnimp_sumo.common import schemas
from attnimp_sumo.scoring.attention import aggregate, rank_scores
from attnimp_sumo.scoring.mechanisms import scene_labels


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def scores_table(scenes: Sequence[Any], results: Sequence[tuple[Any, dict[str, np.ndarray]]], kind: str,
                 names: Sequence[str], layers: int) -> Any:
    """Rows of scores.parquet for scored scenes (``model.importance.score_scenes`` results), NaN -> null."""
    schema = schemas.scores(names, layers)
    cols: dict[str, list[Any]] = {f.name: [] for f in schema}
    for sc, (view, scores) in zip(scenes, results, strict=True):
        a = sc.num_agents
        xy = sc.hist_xy[1:, -1].astype(np.float64)
        dist = np.hypot(xy[:, 0], xy[:, 1])
        agg = {h: aggregate(view.gamma_hat, h) for h in schemas.AGGREGATIONS}
        removed = 1.0 - view.self_share[:, None]  # (L, 1): the attention removed by remove_all
        ranks = {n: rank_scores(scores[n], dist) for n in names}
        before = view.pred_before.astype(np.float32)
        relation, state = scene_labels(sc)
        for j in range(a):  # j = 0..A-2 the agents 1..A-1, j = A-1 the remove_all row
            agent = j < a - 1
            cols["scene_id"].append(sc.scene_id)
            cols["scenario"].append(sc.scenario)
            cols["row_kind"].append("agent" if agent else "remove_all")
            cols["agent_id"].append(str(sc.agent_ids[j + 1]) if agent else "")
            cols["a2a_kind"].append(kind)
            cols["x"].append(_num(xy[j, 0]) if agent else None)
            cols["y"].append(_num(xy[j, 1]) if agent else None)
            cols["distance"].append(_num(dist[j]) if agent else None)
            for k in range(layers):
                cols[f"gamma_l{k + 1}"].append(_num(view.gamma_hat[k, j] if agent else removed[k, 0]))
                cols[f"self_share_l{k + 1}"].append(_num(view.self_share[k]))
            for h in schemas.AGGREGATIONS:
                cols[f"attention_{h}"].append(_num(agg[h][j] if agent else aggregate(removed, h)[0]))
            for n in names:
                cols[f"score_{n}"].append(_num(scores[n][j]) if agent else None)
                r = int(ranks[n][j]) if agent else 0
                cols[f"rank_{n}"].append(r if r > 0 else None)
            cols["pred_traj_delta"].append(_num(view.traj_delta[j]))
            cols["pred_error_delta"].append(_num(view.error_delta[j]))
            cols["pred_angular_delta"].append(_num(view.angular_delta[j]))
            for c, v in (("pred_traj_delta_matched", view.traj_delta_matched),
                         ("pred_traj_delta_weighted", view.traj_delta_weighted)):
                cols[c].append(None if v is None else _num(v[j]))
            after = view.pred_after[j].astype(np.float32)
            known = bool(np.isfinite(after).all())  # a removal not computed (read-outs "paper"): null
            cols["pred_after_x"].append(after[:, 0].tolist() if known else None)
            cols["pred_after_y"].append(after[:, 1].tolist() if known else None)
            cols["pred_before_x"].append(before[:, 0].tolist())
            cols["pred_before_y"].append(before[:, 1].tolist())
            cols["relation"].append(relation[j] if agent else "")
            cols["ego_state"].append(state)
    return pa.Table.from_pydict(cols, schema=schema)
