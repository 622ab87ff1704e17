"""What the supervised scorer reads: the predictor's view of each (scene, agent) and the scene's geometry,
lanes and signals as feature rows (:func:`feature_names`, :func:`scene_features`, :func:`compute_features`);
the predictor's digest and the dataset features a scorer needs. The future is never read."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.scene import SCENE_FEATURES, Scene
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.supervised.config import (
    _LOG_EPS_DELTA,
    _LOG_EPS_GAMMA,
    DT,
    HORIZON,
    NUM_LEVELS,
    NUM_TL_CODES,
    SCORER_FEATURES,
)
from attnimp_sumo.scoring.attention import rollout
from attnimp_sumo.scoring.baselines import (
    closest_approach,
    lane_relation_levels,
    time_to_collision,
)

# ------------------------------------------------------------------------------------------ the predictor


def predictor_digest(model: Predictor) -> str:
    """sha256 (hex) of a predictor's model config and weights: the same for every copy of one checkpoint,
    whatever its file's bytes."""
    from attnimp_sumo.common.config import to_dict

    h = hashlib.sha256(json.dumps(to_dict(model.cfg), sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def needed_features(model_inputs: Sequence[str]) -> tuple[str, ...]:
    """The scene features a scorer on a predictor with ``model_inputs`` needs, in SCENE_FEATURES order."""
    want = set(model_inputs) | set(SCORER_FEATURES)
    return tuple(f for f in SCENE_FEATURES if f in want)


def check_dataset_features(need: Sequence[str], dataset: str | Path, who: str) -> None:
    """Refuse, in one line naming the first missing one, a dataset built without a feature in ``need``."""
    from attnimp_sumo.scenes.shards import dataset_features

    have = dataset_features(dataset)
    missing = [f for f in need if f not in have]
    if missing:
        raise ValueError(f"{dataset}: {who} reads the scene feature {missing[0]!r} (it needs {list(need)}) but the "
                         f"dataset was built with {list(have) or 'none of them'}; rebuild it with `attnimp dataset "
                         f"build` (this version writes {list(SCENE_FEATURES)})")


# -------------------------------------------------------------------------------------------- features


def feature_names(hidden: int, layers: int, embeddings: bool = False) -> list[str]:
    """The columns of :func:`scene_features`, in order (``hidden`` matters only with ``embeddings``)."""
    names = []
    if embeddings:
        names += [f"emb_j{k}" for k in range(hidden)] + [f"emb_ego{k}" for k in range(hidden)]
        names += [f"g_last{k}" for k in range(hidden)]
    for ell in range(1, layers + 1):
        names += [f"gamma_hat_l{ell}", f"log_gamma_l{ell}", f"self_share_l{ell}"]
    names += ["log_model_loo", "log_model_loo_matched", "log_model_remove_all", "rollout"]
    names += ["x", "y", "distance", "log1p_distance", "cos_rel_yaw", "sin_rel_yaw", "speed", "ego_speed",
              "rel_vx", "rel_vy", "closing_speed", "log1p_closest_approach", "t_closest_approach", "ttc",
              "collides", "accel", "ego_accel", "hist_valid_share", "length", "width"]
    names += [f"level{k}" for k in range(NUM_LEVELS)]
    names += [f"ego_tl{k}" for k in range(NUM_TL_CODES)] + ["ego_tl_since", "ego_lane_left"]
    names += [f"tl{k}" for k in range(NUM_TL_CODES)]
    return names


def _accel(scene: Scene) -> np.ndarray:
    """(A,) [m/s^2] speed change over the last second of history (0 where either end is invalid)."""
    v, ok = scene.hist_speed.astype(np.float64), scene.hist_valid
    k = min(10, v.shape[1] - 1)
    if k < 1:
        return np.zeros(v.shape[0])
    return np.where(ok[:, -1] & ok[:, -1 - k], (v[:, -1] - v[:, -1 - k]) / (k * DT), 0.0)


def _lane_signals(scene: Scene) -> dict[str, tuple[int, float]]:
    """lane id -> (its traffic-light code at t0, time since it changed [s]) over the lane's nodes."""
    out: dict[str, tuple[int, float]] = {}
    codes = scene.node_tl_state[:, -1].astype(np.int64)
    for k, ln in enumerate(scene.node_lane):
        c, s = out.get(str(ln), (0, 0.0))
        out[str(ln)] = (max(c, int(codes[k])), max(s, float(scene.node_tl_since[k])))
    return out


def _onehot(idx: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((idx.size, n))
    out[np.arange(idx.size), np.clip(idx, 0, n - 1)] = 1.0
    return out


def _geometry(scene: Scene, lookahead: float) -> np.ndarray:
    """(A-1, 20 + 6 + 8 + 6) the model-free columns of :func:`feature_names` (x ... tl5)."""
    n = scene.num_agents - 1
    p = scene.hist_xy[:, -1].astype(np.float64)
    yaw = scene.hist_yaw[:, -1].astype(np.float64)
    spd = scene.hist_speed[:, -1].astype(np.float64)
    vel = spd[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    rel, dv = p[1:] - p[0], vel[1:] - vel[0]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    closing = -(rel * dv).sum(1) / np.maximum(dist, 1e-3)
    vv = (dv * dv).sum(1)
    t_ca = np.clip(np.divide(-(rel * dv).sum(1), vv, out=np.zeros_like(vv), where=vv > 1e-12), 0.0, HORIZON)
    ca = closest_approach(scene, HORIZON)
    ttc = time_to_collision(scene, HORIZON, DT)
    hit = np.isfinite(ttc)
    acc = _accel(scene)
    dyaw = yaw[1:] - yaw[0]
    size = scene.agent_size.astype(np.float64)
    geo = np.stack([
        rel[:, 0] / 50.0, rel[:, 1] / 50.0, dist / 50.0, np.log1p(dist), np.cos(dyaw), np.sin(dyaw),
        spd[1:] / 10.0, np.full(n, spd[0] / 10.0), dv[:, 0] / 10.0, dv[:, 1] / 10.0, closing / 10.0,
        np.log1p(ca), t_ca / HORIZON, np.where(hit, ttc, HORIZON + DT) / HORIZON, hit.astype(float),
        acc[1:] / 3.0, np.full(n, acc[0] / 3.0), scene.hist_valid[1:].mean(1), size[1:, 0] / 5.0, size[1:, 1] / 2.0,
    ], 1)
    levels = _onehot(lane_relation_levels(scene, lookahead), NUM_LEVELS)
    sig = _lane_signals(scene)
    ego_lane = str(scene.agent_lane[0])
    code, since = sig.get(ego_lane, (0, 0.0))
    on = np.array([str(x) == ego_lane for x in scene.node_lane], dtype=bool)
    left = 0.0
    if on.any():  # what is left of the ego's lane ahead of it (to its stop line at a junction) [m]
        ends = scene.node_ctr[on].astype(np.float64) + scene.node_vec[on].astype(np.float64) / 2
        left = float(np.clip(ends[:, 0].max(), 0.0, 200.0))
    ego_tl = np.concatenate([_onehot(np.array([code]), NUM_TL_CODES)[0], [since / 60.0, left / 100.0]])
    j_tl = _onehot(np.array([sig.get(str(x), (0, 0.0))[0] for x in scene.agent_lane[1:]], dtype=np.int64),
                   NUM_TL_CODES)
    return np.concatenate([geo, levels, np.broadcast_to(ego_tl, (n, ego_tl.size)), j_tl], 1)


def _log10(x: Any, eps: float) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    return np.log10(np.maximum(np.where(np.isfinite(a), a, 0.0), eps))


def _embeddings(predictor: Predictor, scenes: Sequence[Scene]) -> list[np.ndarray]:
    """(A-1, 3 hidden) per scene: the predictor's agent feature of j, of the ego, and the last A2A layer's
    g(ego, j) (zeros without an edge), from one factual pass of the scenes."""
    was_training = predictor.training
    predictor.eval()
    try:
        with torch.no_grad():
            batch = collate(list(scenes))
            out = predictor(batch, return_attention=True)
    finally:
        predictor.train(was_training)
    feats = out.features.detach().float().numpy().astype(np.float64)
    last = out.attention[-1] if out.attention else None
    off = batch.agent_offset.numpy()
    hidden = feats.shape[1]
    result = []
    for s in range(len(scenes)):
        lo, hi = int(off[s]), int(off[s + 1])
        n = hi - lo - 1
        g = np.zeros((n, hidden))
        if last is not None and n:
            dst, src = last.dst.numpy(), last.src.numpy()
            into = (dst == lo) & (src > lo) & (src < hi)
            g[src[into] - lo - 1] = last.vectors[torch.from_numpy(into)].detach().float().numpy()
        result.append(np.concatenate([feats[lo + 1:hi], np.broadcast_to(feats[lo], (n, hidden)), g], 1))
    return result


def scene_features(predictor: Predictor, scenes: Sequence[Scene], views: Sequence[Any], lane_lookahead: float = 60.0,
                   embeddings: bool = False) -> list[np.ndarray]:
    """(A-1, D) float32 features of each scene's non-ego agents (D = len(:func:`feature_names`)).

    ``views``: the scenes' ``importance.ModelView`` (``run_removals``) from the same ``predictor``; with
    ``embeddings`` one more factual pass gives the agent features and the attention vectors. NaN (an
    undefined attention share) becomes 0.
    """
    if not scenes:
        return []
    emb = _embeddings(predictor, scenes) if embeddings else None
    dim = len(feature_names(predictor.cfg.hidden, predictor.cfg.a2a_layers, embeddings))
    result = []
    for s, (sc, view) in enumerate(zip(scenes, views, strict=True)):
        n = sc.num_agents - 1
        if n == 0:
            result.append(np.zeros((0, dim), np.float32))
            continue
        cols = [] if emb is None else [emb[s]]
        for ell in range(view.gamma.shape[0]):
            cols.append(np.stack([view.gamma_hat[ell], _log10(view.gamma[ell, 1:], _LOG_EPS_GAMMA),
                                  np.full(n, view.self_share[ell])], 1))
        matched = view.traj_delta_matched if view.traj_delta_matched is not None else view.traj_delta
        cols.append(np.stack([_log10(view.traj_delta[:-1], _LOG_EPS_DELTA), _log10(matched[:-1], _LOG_EPS_DELTA),
                              np.full(n, _log10(view.traj_delta[-1], _LOG_EPS_DELTA)),
                              rollout(view.mats)[0, 1:]], 1))
        cols.append(_geometry(sc, lane_lookahead))
        x = np.concatenate(cols, 1)
        result.append(np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32))
    return result


def compute_features(predictor: Predictor, scenes: Sequence[Scene], lane_lookahead: float = 60.0,
                     embeddings: bool = False) -> list[np.ndarray]:
    """:func:`scene_features` of scenes without views: runs the predictor's removals first (as ``attnimp
    score`` does, without the saliency that the scorer does not read)."""
    from attnimp_sumo.model.importance import run_removals

    views = run_removals(predictor, scenes)
    return scene_features(predictor, scenes, views, lane_lookahead, embeddings)
