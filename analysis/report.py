"""Build the correlation report: scores + counterfactuals -> index.html, report.md, figures/, tables/.

Reads result files only (never the simulator, never the model). :func:`build_report` is the entry
point; ``attnimp report`` (attnimp_sumo/cli/report.py) is its command line.
"""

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

from analysis import figures, stats
from analysis import tables as T
from analysis.load import Inputs, load_inputs
from attnimp_sumo.common.config import ReportConfig, write_config
from attnimp_sumo.common.files import refuse_occupied, staging_dir

REPORT_FILES = {"index.html", "report.md", "figures", "tables", "config.toml"}

# The paper's numbers (Hazard et al. 2022, "Importance is in your attention", CVPRW, arXiv 2204.09121).
# Keyed by Table 1 row (0..2 = k 1..3, 3 = remove all). Left empty: the stored copies reachable when
# this was written (ar5iv.labs.arxiv.org/html/2204.09121, tomesphere.com/paper/2204.09121) held the
# abstract and the introduction only, not the tables. Never fill a value that was not read in the paper.
PAPER_TABLE1: dict[int, dict[str, str]] = {}
PAPER_NOTE = ("The paper's own values (Hazard et al. 2022, Tables 1-3) are shown as \"n/a (not found)\": the "
              "copies of the paper reachable when this report generator was written (ar5iv.labs.arxiv.org/html/"
              "2204.09121) held only its abstract and introduction, and no number is filled in from memory.")




def noise_floor(placebo: np.ndarray, cfg: ReportConfig) -> tuple[float, str]:
    """The run's placebo noise floor [m] and a sentence that defines it."""
    p = placebo[np.isfinite(placebo)]
    if p.size == 0:
        return cfg.min_floor, f"no placebo branch in the counterfactuals: the floor is {cfg.min_floor * 1000:g} mm"
    q = float(np.percentile(p, cfg.placebo_quantile))
    floor = max(q, cfg.min_floor)
    return floor, (f"the noise floor is max({cfg.placebo_quantile:g}th percentile of the {p.size} placebo branches' "
                   f"sim traj delta = {q:.3g} m, {cfg.min_floor * 1000:g} mm) = {floor:.3g} m; "
                   f"{int((p > 0).sum())} of the placebos moved the ego at all")


@dataclasses.dataclass
class Section:
    title: str
    text: str = ""
    tables: list[T.Table] = dataclasses.field(default_factory=list)
    figures: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (file name, caption)


def _with_kind(kind: str, rows: list[dict]) -> list[dict]:
    return [{"A2A": kind, **r} for r in rows]


def _lanes_for(dataset: str | None, scene_ids: list[str]) -> tuple[dict[str, list[np.ndarray]], str]:
    if not dataset:
        return {}, "Lanes are not in the scores or counterfactuals files; pass --dataset DIR to draw them."
    try:
        from attnimp_sumo.scenes.shards import load_shard, read_index
    except ImportError as e:
        return {}, f"Lanes not drawn: attnimp_sumo.scenes.build is not available ({e})."
    try:  # only the shards that hold gallery scenes are read
        idx = read_index(dataset)
        shards = list(dict.fromkeys(idx.loc[idx["scene_id"].isin(scene_ids), "shard"]))
        scenes = {s.scene_id: s for sh in shards for s in load_shard(Path(dataset) / sh)}
    except Exception as e:  # a broken optional input must not stop the report
        return {}, f"Lanes not drawn: {dataset} could not be read ({str(e).splitlines()[0] if str(e) else type(e).__name__})."
    out = {}
    for sid in scene_ids:
        s = scenes.get(sid)
        if s is not None:
            a, b = s.node_ctr - s.node_vec / 2, s.node_ctr + s.node_vec / 2
            out[sid] = [np.stack([a[i], b[i]]) for i in range(s.num_nodes)]
    return out, f"Lanes from {dataset} ({len(out)} of {len(scene_ids)} gallery scenes found there)."


def _headline(rows_sim: list[dict], scorer_rows: list[dict], attention: str) -> str:
    by = {r["scorer"]: r for r in scorer_rows}
    parts = [f"Removing the most attended agent: Pearson of its attention with the sim traj delta "
             f"{rows_sim[0]['Pearson vs sim traj delta'].fmt()}."]
    for name in (attention, "lane_relation", "distance"):
        if name in by:
            parts.append(f"precision@1 of {name}: {by[name]['precision@1'].fmt()}.")
    a, lr = by.get(attention), by.get("lane_relation")
    if a and lr and a["precision@1"].ok and lr["precision@1"].ok:
        pa, pl = a["precision@1"], lr["precision@1"]
        if pl.lo is not None and pa.hi is not None and pl.lo > pa.hi:
            parts.append("The lane-relation baseline finds the most influential vehicle more often than attention "
                         "(the intervals do not overlap).")
        elif pa.lo is not None and pl.hi is not None and pa.lo > pl.hi:
            parts.append("Attention finds the most influential vehicle more often than the lane-relation baseline "
                         "(the intervals do not overlap).")
        else:
            parts.append("Attention and the lane-relation baseline are not distinguishable at precision@1 "
                         "(the intervals overlap).")
    return " ".join(parts)


def compute(inputs: Inputs, cfg: ReportConfig, out_figs: Path, dataset: str | None = None) -> tuple[list[Section], dict]:
    """Compute every section; figures are written as PNG files into ``out_figs``."""
    rng = stats.Resampler(cfg.seed)
    floor, floor_text = noise_floor(inputs.placebo, cfg)
    ctx = T.Ctx(cfg.bootstrap, rng, cfg.attention, floor, cfg.relevant_attention)
    agents, ra = inputs.agents, inputs.remove_all
    kinds = sorted(set(agents["a2a_kind"]) | set(ra["a2a_kind"])) or ["(none)"]
    figs: dict[str, bytes] = {}
    t1m, t1s, t2, t3, t7, t8, t9, tj = [], [], [], [], [], [], [], []
    headline = []
    for kind in kinds:
        a, r = agents[agents["a2a_kind"] == kind], ra[ra["a2a_kind"] == kind]
        t1m += _with_kind(kind, T.table1_model(a, r, ctx, PAPER_TABLE1))
        s1 = T.table1_sim(a, r, ctx)
        t1s += _with_kind(kind, s1)
        t2 += _with_kind(kind, T.table2(a, ctx))
        t3 += _with_kind(kind, T.table3(a, ctx))
        sim_rows = a[np.isfinite(a["sim_traj_delta"].to_numpy(float))]
        cols = [*T.scorer_columns(a), "pred_traj_delta"]
        if cfg.attention not in cols and f"score_{cfg.attention}" not in cols:
            cols.append(cfg.attention)
        metrics = T.per_scene_metrics(sim_rows, cols, floor)
        sv = T.scorers_vs_sim(a, ctx, metrics)
        t7 += _with_kind(kind, sv)
        t8 += _with_kind(kind, T.model_vs_sim(a, r, ctx, metrics))
        t9 += _with_kind(kind, T.breakdown(a, ctx, metrics))
        tj += _with_kind(kind, T.joint_removals(a, inputs.cf, ctx))
        headline.append(f"**{kind}** ({a['scene_id'].nunique()} scenes, {len(a)} agents): " + _headline(s1, sv, cfg.attention))
        sfx = "" if len(kinds) == 1 else f"_{kind}"
        top = T.kth(a, cfg.attention, 1)
        figs[f"delta_distribution{sfx}.png"] = figures.delta_distribution(top, r, floor, cfg.attention)
        figs[f"cell_maps{sfx}.png"] = figures.cell_maps(a, cfg.attention, cfg.cell, cfg.map_extent)
        figs[f"scorers_precision_at_1{sfx}.png"] = figures.scorer_bars(sv, "precision@1")
        figs[f"scorers_spearman{sfx}.png"] = figures.scorer_bars(sv, "Spearman")
        figs[f"model_vs_sim{sfx}.png"] = figures.model_vs_sim_scatter(a, floor)

    # gallery (first A2A kind): the scenes with the largest and the smallest largest-sim-delta
    a0 = agents[agents["a2a_kind"] == kinds[0]]
    per = a0.groupby("scene_id")["sim_traj_delta"].max().dropna().sort_values()
    n_big = (cfg.gallery + 1) // 2
    chosen = list(per.index[::-1][:n_big]) + [s for s in per.index[: cfg.gallery - n_big] if s not in per.index[::-1][:n_big]]
    lanes, lanes_text = _lanes_for(dataset, chosen) if chosen else ({}, "")
    gallery = []
    cf_by = dict(tuple(inputs.cf[inputs.cf["scene_id"].isin(chosen)].groupby("scene_id")))
    for i, sid in enumerate(chosen):
        g = a0[a0["scene_id"] == sid]
        kind = "large" if i < n_big else "small"
        name = f"gallery_{i:02d}.png"
        figs[name] = figures.gallery_scene(g, cf_by.get(sid, inputs.cf.iloc[:0]), cfg.attention,
                                           f"{sid}\n{kind} effect: largest sim delta {per[sid]:.3g} m", lanes.get(sid))
        gallery.append((name, f"{sid}: {kind} effect, the largest sim traj delta of its deletions is {per[sid]:.3g} m"))
    for name, png in figs.items():
        (out_figs / name).write_bytes(png)

    def fk(stem: str) -> list[tuple[str, str]]:
        """(figure file, caption prefix) per A2A kind."""
        if len(kinds) == 1:
            return [(f"{stem}.png", "")]
        return [(f"{stem}_{k}.png", f"[{k}] ") for k in kinds]

    att = cfg.attention
    auroc_n = stats.auroc_resamples(cfg.bootstrap, int(np.isfinite(a0["sim_traj_delta"].to_numpy(float)).sum()))
    sections = [
        Section("1. The paper's protocol (model-side removal)",
                f"Normalised attention γ̂ ({att}) of the k-th most attended agent against the model's own reaction to deleting it: "
                "the pred traj delta (mean L2 between the ego's top-mode predictions before and after, over the future) and the "
                "pred error delta (ADE after − ADE before, against the factual simulated future). Remove all: the attention removed "
                "(1 − self share) against the deltas of deleting every other agent. Pearson across scenes; R² of the least-squares line. "
                + PAPER_NOTE,
                [T.Table("table1_model", "Table 1, model-side", list(t1m[0].keys()), t1m)]),
        Section("2. The same removals against the simulation",
                "Attention against the sim traj delta (mean L2 of the ego centre between the control branch and the branch with the agent "
                "deleted, over the common steps). The counterfactual error delta is ADE(model prediction after the deletion, the simulated "
                "future after the deletion) − ADE(model prediction before, the control branch), both in the ego frame, aligned over the "
                "common steps; the mean counterfactual and factual ADEs are beside it.",
                [T.Table("table1_sim", "Table 1, sim-side", list(t1s[0].keys()), t1s),
                 T.Table("joint_removals", "Agents removed together (set:<name> branches)",
                         list(tj[0].keys()) if tj else ["A2A", "removal set", "scenes"], tj,
                         empty="the counterfactuals hold no set:<name> branch (attnimp counterfactual --removal-sets)")]),
        Section("3. Table 2: quantiles",
                "Quantiles (percent) over scenes. Relevant agents: γ̂ ≥ " f"{cfg.relevant_attention:g}. Angular delta: |angle(p_T − p_0) before − after|, "
                "wrapped to [0, π], of removing the most attended agent.",
                [T.Table("table2", "Table 2", list(t2[0].keys()), t2)]),
        Section("4. Table 3: layer aggregations",
                "The most attended agent by each aggregation of the two A2A layers (max, mean, last) against the model-side and the sim-side "
                "traj delta of deleting it.",
                [T.Table("table3", "Table 3", list(t3[0].keys()), t3)]),
        Section("5. Figure: delta distribution", "", [],
                [(f, k + "Left: the ego's L2 delta after removing the most attended agent, model-side and sim-side (log scale; exact zeros "
                  "counted in the legend). Right: the attention removed.") for f, k in fk("delta_distribution")]),
        Section("6. Figure: where attention and influence are",
                "Every scored agent placed at its centre at t0 in the ego frame (ego at the origin, heading up); each cell shows the mean "
                "over the agents in it.", [],
                [(f, k + f"Mean normalised attention (left) and mean sim traj delta (right, log colour) per {cfg.cell:g} x {cfg.cell:g} m cell.")
                 for f, k in fk("cell_maps")]),
        Section("7. Every scorer against the simulated ground truth",
                f"Per scene: Spearman and Kendall between the score and the sim traj delta of each agent's deletion, NDCG@3 with the sim "
                f"delta as gain, precision@1 (is the top-scored agent the one whose deletion moved the ego most); means over scenes. "
                f"Deltas at or below the noise floor count as 0, and a scene with no delta above it is left out of these four. AUROC: "
                f"pooled over agents, for 'the deletion moved the ego by more than the floor' (its interval from "
                f"{auroc_n} resamples: the cost grows with resamples x rows). {floor_text}. nearest_ahead is derived here from x and "
                f"distance (the nearest vehicle ahead first); the others come from the scores file.",
                [T.Table("sim_sparsity", "How sparse the simulated ground truth is", ["quantity", "value", "count"],
                         T.sparsity(inputs.cf, floor)),
                 T.Table("scorers_vs_sim", "Scorers against the simulation", list(t7[0].keys()) if t7 else ["A2A", "scorer"], t7)],
                [(f, k + "precision@1 of every scorer (attention in orange).") for f, k in fk("scorers_precision_at_1")]
                + [(f, k + "Spearman per scene of every scorer.") for f, k in fk("scorers_spearman")]),
        Section("8. Model-side against sim-side",
                "How well the model's own reaction to a deletion predicts the simulated one.",
                [T.Table("model_vs_sim", "Model-side vs sim-side", list(t8[0].keys()), t8)],
                [(f, k + "Model-side against sim-side traj delta of every deletion (log-log).") for f, k in fk("model_vs_sim")]),
        Section("9. Breakdowns",
                "Per scenario family (from the scenario name) and per imported scenario" + (", per A2A kind" if len(kinds) > 1 else "")
                + ". precision@1 and Spearman as in section 7.",
                [T.Table("breakdown", "Breakdown", sorted({k for r in t9 for k in r}, key=list(t9[0].keys()).index)
                         if t9 else ["A2A", "group"], t9)]),
        Section("10. Gallery",
                "Agents coloured by normalised attention; the ego (red triangle, heading up); the ego's factual simulated future (black), "
                "its simulated future without the agent whose deletion moved it most (red dashed, that agent circled), the model's "
                "prediction before (blue) and after that deletion (blue dotted). " + lanes_text
                + ("" if gallery else " n/a: no scene has a leave-one-out branch."), [], gallery),
    ]
    meta = {"floor": floor, "floor_text": floor_text, "kinds": kinds, "headline": headline,
            "scenes": int(agents["scene_id"].nunique()), "agents": len(agents)}
    return sections, meta


def _prepare_out(out: Path) -> None:
    refuse_occupied(out, own=REPORT_FILES)  # an earlier report in the folder is replaced whole


def build_report(scores: list[str | Path], counterfactuals: list[str | Path], out: str | Path,
                 cfg: ReportConfig | None = None, dataset: str | None = None) -> Path:
    """Write the report into ``out`` (built in a temporary sibling folder, then renamed); returns
    the path of index.html."""
    cfg = cfg or ReportConfig()
    out = Path(out)
    _prepare_out(out)
    inputs = load_inputs(list(scores), list(counterfactuals))
    tmp = staging_dir(out.parent, out.name)
    try:
        (tmp / "figures").mkdir()
        (tmp / "tables").mkdir()
        sections, meta = compute(inputs, cfg, tmp / "figures", dataset)
        for s in sections:
            for t in s.tables:
                t.to_frame().to_csv(tmp / "tables" / f"{t.name}.csv", index=False)
        info = {"generated": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "scores": list(inputs.scores_paths), "counterfactuals": list(inputs.cf_dirs),
                "notes": list(inputs.notes), "bootstrap": cfg.bootstrap, "seed": cfg.seed, **meta}
        (tmp / "index.html").write_text(render_html(sections, info, tmp / "figures"), encoding="utf-8")
        (tmp / "report.md").write_text(render_markdown(sections, info), encoding="utf-8")
        write_config(tmp / "config.toml", {"report": cfg, "inputs": {
            "scores": [str(Path(p).resolve()) for p in scores],
            "counterfactuals": [str(Path(d).resolve()) for d in counterfactuals],
            **({"dataset": str(Path(dataset).resolve())} if dataset else {})}})
        if out.exists():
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
    def data_uri(name: str) -> str:
        return "data:image/png;base64," + base64.b64encode((fig_dir / name).read_bytes()).decode("ascii")

    return _ENV.get_template("report.html.j2").render(sections=sections, info=info, data_uri=data_uri)


def render_markdown(sections: list[Section], info: dict) -> str:
    lines = ["# attnimp-sumo: attention importance against counterfactual simulation", "",
             f"Generated {info['generated']} from {', '.join(info['scores'])} and {', '.join(info['counterfactuals'])}: "
             f"{info['scenes']} scenes, {info['agents']} scored agents. Intervals: 95% bootstrap over scenes "
             f"({info['bootstrap']} resamples, seed {info['seed']}); n = scenes.", ""]
    lines += [f"- {h}" for h in info["headline"]] + [""]
    lines += [f"> {n}" for n in info["notes"]] + ([""] if info["notes"] else [])
    for s in sections:
        lines += [f"## {s.title}", ""]
        if s.text:
            lines += [s.text, ""]
        for t in s.tables:
            lines += [f"**{t.title}** (tables/{t.name}.csv)", "", t.to_markdown(), ""]
        for f, cap in s.figures:
            lines += [f"![{cap}](figures/{f})", "", f"*{cap}*", ""]
    return "\n".join(lines)


def frame(table: T.Table) -> pd.DataFrame:
    """A table as a DataFrame (Stat cells expanded): handy in notebooks and tests."""
    return table.to_frame()
