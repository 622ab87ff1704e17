"""The robustness table (CausalAgents, exact) and the external predictors against the simulation, from the
predictions tables of ``attnimp report --external`` (anyone's predictor, and the shipped ones through
``attnimp predict-av2``). Reads files only.

Per predictor, over the factual scenes that have the perturbation, the focal track's (the ego's) minADE6 /
minFDE6 (the best of the 6 most probable modes) and ADE1 (the most probable mode) [m]:

- **remove non-causal**: every vehicle whose own deletion moved the ego by at most the floor is deleted; the
  error against the factual future (CausalAgents' assumption: the future is unchanged) and against the
  simulator's re-simulation of that joint deletion (``sim_effect_m``, its median printed, says how far the
  joint deletion really moved the ego: vehicles that do not matter one by one can matter together), and on the
  scenes where that joint deletion also stayed within the floor (the exact version of CausalAgents' test). A robust
  model's error does not change; "prediction moved" is how far its top mode moved.
- **remove causal**: the vehicles above the floor deleted, the error against the re-simulated (changed)
  future; beside it the factual scenario's prediction against that same re-simulated future (what the error
  would be had the model not reacted): the model reacted correctly where its error is below that.

Relative change = mean(perturbed) / mean(factual) - 1 over the same scenes, its 95% interval by the report's
bootstrap over blocks of scenes (the scenes of one run within ``[report] block_seconds``: hierarchical over
runs and time). CausalAgents (Roelofs et al., arXiv 2207.03586) printed as the reference: deleting the agents
*human* labellers judged non-causal changed minADE by 25-38 % on Waymo Open (their Table 2, over models).

The leave-one-out scenarios give each external predictor's own deletion effect (the mean distance between its
most probable trajectories with and without the vehicle, the paper's pred traj delta), set against the
simulated effect as in the report's model-vs-sim section.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis import tables as T
from analysis.external import External
from analysis.stats import Stat

CAUSAL_AGENTS = "25-38 % (minADE, human labels, Waymo; Roelofs et al. 2022)"
METRICS = ("minADE6", "minFDE6", "ADE1")


def _modes(g: pd.DataFrame, f: int) -> tuple[np.ndarray, np.ndarray]:
    g = g.sort_values(["probability", "mode"], ascending=[False, True])
    xy = np.stack([np.stack([np.asarray(x), np.asarray(y)], -1) for x, y in zip(g["x"], g["y"], strict=True)])
    return xy[:, :f], g["probability"].to_numpy(float)


def errors(xy: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """minADE6 / minFDE6 / ADE1 [m] of (K, F, 2) modes sorted by probability against the (F, 2) truth."""
    if not valid.any():
        return dict.fromkeys(METRICS, np.nan)
    d = np.linalg.norm(xy[:, valid] - truth[valid], axis=-1)  # (K, F_valid)
    ade, fde = d.mean(1), d[:, -1]
    return {"minADE6": float(ade[:6].min()), "minFDE6": float(fde[:6].min()), "ADE1": float(ade[0])}


def per_scenario(ext: External) -> pd.DataFrame:
    """One row per (predictor, exported scenario): its errors, the factual prediction's errors against this
    scenario's future (``fact_on_*``), and its top-mode distance from the factual top mode (``pred_delta``)."""
    ex, pr = ext.export, ext.predictions
    if pr.empty:
        return pd.DataFrame()
    idx = ex.index.set_index("scenario_id")
    truth: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rows = []
    for pred, gp in pr.groupby("predictor", sort=True):
        modes = {sid: _modes(g, ex.future_steps) for sid, g in gp.groupby("scenario_id", sort=True)}
        for sid, (xy, _p) in modes.items():
            r = idx.loc[sid]
            if sid not in truth:
                truth[sid] = ex.future(sid)
            t, v = truth[sid]
            fid = str(r["factual_scenario_id"])
            row = {"predictor": pred, "scenario_id": sid, "kind": r["kind"], "factual_scenario_id": fid,
                   "scene_id": r["scene_id"], "removed": list(r["removed_track_ids"]),
                   "sim_effect_m": float(r["sim_effect_m"]), "floor_m": float(r["floor_m"]), **errors(xy, t, v)}
            if fid in modes:
                fxy = modes[fid][0]
                if fid not in truth:
                    truth[fid] = ex.future(fid)
                row.update({f"fact_on_{k}": val for k, val in errors(fxy, t, v).items()})
                row.update({f"on_fact_{k}": val for k, val in errors(xy, *truth[fid]).items()})
                row["pred_delta"] = float(np.linalg.norm(xy[0] - fxy[0], axis=-1).mean())
            rows.append(row)
    return pd.DataFrame(rows)


def _rel(pert: np.ndarray, fact: np.ndarray, ids: np.ndarray, n_boot: int, rng: st.Resampler) -> Stat:
    ok = np.isfinite(pert) & np.isfinite(fact)
    p, f, ids = pert[ok], fact[ok], ids[ok]
    if not p.size or f.sum() <= 0:
        return Stat.na("no scene with both")
    v = 100.0 * (p.mean() / f.mean() - 1.0)
    if p.size < 2:
        return Stat(v, None, None, p.size, "1 scene")
    c = st.scene_weights(ids, p.size, n_boot, rng)
    if not c.shape[0]:
        return Stat(v, None, None, p.size, "no bootstrap")
    with np.errstate(invalid="ignore", divide="ignore"):
        lo, hi, why = st._interval(100.0 * ((c @ p) / (c @ f) - 1.0))
    return Stat(v, lo, hi, p.size, why)


def robustness_rows(ps: pd.DataFrame, n_boot: int, rng: st.Resampler) -> list[dict]:
    """The robustness table's rows (see the module docstring)."""
    rows: list[dict] = []
    if ps.empty:
        return rows
    for pred, g in ps.groupby("predictor", sort=True):
        fact = g[g["kind"] == "factual"].set_index("scenario_id")
        for kind, label, on in (("remove_noncausal", "remove non-causal, against the factual future (CausalAgents' "
                                                     "assumption: unchanged)", "on_fact_"),
                                ("remove_noncausal", "remove non-causal, against its re-simulated future", ""),
                                ("remove_noncausal_exact", "remove non-causal where the joint deletion also moved the ego "
                                                           "<= the floor (exact: the future is unchanged)", ""),
                                ("remove_causal", "remove causal, against its re-simulated future", "")):
            if kind == "remove_noncausal_exact":
                k = g[(g["kind"] == "remove_noncausal") & (g["sim_effect_m"] <= g["floor_m"])]
            else:
                k = g[g["kind"] == kind]
            k = k[k["factual_scenario_id"].isin(fact.index)]
            if k.empty:
                rows.append({"predictor": pred, "perturbation": label, "metric": "all", "scenes": 0,
                             "factual [m]": np.nan, "perturbed [m]": np.nan,
                             "relative change [%]": Stat.na("no such scenario predicted"),
                             "CausalAgents (reference)": CAUSAL_AGENTS if kind.startswith("remove_noncausal") else ""})
                continue
            ids = fact.loc[k["factual_scenario_id"], "scene_id"].to_numpy(dtype=object)
            moved = k["pred_delta"].to_numpy(float)
            rows.append({"predictor": pred, "perturbation": label, "metric": "prediction moved (top mode, mean L2)",
                         "scenes": int(len(k)), "perturbed [m]": float(np.nanmean(moved)),
                         "median sim effect of the deletion [m]": float(np.nanmedian(k["sim_effect_m"].to_numpy(float)))})
            for m in METRICS:
                f = fact.loc[k["factual_scenario_id"], m].to_numpy(float)
                p = k[f"{on}{m}"].to_numpy(float)
                row = {"predictor": pred, "perturbation": label, "metric": m, "scenes": int(len(k)),
                       "factual [m]": float(np.nanmean(f)), "perturbed [m]": float(np.nanmean(p)),
                       "relative change [%]": _rel(p, f, ids, n_boot, rng),
                       "CausalAgents (reference)": CAUSAL_AGENTS if kind.startswith("remove_noncausal") and m == "minADE6"
                       else ""}
                if kind == "remove_causal":
                    row["unreacting [m]"] = float(np.nanmean(k[f"fact_on_{m}"].to_numpy(float)))
                rows.append(row)
    return rows


def model_vs_sim_rows(ps: pd.DataFrame, floor: float, n_boot: int, rng: st.Resampler) -> list[dict]:
    """Each predictor's own leave-one-out effect (pred_delta) against the simulated one (sim_effect_m)."""
    rows: list[dict] = []
    if ps.empty:
        return rows
    for pred, g in ps.groupby("predictor", sort=True):
        loo = g[(g["kind"] == "loo") & g["pred_delta"].notna()] if "pred_delta" in g else g.iloc[:0]
        sim, p = loo["sim_effect_m"].to_numpy(float), loo["pred_delta"].to_numpy(float)
        sid = loo["factual_scenario_id"].to_numpy(dtype=object)
        ok = np.isfinite(sim) & np.isfinite(p)
        sim, p, sid = sim[ok], p[ok], sid[ok]
        if not sim.size:  # e.g. a study's own checkpoints (predict-av2 --kinds robustness): no row for them
            continue
        p1 = []
        for s in np.unique(sid):
            m = sid == s
            if (sim[m] > floor).any():
                p1.append(float(st.precision_at_1(p[m], np.where(sim[m] > floor, sim[m], 0.0))))
        rows += [
            {"predictor": pred, "comparison": "Pearson of log10 deltas (clipped at 0.1 mm), every leave-one-out",
             "value": st.pearson(np.log10(np.maximum(p, 1e-4)), np.log10(np.maximum(sim, 1e-4)), sid, n_boot, rng)},
            {"predictor": pred, "comparison": "pooled Spearman, every leave-one-out",
             "value": st.pearson(st.avg_rank(p), st.avg_rank(sim), sid, n_boot, rng)},
            {"predictor": pred, "comparison": "pooled AUROC for sim delta > floor",
             "value": st.auroc(p, sim > floor, sid, n_boot, rng)},
            {"predictor": pred, "comparison": "precision@1: its largest removal effect is the sim's",
             "value": st.mean_over_scenes(np.array(p1), n_boot, rng, "precision@1")},
        ]
    return rows


def tables(ext: External, floor: float, n_boot: int, rng: st.Resampler) -> list[T.Table]:
    ps = per_scenario(ext)
    rob = robustness_rows(ps, n_boot, rng)
    cols = ["predictor", "perturbation", "metric", "scenes", "factual [m]", "perturbed [m]", "relative change [%]",
            "unreacting [m]", "median sim effect of the deletion [m]", "CausalAgents (reference)"]
    mvs = model_vs_sim_rows(ps, floor, n_boot, rng)
    return [T.Table("robustness", "Robustness to deleted vehicles (CausalAgents, exact labels)", cols, rob,
                    empty="no predictions table among the --external files"),
            T.Table("model_vs_sim_external", "Predictors' own deletion effect against the simulation (export)",
                    ["predictor", "comparison", "value"], mvs,
                    empty="no predictor with leave-one-out predictions among the --external files (a study predicts "
                          "only the robustness scenarios with its own checkpoints: their deletion effects are in the "
                          "scorer tables, from attnimp score)")]


def robustness_section(ext: External, inputs, cfg):  # noqa: ANN001, ANN201 - analysis.report types (no cycle)
    """The report's section 12: the robustness table and the external predictors against the simulation."""
    from analysis.page import Section, noise_floor

    floor, _ = noise_floor(inputs.placebo, cfg)
    rng = st.Resampler(cfg.seed, cfg.block_seconds, cfg.hierarchical)
    tbls = tables(ext, floor, cfg.bootstrap, rng)
    preds = sorted(set(ext.predictions["predictor"])) if len(ext.predictions) else []
    scorers = [c[6:] for c in ext.scores.columns if c.startswith("score_")]
    return Section(
        "12. Robustness to deleted vehicles (CausalAgents, exact) and external results",
        f"External files: {', '.join(ext.files)} against the export {ext.export.path}. External scorers "
        f"({', '.join(scorers) or 'none'}) are in every scorer table above beside the shipped ones. Predictors here: "
        f"{', '.join(preds) or 'none'} (the shipped ones enter through `attnimp predict-av2`). The focal track is the "
        "ego; minADE6 / minFDE6 = the best of the 6 most probable modes, ADE1 = the most probable mode, against "
        "the factual future (CausalAgents' assumption) and each scenario's own future: for remove non-causal the "
        "simulator's re-simulation of the joint deletion (the median sim effect column says how far it really moved "
        "the ego: vehicles that do not matter one by one can matter together; the 'exact' rows keep the scenes where "
        "it also stayed within the floor), for remove causal the re-simulated, changed future ('unreacting' = the factual prediction against that "
        "future: a model that reacts correctly is below it). Relative change = mean(perturbed) / mean(factual) - 1 "
        "over the same scenes, 95% interval over blocks of scenes. CausalAgents' 25-38 % is their change on "
        "deleting human-judged non-causal agents (Waymo Open), printed as the reference. The second table: each "
        f"predictor's own leave-one-out effect (top-mode distance, the paper's pred traj delta) against the simulated "
        f"one; floor {floor:.3g} m.",
        tbls, lead="Does a predictor change its prediction when vehicles that do not matter vanish, and does it "
                   "change it correctly when vehicles that matter vanish?")
