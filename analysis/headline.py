"""The report's first screen: every scorer per population (each generated family, each imported scenario,
all scenes) against the random floor, the paper's protocol beside it (:func:`headline`, :class:`Headline`);
what a population is (:func:`population_of`) and which scorers are rules (:func:`rule_scorers`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from analysis import paper
from analysis import stats as st
from analysis.load import FAMILIES, family_of
from analysis.stats import Stat
from analysis.tables import NO_SCENES, RANDOM, Ctx, _mean, _pair, kth

# ------------------------------------------------------------------------------- the headline

ALL_SCENES = "all scenes"


def rule_scorers() -> tuple[str, ...]:
    """The model-free scorers (rules): the scoring package's, and nearest_ahead (derived in analysis.load)."""
    from attnimp_sumo.scoring.baselines import MODEL_FREE_SCORERS

    return (*MODEL_FREE_SCORERS, "nearest_ahead")


def population_of(scenario: str) -> str:
    """The population a scenario belongs to: its generated family (``grid-s3`` -> ``grid``), or an
    imported scenario's own name (``bologna-pasubio``)."""
    fam = family_of(scenario)
    return str(scenario) if fam == "imported" else fam


def populations(agents: pd.DataFrame) -> list[tuple[str, set]]:
    """(name, scene ids) of every population: all scenes, every generated family (those absent from the
    inputs too, with no scenes), then every imported scenario found."""
    pop = agents["scenario"].map(population_of) if len(agents) else pd.Series(dtype=str)
    out = [(ALL_SCENES, set(agents["scene_id"]))]
    for fam in FAMILIES:
        out.append((fam, set(agents.loc[pop == fam, "scene_id"])))
    imported = sorted(set(pop) - set(FAMILIES))
    out += [(sc, set(agents.loc[pop == sc, "scene_id"])) for sc in imported]
    return out


@dataclasses.dataclass
class Headline:
    """The numbers of the report's first screen.

    populations: [(name, number of scored scenes)]; judged: {population: scenes where some deletion moved
    the ego above the noise floor (where precision@1 is defined)}; rows: one per population and scorer
    (population, scorer = label, A2A, role = "model" | "rule" | "random", scenes, precision@1, Spearman);
    scorers: the labels in figure order (the random scorer last); protocol: per population and A2A kind,
    the paper's protocol (Pearson of the most attended agent's attention vs the model's pred traj delta)
    beside the same attention vs the sim traj delta.
    """

    populations: list[tuple[str, int]]
    judged: dict[str, int]
    rows: list[dict]
    scorers: list[str]
    protocol: list[dict]
    lead: str = ALL_SCENES  # the population the figure and the answer lead with (big marker, scorer order)

    def get(self, population: str, scorer: str) -> dict | None:
        for r in self.rows:
            if r["population"] == population and r["scorer"] == scorer:
                return r
        return None


def _same_metrics(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    return a.index.equals(b.index) and all(
        np.array_equal(a[c].to_numpy(float), b[c].to_numpy(float), equal_nan=True) for c in ("p_at_1", "spearman"))


def headline(agents: pd.DataFrame, metrics: dict[str, dict[str, pd.DataFrame]], ctx: Ctx, n_draws: int,
             seed: int, lead: list[tuple[str, set]] | None = None) -> Headline:
    """Every scorer's precision@1 and per-scene Spearman against the sim truth per population, with the
    random scorer's floor and the paper's protocol (see :class:`Headline`).

    ``agents``: every A2A kind's agent rows (analysis.load); ``metrics``: {A2A kind: per_scene_metrics of
    that kind's rows with a sim delta}; means over a population's scenes of those per-scene values,
    bootstrapped by scene (``ctx``). The random floor: ``n_draws`` random scorers drawn with ``seed``
    (:func:`analysis.stats.random_scorer`) on the agents with a sim delta (one row per scene and agent).
    ``lead``: populations (name, scene ids) put first (``analysis.populations.leader_split``); the first of
    them orders the scorers and is the figure's lead.
    """
    kinds = list(metrics)
    pops = [*(lead or []), *populations(agents)]
    lead_name = lead[0][0] if lead else ALL_SCENES
    rules = set(rule_scorers())
    # scorer labels: a scorer whose per-scene results are the same for every kind (a rule) is shown once
    entries: list[tuple[str, str, str, pd.DataFrame]] = []  # (label, A2A, role, per-scene metrics)
    cols = list(dict.fromkeys(c for k in kinds for c in metrics[k] if c.startswith("score_")))
    for col in cols:
        have = [k for k in kinds if col in metrics[k]]
        name = col.removeprefix("score_")
        role = "rule" if name in rules else "model"
        if len(have) == 1 and len(kinds) == 1:
            entries.append((name, have[0], role, metrics[have[0]][col]))
        elif all(_same_metrics(metrics[have[0]][col], metrics[k][col]) for k in have[1:]) and role == "rule":
            entries.append((name, "any", role, metrics[have[0]][col]))
        else:
            entries += [(f"{name} · {k}", k, role, metrics[k][col]) for k in have]

    def mean_of(m: pd.DataFrame, col: str, scenes: set, what: str) -> Stat:
        if not scenes:
            return Stat.na(NO_SCENES)
        return _mean(m, col, ctx, what, scenes)

    # the random scorer, on one row per (scene, agent) with a sim delta
    sim = agents[np.isfinite(agents["sim_traj_delta"].to_numpy(float))].drop_duplicates(["scene_id", "agent_id"])
    codes, uniq = pd.factorize(sim["scene_id"], sort=False)
    d = sim["sim_traj_delta"].to_numpy(float)
    gain = np.where(d > ctx.floor, d, 0.0)
    rnd = st.random_scorer(codes, gain, n_draws, np.random.default_rng([seed, 20220419]))
    scene_index = pd.Index(np.asarray(uniq))
    rows, order = [], []
    judged = {}
    for pop, scenes in pops:
        mask = scene_index.isin(scenes)
        judged[pop] = int(np.isfinite(rnd["p_at_1_expected"][mask]).sum())
        for label, kind, role, m in entries:
            rows.append({"population": pop, "scorer": label, "A2A": kind, "role": role,
                         "scenes": len(scenes),
                         "precision@1": mean_of(m, "p_at_1", scenes, "precision@1 (needs a delta above the floor)"),
                         "Spearman": mean_of(m, "spearman", scenes,
                                             "Spearman (needs 3+ agents and a delta above the floor)")})
        if scenes:
            p1 = st.random_floor(rnd["p_at_1_expected"][mask], rnd["p_at_1"][:, mask],
                                 "precision@1 (needs a delta above the floor)")
            rho = st.random_floor(rnd["spearman_expected"][mask], rnd["spearman"][:, mask],
                                  "Spearman (needs 3+ agents and a delta above the floor)")
        else:
            p1 = rho = Stat.na(NO_SCENES)
        rows.append({"population": pop, "scorer": RANDOM, "A2A": "any", "role": "random", "scenes": len(scenes),
                     "precision@1": p1, "Spearman": rho})
    all_p1 = {r["scorer"]: r["precision@1"] for r in rows if r["population"] == lead_name}
    order = sorted((e[0] for e in entries), key=lambda s: -(all_p1[s].value if all_p1[s].ok else -1.0))
    protocol = []
    for pop, scenes in pops:
        for kind in kinds:
            if not (agents["a2a_kind"] == kind).any():  # a pseudo-kind (the mean over seeds) has no agent rows
                continue
            a = agents[(agents["a2a_kind"] == kind) & agents["scene_id"].isin(scenes)]
            top = kth(a, ctx.attention, 1)
            sim_top = top[np.isfinite(top["sim_traj_delta"].to_numpy(float))]
            empty = Stat.na(NO_SCENES)
            protocol.append({
                "population": pop, "A2A": kind, "scenes": int(top["scene_id"].nunique()),
                "Pearson vs pred traj delta (the paper's protocol)":
                    _pair(top, ctx.attention, "pred_traj_delta", ctx) if scenes else empty,
                "Pearson vs sim traj delta": _pair(sim_top, ctx.attention, "sim_traj_delta", ctx) if scenes else empty,
                "paper (Table 1, k = 1)": paper.table1_cell(0, "traj_r")})
    return Headline([(p, len(s)) for p, s in pops], judged, rows, [*order, RANDOM], protocol, lead_name)
