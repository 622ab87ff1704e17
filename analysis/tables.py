"""The report's tables, computed from joined inputs (:mod:`analysis.load`).

A :class:`Table` holds rows of plain values and :class:`~analysis.stats.Stat` cells; it renders to
HTML, Markdown and CSV (a Stat becomes four CSV columns: value, lo, hi, n_scenes, plus a note)."""

from __future__ import annotations

import dataclasses
import html
import math
from collections.abc import Callable

import numpy as np
import pandas as pd

from analysis import paper
from analysis import stats as st
from analysis.stats import Stat
from attnimp_sumo.common import schemas

QUANTILES = (0, 30, 50, 80, 90, 100)
PAPER_NA = "n/a (no such number in the paper)"
#: The model-side deltas of a removal: the paper's (top mode before vs top mode after) and two that a flip
#: of the top mode cannot make jump (every mode against itself; the expected trajectory), as in the scores file.
PRED_DELTAS = (("top mode", "pred_traj_delta"), ("mode-matched", "pred_traj_delta_matched"),
               ("expected trajectory", "pred_traj_delta_weighted"))
RANDOM_DRAWS = 200  # random scorers behind every ranking table's random row


@dataclasses.dataclass
class Table:
    """One table: ``name`` (file stem), ``title``, ``columns``, ``rows`` (dicts), a ``note`` below it."""

    name: str
    title: str
    columns: list[str]
    rows: list[dict]
    note: str = ""
    empty: str = ""  # why there are no rows, when there are none

    def _cell(self, v) -> str:
        if isinstance(v, Stat):
            return v.fmt()
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "n/a"
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    def to_html(self) -> str:
        head = "".join(f"<th>{html.escape(c)}</th>" for c in self.columns)
        body = "".join(
            "<tr>" + "".join(f"<td>{html.escape(self._cell(r.get(c)))}</td>" for c in self.columns) + "</tr>"
            for r in self.rows)
        if not self.rows:
            body = f'<tr><td colspan="{len(self.columns)}">n/a ({html.escape(self.empty or "no rows")})</td></tr>'
        return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"

    def to_markdown(self) -> str:
        def esc(s: str) -> str:  # a scenario name is text, never markup: no raw HTML, no cell break
            return s.replace("<", "&lt;").replace(">", "&gt;").replace("|", "\\|")

        lines = ["| " + " | ".join(esc(c) for c in self.columns) + " |",
                 "|" + "---|" * len(self.columns)]
        for r in self.rows:
            lines.append("| " + " | ".join(esc(self._cell(r.get(c))) for c in self.columns) + " |")
        if not self.rows:
            lines.append(f"| n/a ({esc(self.empty or 'no rows')}) |" + " |" * (len(self.columns) - 1))
        return "\n".join(lines)

    def to_frame(self) -> pd.DataFrame:
        out = []
        for r in self.rows:
            d: dict = {}
            for c in self.columns:
                v = r.get(c)
                if isinstance(v, Stat):
                    d[c] = v.value if v.ok else None
                    d[f"{c} lo"], d[f"{c} hi"], d[f"{c} n_scenes"] = v.lo, v.hi, v.n
                    d[f"{c} note"] = v.reason
                else:
                    d[c] = v
            out.append(d)
        return pd.DataFrame(out)


@dataclasses.dataclass(frozen=True)
class Ctx:
    """What every section needs: bootstrap size, a seeded generator, the attention column, the floor."""

    n_boot: int
    rng: st.Resampler | np.random.Generator
    attention: str  # "attention_last" | "attention_max" | "attention_mean"
    floor: float  # [m] the placebo noise floor
    relevant: float  # normalised attention at or above which an agent is "relevant"


def kth(agents: pd.DataFrame, col: str, k: int) -> pd.DataFrame:
    """Per scene, the agent ranked k-th by ``col``: the scores file's own ``rank_<col>`` (ties by distance)
    where it is there for every row, else the k-th highest ``col`` (ties by row order). Scenes with fewer
    agents are out."""
    rank_col = f"rank_{col}"
    if rank_col in agents and len(agents) and agents[rank_col].notna().all():
        return agents[agents[rank_col].to_numpy(float) == k]
    r = agents.groupby("scene_id", sort=False)[col].rank(method="first", ascending=False)
    return agents[r == k]


def _pair(df: pd.DataFrame, x: str, y: str, ctx: Ctx, squared: bool = False) -> Stat:
    if df.empty or x not in df or y not in df:
        return Stat.na("no rows")
    return st.pearson(df[x].to_numpy(float), df[y].to_numpy(float), df["scene_id"].to_numpy(), ctx.n_boot,
                      ctx.rng, squared)


def _removal_rows(agents: pd.DataFrame, remove_all: pd.DataFrame, ctx: Ctx):
    """(label, rows, the paper's Table 1 row or None): k = 1..3, "All" read both ways."""
    for k in (1, 2, 3):
        yield (f"k = {k} (remove the {['', 'most', '2nd most', '3rd most'][k]} attended agent)",
               kth(agents, ctx.attention, k), k - 1)
    yield "All: remove every other agent (attention removed = 1 - self share)", remove_all, 3
    yield "All: every single removal pooled (each agent's attention vs its own deletion)", agents, None


def table1_model(agents: pd.DataFrame, remove_all: pd.DataFrame, ctx: Ctx) -> list[dict]:
    """The paper's Table 1 on the model side: Pearson of the attention with the pred traj delta (the paper's
    top-mode delta, and the mode-matched and expected-trajectory deltas) and the pred error delta; r² (the R² of
    the least-squares line); the paper's values as printed beside them."""
    rows = []
    x = ctx.attention
    for label, df, prow in _removal_rows(agents, remove_all, ctx):
        p = {k: paper.table1_cell(prow, k) for k in paper.TABLE1[prow]} if prow is not None else {}
        row = {"removal": label, "scenes": int(df["scene_id"].nunique()),
               "Pearson vs pred traj delta (top mode)": _pair(df, x, "pred_traj_delta", ctx),
               "r² (top mode)": _pair(df, x, "pred_traj_delta", ctx, True),
               "paper Pearson (traj)": p.get("traj_r", PAPER_NA), "paper R² (traj, as printed)": p.get("traj_r2", PAPER_NA)}
        for name, col in PRED_DELTAS[1:]:
            have = col in df and np.isfinite(df[col].to_numpy(float)).any()
            row[f"Pearson vs pred traj delta ({name})"] = (_pair(df, x, col, ctx) if have else Stat.na(
                f"no {col} in the scores files: rescore with attnimp score"))
        row.update({"Pearson vs pred error delta": _pair(df, x, "pred_error_delta", ctx),
                    "r² (error)": _pair(df, x, "pred_error_delta", ctx, True),
                    "paper Pearson (error)": p.get("err_r", PAPER_NA),
                    "paper R² (error, as printed)": p.get("err_r2", PAPER_NA)})
        rows.append(row)
    return rows


def table1_ranks(agents: pd.DataFrame, ctx: Ctx) -> list[dict]:
    """Table 1 read as ranks, per scene: the Spearman, over a scene's agents, of the attention with each delta of
    deleting them (3+ agents and a delta that is not constant), the mean over scenes; and the pooled Spearman
    over every single removal."""
    rows = []
    targets = [*PRED_DELTAS, ("simulated", "sim_traj_delta")]
    for name, col in targets:
        if col not in agents or not np.isfinite(agents[col].to_numpy(float)).any():
            rows.append({"delta": name, "scenes": 0, "per-scene Spearman (mean)": Stat.na(f"no {col} in the inputs"),
                         "pooled Spearman (every single removal)": Stat.na(f"no {col} in the inputs")})
            continue
        d = agents[np.isfinite(agents[col].to_numpy(float)) & np.isfinite(agents[ctx.attention].to_numpy(float))]
        codes, uniq = pd.factorize(d["scene_id"], sort=False)
        delta = d[col].to_numpy(float)
        if col == "sim_traj_delta":  # at or below the noise floor is no effect, as everywhere in the report
            delta = np.where(delta > ctx.floor, delta, 0.0)
        m = st.scene_rank_metrics(st.SceneGroups.of(codes), d[ctx.attention].to_numpy(float), delta)
        per = pd.Series(m["spearman"], index=pd.Index(np.asarray(uniq), name="scene_id"))
        ranks = (st.avg_rank(d[ctx.attention].to_numpy(float)), st.avg_rank(delta))
        rows.append({"delta": f"{name} ({col})", "scenes": int(np.isfinite(per.to_numpy()).sum()),
                     "per-scene Spearman (mean)": st.mean_over_scenes(per.to_numpy(float), ctx.n_boot, ctx.rng,
                                                                      "Spearman (needs 3+ agents)",
                                                                      per.index.to_numpy()),
                     "pooled Spearman (every single removal)": st.pearson(*ranks, d["scene_id"].to_numpy(), ctx.n_boot,
                                                                          ctx.rng)})
    return rows


def table1_sim(agents: pd.DataFrame, remove_all: pd.DataFrame, ctx: Ctx) -> list[dict]:
    rows = []
    x = ctx.attention
    for label, df, _ in _removal_rows(agents, remove_all, ctx):
        sim = df[np.isfinite(df["sim_traj_delta"].to_numpy(float))] if "sim_traj_delta" in df else df.iloc[:0]
        rows.append({
            "removal": label, "scenes": int(sim["scene_id"].nunique()),
            "Pearson vs sim traj delta": _pair(sim, x, "sim_traj_delta", ctx),
            "R² vs sim traj delta": _pair(sim, x, "sim_traj_delta", ctx, True),
            "Pearson vs counterfactual error delta": _pair(sim, x, "cf_error_delta", ctx),
            "R² vs counterfactual error delta": _pair(sim, x, "cf_error_delta", ctx, True),
            "mean counterfactual ADE [m]": st.mean_over_scenes(sim["cf_ade"].to_numpy(float), ctx.n_boot, ctx.rng,
                                                               "counterfactual ADE", sim["scene_id"].to_numpy()),
            "mean factual ADE [m]": st.mean_over_scenes(sim["cf_ade_before"].to_numpy(float), ctx.n_boot, ctx.rng,
                                                        "factual ADE", sim["scene_id"].to_numpy()),
        })
    return rows


def table2(agents: pd.DataFrame, ctx: Ctx) -> list[dict]:
    g = agents.groupby("scene_id", sort=False)
    top = kth(agents, ctx.attention, 1)
    quantities = [
        ("highest attention max_j γ̂(j)", g[ctx.attention].max()),
        (f"relevant agents #{{j: γ̂(j) ≥ {ctx.relevant:g}}}", g[ctx.attention].apply(lambda v: float((v >= ctx.relevant).sum()))),
        ("max attention shift max_j |γ̂₂(j) − γ̂₁(j)|", (agents["gamma_l2"] - agents["gamma_l1"]).abs().groupby(agents["scene_id"]).max()),
        ("traj angular delta [rad], model-side (top-1 removal)", top.set_index("scene_id")["pred_angular_delta"]),
        ("traj angular delta [rad], sim-side (top-1 removal)", top.set_index("scene_id")["sim_angular_delta"]
         if "sim_angular_delta" in top else pd.Series(dtype=float)),
        ("sim traj delta [m] (top-1 removal)", top.set_index("scene_id")["sim_traj_delta"]
         if "sim_traj_delta" in top else pd.Series(dtype=float)),
    ]
    rows = []
    for name, series in quantities:
        v = pd.to_numeric(series, errors="coerce").to_numpy(float)
        v = v[np.isfinite(v)]
        row: dict = {"quantity": name, "source": "ours", "scenes": int(v.size)}
        qs = np.percentile(v, QUANTILES) if v.size else [None] * len(QUANTILES)
        for q, val in zip(QUANTILES, qs, strict=True):
            row[f"q{q}"] = None if val is None else float(val)
        rows.append(row)
        theirs = paper.table2_cells(name)
        if theirs is not None:
            rows.append({"quantity": name, "source": "paper (nuPlan, logged)", "scenes": "2,000 samples", **theirs})
    return rows


def table3(agents: pd.DataFrame, ctx: Ctx) -> list[dict]:
    rows = []
    for agg in ("attention_max", "attention_mean", "attention_last"):
        top = kth(agents, agg, 1)
        sim = top[np.isfinite(top["sim_traj_delta"].to_numpy(float))]
        rows.append({
            "aggregation": agg.split("_")[1], "scenes": int(top["scene_id"].nunique()),
            "Pearson vs pred traj delta": _pair(top, agg, "pred_traj_delta", ctx),
            "R² vs pred traj delta": _pair(top, agg, "pred_traj_delta", ctx, True),
            "Pearson vs sim traj delta": _pair(sim, agg, "sim_traj_delta", ctx),
            "R² vs sim traj delta": _pair(sim, agg, "sim_traj_delta", ctx, True),
            "paper Pearson (R²) vs pred traj delta": paper.table3_cell(agg.split("_")[1]),
        })
    return rows


def per_scene_metrics(agents: pd.DataFrame, scorers: list[str], floor: float) -> dict[str, pd.DataFrame]:
    """Per scene (with every agent's sim delta known) and per scorer column: Spearman, Kendall, NDCG@3
    and precision@1 against the sim traj delta, deltas at or below ``floor`` [m] counted as 0.

    Returns {scorer: DataFrame indexed by scene_id with columns spearman, kendall, ndcg3, p_at_1}; a
    scene where the scorer is undefined for some agent is left out for that scorer.
    """
    d = agents["sim_traj_delta"].to_numpy(float)
    codes, uniq = pd.factorize(agents["scene_id"], sort=False)
    groups = st.SceneGroups.of(codes)
    d_ok = np.bincount(codes, ~np.isfinite(d), minlength=uniq.size) == 0
    gain = np.where(np.isfinite(d) & (d > floor), d, 0.0)
    out = {}
    for col in scorers:
        s = agents[col].to_numpy(float)
        ok = d_ok & (np.bincount(codes, ~np.isfinite(s), minlength=uniq.size) == 0) & (groups.sizes > 0)
        m = st.scene_rank_metrics(groups, np.where(np.isfinite(s), s, 0.0), gain)
        out[col] = pd.DataFrame({k: v[ok] for k, v in m.items()}, index=pd.Index(np.asarray(uniq)[ok], name="scene_id"))
    return out


def _mean(m: pd.DataFrame, col: str, ctx: Ctx, what: str, scenes: set | None = None) -> Stat:
    if scenes is not None:
        m = m[m.index.isin(scenes)]
    return st.mean_over_scenes(m[col].to_numpy(float) if len(m) else np.zeros(0), ctx.n_boot, ctx.rng, what,
                               m.index.to_numpy() if len(m) else None)


def joint_removals(agents: pd.DataFrame, cf: pd.DataFrame, ctx: Ctx) -> list[dict]:
    """The ``set:<name>`` branches (e.g. ``set:top2_attention_last``, the top-k of a scorer removed
    together): the summed attention of the removed agents against the sim traj delta of removing them."""
    sets = cf[cf["branch"].astype(str).str.startswith("set:")]
    if sets.empty or agents.empty:
        return []
    ex = sets[["scene_id", "branch", "removed_ids", "sim_traj_delta"]].explode("removed_ids")
    ex = ex.merge(agents[["scene_id", "agent_id", ctx.attention]], left_on=["scene_id", "removed_ids"],
                  right_on=["scene_id", "agent_id"], how="left")
    per = ex.groupby(["branch", "scene_id"], sort=True).agg(
        attention=(ctx.attention, lambda v: v.sum() if v.notna().all() else np.nan),
        delta=("sim_traj_delta", "first")).reset_index()
    rows = []
    for name, g in per.groupby("branch", sort=True):
        g = g[np.isfinite(g["attention"].to_numpy(float)) & np.isfinite(g["delta"].to_numpy(float))]
        rows.append({"removal set": name.removeprefix("set:"), "scenes": int(g["scene_id"].nunique()),
                     "Pearson, summed attention vs sim traj delta": _pair(g, "attention", "delta", ctx),
                     "R²": _pair(g, "attention", "delta", ctx, True),
                     "mean sim traj delta [m]": st.mean_over_scenes(g["delta"].to_numpy(float), ctx.n_boot, ctx.rng,
                                                                    "sim traj delta", g["scene_id"].to_numpy())})
    return rows


def sparsity(cf: pd.DataFrame, floor: float) -> list[dict]:
    """How sparse the sim ground truth is (docs/DESIGN.md, Performance): shares of the leave-one-out deletions
    that moved the ego by more than a threshold, and the exactness of control vs control2."""
    loo = cf[cf["branch"] == schemas.LOO]
    d = loo["sim_traj_delta"].to_numpy(float)
    d = d[np.isfinite(d)]
    rows = []
    for label, thr in (("> 1 mm", 1e-3), ("> 1 cm", 1e-2), ("> 0.1 m", 0.1), ("> 1 m", 1.0),
                       (f"> the noise floor ({floor:.3g} m)", floor)):
        rows.append({"quantity": f"share of leave-one-out deletions moving the ego {label}",
                     "value": float((d > thr).mean()) if d.size else None, "count": f"{int((d > thr).sum())} of {d.size}"})
    per = loo.groupby("scene_id")["sim_traj_delta"].max()
    rows.append({"quantity": "share of scenes where some deletion moved the ego above the floor",
                 "value": float((per > floor).mean()) if len(per) else None, "count": f"{int((per > floor).sum())} of {len(per)}"})
    rows.append({"quantity": "largest sim traj delta of a deletion [m]", "value": float(d.max()) if d.size else None,
                 "count": str(d.size)})
    pl = cf.loc[cf["branch"] == schemas.PLACEBO, "sim_traj_delta"].to_numpy(float)
    pl = pl[np.isfinite(pl)]
    rows.append({"quantity": "share of scenes whose placebo deletion (a vehicle too far to matter) moved the ego > 1 mm",
                 "value": float((pl > 1e-3).mean()) if pl.size else None,
                 "count": f"{int((pl > 1e-3).sum())} of {pl.size}" if pl.size else "no placebo branch"})
    c2 = cf.loc[cf["branch"] == schemas.CONTROL2, "sim_traj_delta"].to_numpy(float)
    rows.append({"quantity": "control vs control2: largest sim traj delta [m] (exact branching: 0)",
                 "value": float(np.nanmax(c2)) if c2.size and np.isfinite(c2).any() else None,
                 "count": f"{c2.size} scenes" if c2.size else "no control2 branch"})
    return rows


def scorer_columns(agents: pd.DataFrame) -> list[str]:
    return [c for c in agents.columns if c.startswith("score_") and agents[c].notna().any()]


RANKING_METRICS = (("Spearman", "spearman", "Spearman (needs 3+ agents and a delta above the floor)"),
                   ("Kendall", "kendall", "Kendall (needs 3+ agents and a delta above the floor)"),
                   ("NDCG@3", "ndcg3", "NDCG (needs a delta above the floor)"),
                   ("precision@1", "p_at_1", "precision@1 (needs a delta above the floor)"),
                   ("per-scene AUROC", "auroc", "per-scene AUROC (needs agents on both sides of the floor)"))


def scorers_vs_sim(agents: pd.DataFrame, ctx: Ctx, metrics: dict[str, pd.DataFrame],
                   seed: int = 0) -> list[dict]:
    """Every scorer's per-scene ranking metrics and pooled AUROC against the sim truth, and the random
    scorer's row (:func:`random_row`) last."""
    rows = []
    sim = agents[np.isfinite(agents["sim_traj_delta"].to_numpy(float))]
    for col in scorer_columns(agents):
        m = metrics[col]
        fin = sim[np.isfinite(sim[col].to_numpy(float))]
        row: dict = {"scorer": col.removeprefix("score_")}
        for label, key, what in RANKING_METRICS:
            row[label] = _mean(m, key, ctx, what)
        row["pooled AUROC (delta > floor)"] = st.auroc(fin[col].to_numpy(float),
                                                      fin["sim_traj_delta"].to_numpy(float) > ctx.floor,
                                                      fin["scene_id"].to_numpy(), ctx.n_boot, ctx.rng)
        rows.append(row)
    if len(sim):
        rows.append({"scorer": RANDOM, **random_row(sim, ctx.floor, seed)})
    return rows


def random_row(sim: pd.DataFrame, floor: float, seed: int, scenes: set | None = None,
               n_draws: int = RANDOM_DRAWS) -> dict[str, Stat]:
    """The random scorer on every ranking metric: ``n_draws`` scorers with uniform random scores (seeded),
    each scored exactly as a real scorer; the value is their mean (the expectation, up to Monte Carlo
    error) and the interval the 2.5-97.5 percentiles of their results (where a scorer that knows nothing
    lands 95% of the time), over the scenes of ``sim`` (agent rows with a sim delta), or of ``scenes``."""
    if scenes is not None:
        sim = sim[sim["scene_id"].isin(scenes)]
    if "agent_id" in sim:  # one row per (scene, agent), whatever the A2A kinds
        sim = sim.drop_duplicates(["scene_id", "agent_id"])
    if sim.empty:
        return {label: Stat.na(NO_SCENES) for label, _, _ in RANKING_METRICS} | {
            "pooled AUROC (delta > floor)": Stat.na(NO_SCENES)}
    d = sim["sim_traj_delta"].to_numpy(float)
    gain = np.where(d > floor, d, 0.0)
    codes, _ = pd.factorize(sim["scene_id"], sort=False)
    groups = st.SceneGroups.of(codes)
    rng = np.random.default_rng([seed, 20220420])
    draws: dict[str, list[float]] = {key: [] for _, key, _ in RANKING_METRICS}
    pooled, counts = [], {}
    for _ in range(n_draws):
        u = rng.random(d.size)
        m = st.scene_rank_metrics(groups, u, gain)
        for _, key, _ in RANKING_METRICS:
            v = m[key][np.isfinite(m[key])]
            counts[key] = v.size
            draws[key].append(float(v.mean()) if v.size else math.nan)
        pooled.append(st.pooled_auroc(u, gain > 0))
    out = {}
    for label, key, what in RANKING_METRICS:
        out[label] = _draw_stat(np.asarray(draws[key]), counts.get(key, 0), what)
    out["pooled AUROC (delta > floor)"] = _draw_stat(np.asarray(pooled), int(groups.sizes.size),
                                                     "pooled AUROC (needs agents on both sides of the floor)")
    return out


def _draw_stat(v: np.ndarray, n: int, what: str) -> Stat:
    v = v[np.isfinite(v)]
    if n == 0 or v.size == 0:
        return Stat.na(f"no scene where the {what} is defined")
    lo, hi = np.percentile(v, [2.5, 97.5])
    return Stat(float(v.mean()), float(lo), float(hi), n)


def model_vs_sim(agents: pd.DataFrame, remove_all: pd.DataFrame, ctx: Ctx, metrics: dict[str, pd.DataFrame]) -> list[dict]:
    """How the model's own reaction to each deletion tracks the simulated one, for each model-side delta
    (:data:`PRED_DELTAS`): log10 and rank correlations first (the deltas are heavy-tailed: a pooled raw
    Pearson over thousands of deletions is driven by a few metre-sized ones and is kept last, for
    reference), then the per-scene ranking of the model-side delta used as a scorer."""
    sim = agents[np.isfinite(agents["sim_traj_delta"].to_numpy(float))]
    ra = remove_all[np.isfinite(remove_all["sim_traj_delta"].to_numpy(float))] if "sim_traj_delta" in remove_all else remove_all
    sid = sim["scene_id"].to_numpy()
    sim_d = sim["sim_traj_delta"].to_numpy(float)
    logs = np.log10(np.maximum(sim_d, 1e-4))
    rows: list[dict] = []
    for name, col in PRED_DELTAS:
        p = sim[col].to_numpy(float) if col in sim else np.full(len(sim), np.nan)
        if not np.isfinite(p).any():
            rows.append({"model-side delta": name, "comparison": "every comparison",
                         "value": Stat.na(f"the scores files have no {col} (written by attnimp score since the "
                                          "mode-matched deltas)")})
            continue
        ok = np.isfinite(p)
        logp = np.log10(np.maximum(p, 1e-4))
        rp, rs = st.avg_rank(p[ok]), st.avg_rank(sim_d[ok])
        m = metrics.get(col)
        rows += [
            {"model-side delta": name, "comparison": "Pearson of log10 deltas (clipped at 0.1 mm), every leave-one-out",
             "value": st.pearson(logp, logs, sid, ctx.n_boot, ctx.rng)},
            {"model-side delta": name, "comparison": "pooled Spearman, every leave-one-out",
             "value": st.pearson(rp, rs, sid[ok], ctx.n_boot, ctx.rng)},
            {"model-side delta": name, "comparison": "Spearman per scene (the model-side delta ranks the agents)",
             "value": _mean(m, "spearman", ctx, "Spearman") if m is not None else Stat.na("not computed")},
            {"model-side delta": name, "comparison": "precision@1: the model's largest removal effect is the sim's",
             "value": _mean(m, "p_at_1", ctx, "precision@1") if m is not None else Stat.na("not computed")},
            {"model-side delta": name, "comparison": "pooled AUROC for sim delta > floor",
             "value": st.auroc(p, sim_d > ctx.floor, sid, ctx.n_boot, ctx.rng)},
            {"model-side delta": name, "comparison": "per-scene AUROC for sim delta > floor",
             "value": _mean(m, "auroc", ctx, "per-scene AUROC") if m is not None else Stat.na("not computed")},
            {"model-side delta": name, "comparison": "Pearson of log10 deltas, remove-all",
             "value": st.pearson(np.log10(np.maximum(ra[col].to_numpy(float), 1e-4)) if col in ra else np.zeros(0),
                                 np.log10(np.maximum(ra["sim_traj_delta"].to_numpy(float), 1e-4)) if col in ra else np.zeros(0),
                                 ra["scene_id"].to_numpy() if col in ra else np.zeros(0), ctx.n_boot, ctx.rng)},
        ]
    rows += [
        {"model-side delta": "top mode", "comparison": "raw Pearson, every leave-one-out (heavy-tailed: for reference)",
         "value": _pair(sim, "pred_traj_delta", "sim_traj_delta", ctx)},
        {"model-side delta": "top mode", "comparison": "raw Pearson, remove-all (for reference)",
         "value": _pair(ra, "pred_traj_delta", "sim_traj_delta", ctx)},
        {"model-side delta": "top mode", "comparison": "Pearson, pred angular delta vs sim angular delta",
         "value": _pair(sim, "pred_angular_delta", "sim_angular_delta", ctx)},
    ]
    return rows


def breakdown(agents: pd.DataFrame, ctx: Ctx, metrics: dict[str, pd.DataFrame]) -> list[dict]:
    """Per scenario family and per imported scenario: the headline numbers."""
    groups: list[tuple[str, Callable[[pd.DataFrame], pd.Series]]] = [("all", lambda d: pd.Series(True, index=d.index))]
    for fam in sorted(set(agents["family"]) - {"imported"}):
        groups.append((f"family {fam}", lambda d, fam=fam: d["family"] == fam))
    for sc in sorted(set(agents.loc[agents["family"] == "imported", "scenario"])):
        groups.append((f"imported {sc}", lambda d, sc=sc: d["scenario"] == sc))
    att = f"score_{ctx.attention}" if f"score_{ctx.attention}" in agents else ctx.attention
    sim = agents[np.isfinite(agents["sim_traj_delta"].to_numpy(float))]
    sim = sim.drop_duplicates(["scene_id", "agent_id"]) if "agent_id" in sim else sim
    codes, uniq = pd.factorize(sim["scene_id"], sort=False)
    d_sim = sim["sim_traj_delta"].to_numpy(float)
    p1_random = pd.Series(st.random_scorer(codes, np.where(d_sim > ctx.floor, d_sim, 0.0), 0,
                                           np.random.default_rng(0))["p_at_1_expected"], index=np.asarray(uniq))
    rows = []
    for name, sel in groups:
        d = agents[sel(agents)]
        scenes = set(d["scene_id"])
        top = kth(d, ctx.attention, 1)
        top = top[np.isfinite(top["sim_traj_delta"].to_numpy(float))]
        row = {"group": name, "scenes": len(scenes),
               "Pearson top-1 attention vs sim delta": _pair(top, ctx.attention, "sim_traj_delta", ctx)}
        for label, col in (("attention", att), ("lane_relation", "score_lane_relation"), ("distance", "score_distance")):
            if col in metrics:
                row[f"precision@1 {label}"] = _mean(metrics[col], "p_at_1", ctx, "precision@1", scenes)
                if label == "attention":
                    row["Spearman attention"] = _mean(metrics[col], "spearman", ctx, "Spearman", scenes)
            else:
                row[f"precision@1 {label}"] = Stat.na(f"no {col} column")
        pr = p1_random[p1_random.index.isin(scenes)]
        row["precision@1 random (expected)"] = st.mean_over_scenes(pr.to_numpy(float), 0, ctx.rng,
                                                                   "precision@1 (needs a delta above the floor)")
        rows.append(row)
    return rows
RANDOM = "random"


NO_SCENES = "no scenes of this population in the inputs"
