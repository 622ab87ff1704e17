"""Several training seeds of one A2A kind: the mean over seeds and the spread, and how stable attention is.

``analysis.load`` labels the scores of a kind given with several seeds ``<kind>-seed<N>`` (``a2a_base`` keeps
the kind, ``train_seed`` the seed), so every table of the report holds one row per seed. Here:

- :func:`over_seeds`: any table's rows regrouped per kind (over its seeds): for each metric the mean over
  seeds, their standard deviation (ddof 1) and the smallest and largest seed's value;
- :func:`stability`: per pair of seeds, on the scenes both scored, the per-scene Spearman between their
  scores of the same agents (does a second training run rank the vehicles the same way?) and the share of
  scenes whose top-scored vehicle is the same, each a mean over scenes with the report's (hierarchical)
  bootstrap interval.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis.stats import Stat

STABILITY_COLUMNS = ["A2A", "scorer", "seeds", "population", "scenes", "per-scene Spearman between the seeds",
                     "share of scenes with the same top vehicle"]


def seed_groups(agents: pd.DataFrame) -> dict[str, list[str]]:
    """{kind: its seed labels} for every kind given with two or more seeds."""
    if "a2a_base" not in agents or agents.empty:
        return {}
    pairs = agents[["a2a_base", "a2a_kind"]].drop_duplicates()
    out = {b: sorted(g["a2a_kind"]) for b, g in pairs.groupby("a2a_base") if g["a2a_kind"].nunique() > 1}
    return {b: sorted(k, key=lambda s: int(s.rsplit("seed", 1)[1]) if s.rsplit("seed", 1)[-1].isdigit() else 0)
            for b, k in out.items()}


def _num(v) -> float:
    if isinstance(v, Stat):
        return v.value if v.ok else np.nan
    return float(v) if isinstance(v, int | float) and v is not None else np.nan


def over_seeds(rows: list[dict], groups: dict[str, list[str]], keys: list[str], metrics: list[str]) -> list[dict]:
    """Rows of a per-seed table (with an ``A2A`` column) regrouped per kind: ``keys`` identify a row within a
    seed (a ``scorer`` label ``name · kind`` is reduced to the name), and for each of ``metrics`` the mean over
    the seeds where it is defined, the sd, min and max."""
    kind_base = {k: b for b, ks in groups.items() for k in ks}
    acc: dict[tuple, dict[str, list[float]]] = {}
    for r in rows:
        base = kind_base.get(r.get("A2A"))
        if base is None:
            continue
        key = (base, *(str(r.get(k, "")).split(" · ")[0] if k == "scorer" else r.get(k) for k in keys))
        d = acc.setdefault(key, {m: [] for m in metrics})
        for m in metrics:
            d[m].append(_num(r.get(m)))
    out = []
    for key, d in acc.items():
        row = {"A2A": key[0], **dict(zip(keys, key[1:], strict=True))}
        for m in metrics:
            v = np.asarray(d[m], dtype=float)
            v = v[np.isfinite(v)]
            row[f"seeds ({m})"] = int(v.size)
            row[f"{m}: mean over seeds"] = float(v.mean()) if v.size else None
            row[f"{m}: sd"] = float(v.std(ddof=1)) if v.size > 1 else None
            row[f"{m}: min"] = float(v.min()) if v.size else None
            row[f"{m}: max"] = float(v.max()) if v.size else None
        out.append(row)
    return out


def columns(keys: list[str], metrics: list[str]) -> list[str]:
    return ["A2A", *keys, *(f"{m}: {s}" for m in metrics for s in ("mean over seeds", "sd", "min", "max")),
            *(f"seeds ({m})" for m in metrics[:1])]


def _per_scene(a: pd.DataFrame, b: pd.DataFrame, col: str) -> pd.DataFrame:
    """Per scene both seeds scored: Spearman of their scores over the same agents and whether the top agent
    (the highest score, the first such row on ties) is the same."""
    j = a[["scene_id", "agent_id", col]].merge(b[["scene_id", "agent_id", col]], on=["scene_id", "agent_id"],
                                               suffixes=("_a", "_b"))
    j = j[np.isfinite(j[f"{col}_a"].to_numpy(float)) & np.isfinite(j[f"{col}_b"].to_numpy(float))]
    rows = []
    for sid, g in j.groupby("scene_id", sort=False):
        x, y = g[f"{col}_a"].to_numpy(float), g[f"{col}_b"].to_numpy(float)
        rows.append((sid, st.spearman(x, y), float(g["agent_id"].iloc[int(x.argmax())] == g["agent_id"].iloc[int(y.argmax())])))
    return pd.DataFrame(rows, columns=["scene_id", "spearman", "same_top"]).set_index("scene_id")


def stability(agents: pd.DataFrame, groups: dict[str, list[str]], cols: list[str], pops: list[tuple[str, set]],
              n_boot: int, rng) -> list[dict]:
    """The stability table (module docstring): per kind, scorer column, pair of seeds and population."""
    out = []
    for base, kinds in groups.items():
        for col in cols:
            for ka, kb in itertools.combinations(kinds, 2):
                a, b = agents[agents["a2a_kind"] == ka], agents[agents["a2a_kind"] == kb]
                if col not in a or not a[col].notna().any() or not b[col].notna().any():
                    continue
                per = _per_scene(a, b, col)
                pair = f"{ka.rsplit('-', 1)[-1]} vs {kb.rsplit('-', 1)[-1]}"
                for pop, scenes in pops:
                    p = per[per.index.isin(scenes)]
                    ids = p.index.to_numpy()
                    out.append({"A2A": base, "scorer": col.removeprefix("score_"), "seeds": pair, "population": pop,
                                "scenes": len(p),
                                "per-scene Spearman between the seeds": st.mean_over_scenes(
                                    p["spearman"].to_numpy(float), n_boot, rng, "Spearman (3+ agents)", ids),
                                "share of scenes with the same top vehicle": st.mean_over_scenes(
                                    p["same_top"].to_numpy(float), n_boot, rng, "top vehicle", ids)})
    return out


def sentences(over_headline: list[dict], stab: list[dict], attention: str, population: str) -> list[str]:
    """One sentence per kind with seeds: the headline attention's precision@1 in ``population`` as mean ± sd
    (min-max) over the seeds, and how well the seeds agree on it."""
    out = []
    for r in over_headline:
        if r.get("population") != population or r.get("scorer") != attention:
            continue
        m = r.get("precision@1: mean over seeds")
        if m is None:
            continue
        sd = r.get("precision@1: sd")
        s = (f"Over the {r['seeds (precision@1)']} training seeds of {r['A2A']}, {attention} {population} reaches "
             f"precision@1 {m:.2f}" + (f" ± {sd:.2f} (sd)" if sd is not None else "")
             + f", {r['precision@1: min']:.2f} to {r['precision@1: max']:.2f}")
        agree = [x for x in stab if x["A2A"] == r["A2A"] and x["scorer"] == attention and x["population"] == population
                 and x["per-scene Spearman between the seeds"].ok]
        if agree:
            rho = [x["per-scene Spearman between the seeds"].value for x in agree]
            top = [x["share of scenes with the same top vehicle"].value for x in agree
                   if x["share of scenes with the same top vehicle"].ok]
            s += (f"; pairs of seeds rank a scene's vehicles with a per-scene Spearman of {min(rho):.2f} to "
                  f"{max(rho):.2f}" + (f" and put the same vehicle first in {min(top):.0%} to {max(top):.0%} of the "
                                       "scenes" if top else ""))
        out.append(s + ".")
    return out


def mean_label(base: str, n: int) -> str:
    return f"{base} (mean of {n} seeds)"


def mean_metrics(metrics_by_kind: dict[str, dict[str, pd.DataFrame]], groups: dict[str, list[str]]
                 ) -> dict[str, dict[str, pd.DataFrame]]:
    """Per kind with seeds, a pseudo-kind :func:`mean_label` whose per-scene metrics are the mean over its seeds
    of each seed's per-scene value (a scene counts where every seed defines it): its precision@1 is the
    expected precision@1 of a seed drawn at random, and paired differences against it average the seeds'."""
    out = {}
    for base, kinds in groups.items():
        have = [k for k in kinds if k in metrics_by_kind]
        if len(have) < 2:
            continue
        cols = set.intersection(*(set(metrics_by_kind[k]) for k in have))
        frames = {}
        for col in sorted(cols):
            parts = [metrics_by_kind[k][col] for k in have]
            idx = parts[0].index
            for p in parts[1:]:
                idx = idx[idx.isin(p.index)]  # the first seed's order (a rule's frames stay equal to the seeds')
            if all(p.index.equals(parts[0].index) and p.equals(parts[0]) for p in parts[1:]):
                frames[col] = parts[0]  # the same in every seed (a rule): exactly, not up to round-off
            else:
                frames[col] = sum(p.loc[idx] for p in parts) / len(parts)
        out[mean_label(base, len(have))] = frames
    return out
