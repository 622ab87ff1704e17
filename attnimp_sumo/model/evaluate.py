"""Evaluation of the predictor against simple baselines on the same scenes.

Metrics (valid-masked; an agent counts at horizon t when it is valid at step t; ADE averages its valid
steps up to t): minADE6, minFDE6 (best of the K modes), ADE1, FDE1 (the highest-scored mode), and miss
rate (minFDE6 > 2 m), at 3 s and 8 s, for the ego and for all agents. Baselines are single-mode, so
their min and top-1 figures coincide:

- ``cv``: constant velocity: the t0 speed along the t0 heading.
- ``ca``: constant acceleration: the speed change over the last second continues (never below 0), along
  the t0 heading.
- ``cv_lane``: constant speed along the lane graph: from the lane node nearest the agent (aligned with its
  heading), follow the first successor at every node; off the graph, straight on.

Outputs a table (:func:`format_table`) and a JSON-ready dict (:func:`evaluate_scenes`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.config import EVAL_BASELINES
from attnimp_sumo.common.geometry import angle_between
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model.batch import Batch, collate
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.train import displacement_metrics

HORIZONS_S = (3.0, 8.0)
METRICS = ("minADE", "minFDE", "ADE1", "FDE1", "miss")
BASELINES = EVAL_BASELINES


def constant_velocity(batch: Batch, dt: float = 0.1) -> torch.Tensor:
    """(A, F, 2) [m] scene frame: each agent keeps its t0 speed and heading."""
    f = batch.fut_xy.shape[1]
    speed = _last_valid(batch.hist_speed, batch.hist_valid)
    t = dt * torch.arange(1, f + 1, dtype=torch.float32)
    d = speed[:, None] * t[None]  # (A, F)
    return _along_heading(batch, d)


def constant_acceleration(batch: Batch, dt: float = 0.1, window: int = 10) -> torch.Tensor:
    """(A, F, 2) [m]: the speed change of the last ``window`` steps (1 s) goes on, stopping at 0 m/s."""
    f, h = batch.fut_xy.shape[1], batch.hist_speed.shape[1]
    w = min(window, h - 1)
    v0 = _last_valid(batch.hist_speed, batch.hist_valid)
    ok = batch.hist_valid[:, -1] & batch.hist_valid[:, -1 - w]
    acc = torch.where(ok, (batch.hist_speed[:, -1] - batch.hist_speed[:, -1 - w]) / (w * dt), torch.zeros_like(v0))
    t = dt * torch.arange(1, f + 1, dtype=torch.float32)[None]
    # distance under v(t) = max(0, v0 + a t)
    t_stop = torch.where(acc < 0, -v0 / acc.clamp(max=-1e-6), torch.full_like(v0, math.inf))[:, None]
    te = torch.minimum(t, t_stop)
    d = v0[:, None] * te + 0.5 * acc[:, None] * te**2
    return _along_heading(batch, d)


def constant_velocity_along_lane(batch: Batch, dt: float = 0.1, max_heading_diff: float = 0.8,
                                 max_offset: float = 4.0) -> torch.Tensor:
    """(A, F, 2) [m]: the t0 speed along the lane centreline chain starting at the nearest node whose
    direction is within ``max_heading_diff`` [rad] of the agent's heading and centre within ``max_offset``
    [m] (perpendicular offset kept); agents with no such node, or past the end of the chain, go straight."""
    f = batch.fut_xy.shape[1]
    cv = constant_velocity(batch, dt).numpy()
    speed = _last_valid(batch.hist_speed, batch.hist_valid).numpy()
    pos, yaw = batch.agent_pos.numpy(), batch.agent_yaw.numpy()
    ctr, vec = batch.node_ctr.numpy(), batch.node_vec.numpy()
    suc1 = batch.suc.get(1)
    nxt: dict[int, int] = {}
    if suc1 is not None:
        for u, v in suc1.T.tolist()[::-1]:  # the first listed successor wins
            nxt[u] = v
    out = cv.copy()
    no = batch.node_offset.numpy()
    for i in range(pos.shape[0]):
        s = int(batch.agent_scene[i])
        lo, hi = no[s], no[s + 1]
        if hi == lo:
            continue
        c, v = ctr[lo:hi], vec[lo:hi]
        ang = angle_between(np.arctan2(v[:, 1], v[:, 0]) - yaw[i])
        dist = np.hypot(*(c - pos[i]).T)
        cand = np.flatnonzero((ang < max_heading_diff) & (dist < max_offset + np.hypot(*v.T) / 2))
        if cand.size == 0:
            continue
        n = lo + int(cand[np.argmin(dist[cand])])
        # polyline: the agent, then the end points of the chain of segments
        pts = [pos[i]]
        seen = set()
        cur = n
        while len(pts) < 200 and cur not in seen:
            seen.add(cur)
            pts.append(ctr[cur] + vec[cur] / 2)
            if cur not in nxt:
                break
            cur = nxt[cur]
        pts_a = np.asarray(pts, np.float64)
        seg = np.diff(pts_a, axis=0)
        seg_len = np.hypot(*seg.T)
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        d = speed[i] * dt * np.arange(1, f + 1)
        inside = d <= cum[-1]
        k = np.clip(np.searchsorted(cum, d[inside], side="right") - 1, 0, len(seg) - 1)
        frac = (d[inside] - cum[k]) / np.maximum(seg_len[k], 1e-9)
        out[i, inside] = pts_a[k] + frac[:, None] * seg[k]
        if (~inside).any() and seg_len[-1] > 1e-6:
            u = seg[-1] / seg_len[-1]
            out[i, ~inside] = pts_a[-1] + (d[~inside] - cum[-1])[:, None] * u
    return torch.from_numpy(out.astype(np.float32))


def _last_valid(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(A,) the value at each agent's last valid history step (0 if none)."""
    h = valid.shape[1]
    idx = torch.where(valid.any(1), h - 1 - valid.flip(1).float().argmax(1), torch.full((valid.shape[0],), h - 1))
    return torch.where(valid.any(1), x[torch.arange(x.shape[0]), idx], torch.zeros(x.shape[0]))


def _along_heading(batch: Batch, d: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(batch.agent_yaw)[:, None], torch.sin(batch.agent_yaw)[:, None]
    return torch.stack([batch.agent_pos[:, None, 0] + c * d, batch.agent_pos[:, None, 1] + s * d], -1)


@torch.no_grad()
def evaluate_scenes(model: Predictor | None, scenes: Sequence[Scene], batch_size: int = 32, dt: float = 0.1,
                    baselines: Sequence[str] = BASELINES, progress: bool = False) -> dict[str, Any]:
    """Metrics of the model (if given) and the baselines on the same scenes.

    Returns ``{"scenes": n, "predictors": {name: {"ego"|"all": {"3s"|"8s": {metric: value, "count": n}}}}}``
    with the model under ``"model"``.
    """
    from tqdm import tqdm

    if not scenes:
        raise ValueError("evaluate: no scenes")
    names = (["model"] if model is not None else []) + list(baselines)
    f = scenes[0].future_len
    steps = {f"{h:g}s": min(f, round(h / dt)) for h in HORIZONS_S}
    acc: dict[str, dict[str, dict[str, list]]] = {n: {g: {k: [] for k in steps} for g in ("ego", "all")} for n in names}
    if model is not None:
        model.eval()
    for i in tqdm(range(0, len(scenes), batch_size), disable=not progress, desc="evaluate", unit="batch"):
        b = collate(scenes[i: i + batch_size])
        preds: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        if model is not None:
            out = model(b)
            preds["model"] = (out.traj, out.mode_logits)
        for name in baselines:
            fn = {"cv": constant_velocity, "ca": constant_acceleration, "cv_lane": constant_velocity_along_lane}[name]
            preds[name] = (fn(b, dt)[:, None], torch.zeros(b.num_agents, 1))
        e = b.ego_index
        for name, (traj, logits) in preds.items():
            for group, rows in (("ego", e), ("all", torch.arange(b.num_agents))):
                for key, h in steps.items():
                    m = displacement_metrics(traj[rows], logits[rows], b.fut_xy[rows], b.fut_valid[rows], h)
                    acc[name][group][key].append(m)
    result: dict[str, Any] = {"scenes": len(scenes), "horizon_steps": steps, "predictors": {}}
    for name in names:
        result["predictors"][name] = {}
        for group in ("ego", "all"):
            result["predictors"][name][group] = {}
            for key in steps:
                parts = acc[name][group][key]
                n = sum(p["count"] for p in parts)
                agg = {m: (sum(p[m] * p["count"] for p in parts if p["count"]) / n if n else math.nan) for m in METRICS}
                agg["count"] = n
                result["predictors"][name][group][key] = agg
    return result


def format_table(result: dict[str, Any]) -> str:
    """A fixed-width table: one row per (group, horizon, predictor), one column per metric."""
    lines = [f"{'group':<6}{'horizon':>8}  {'predictor':<10}" + "".join(f"{m:>9}" for m in METRICS) + f"{'agents':>9}"]
    preds = result["predictors"]
    for group in ("ego", "all"):
        for key in result["horizon_steps"]:
            for name, r in preds.items():
                row = r[group][key]
                vals = "".join(f"{row[m]:>9.3f}" for m in METRICS)
                lines.append(f"{group:<6}{key:>8}  {name:<10}{vals}{row['count']:>9d}")
    if "model" in preds and "cv" in preds:
        m, cv = preds["model"]["ego"]["8s"], preds["cv"]["ego"]["8s"]
        lines.append(f"ego @8s as a share of constant velocity: minFDE6 {m['minFDE'] / max(cv['minFDE'], 1e-9):.3f}, "
                     f"ADE1 {m['ADE1'] / max(cv['ADE1'], 1e-9):.3f}")
    return "\n".join(lines)
