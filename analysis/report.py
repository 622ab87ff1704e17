"""Build the correlation report: scores + counterfactuals -> index.html, report.md, figures/, tables/.

Reads result files only (never the simulator, never the model). :func:`build_report` is the entry
point; ``attnimp report`` (attnimp_sumo/cli/report.py) is its command line.

The page leads with the answer: one figure (every scorer's precision@1 and per-scene Spearman against the
simulated truth per population, the random scorer as the floor, the paper's protocol beside it,
:func:`analysis.tables.headline`, :func:`analysis.figures.headline`) and three sentences generated from its
numbers (:func:`headline_sentences`); then the paper's tables and figures; then the details, down to the
gallery, whose scenes are also animated (:mod:`analysis.animation`). Every section opens with one sentence
saying what it shows (``Section.lead``)."""

from __future__ import annotations

import base64
import dataclasses
import datetime
import os
import shutil
from pathlib import Path

import jinja2
import numpy as np
import pandas as pd

from analysis import deltas, figures, paper, stats, truths
from analysis import headline as H
from analysis import mechanisms as mech
from analysis import populations as pops_mod
from analysis import seeds as seeds_mod
from analysis import table1 as t1x_mod
from analysis import tables as T
from analysis.gallery import _gallery
from analysis.load import Inputs, load_inputs
from analysis.page import PARTS, Section, noise_floor
from analysis.sentences import headline_sentences
from attnimp_sumo.common.config import ReportConfig, write_config
from attnimp_sumo.common.files import refuse_occupied, staging_dir

REPORT_FILES = {"index.html", "report.md", "figures", "tables", "config.toml"}

PAPER_NOTE = (f"The paper columns: {paper.CITATION}, Tables 1-3 as printed ({paper.SETTING}); a different model "
              f"on logged data, to be compared by eye. R²: {paper.R2_NOTE}.")




def _with_kind(kind: str, rows: list[dict]) -> list[dict]:
    return [{"A2A": kind, **r} for r in rows]


def _blocks_text(cfg: ReportConfig) -> str:
    runs = ("hierarchical: each resample draws the runs (scenario and seed) with replacement, then the blocks "
            "within each drawn run; " if cfg.hierarchical else "")
    if cfg.block_seconds <= 0:
        return runs + "every scene its own block"
    return (runs + f"a block is the scenes of one run whose t0 falls in one {cfg.block_seconds:g} s window: several "
            f"egos per branch time and horizons that overlap make them dependent")


def _kind_tables(agents, cfg, ctx, figs, floor, inputs, kinds, ra, rng):  # noqa: ANN001, ANN202 - a step of compute
    """The tables of sections 1-9 and the figures of every A2A kind, and each kind's per-scene metrics."""
    t1m, t1r, t1s, t2, t3, t7, t8, t9, tj, t1x = [], [], [], [], [], [], [], [], [], []
    metrics_by_kind: dict[str, dict[str, pd.DataFrame]] = {}
    for kind in kinds:
        a, r = agents[agents["a2a_kind"] == kind], ra[ra["a2a_kind"] == kind]
        t1m += _with_kind(kind, T.table1_model(a, r, ctx))
        t1r += _with_kind(kind, T.table1_ranks(a, ctx))
        t1x += t1x_mod.explain(a, cfg.attention, floor, cfg.relevant_attention, cfg.bootstrap, rng, kind)
        s1 = T.table1_sim(a, r, ctx)
        t1s += _with_kind(kind, s1)
        t2 += _with_kind(kind, T.table2(a, ctx))
        t3 += _with_kind(kind, T.table3(a, ctx))
        sim_rows = a[np.isfinite(a["sim_traj_delta"].to_numpy(float))]
        cols = [*T.scorer_columns(a), *(c for _, c in T.PRED_DELTAS if c in a and a[c].notna().any())]
        if cfg.attention not in cols and f"score_{cfg.attention}" not in cols:
            cols.append(cfg.attention)
        metrics = T.per_scene_metrics(sim_rows, cols, floor)
        metrics_by_kind[kind] = metrics
        sv = T.scorers_vs_sim(a, ctx, metrics, cfg.seed)
        t7 += _with_kind(kind, sv)
        t8 += _with_kind(kind, T.model_vs_sim(a, r, ctx, metrics))
        t9 += _with_kind(kind, T.breakdown(a, ctx, metrics))
        tj += _with_kind(kind, T.joint_removals(a, inputs.cf, ctx))
        sfx = "" if len(kinds) == 1 else f"_{kind}"
        top = T.kth(a, cfg.attention, 1)
        figs[f"delta_distribution{sfx}.png"] = figures.delta_distribution(top, r, floor, cfg.attention)
        figs[f"cell_maps{sfx}.png"] = figures.cell_maps(a, cfg.attention, cfg.cell, cfg.map_extent)
        figs[f"scorers_precision_at_1{sfx}.png"] = figures.scorer_bars(sv, "precision@1")
        figs[f"scorers_spearman{sfx}.png"] = figures.scorer_bars(sv, "Spearman")
        figs[f"model_vs_sim{sfx}.png"] = figures.model_vs_sim_scatter(a, floor)
    return metrics_by_kind, t1m, t1r, t1s, t1x, t2, t3, t7, t8, t9, tj


def _first_screen(agents, cfg, ctx, figs, floor, kinds, metrics_by_kind, rng, t1x, t7):  # noqa: ANN001, ANN202 - a step of compute
    """The first screen: every scorer per population against the random floor, the paired comparisons,
    the answer's sentences and the seed tables."""
    # the first screen: every scorer per population against the random floor, the paper's protocol beside it
    split, split_text = pops_mod.leader_split(agents, floor)
    seed_means = seeds_mod.mean_metrics(metrics_by_kind, seeds_mod.seed_groups(agents))
    hl = H.headline(agents, {**metrics_by_kind, **seed_means}, ctx, cfg.bootstrap, cfg.seed, lead=split)
    figs["headline.png"] = figures.headline(hl)
    head_att, secondary = _headline_attention(cfg, hl)
    paired_pops = [*split, (H.ALL_SCENES, set(agents["scene_id"]))]
    paired = pops_mod.paired_rows({**metrics_by_kind, **seed_means}, paired_pops, head_att, cfg.bootstrap, rng)
    answer = (pops_mod.lead_sentences(hl, paired, head_att, split_text, secondary, only=list(seed_means) or None)
              + headline_sentences(hl, head_att, floor, _paired_p1(metrics_by_kind, set(agents["scene_id"]),
                                                                   cfg.bootstrap, rng)))
    detect = []
    for kind in kinds:
        a = agents[agents["a2a_kind"] == kind]
        cols = [*T.scorer_columns(a), *(c for _, c in T.PRED_DELTAS[:1] if c in a and a[c].notna().any())]
        detect += [{"A2A": kind, **r} for r in pops_mod.detection_rows(a, cols, paired_pops, floor, cfg.bootstrap,
                                                                         rng, cfg.seed)]
    seed_tables = _seed_tables(agents, hl, t7, detect, t1x, head_att, secondary, paired_pops, cfg, rng)
    if seed_tables:
        answer[len(answer) - 3:len(answer) - 3] = seed_tables.pop()
    return answer, detect, hl, paired, seed_tables, split_text


def _mechanisms(agents, cfg, dataset, figs, floor, metrics_by_kind, rng):  # noqa: ANN001, ANN202 - a step of compute
    """Why a vehicle matters (section 10): relation classes and the ego's state (older scores files:
    labels recomputed from the dataset), its tables and figure."""
    # why a vehicle matters: relation classes and the ego's state (older scores files: labels from the dataset)
    mech_agents, extra_notes = agents, []
    if dataset and (agents.get("relation", pd.Series(dtype=str)).astype(str) == "unknown").any():
        try:
            mech_agents = mech.labels_from_dataset(agents, dataset)
        except (OSError, ValueError) as e:
            extra_notes.append(f"Relation classes not recomputed from {dataset}: {e}")
    mm = mech.mechanism_tables(mech_agents, [*T.scorer_columns(agents), "pred_traj_delta"], floor, cfg.bootstrap, rng,
                               metrics_by_kind)
    figs["mechanisms.png"] = mech.mechanism_figure(mm)
    return extra_notes, mm


def _sections(agents, rng, a0, anim_text, answer, cfg, detect, floor, floor_text, gallery, hl, inputs, kinds, lanes_text, mm, paired, seed_tables, split_text, t1m, t1r, t1s, t1x, t2, t3, t7, t8, t9, tj):  # noqa: ANN001, ANN202 - a step of compute
    """The report's sections in order: the answer, the paper's tables and figures, the details."""
    def fk(stem: str) -> list[tuple[str, str]]:
        """(figure file, caption prefix) per A2A kind."""
        if len(kinds) == 1:
            return [(f"{stem}.png", "")]
        return [(f"{stem}_{k}.png", f"[{k}] ") for k in kinds]

    att = cfg.attention
    sparsity_rows = T.sparsity(inputs.cf, floor)
    auroc_n = stats.auroc_resamples(cfg.bootstrap, int(np.isfinite(a0["sim_traj_delta"].to_numpy(float)).sum()))
    pop_names = [f"{n} ({c} scenes)" if c else f"{n} (no scenes)" for n, c in hl.populations
                 if n not in (H.ALL_SCENES, pops_mod.BEYOND, pops_mod.LEADER)]
    answer_section = Section(
        "The answer",
        f"Populations: beyond the leader and the leader ({split_text}; on the leader the lane rule scores 1 by "
        f"construction); every generated family and every imported scenario, by the scenario name: {', '.join(pop_names)}. "
        f"precision@1 and Spearman per scene as in section 7 (deltas at or below the noise floor, {floor:.3g} m, count as 0; "
        f"a scene with no delta above it is not judged); intervals: 95% bootstrap over the population's blocks of scenes "
        f"({_blocks_text(cfg)}). The random "
        f"scorer orders each scene's vehicles at random: its expected precision@1 is the mean over the judged scenes of "
        f"1 / (number of vehicles) (ties at the largest delta counted), its expected Spearman 0, and its interval the 2.5-97.5 "
        f"percentiles of the means of {cfg.bootstrap} random scorers (seed {cfg.seed}). The paper's protocol: Pearson over scenes "
        f"of the most attended vehicle's normalised attention ({att}) with the model's own pred traj delta when it is deleted "
        f"(Table 1, k = 1, section 1), beside the same attention against the sim traj delta (section 2).",
        [T.Table("headline", "The numbers of the figure", ["population", "scorer", "A2A", "scenes", "precision@1", "Spearman"],
                 hl.rows),
         T.Table("paired", "The answer's comparisons as paired differences on the same scenes (B − A per scene, "
                 "mean with its hierarchical 95% interval)", pops_mod.PAIRED_COLUMNS, paired,
                 empty="the inputs lack the scorers compared"),
         *seed_tables,
         T.Table("headline_protocol", "The paper's protocol per population",
                 ["population", "A2A", "scenes", "Pearson vs pred traj delta (the paper's protocol)",
                  "Pearson vs sim traj delta", "paper (Table 1, k = 1)"], hl.protocol)],
        [("headline.png", "Left and middle: every scorer's precision@1 and per-scene Spearman against the simulated truth, "
                          "one marker per population (the large diamond: beyond the leader, the scenes where the vehicle that "
                          "mattered most is not the ego's leader, the population the answer leads with; black: all "
                          "scenes) with its 95% interval; the last row is a "
                          "random scorer, the floor (dotted line: its expectation beyond the leader). Right: the paper's protocol "
                          "(hollow: the most attended vehicle's attention against the model's own pred traj delta) beside "
                          "the same attention against the simulated delta (filled)."),
         ("mechanisms.png", "Why a vehicle matters (section 10): left, the share of all the simulated effect mass by the "
                            "deleted vehicle's relation to the ego and the ego's state at t0; right, each scorer's "
                            "precision@1 by the relation of the vehicle that mattered most.")],
        lead="How often each scorer puts first the vehicle whose deletion changes the ego's simulated future most, and how "
             "well it orders all of them, per population, against a random scorer and beside the paper's protocol.",
        part="answer", answer=answer)
    sections = [
        answer_section,
        Section("1. The paper's protocol (model-side removal)",
                f"Normalised attention γ̂ ({att}) of the k-th most attended agent against the model's own reaction to deleting it: "
                "the pred traj delta (the paper's: mean L2 between the ego's top-mode predictions before and after, over the future) and the "
                "pred error delta (ADE after − ADE before, against the factual simulated future). A removal that flips which mode scores "
                "highest makes the top-mode delta jump by the distance between two hypotheses, metres where nothing reacted, so two "
                "deltas that cannot jump are beside it: mode-matched (each of the K modes against the same mode after the removal, "
                "weighted by the factual mode probabilities) and expected trajectory (between the probability-weighted mean "
                "trajectories before and after). 'All' is read both ways: the paper's (remove every other agent at once, against the "
                "attention removed, 1 − self share) and every single removal pooled (each agent's attention against its own deletion). "
                "Pearson across scenes; r² = the R² of the least-squares line. The second table reads Table 1 as ranks: per scene, the "
                "Spearman over its agents of the attention with each delta (3+ agents), the mean over scenes, and the pooled Spearman "
                "over every single removal. " + PAPER_NOTE,
                [T.Table("table1_model", "Table 1, model-side", list(t1m[0].keys()), t1m),
                 T.Table("table1_ranks", "Table 1 as ranks", list(t1r[0].keys()), t1r)],
                lead="What the paper measured: how well the attention an agent gets predicts how much the model's own "
                     "prediction changes when that agent is deleted.", part="paper"),
        Section("1b. Table 1 explained",
                t1x_mod.conclusion(t1x) + " Each row changes one thing against ours (the k = 1 row of section 1: "
                "the most attended agent's normalised attention against the model's own top-mode pred traj delta, "
                "Pearson pooled over scenes) and measures it again; 'share of the gap closed' = (row − ours) / "
                f"(paper {t1x_mod.paper_value():.3f} − ours). Per-scene normalisation: both sides divided by the mean "
                "over the scene's agents; log scale: log10, deltas clipped at 0.1 mm; without the self-edge: γ̂ / (1 − "
                "self share) per layer; density: other scored agents within 50 m at t0; relation: the removed agent's "
                "class from the map; the last row combines the factors that raised the Pearson.",
                [T.Table("table1_explained", "Table 1, k = 1: from ours towards the paper's, one factor at a time",
                         t1x_mod.COLUMNS, t1x)],
                lead="Why our Table 1 Pearson is weaker than the paper's: which differences of protocol account for the "
                     "gap, each measured.", part="paper"),
        Section("2. The same removals against the simulation",
                "Attention against the sim traj delta (mean L2 of the ego centre between the control branch and the branch with the agent "
                "deleted, over the common steps). The counterfactual error delta is ADE(model prediction after the deletion, the simulated "
                "future after the deletion) − ADE(model prediction before, the control branch), both in the ego frame, aligned over the "
                "common steps; the mean counterfactual and factual ADEs are beside it.",
                [T.Table("table1_sim", "Table 1, sim-side", list(t1s[0].keys()), t1s),
                 T.Table("joint_removals", "Agents removed together (set:<name> branches)",
                         list(tj[0].keys()) if tj else ["A2A", "removal set", "scenes"], tj,
                         empty="the counterfactuals hold no set:<name> branch (attnimp counterfactual --removal-sets)")],
                lead="The same removals measured in the simulator instead of the model: does attention predict how much "
                     "the ego's simulated future changes?", part="paper"),
        Section("3. Table 2: quantiles",
                "Quantiles (percent) over scenes. Relevant agents: γ̂ ≥ " f"{cfg.relevant_attention:g}. Angular delta: |angle(p_T − p_0) before − after|, "
                "wrapped to [0, π], of removing the most attended agent.",
                [T.Table("table2", "Table 2", list(t2[0].keys()), t2)],
                lead="How concentrated the attention is and how large the removal effects are, as quantiles over scenes "
                     "(the paper's Table 2).", part="paper"),
        Section("4. Table 3: layer aggregations",
                "The most attended agent by each aggregation of the two A2A layers (max, mean, last) against the model-side and the sim-side "
                "traj delta of deleting it.",
                [T.Table("table3", "Table 3", list(t3[0].keys()), t3)],
                lead="Whether another aggregation of the two attention layers (max, mean, last) changes Table 1's answer "
                     "(the paper's Table 3).", part="paper"),
        Section("5. Figure: delta distribution", "", [],
                [(f, k + "Left: the ego's L2 delta after removing the most attended agent, model-side and sim-side (log scale; exact zeros "
                  "counted in the legend). Right: the attention removed.") for f, k in fk("delta_distribution")],
                lead="How far the ego's future moves when its most attended agent is deleted, in the model and in the "
                     "simulation, and how much attention that deletion removes.", part="paper"),
        Section("6. Figure: where attention and influence are",
                "Every scored agent placed at its centre at t0 in the ego frame (ego at the origin, heading up); each cell shows the mean "
                "over the agents in it.", [],
                [(f, k + f"Mean normalised attention (left) and mean sim traj delta (right, log colour) per {cfg.cell:g} x {cfg.cell:g} m cell.")
                 for f, k in fk("cell_maps")],
                lead="Where around the ego the model looks, and where the vehicles whose deletion moves the ego are.",
                part="paper"),
        Section("7. Every scorer against the simulated ground truth",
                f"Per scene: Spearman and Kendall between the score and the sim traj delta of each agent's deletion, NDCG@3 with the sim "
                f"delta as gain, precision@1 (is the top-scored agent the one whose deletion moved the ego most); means over scenes. "
                f"Deltas at or below the noise floor count as 0, and a scene with no delta above it is left out of these four. AUROC, "
                f"for 'the deletion moved the ego by more than the floor': per scene (over the scene's agents, in scenes with agents "
                f"on both sides of the floor; mean over scenes) and pooled over every agent (its interval from {auroc_n} resamples: "
                f"the cost grows with resamples x rows). The random row: {T.RANDOM_DRAWS} scorers with uniform random scores, scored "
                f"the same way; its value is their mean (the expectation) and its interval where 95% of them land. Intervals of the "
                f"other rows: 95% bootstrap over blocks of scenes ({_blocks_text(cfg)}). {floor_text}. nearest_ahead is derived here "
                f"from x and distance (the nearest vehicle ahead first); the others come from the scores file.",
                [T.Table("sim_sparsity", "How sparse the simulated ground truth is", ["quantity", "value", "count"],
                         sparsity_rows),
                 T.Table("scorers_vs_sim", "Scorers against the simulation", list(t7[0].keys()) if t7 else ["A2A", "scorer"], t7),
                 T.Table("scorers_ap_f1", "Average precision and best-threshold F1 for 'this deletion moves the ego above "
                         "the floor' (HOIST's metrics), beside the pooled AUROC, per population",
                         pops_mod.AP_COLUMNS, detect),
                 deltas.delta_table(agents, inputs.cf, T.scorer_columns(agents), quantile=cfg.placebo_quantile,
                                    min_floor=cfg.min_floor, n_boot=cfg.bootstrap, rng=rng)],
                [(f, k + "precision@1 of every scorer (attention in orange).") for f, k in fk("scorers_precision_at_1")]
                + [(f, k + "Spearman per scene of every scorer.") for f, k in fk("scorers_spearman")],
                lead="Every scorer against the simulated truth over all scenes, with every ranking metric, and how sparse "
                     "that truth is."),
        Section("8. Model-side against sim-side",
                "For each model-side delta (top mode, the paper's; mode-matched; expected trajectory; section 1): the Pearson of "
                "log10 deltas and the pooled Spearman across every deletion, then the per-scene rank metrics of that delta used as a "
                "scorer. The raw Pearson of thousands of heavy-tailed deletions, driven by a few metre-sized ones, is kept last for "
                "reference only.",
                [T.Table("model_vs_sim", "Model-side vs sim-side", list(t8[0].keys()), t8)],
                [(f, k + "Model-side against sim-side traj delta of every deletion (log-log).") for f, k in fk("model_vs_sim")],
                lead="How well the model's own reaction to a deletion predicts the simulated one."),
        Section("9. Breakdowns",
                "Per scenario family (from the scenario name) and per imported scenario" + (", per A2A kind" if len(kinds) > 1 else "")
                + ". precision@1 and Spearman as in section 7.",
                [T.Table("breakdown", "Breakdown", sorted({k for r in t9 for k in r}, key=list(t9[0].keys()).index)
                         if t9 else ["A2A", "group"], t9)],
                lead="The main numbers per scenario family and per imported scenario."),
        Section("10. Why a vehicle matters",
                "Each deletion is classed by its vehicle's relation to the ego (leader, queued ahead, junction foe, adjacent, "
                "follower, other; attnimp_sumo/scoring/mechanisms.py, from the lane-relation rule's levels; through_vehicle, "
                "through another vehicle, where the counterfactuals show the deletion changing the ego's leader before the ego) "
                "and each scene by "
                "the ego's state at t0 (stopped at a light, queued, turning, free; the first that applies). Effect mass: the sim "
                "traj delta of the deletions above the noise floor. precision@1 per class: over the judged scenes whose largest "
                "effect is of that class (the lane-relation rule puts its own leader first by construction). Intervals: "
                f"bootstrap over blocks of scenes ({_blocks_text(cfg)}).",
                mech.mechanism_report_tables(mm),
                [("mechanisms.png", "Left: share of all the effect mass by relation class and ego state (deletions in "
                  "brackets). Right: every scorer's precision@1 by the relation class of the scene's largest effect.")],
                lead="Which kinds of vehicle carry the simulated effects, and where each scorer finds or misses them."),
        Section("11. Gallery",
                "Agents coloured by normalised attention; the ego (red triangle, heading up); the ego's factual simulated future (black), "
                "its simulated future without the agent whose deletion moved it most (red dashed, that agent circled), the model's "
                "prediction before (blue) and after that deletion (blue dotted). " + lanes_text
                + anim_text + ("" if gallery else " n/a: no scene has a leave-one-out branch."), [], gallery,
                lead="Single scenes, the largest and the smallest simulated effects, drawn and animated: watch the "
                     "counterfactual.", layout="gallery"),
    ]
    return sections, sparsity_rows


def compute(inputs: Inputs, cfg: ReportConfig, out_figs: Path, dataset: str | None = None,
            second_truth: tuple[pd.DataFrame, pd.DataFrame, str] | None = None) -> tuple[list[Section], dict]:
    """Compute every section; figures are written as PNG files into ``out_figs``. ``second_truth``: another
    report's headline, sparsity and truth label (:func:`analysis.truths.read_second_truth`)."""
    rng = stats.Resampler(cfg.seed, cfg.block_seconds, cfg.hierarchical)
    floor, floor_text = noise_floor(inputs.placebo, cfg)
    ctx = T.Ctx(cfg.bootstrap, rng, cfg.attention, floor, cfg.relevant_attention)
    agents, ra = inputs.agents, inputs.remove_all
    kinds = sorted(set(agents["a2a_kind"]) | set(ra["a2a_kind"])) or ["(none)"]
    figs: dict[str, bytes] = {}
    metrics_by_kind, t1m, t1r, t1s, t1x, t2, t3, t7, t8, t9, tj = _kind_tables(agents, cfg, ctx, figs, floor, inputs, kinds, ra, rng)
    answer, detect, hl, paired, seed_tables, split_text = _first_screen(agents, cfg, ctx, figs, floor, kinds, metrics_by_kind, rng, t1x, t7)
    extra_notes, mm = _mechanisms(agents, cfg, dataset, figs, floor, metrics_by_kind, rng)
    a0, anim_text, gallery, lanes_text = _gallery(agents, cfg, dataset, figs, inputs, kinds, out_figs)
    sections, sparsity_rows = _sections(agents, rng, a0, anim_text, answer, cfg, detect, floor, floor_text, gallery, hl, inputs, kinds, lanes_text, mm, paired, seed_tables, split_text, t1m, t1r, t1s, t1x, t2, t3, t7, t8, t9, tj)
    label = truths.truth_label(inputs.cf_dirs)
    if second_truth is not None:
        rows2, spars2, said = truths.compare(hl.rows, sparsity_rows, label, second_truth)
        sections.insert(1, Section(
            "Two truths",
            f"This report's truth: {label}. The second: {second_truth[2]}, read from another report of the same scenarios "
            "simulated that way (so its scenes are not these scenes: what is compared is the result). With driver noise "
            "a deletion re-deals the noise draws of every vehicle on the deleted vehicle's lane, so part of every "
            "simulated delta is noise; without it every delta is caused by car following, lane changes or right of way. "
            "Each truth's numbers use its own noise floor and its own judged scenes.",
            [T.Table("two_truths", "Every scorer under both truths", list(rows2[0].keys()) if rows2 else ["population"],
                     rows2),
             T.Table("two_truths_sparsity", "How sparse each truth is, and how often the placebo moved the ego",
                     list(spars2[0].keys()) if spars2 else ["quantity"], spars2)],
            lead="Whether the answer depends on driver noise in the simulated ground truth: " + " ".join(said),
            part="truths"))
    meta = {"floor": floor, "floor_text": floor_text, "kinds": kinds, "answer": answer, "truth": label,
            "extra_notes": extra_notes,
            "scenes": int(agents["scene_id"].nunique()), "agents": len(agents)}
    return sections, meta


ATTENTION_FAMILY = ("attention_", "rollout", "softmax")


def _paired_p1(metrics_by_kind: dict[str, dict[str, pd.DataFrame]], scenes: set, n_boot: int, rng):
    """diff(a, b) for :func:`headline_sentences`: the paired precision@1 difference b − a over ``scenes`` of two
    headline labels (``name`` or ``name · kind``)."""
    frames: dict[str, pd.DataFrame] = {}
    for kind, metrics in metrics_by_kind.items():
        for col, m in metrics.items():
            name = col.removeprefix("score_")
            frames.setdefault(name, m)
            frames[f"{name} · {kind}"] = m

    def diff(a: str, b: str) -> stats.Stat:
        if a not in frames or b not in frames:
            return stats.Stat.na(f"no per-scene values of {a if a not in frames else b}")
        pop = [(H.ALL_SCENES, scenes)]
        rows = pops_mod.paired_rows({"": {"score_a": frames[a], "score_b": frames[b]}}, pop, "b", n_boot, rng,
                                    pairs=[("a", "b")])
        return next(r["B − A"] for r in rows if r["metric"] == "precision@1")
    return diff


def _seed_tables(agents: pd.DataFrame, hl: H.Headline, t7: list[dict], detect: list[dict], t1x: list[dict],
                 head_att: str, secondary: list[str], pops: list[tuple[str, set]], cfg: ReportConfig, rng) -> list:
    """When a kind comes with several training seeds: the tables of the mean over seeds and the spread, the
    stability table, and (last, popped by the caller) the answer's sentences about them; [] otherwise."""
    groups = seeds_mod.seed_groups(agents)
    if not groups:
        return []
    att_cols = [f"score_{n}" for n in [head_att, *secondary] if f"score_{n}" in agents]
    stab = seeds_mod.stability(agents, groups, att_cols, pops, cfg.bootstrap, rng)
    specs = [("seeds_headline", "The headline over seeds: mean, sd, min and max of the seeds' values",
              hl.rows, ["population", "scorer"], ["precision@1", "Spearman"]),
             ("seeds_scorers_vs_sim", "Scorers against the simulation over seeds", t7, ["scorer"],
              ["precision@1", "Spearman", "NDCG@3", "pooled AUROC (delta > floor)"]),
             ("seeds_ap_f1", "Average precision and best-threshold F1 over seeds", detect, ["population", "scorer"],
              ["average precision", "best-threshold F1"]),
             ("seeds_table1_explained", "Table 1 explained, over seeds", t1x, ["factor"],
              ["Pearson vs pred traj delta (top mode)"])]
    tables: list = []
    over_head = []
    for name, title, rows, keys, metrics in specs:
        over = seeds_mod.over_seeds(rows, groups, keys, metrics)
        over_head = over if name == "seeds_headline" else over_head
        tables.append(T.Table(name, title, seeds_mod.columns(keys, metrics), over))
    seeds_text = ", ".join(f"{b} ({', '.join(k)})" for b, k in groups.items())
    tables.append(T.Table("stability", f"Stability across training seeds ({seeds_text}): per pair of seeds, the "
                          "per-scene Spearman between their scores of the same vehicles and the share of scenes whose "
                          "top-scored vehicle is the same", seeds_mod.STABILITY_COLUMNS, stab))
    tables.append(seeds_mod.sentences(over_head, stab, head_att, pops_mod.BEYOND))
    return tables


def _headline_attention(cfg: ReportConfig, hl: H.Headline) -> tuple[str, list[str]]:
    """The attention scorer the answer names (``[report] headline_attention``, else ``attention``) and the other
    attention variants of the inputs (secondary); refused in one line when the inputs have no such scorer."""
    names = list(dict.fromkeys(r["scorer"].split(" · ")[0] for r in hl.rows if r["role"] == "model"))
    chosen = cfg.headline_attention or cfg.attention
    if cfg.headline_attention and names and chosen not in names:
        raise ValueError(f"report.headline_attention = {chosen!r}: no such scorer in the scores files "
                         f"(they hold {', '.join(names)})")
    return chosen, [n for n in names if n != chosen and n.startswith(ATTENTION_FAMILY)]


def _prepare_out(out: Path) -> None:
    """Refuse an --out that holds anything but an earlier report, which is replaced whole: a file in its
    figures/ or tables/ that its report.md / index.html does not name is a user's, refused in one line."""
    refuse_occupied(out, own=REPORT_FILES)
    if not out.is_dir():
        return
    text = "".join((out / n).read_text(encoding="utf-8", errors="replace") for n in ("report.md", "index.html")
                   if (out / n).is_file())
    for sub in ("figures", "tables"):
        d = out / sub
        if d.exists() and not d.is_dir():
            raise ValueError(f"{out}: --out holds {sub} that is not a report's folder; give a new or empty folder")
        for q in sorted(d.iterdir()) if d.is_dir() else []:
            if q.is_dir() or f"{sub}/{q.name}" not in text:
                raise ValueError(f"{out}: --out holds {sub}/{q.name}, which the earlier report there did not write; "
                                 f"move it away or give a new --out (an earlier report is replaced whole)")


def build_report(scores: list[str | Path], counterfactuals: list[str | Path], out: str | Path,
                 cfg: ReportConfig | None = None, dataset: str | None = None,
                 second_truth: str | Path | None = None, external: list[str | Path] | None = None,
                 export: str | Path | None = None) -> Path:
    """Write the report into ``out`` (built in a temporary sibling folder, then renamed); returns
    the path of index.html. ``second_truth``: another report folder whose headline is set beside this
    one's (:mod:`analysis.truths`)."""
    cfg = cfg or ReportConfig()
    out = Path(out)
    other = truths.read_second_truth(second_truth) if second_truth else None  # refused before any work
    if other is not None and Path(second_truth).resolve() == out.resolve():
        raise ValueError(f"{out}: the second truth must be another report folder than --out")
    _prepare_out(out)
    inputs = load_inputs(list(scores), list(counterfactuals))
    ext = None
    if external:  # anyone's scorer / predictor keyed by an export-av2 folder (analysis.external)
        from analysis.external import add_scores, read_external

        if not export:
            raise ValueError("--external: give the export-av2 folder its ids refer to with --export DIR")
        ext = read_external(list(external), export)
        agents, ext_notes = add_scores(inputs.agents, ext)
        inputs = dataclasses.replace(inputs, agents=agents, notes=(*inputs.notes, *ext_notes))
    tmp = staging_dir(out.parent, out.name)
    try:
        (tmp / "figures").mkdir()
        (tmp / "tables").mkdir()
        sections, meta = compute(inputs, cfg, tmp / "figures", dataset, other)
        if ext is not None:
            from analysis.robustness import robustness_section

            sections.append(robustness_section(ext, inputs, cfg))
        for s in sections:
            for t in s.tables:
                t.to_frame().to_csv(tmp / "tables" / f"{t.name}.csv", index=False)
        info = {"generated": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "scores": list(inputs.scores_paths), "counterfactuals": list(inputs.cf_dirs),
                "bootstrap": cfg.bootstrap, "seed": cfg.seed, **meta}
        info["notes"] = list(inputs.notes) + info.pop("extra_notes")
        if pinned := truths.pinned_note(inputs.cf_dirs):
            info["notes"].append(pinned)
        (tmp / "index.html").write_text(render_html(sections, info, tmp / "figures"), encoding="utf-8")
        (tmp / "report.md").write_text(render_markdown(sections, info), encoding="utf-8")
        write_config(tmp / "config.toml", {"report": cfg, "inputs": {
            "scores": [str(Path(p).resolve()) for p in scores],
            "counterfactuals": [str(Path(d).resolve()) for d in counterfactuals],
            **({"dataset": str(Path(dataset).resolve())} if dataset else {}),
            **({"second_truth": str(Path(second_truth).resolve())} if second_truth else {}),
            **({"external": [str(Path(p).resolve()) for p in external], "export": str(Path(export).resolve())}
               if ext is not None else {})}})
        if out.exists():
            _prepare_out(out)  # again: a file a user added while the report was built is not deleted
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out / "index.html"


_ENV = jinja2.Environment(loader=jinja2.PackageLoader("analysis", "."), autoescape=True,
                          undefined=jinja2.StrictUndefined)


def render_html(sections: list[Section], info: dict, fig_dir: Path) -> str:
    def data_uri(name: str) -> str:  # every figure is a PNG, the animations animated PNGs
        return "data:image/png;base64," + base64.b64encode((fig_dir / name).read_bytes()).decode("ascii")

    return _ENV.get_template("report.html.j2").render(sections=sections, info=info, data_uri=data_uri, parts=PARTS)


def _md(text: str) -> str:
    """Text for report.md: scenario names and ids are text, never markup (as the HTML page escapes them)."""
    return text.replace("<", "&lt;").replace(">", "&gt;")


def _md_section(s: Section, heading: bool = True) -> list[str]:
    lines = [f"## {s.title}", ""] if heading else []
    if s.lead:
        lines += [f"*{_md(s.lead)}*", ""]
    if s.text:
        lines += [_md(s.text), ""]
    for t in s.tables:
        lines += [f"**{t.title}** (tables/{t.name}.csv)", "", t.to_markdown(), ""]
    for f, cap in s.figures:
        lines += [f"![{_md(cap)}](figures/{f})", "", f"*{_md(cap)}*", ""]
    return lines


def render_markdown(sections: list[Section], info: dict) -> str:
    lines = ["# attnimp-sumo: attention importance against counterfactual simulation", ""]
    for s in sections:
        if s.part == "answer":  # the first screen: what it shows, the three sentences, the figure
            lines += [f"*{s.lead}*", "", " ".join(s.answer), ""]
            lines += [x for f, cap in s.figures for x in (f"![{_md(cap)}](figures/{f})", "", f"*{_md(cap)}*", "")]
            lines += _md_section(dataclasses.replace(s, figures=[], lead=""), heading=False)
    lines += [f"Generated {info['generated']} from {', '.join(info['scores'])} and {', '.join(info['counterfactuals'])}: "
              f"{info['scenes']} scenes, {info['agents']} scored agents; simulated truth: {info['truth']}. Intervals: "
              f"95% bootstrap over blocks of scenes ({info['bootstrap']} resamples, seed {info['seed']}); n = scenes.", ""]
    lines += [f"> {n}" for n in info["notes"]] + ([""] if info["notes"] else [])
    part = "answer"
    for s in sections:
        if s.part == "answer":
            continue
        if s.part != part:
            part = s.part
            lines += [f"# {PARTS[part]}", ""]
        lines += _md_section(s)
    return "\n".join(lines)


def frame(table: T.Table) -> pd.DataFrame:
    """A table as a DataFrame (Stat cells expanded): handy in notebooks and tests."""
    return table.to_frame()
