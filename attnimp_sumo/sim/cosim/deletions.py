"""Which vehicles the co-simulation deletes: the removal sets of one scene's scores (no torch).

``top<k>_<scorer>`` is the batch runner's rule (``runner.topk_removal_sets``), so a cosim scene and an
offline ``attnimp counterfactual --removal-sets`` run of the same scores delete the same vehicles.
"""

from __future__ import annotations

import pandas as pd

from attnimp_sumo.sim import runner as rn


def deletions(scores: pd.DataFrame, scorer: str, k: int, bottom: bool
              ) -> tuple[tuple[str, ...], tuple[tuple[str, tuple[str, ...]], ...]]:
    """(the top-k agent ids, the removal sets) of one scene's scores: ``top<k>_<scorer>`` as
    :func:`runner.topk_removal_sets` makes it (none when the scene has fewer than k agents) and, with
    ``bottom``, ``bottom<k>_<scorer>`` = the k agents of the largest ranks. Sets sorted by name."""
    col = f"rank_{scorer}"
    agents = scores[scores["row_kind"] == "agent"]
    if col not in agents.columns:
        raise ValueError(f"cosim.scorer: no column {col!r} in the scores (scorers: "
                         f"{sorted(c[5:] for c in agents.columns if c.startswith('rank_'))})")
    ranked = agents.dropna(subset=[col]).sort_values([col, "agent_id"])
    ids = [str(a) for a in ranked["agent_id"]]
    sets = [(str(r["name"]), tuple(str(x) for x in r["removed_ids"]))
            for r in rn.topk_removal_sets(scores, [scorer], [k]).to_dict("records")]
    if bottom and len(ids) >= k:
        sets.append((f"bottom{k}_{scorer}", tuple(ids[-k:])))
    return tuple(ids[:k]), tuple(sorted(sets))
