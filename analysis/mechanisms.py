"""Why a vehicle matters: which mechanisms carry the simulated effects, and where each scorer finds them.

Reads the joined frames of :mod:`analysis.load` only (the ``relation`` and ``ego_state`` columns that
``attnimp score`` writes, defined in :mod:`attnimp_sumo.scoring.mechanisms`; "unknown" for a scores file
written before them; the class ``through_vehicle`` is applied here, :func:`with_chains`, where the
counterfactuals carry the divergence steps). :func:`mechanism_tables` gives the rows of two tables, :func:`mechanism_figure` their
figure, :func:`mechanism_report_tables` the two as report tables. :func:`labels_from_dataset` is the one
helper that reads something else: it fills the labels of older scores files from the dataset's scenes.

Definitions (a deletion = one leave-one-out branch with a sim traj delta; "above the floor" = its sim traj
delta > the placebo noise floor; its effect mass = that delta, 0 at or below the floor):

- per group (relation class, ego state, and their cross): deletions, share above the floor, median and 90th
  percentile of the effects above the floor, the group's share of all the effect mass, and the judged scenes
  (some deletion above the floor) whose largest effect is of the group;
- per group and scorer: precision@1 over the judged scenes whose largest effect is of that relation class (or,
  for an ego state, that are in that state), i.e. "when the vehicle that matters most is a leader, how often
  does the scorer put it first" (the per-scene value of :func:`analysis.tables.per_scene_metrics`, ties at the
  top counted as there); recall@1 / recall@3: the share of the group's deletions above the floor whose agent
  the scorer ranks first / in its top 3 in its scene (the scores file's ranks, ties broken by distance).

Intervals: 95% bootstrap over scenes, from the report's resamples (:func:`analysis.stats.scene_counts`; shares
are ratios of per-scene sums, quantiles weighted by the resampled scene counts); precision@1 is
:func:`analysis.stats.mean_over_scenes` of the per-scene values.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis.figures import _empty, _png, plt
from analysis.stats import Stat

#: The class orders (as :mod:`attnimp_sumo.scoring.mechanisms`; kept here so that the report does not need it).
RELATIONS = ("leader", "queued_ahead", "through_vehicle", "junction_foe", "adjacent", "follower", "other")
EGO_STATES = ("stopped_at_light", "queued", "turning", "free")
UNKNOWN = "unknown"
ALL = "all"

CLASS_COLUMNS = ["relation", "ego state", "deletions", "scenes", "share above floor",
                 "median effect above floor [m]", "p90 effect above floor [m]", "share of effect mass",
                 "judged scenes with the largest effect here"]
SCORER_COLUMNS = ["relation", "ego state", "scorer", "A2A", "judged scenes", "precision@1", "recall@1", "recall@3"]


@dataclasses.dataclass
class Mechanisms:
    """The rows of the two tables: ``classes`` (per relation class, per ego state, per pair; columns
    :data:`CLASS_COLUMNS`) and ``scorers`` (per relation class or ego state and scorer; :data:`SCORER_COLUMNS`);
    ``relations`` / ``states`` the labels found, in table order; ``floor`` [m]."""

    classes: list[dict]
    scorers: list[dict]
    relations: list[str]
    states: list[str]
    floor: float

    def get(self, relation: str = ALL, state: str = ALL, scorer: str | None = None) -> dict | None:
        rows = self.classes if scorer is None else self.scorers
        for r in rows:
            if r["relation"] == relation and r["ego state"] == state and (scorer is None or r["scorer"] == scorer):
                return r
        return None


def _order(found, known: tuple[str, ...]) -> list[str]:
    found = {str(x) for x in found}
    return [c for c in known if c in found] + sorted(found - set(known))


def _interval(samples: np.ndarray) -> tuple[float | None, float | None, str]:
    """The 2.5-97.5 percentiles of the defined resamples (as :mod:`analysis.stats`: n/a when fewer than
    10 or half of them are defined)."""
    s = samples[np.isfinite(samples)]
    if s.size < max(10, 0.5 * samples.size):
        return None, None, "too few resamples are defined"
    lo, hi = np.percentile(s, [2.5, 97.5])
    return float(lo), float(hi), ""


class _Boot:
    """The scenes of the deletion rows and the report's resamples over them (one (B, S) weight matrix,
    :func:`analysis.stats.scene_weights`: blocks of scenes under a blocked Resampler)."""

    def __init__(self, scene_ids: np.ndarray, n_boot: int, rng) -> None:
        self.codes, uniq = pd.factorize(pd.Series(scene_ids, dtype=object), sort=True)
        self.n = int(uniq.size)
        self.counts = (st.scene_weights(np.asarray(uniq, dtype=object), self.n, n_boot, rng) if rng is not None
                       else np.zeros((0, self.n)))

    def per_scene(self, w: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        c = self.codes if rows is None else self.codes[rows]
        return np.bincount(c, np.asarray(w, dtype=np.float64), minlength=self.n)

    def ratio(self, num: np.ndarray, den: np.ndarray, what: str) -> Stat:
        """sum(num) / sum(den) of per-scene sums (S,), bootstrapped by scene."""
        scenes = int((den > 0).sum())
        if den.sum() <= 0:
            return Stat.na(f"no {what}")
        v = float(num.sum() / den.sum())
        if not self.counts.shape[0]:
            return Stat(v, None, None, scenes, "no bootstrap")
        if scenes < 2:
            return Stat(v, None, None, scenes, "1 scene")
        with np.errstate(invalid="ignore", divide="ignore"):
            boot = (self.counts @ num) / (self.counts @ den)
        lo, hi, why = _interval(boot)
        return Stat(v, lo, hi, scenes, why)

    def quantile(self, values: np.ndarray, rows: np.ndarray, q: float, what: str) -> Stat:
        """The q-quantile (inverted CDF) of ``values`` of the deletion rows ``rows`` (indices), with its
        interval from the quantiles weighted by the resampled counts of their scenes."""
        if values.size == 0:
            return Stat.na(f"no {what}")
        scenes = int(np.unique(self.codes[rows]).size)
        v = float(np.quantile(values, q, method="inverted_cdf"))
        if not self.counts.shape[0]:
            return Stat(v, None, None, scenes, "no bootstrap")
        if scenes < 2:
            return Stat(v, None, None, scenes, "1 scene")
        order = np.argsort(values, kind="stable")
        w = self.counts[:, self.codes[rows][order]]  # (B, n)
        cum = np.cumsum(w, axis=1)
        total = cum[:, -1]
        idx = (cum < (q * total)[:, None]).sum(axis=1)
        boot = np.where(total > 0, values[order][np.minimum(idx, values.size - 1)], np.nan)
        lo, hi, why = _interval(boot)
        return Stat(v, lo, hi, scenes, why)


def _ranks(df: pd.DataFrame, col: str) -> np.ndarray:
    """The rank of every row by ``col`` in its scene (1 = first): the scores file's ``rank_<name>`` where it
    is there for every row (ties broken by distance), else by the score, highest first (ties by row order)."""
    rank_col = "rank_" + col.removeprefix("score_")
    if rank_col in df and len(df) and df[rank_col].notna().all():
        return df[rank_col].to_numpy(float)
    s = df[col].astype(float)
    r = s.groupby(df["scene_id"], sort=False).rank(method="first", ascending=False)
    return r.to_numpy(float)


def _scorer_entries(agents: pd.DataFrame, scorers: list[str]) -> list[tuple[str, str, str]]:
    """(label, A2A kind, column): a rule (its scores do not depend on the model) once, from the first kind;
    a model scorer per kind, labelled ``name · kind`` when there are several kinds."""
    from analysis.headline import rule_scorers

    kinds = sorted(set(agents["a2a_kind"].astype(str))) if len(agents) else []
    rules = set(rule_scorers())
    out = []
    for col in scorers:
        name = col.removeprefix("score_")
        have = [k for k in kinds if col in agents and agents.loc[agents["a2a_kind"] == k, col].notna().any()]
        if not have:
            continue
        if name in rules:
            out.append((name, "any", col) if len(kinds) > 1 else (name, have[0], col))
        else:
            out += [(f"{name} · {k}" if len(kinds) > 1 else name, k, col) for k in have]
    return out


def mechanism_tables(agents: pd.DataFrame, scorers: list[str] | None, floor: float, n_boot: int = 1000,
                     rng: st.Resampler | np.random.Generator | None = None,
                     metrics: dict[str, dict[str, pd.DataFrame]] | None = None) -> Mechanisms:
    """The rows of the two tables (module docstring) from the joined agent rows of every A2A kind.

    ``scorers``: score columns (``score_<name>``, or ``pred_traj_delta`` for the model's own reaction);
    None = every ``score_`` column with a value. ``floor`` [m]: the placebo noise floor. ``n_boot``, ``rng``:
    the report's bootstrap (its :class:`analysis.stats.Resampler`; None = no intervals). ``metrics``: the
    report's ``{A2A kind: analysis.tables.per_scene_metrics(...)}`` when already computed (else computed here).
    A deletion counts once whatever the number of A2A kinds (the sim side and the labels are the kind's own)."""
    from analysis.tables import per_scene_metrics, scorer_columns

    agents = with_chains(agents)
    if scorers is None:
        scorers = scorer_columns(agents)
    d_all = agents["sim_traj_delta"].to_numpy(float) if "sim_traj_delta" in agents else np.full(len(agents), np.nan)
    sim = agents[np.isfinite(d_all)]
    dels = sim.drop_duplicates(["scene_id", "agent_id"]).reset_index(drop=True)
    rel, state = dels["relation"].to_numpy(str), dels["ego_state"].to_numpy(str)
    d = dels["sim_traj_delta"].to_numpy(float)
    above = d > floor
    mass = np.where(above, d, 0.0)
    boot = _Boot(dels["scene_id"].to_numpy(), n_boot, rng)
    relations, states = _order(rel, RELATIONS), _order(state, EGO_STATES)

    # the judged scenes (a deletion above the floor) and the classes of their largest effect (all tied ones)
    top = dels.assign(_d=d)[above]
    best = top[top["_d"] == top.groupby("scene_id")["_d"].transform("max")]
    top_rel = best.groupby("scene_id")["relation"].agg(lambda v: set(v.astype(str)))
    scene_state = dels.drop_duplicates("scene_id").set_index("scene_id")["ego_state"].astype(str)
    judged = set(top_rel.index)

    total_mass = boot.per_scene(mass)
    groups: list[tuple[str, str, np.ndarray, set]] = [(ALL, ALL, np.ones(len(dels), bool), judged)]
    groups += [(r, ALL, rel == r, {s for s in judged if r in top_rel[s]}) for r in relations]
    groups += [(ALL, s, state == s, {x for x in judged if scene_state[x] == s}) for s in states]
    groups += [(r, s, (rel == r) & (state == s), {x for x in judged if r in top_rel[x] and scene_state[x] == s})
               for s in states for r in relations]
    classes = []
    for r, s, m, jud in groups:
        idx = np.flatnonzero(m & above)
        classes.append({
            "relation": r, "ego state": s, "deletions": int(m.sum()),
            "scenes": int(dels.loc[m, "scene_id"].nunique()),
            "share above floor": boot.ratio(boot.per_scene(above[m], np.flatnonzero(m)),
                                            boot.per_scene(np.ones(int(m.sum())), np.flatnonzero(m)), "deletion"),
            "median effect above floor [m]": boot.quantile(d[idx], idx, 0.5, "deletion above the floor"),
            "p90 effect above floor [m]": boot.quantile(d[idx], idx, 0.9, "deletion above the floor"),
            "share of effect mass": boot.ratio(boot.per_scene(mass[m], np.flatnonzero(m)), total_mass,
                                               "effect above the floor"),
            "judged scenes with the largest effect here": len(jud),
        })

    # per scorer
    entries = _scorer_entries(agents, list(scorers))
    rows = []
    first = str(sim["a2a_kind"].iloc[0]) if len(sim) else ""
    for label, kind, col in entries:
        k = first if kind == "any" else kind  # a rule is scored alike by every kind: the first kind's rows
        a = sim[sim["a2a_kind"].astype(str) == k]
        if metrics is not None and col in metrics.get(k, {}):
            per = metrics[k][col]
        else:
            per = per_scene_metrics(a, [col], floor)[col]
        p1 = per["p_at_1"]
        # recall: the deletion rows of this kind, their rank by the scorer in their scene
        a = a.reset_index(drop=True)
        ranks = _ranks(a, col)
        pos = pd.MultiIndex.from_frame(dels[["scene_id", "agent_id"]]).get_indexer(
            pd.MultiIndex.from_frame(a[["scene_id", "agent_id"]]))
        rank_of = np.full(len(dels), np.nan)
        rank_of[pos[pos >= 0]] = ranks[pos >= 0]
        scored = np.isfinite(rank_of)
        for r, s, m, jud in groups:
            if r != ALL and s != ALL:
                continue
            what = "precision@1 (needs a judged scene whose largest effect is here)"
            sel = p1[p1.index.isin(jud)].to_numpy(float) if jud else np.zeros(0)
            hit = m & above & scored
            rows.append({
                "relation": r, "ego state": s, "scorer": label, "A2A": kind, "judged scenes": len(jud),
                "precision@1": st.mean_over_scenes(sel, n_boot, rng, what) if rng is not None
                else _plain_mean(sel, what),
                **{f"recall@{k}": boot.ratio(boot.per_scene((rank_of[hit] <= k).astype(float), np.flatnonzero(hit)),
                                             boot.per_scene(np.ones(int(hit.sum())), np.flatnonzero(hit)),
                                             "scored deletion above the floor")
                   for k in (1, 3)},
            })
    return Mechanisms(classes, rows, relations, states, float(floor))


def with_chains(agents: pd.DataFrame) -> pd.DataFrame:
    """A copy of ``agents`` with ``relation`` / ``ego_state`` filled ("unknown" where missing) and the class
    ``through_vehicle`` applied where the counterfactuals carry the divergence steps
    (:func:`attnimp_sumo.scoring.mechanisms.chain_relations`); ``relation_map`` keeps the map class."""
    from attnimp_sumo.scoring.mechanisms import chain_relations

    agents = agents.copy()
    for c in ("relation", "ego_state"):
        if c not in agents:
            agents[c] = UNKNOWN
        agents[c] = agents[c].fillna(UNKNOWN).astype(str).replace("", UNKNOWN)
    agents["relation_map"] = agents["relation"]
    need = ("ego_diverge_step", "leader_diverge_step", "leader_id")
    if len(agents) and all(c in agents for c in need):
        agents["relation"] = chain_relations(
            agents["relation"].to_numpy(object), agents["agent_id"].astype(str).to_numpy(object),
            agents["leader_id"].fillna("").astype(str).to_numpy(object),
            pd.to_numeric(agents["ego_diverge_step"], errors="coerce").to_numpy(float),
            pd.to_numeric(agents["leader_diverge_step"], errors="coerce").to_numpy(float))
    return agents


def _plain_mean(v: np.ndarray, what: str) -> Stat:
    v = v[np.isfinite(v)]
    return Stat(float(v.mean()), None, None, int(v.size), "no bootstrap") if v.size else Stat.na(
        f"no scene where the {what} is defined")


def mechanism_report_tables(m: Mechanisms):
    """The two tables as :class:`analysis.tables.Table` (names ``mechanism_classes``, ``mechanism_scorers``)."""
    from analysis.tables import Table

    unknown = UNKNOWN in m.relations or UNKNOWN in m.states
    note = (" Some scores files were written before the relation / ego-state labels: their rows are 'unknown' "
            "(analysis.mechanisms.labels_from_dataset fills them from the dataset)." if unknown else "")
    return [
        Table("mechanism_classes", "Which classes carry the simulated effects", CLASS_COLUMNS, m.classes,
              note=f"Deletions with a sim traj delta, once per scene and agent; above the floor = more than "
                   f"{m.floor:.3g} m.{note}", empty="no deletion with a sim traj delta"),
        Table("mechanism_scorers", "Where each scorer finds the vehicle that matters, per class", SCORER_COLUMNS,
              m.scorers, note="precision@1 over the judged scenes whose largest effect is of the relation class (or in "
                              "the ego state); recall@k: share of the class's deletions above the floor ranked in the "
                              "scorer's top k of their scene." + note, empty="no scorer"),
    ]


def mechanism_figure(m: Mechanisms) -> bytes:
    """Left: the share of all the effect mass carried by each relation class (rows) in each ego state
    (columns; the margins "all"), with the number of deletions. Right: every scorer's precision@1 per relation
    class of the scene's largest effect (columns, with the number of judged scenes; "all" = every judged
    scene)."""
    rels, sts = [*m.relations, ALL], [*m.states, ALL]
    labels = list(dict.fromkeys(r["scorer"] for r in m.scorers))
    h = max(3.6, 0.32 * max(len(rels), len(labels)) + 1.8)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(14.5, h), gridspec_kw={"width_ratios": [1, 1.25]})
    fig.subplots_adjust(left=0.09, right=0.98, bottom=1.0 / h, top=1 - 0.55 / h, wspace=0.42)
    mass = np.full((len(rels), len(sts)), np.nan)
    n = np.zeros((len(rels), len(sts)), int)
    for i, r in enumerate(rels):
        for j, s in enumerate(sts):
            row = m.get(r, s)
            if row is not None:
                n[i, j] = row["deletions"]
                v = row["share of effect mass"]
                mass[i, j] = v.value if v.ok else np.nan
    if np.isfinite(mass).any():
        inner = mass[:-1, :-1]  # the cross cells set the colour scale (the margins hold their sums)
        top = float(np.nanmax(inner)) if np.isfinite(inner).any() else 1.0
        a1.imshow(np.where(np.isfinite(mass), mass, 0.0), cmap="Oranges", vmin=0, vmax=max(0.05, top), aspect="auto")
        for i in range(len(rels)):
            for j in range(len(sts)):
                txt = "n/a" if not np.isfinite(mass[i, j]) else f"{mass[i, j]:.0%}"
                a1.text(j, i, f"{txt}\n({n[i, j]})", ha="center", va="center", fontsize=7,
                        fontweight="bold" if ALL in (rels[i], sts[j]) else "normal")
        a1.axhline(len(rels) - 1.5, color="k", lw=0.8)
        a1.axvline(len(sts) - 1.5, color="k", lw=0.8)
        a1.set_xticks(range(len(sts)), sts, fontsize=8, rotation=20, ha="right")
        a1.set_yticks(range(len(rels)), rels, fontsize=8)
        a1.set_xlabel("ego state at t0", fontsize=8)
    else:
        _empty(a1, "n/a: no deletion moved the ego above the noise floor")
    a1.set_title(f"share of the effect mass (sim traj delta > {m.floor:.3g} m)\n(deletions)", fontsize=9)
    cols = [*m.relations, ALL]
    p1 = np.full((len(labels), len(cols)), np.nan)
    for i, lab in enumerate(labels):
        for j, r in enumerate(cols):
            row = m.get(r, ALL, lab)
            if row is not None and row["precision@1"].ok:
                p1[i, j] = row["precision@1"].value
    judged = [(m.get(r, ALL) or {}).get("judged scenes with the largest effect here", 0) for r in cols]
    if labels and np.isfinite(p1).any():
        a2.imshow(np.where(np.isfinite(p1), p1, np.nan), cmap="viridis", vmin=0, vmax=1, aspect="auto")
        for i in range(len(labels)):
            for j in range(len(cols)):
                a2.text(j, i, "n/a" if not np.isfinite(p1[i, j]) else f"{p1[i, j]:.2f}", ha="center", va="center",
                        fontsize=7, color="white" if np.isfinite(p1[i, j]) and p1[i, j] < 0.55 else "black")
        a2.axvline(len(cols) - 1.5, color="k", lw=0.8)
        a2.set_xticks(range(len(cols)), [f"{c}\n({k})" for c, k in zip(cols, judged, strict=True)], fontsize=8)
        a2.set_yticks(range(len(labels)), labels, fontsize=8)
        a2.set_xlabel("relation class of the scene's largest effect (judged scenes)", fontsize=8)
    else:
        _empty(a2, "n/a: no judged scene")
    a2.set_title("precision@1: the scorer puts the vehicle that matters most first", fontsize=9)
    return _png(fig)


def labels_from_dataset(agents: pd.DataFrame, dataset: str | Path) -> pd.DataFrame:
    """``agents`` with ``relation`` and ``ego_state`` computed from the dataset's scenes
    (:func:`attnimp_sumo.scoring.mechanisms.scene_labels`, the shards that hold the agents' scenes only) where
    they are missing or "unknown"; rows whose scene or agent is not in the dataset stay "unknown"."""
    from attnimp_sumo.scenes.shards import load_shard, read_index
    from attnimp_sumo.scoring.mechanisms import scene_labels

    out = agents.copy()
    for c in ("relation", "ego_state"):
        if c not in out:
            out[c] = UNKNOWN
        out[c] = out[c].fillna(UNKNOWN).astype(str)
    need = out["relation"].eq(UNKNOWN) | out["ego_state"].eq(UNKNOWN)
    if not need.any():
        return out
    ids = set(out.loc[need, "scene_id"].astype(str))
    idx = read_index(dataset)
    rel: dict[tuple[str, str], str] = {}
    state: dict[str, str] = {}
    for shard in dict.fromkeys(idx.loc[idx["scene_id"].isin(ids), "shard"]):
        for sc in load_shard(Path(dataset) / shard):
            if sc.scene_id not in ids:
                continue
            r, s = scene_labels(sc)
            state[sc.scene_id] = s
            rel.update({(sc.scene_id, str(a)): c for a, c in zip(sc.agent_ids[1:], r, strict=True)})
    keys = list(zip(out["scene_id"].astype(str), out["agent_id"].astype(str), strict=True))
    out.loc[need, "relation"] = [rel.get(k, UNKNOWN) for k, n in zip(keys, need, strict=True) if n]
    out.loc[need, "ego_state"] = [state.get(k[0], UNKNOWN) for k, n in zip(keys, need, strict=True) if n]
    return out
