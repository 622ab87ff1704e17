"""Counterfactual metrics of a predictor (``attnimp evaluate --counterfactuals``): how its prediction of a scene
with vehicles deleted matches what the simulated ego then drove, and how its *change* of prediction matches the
simulated change. Torch, numpy and pyarrow; the counterfactuals are read from files, never simulated here.

For every factual scene of the evaluated split that has branches in the counterfactuals tables, and every
``loo`` / ``remove_all`` branch of it:

- the deletion scene = the factual scene without the removed agents (the model-side removal: the branch's
  inputs are exactly these, since the deletion happens at t0);
- counterfactual ADE1 / minADE6 / minFDE6 [m] over the full horizon: the prediction of the deletion scene
  against the ego's simulated future after the deletion (``ego_x`` / ``ego_y`` of the branch, the harness's ego
  frame, within float32 round-off of the dataset's); the factual ones of the same scene against its own future,
  so ``cf ADE1 / factual ADE1`` compares the two on the same scenes (a branch whose ego arrived before the end
  of the horizon has no ADE; its deltas are kept);
- the ego's predicted change, three ways (docs/DESIGN.md, model-side deltas): ``top`` = mean_t |top mode after -
  top mode before| (each pass's own top mode), ``matched`` and ``weighted``
  (:func:`attnimp_sumo.model.importance.mode_deltas`); the simulated change is the table's ``sim_traj_delta``.

Summaries (:func:`summarise`), per population (``generated``: the scenario families of ``sumo_scenarios``; each
imported scenario by name) and over all: Pearson of the deltas raw and of their log10 (clipped at 0.1 mm, as the
report), per-scene Spearman and precision@1 of the model's own deletion effect over the scenes with at least
two deletions and a simulated effect above the noise floor, pooled AUROC for "sim delta above the floor". The
floor is the report's: max(99th percentile of the placebo branches' sim delta, 1 mm).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import torch

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import ReportConfig
from attnimp_sumo.common.scene import Scene, family_of
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.importance import ego_modes, mode_deltas
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.scoring.attention import drop_agents
from attnimp_sumo.scoring.ranking import avg_rank

BRANCHES = (schemas.LOO, schemas.REMOVE_ALL)
DELTAS = ("top", "matched", "weighted")
LOG_CLIP = 1e-4  # [m] as the report's log10 deltas
_COLUMNS = ("scene_id", "scenario", "branch", "removed_ids", "sim_traj_delta", "ego_x", "ego_y")


@dataclasses.dataclass(frozen=True)
class Branches:
    """The rows of counterfactuals tables needed here: per factual scene id its branches as
    (branch, removed ids, ego future (n, 2) [m], sim traj delta [m]); and the placebo branches' deltas."""

    by_scene: Mapping[str, list[tuple[str, tuple[str, ...], np.ndarray, float]]]
    placebo: np.ndarray
    sources: tuple[str, ...]


def read_branches(cf_dirs: Sequence[str | Path], scene_ids: set[str] | None = None) -> Branches:
    """The loo / remove_all branches (and the placebo deltas) of ``cf_dirs``' counterfactuals.parquet, restricted
    to ``scene_ids`` when given. A folder without a table, or a table without these columns, is one ValueError."""
    by: dict[str, list[tuple[str, tuple[str, ...], np.ndarray, float]]] = {}
    placebo: list[float] = []
    srcs = []
    for d in cf_dirs:
        f = Path(d) / "counterfactuals.parquet"
        if not f.is_file():
            raise ValueError(f"{d}: no counterfactuals.parquet (a folder written by `attnimp counterfactual`)")
        schemas.require(pq.read_schema(f).names, _COLUMNS, f)
        t = pq.read_table(f, columns=list(_COLUMNS)).to_pandas()
        placebo += t.loc[t["branch"] == schemas.PLACEBO, "sim_traj_delta"].astype(float).tolist()
        t = t[t["branch"].isin(BRANCHES)]
        if scene_ids is not None:
            t = t[t["scene_id"].isin(scene_ids)]
        for sid, br, rem, d_sim, ex, ey in zip(t["scene_id"], t["branch"], t["removed_ids"], t["sim_traj_delta"],
                                               t["ego_x"], t["ego_y"], strict=True):
            xy = np.column_stack([np.asarray(ex, np.float64), np.asarray(ey, np.float64)])
            by.setdefault(str(sid), []).append((str(br), tuple(str(x) for x in rem), xy, float(d_sim)))
        srcs.append(str(Path(d).resolve()))
    return Branches(by, np.asarray(placebo, np.float64), tuple(srcs))


def population(scenario: str) -> str:
    """``generated`` for a scenario of a ``sumo_scenarios`` family (``grid-s3``, ``rand-s131-dense``), else its
    name (an imported scenario)."""
    return "generated" if family_of(scenario) != "imported" else scenario


def _ade_fde(modes: np.ndarray, probs: np.ndarray, gt: np.ndarray) -> tuple[float, float, float]:
    """(ADE1, minADE6, minFDE6) [m] of modes (K, F, 2) with probabilities (K,) against gt (F, 2)."""
    err = np.linalg.norm(modes - gt[None], axis=-1)  # (K, F)
    ade = err.mean(-1)
    return float(ade[int(np.argmax(probs))]), float(ade.min()), float(err[:, -1].min())


@torch.no_grad()
def branch_records(model: Predictor, scenes: Sequence[Scene], branches: Branches, batch_size: int = 32,
                   progress: bool = False) -> pd.DataFrame:
    """One row per evaluated branch: scene_id, scenario, population, branch, removed_ids, sim_delta, pred_top /
    pred_matched / pred_weighted [m], cf_ade1 / cf_min_ade / cf_min_fde and factual_ade1 / factual_min_ade /
    factual_min_fde [m] (NaN when the ego arrived before the horizon's end in the branch). A branch removing a
    vehicle that is not an agent of the dataset's scene is counted in ``df.attrs["unmatched"]``, not evaluated."""
    from tqdm import tqdm

    model.eval()
    rows: list[dict[str, Any]] = []
    unmatched = 0
    todo = [s for s in scenes if s.scene_id in branches.by_scene]
    for sc in tqdm(todo, disable=not progress, desc="counterfactuals", unit="scene"):
        ids = [str(a) for a in sc.agent_ids]
        pos = {a: i for i, a in enumerate(ids)}
        jobs: list[tuple[str, tuple[str, ...], np.ndarray, float]] = []
        inputs = [sc]
        for br, rem, xy, d_sim in branches.by_scene[sc.scene_id]:
            if not rem or any(r not in pos or pos[r] == 0 for r in rem):
                unmatched += 1
                continue
            gone = {pos[r] for r in rem}
            inputs.append(drop_agents(sc, [i for i in range(len(ids)) if i not in gone]))
            jobs.append((br, rem, xy, d_sim))
        modes, probs = [], []
        for i in range(0, len(inputs), batch_size):
            b = collate(inputs[i: i + batch_size])
            m, p = ego_modes(model(b), b)
            modes.append(m)
            probs.append(p)
        mo, pr = np.concatenate(modes), np.concatenate(probs)
        f = sc.future_len
        gt_f = sc.fut_xy[0].astype(np.float64)
        fac = _ade_fde(mo[0], pr[0], gt_f) if sc.fut_valid[0].all() else (math.nan,) * 3
        if not jobs:
            continue
        matched, weighted = mode_deltas(mo[0], pr[0], mo[1:], pr[1:])
        top_f = mo[0, int(np.argmax(pr[0]))]
        for j, (br, rem, xy, d_sim) in enumerate(jobs):
            top_b = mo[j + 1, int(np.argmax(pr[j + 1]))]
            cf = _ade_fde(mo[j + 1], pr[j + 1], xy[:f]) if xy.shape[0] >= f else (math.nan,) * 3
            rows.append({"scene_id": sc.scene_id, "scenario": sc.scenario, "population": population(sc.scenario),
                         "branch": br, "removed_ids": list(rem), "sim_delta": d_sim,
                         "pred_top": float(np.linalg.norm(top_b - top_f, axis=-1).mean()),
                         "pred_matched": float(matched[j]), "pred_weighted": float(weighted[j]),
                         "cf_ade1": cf[0], "cf_min_ade": cf[1], "cf_min_fde": cf[2],
                         "factual_ade1": fac[0], "factual_min_ade": fac[1], "factual_min_fde": fac[2]})
    df = pd.DataFrame(rows)
    df.attrs["unmatched"] = unmatched
    return df


def branch_records_bytes(df: pd.DataFrame) -> bytes:
    """``counterfactual_branches.parquet`` of :func:`branch_records`' rows, built with
    :data:`schemas.COUNTERFACTUAL_BRANCHES` (an empty frame gives an empty table of those columns)."""
    import io

    import pyarrow as pa

    cols = schemas.COUNTERFACTUAL_BRANCHES.names
    df = df.reindex(columns=cols) if len(df) else pd.DataFrame({c: pd.Series(dtype=object) for c in cols})
    table = pa.Table.from_pandas(df, schema=schemas.COUNTERFACTUAL_BRANCHES, preserve_index=False)
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size < 3 or a.std() == 0 or b.std() == 0:
        return math.nan
    return float(np.corrcoef(a, b)[0, 1])


def auroc(score: np.ndarray, label: np.ndarray) -> float:
    """Mann-Whitney AUROC of ``score`` for the boolean ``label`` (ties one half); NaN without both classes."""
    label = np.asarray(label, bool)
    n1, n0 = int(label.sum()), int((~label).sum())
    if n1 == 0 or n0 == 0:
        return math.nan
    r = avg_rank(np.asarray(score, np.float64))
    return float((r[label].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def per_scene(df: pd.DataFrame, col: str, floor: float) -> tuple[float, float, int]:
    """(mean Spearman, precision@1, scenes) of ``col`` as a ranking of each scene's deletions by sim delta, over
    the scenes with >= 2 deletions and a sim delta above ``floor``. precision@1: the deletion the model changes
    most is one of the scene's largest sim deltas (ties of the maximum all count). Spearman: scenes with >= 3
    deletions whose two sides are not constant."""
    rho, hit = [], []
    for _, g in df.groupby("scene_id", sort=False):
        s, p = g["sim_delta"].to_numpy(float), g[col].to_numpy(float)
        if len(g) < 2 or not np.isfinite(s).all() or not np.isfinite(p).all() or s.max() <= floor:
            continue
        hit.append(float(s[int(np.argmax(p))] >= s.max()))
        if len(g) >= 3 and s.std() > 0 and p.std() > 0:
            rho.append(float(np.corrcoef(avg_rank(p), avg_rank(s))[0, 1]))
    return (float(np.mean(rho)) if rho else math.nan, float(np.mean(hit)) if hit else math.nan, len(hit))


def summarise(df: pd.DataFrame, floor: float) -> dict[str, Any]:
    """The metrics of the module docstring over ``df`` (rows of :func:`branch_records`)."""
    out: dict[str, Any] = {"floor_m": floor, "branches": {}}
    for br in BRANCHES:
        d = df[df["branch"] == br] if len(df) else df
        if d.empty:
            continue
        ok = d[np.isfinite(d["cf_ade1"]) & np.isfinite(d["factual_ade1"])]
        r: dict[str, Any] = {
            "count": int(len(d)), "scenes": int(d["scene_id"].nunique()), "with_ade": int(len(ok)),
            "cf_ade1": float(ok["cf_ade1"].mean()) if len(ok) else math.nan,
            "factual_ade1": float(ok["factual_ade1"].mean()) if len(ok) else math.nan,
            "cf_min_ade6": float(ok["cf_min_ade"].mean()) if len(ok) else math.nan,
            "cf_min_fde6": float(ok["cf_min_fde"].mean()) if len(ok) else math.nan,
            "factual_min_ade6": float(ok["factual_min_ade"].mean()) if len(ok) else math.nan,
            "factual_min_fde6": float(ok["factual_min_fde"].mean()) if len(ok) else math.nan,
            "sim_above_floor": float((d["sim_delta"] > floor).mean()),
        }
        r["cf_ade1_ratio"] = r["cf_ade1"] / r["factual_ade1"] if r["factual_ade1"] else math.nan
        s = d["sim_delta"].to_numpy(float)
        for k in DELTAS:
            p = d[f"pred_{k}"].to_numpy(float)
            m: dict[str, Any] = {
                "pearson_raw": _pearson(p, s),
                "pearson_log10": _pearson(np.log10(np.maximum(p, LOG_CLIP)), np.log10(np.maximum(s, LOG_CLIP))),
                "auroc": auroc(p, s > floor),
            }
            if br == schemas.LOO:
                m["spearman_per_scene"], m["precision_at_1"], m["ranked_scenes"] = per_scene(d, f"pred_{k}", floor)
            r[k] = m
        out["branches"][br] = r
    return out


def evaluate_counterfactuals(model: Predictor, scenes: Sequence[Scene], branches: Branches, batch_size: int = 32,
                             progress: bool = False) -> tuple[dict[str, Any], pd.DataFrame]:
    """(summary over all and per population, the per-branch records) of ``model`` on the branches of ``scenes``."""
    df = branch_records(model, scenes, branches, batch_size, progress)
    if df.empty:
        raise ValueError("evaluate: none of the evaluated scenes has a loo / remove_all branch in the counterfactuals "
                         "(another dataset, split or --max-scenes?)")
    floor = ReportConfig().noise_floor(branches.placebo)
    res = {"all": summarise(df, floor), "unmatched_branches": int(df.attrs.get("unmatched", 0)),
           "counterfactuals": list(branches.sources), "placebo_branches": int(branches.placebo.size)}
    for pop in sorted(df["population"].unique()):
        res[pop] = summarise(df[df["population"] == pop], floor)
    return res, df


def format_summary(res: Mapping[str, Any]) -> str:
    """Fixed-width lines: per population and branch kind the ADE ratio, then each delta's correlations."""
    lines = [f"counterfactuals (noise floor {res['all']['floor_m'] * 1000:.3g} mm):",
             f"{'population':<18}{'branch':<11}{'n':>7}{'cfADE1':>8}{'factADE1':>9}{'ratio':>7}  "
             f"{'delta':<9}{'r':>7}{'r log10':>8}{'rho/scn':>8}{'p@1':>6}{'AUROC':>7}"]
    for pop, r in res.items():
        if not isinstance(r, Mapping) or "branches" not in r:
            continue
        for br, m in r["branches"].items():
            for i, k in enumerate(DELTAS):
                head = (f"{pop:<18}{br:<11}{m['count']:>7d}{m['cf_ade1']:>8.3f}{m['factual_ade1']:>9.3f}"
                        f"{m['cf_ade1_ratio']:>7.3f}  ") if i == 0 else " " * 62
                d = m[k]
                lines.append(f"{head}{k:<9}{d['pearson_raw']:>7.3f}{d['pearson_log10']:>8.3f}"
                             f"{d.get('spearman_per_scene', math.nan):>8.3f}{d.get('precision_at_1', math.nan):>6.3f}"
                             f"{d['auroc']:>7.3f}")
    return "\n".join(lines)


__all__ = ["Branches", "auroc", "branch_records", "evaluate_counterfactuals", "format_summary",
           "per_scene", "population", "read_branches", "summarise"]
