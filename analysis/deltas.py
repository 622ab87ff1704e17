"""Does the verdict depend on the delta? Every scorer ordered under each ground-truth delta (issue 25.5).

Reads the joined agent rows of :mod:`analysis.load` only. The deltas (``attnimp_sumo.sim.counterfactual``
module docstring; docs/DESIGN.md, Deltas):

- ``mean displacement`` (``sim_traj_delta`` [m], the report's truth everywhere else): mean over the horizon
  of the ego's displacement against the control;
- ``final displacement`` (``sim_final_disp`` [m]): at the last common step (8 s);
- ``largest displacement`` (``sim_max_disp`` [m]): the largest over the horizon;
- ``arrival delay`` (``|sim_arrival_delay|`` [s]): the change of the ego's time to travel its first 50 m
  after t0 (censored at the horizon: a lower bound where one branch does not get there, 0 where neither does).

Each delta has its own noise floor, the report's rule applied to that delta's placebo branches
(``ReportConfig.noise_floor``: the placebo quantile, never below ``min_floor`` for a displacement; for the
arrival delay never below :data:`MIN_DELAY_FLOOR`). precision@1 and Spearman per scene are those of
:func:`analysis.tables.per_scene_metrics` with that delta as the truth (values at or below its floor count as
0; a scene is judged when some deletion is above it); the table gives each scorer's rank under each delta, so
a reader sees at once whether the ordering holds. A counterfactuals file written before a column (the
arrival delay came later) makes that delta's rows unavailable, said in the table.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis import stats as st

#: (label, column, unit, absolute value taken) in table order.
DELTAS = (
    ("mean displacement", "sim_traj_delta", "m", False),
    ("final displacement", "sim_final_disp", "m", False),
    ("largest displacement", "sim_max_disp", "m", False),
    ("arrival delay (first 50 m)", "sim_arrival_delay", "s", True),
)
#: [s] the arrival delay's floor is never below this (a tenth of a 0.1 s step).
MIN_DELAY_FLOOR = 0.01
COLUMNS = ["delta", "floor", "scorer", "A2A", "judged scenes", "precision@1", "rank by precision@1",
           "Spearman", "rank by Spearman"]


def delta_values(df: pd.DataFrame, column: str, absolute: bool) -> np.ndarray:
    """The delta's values of ``df`` (NaN where the column is missing)."""
    if column not in df:
        return np.full(len(df), np.nan)
    v = pd.to_numeric(df[column], errors="coerce").to_numpy(float)
    return np.abs(v) if absolute else v


def delta_floor(placebo: np.ndarray, unit: str, quantile: float, min_floor: float) -> float:
    """The floor of one delta: the ``quantile`` [%] of its placebo values, never below ``min_floor`` [m]
    (a displacement) or :data:`MIN_DELAY_FLOOR` (a delay); the minimum alone without placebo values."""
    lo = MIN_DELAY_FLOOR if unit == "s" else min_floor
    p = placebo[np.isfinite(placebo)]
    return float(max(np.percentile(p, quantile), lo)) if p.size else lo


def _ranks(values: list[float]) -> list[int | None]:
    """Competition ranks, highest first (1 = best); None where undefined."""
    ok = [v for v in values if v is not None and np.isfinite(v)]
    return [None if v is None or not np.isfinite(v) else 1 + sum(o > v for o in ok) for v in values]


def delta_ordering(agents: pd.DataFrame, cf: pd.DataFrame, scorers: list[str], *, quantile: float = 99.0,
                   min_floor: float = 0.001, n_boot: int = 1000,
                   rng: st.Resampler | np.random.Generator | None = None) -> list[dict]:
    """The rows of the table (module docstring): per delta and scorer (``score_<name>`` columns, a model
    scorer per A2A kind), precision@1 and Spearman with their intervals and the scorer's rank under that
    delta. ``cf``: every counterfactual row (the placebo branches set the floors)."""
    from analysis.tables import per_scene_metrics

    placebo = cf[cf["branch"] == "placebo"] if "branch" in cf else cf.iloc[:0]
    kinds = sorted(set(agents["a2a_kind"].astype(str))) if len(agents) else []
    rows: list[dict] = []
    for label, col, unit, absolute in DELTAS:
        d = delta_values(agents, col, absolute)
        if col not in cf or not np.isfinite(d).any():
            rows.append({"delta": label, "floor": "n/a", "scorer": "n/a", "A2A": "",
                         "judged scenes": 0, "precision@1": st.Stat.na(f"unavailable: the counterfactuals have no "
                                                                       f"{col} (written before it)"),
                         "rank by precision@1": None, "Spearman": st.Stat.na("unavailable"),
                         "rank by Spearman": None})
            continue
        floor = delta_floor(delta_values(placebo, col, absolute), unit, quantile, min_floor)
        for kind in kinds:
            block: list[dict] = []
            a = agents[agents["a2a_kind"].astype(str) == kind]
            dk = delta_values(a, col, absolute)
            a = a.assign(sim_traj_delta=dk)[np.isfinite(dk)]
            cols = [c for c in scorers if c in a and a[c].notna().any()]
            metrics = per_scene_metrics(a, cols, floor)
            gain = a.assign(_g=a["sim_traj_delta"] > floor).groupby("scene_id")["_g"].any()
            judged = set(gain.index[gain])
            for c in cols:
                m = metrics[c]
                mj = m[m.index.isin(judged)]
                p1 = st.mean_over_scenes(mj["p_at_1"].to_numpy(float), n_boot, rng, "precision@1 (a judged scene)",
                                         mj.index.to_numpy() if len(mj) else None)
                sp = st.mean_over_scenes(mj["spearman"].to_numpy(float), n_boot, rng,
                                         "Spearman (a judged scene with three or more agents)",
                                         mj.index.to_numpy() if len(mj) else None)
                block.append({"delta": label, "floor": f"{floor:.3g} {unit}", "scorer": c.removeprefix("score_"),
                              "A2A": kind, "judged scenes": len(mj), "precision@1": p1, "Spearman": sp})
            for key in ("precision@1", "Spearman"):
                ranks = _ranks([r[key].value if r[key].ok else None for r in block])
                for r, k in zip(block, ranks, strict=True):
                    r[f"rank by {key}"] = k
            rows += [{c: r[c] for c in COLUMNS} for r in block]
    return rows


def delta_table(agents: pd.DataFrame, cf: pd.DataFrame, scorers: list[str], **kw):
    """The table as :class:`analysis.tables.Table` (name ``delta_ordering``)."""
    from analysis.tables import Table

    rows = delta_ordering(agents, cf, scorers, **kw)
    return Table("delta_ordering", "The ordering of the scorers under each ground-truth delta", COLUMNS, rows,
                 note="Each delta is the truth in turn (analysis/deltas.py): its own floor from its placebo branches; "
                      "precision@1 and Spearman per scene over the scenes judged under that delta (some deletion above "
                      "its floor); ranks within the delta and A2A kind's scorers (1 = best). The arrival delay is "
                      "|change of the time to travel the ego's first 50 m|, censored at the horizon.",
                 empty="no scorer")
