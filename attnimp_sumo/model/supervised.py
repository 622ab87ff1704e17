"""The supervised importance scorer ``supervised``: a small MLP trained on the simulated leave-one-out
effects of a dataset's *train split*, from what the predictor sees (torch, never libsumo).

Per (scene, non-ego agent j) the features (:func:`feature_names`, :func:`scene_features`) are:

* the frozen predictor's view (``importance.ModelView`` of ``run_removals``, as ``attnimp score`` computes
  it): per A2A layer gamma_hat(j), log10 gamma(j) and the ego's self share; the model's own leave-one-out
  reaction (log10 of its top-mode and mode-matched pred traj delta, and of its remove-all delta) and the
  attention rollout score. With ``embeddings`` also its agent feature (``ModelOutput.features``, the input
  of its head) of j and of the ego and the last A2A layer's attention vector g(ego, j) (3 x 64 columns, one
  more factual pass); off by default, because in 4-fold cross-validation by scenario on the default suite's
  train split they did not improve precision@1 or Spearman (0.83 / 0.65 with, 0.84 / 0.67 without, over
  five seeds and selection settings) and they are what shifts most between the sparse generated scenes and
  a real city's crowded ones;
* geometry at t0 in the ego frame: x, y, distance, relative heading, both speeds, the relative velocity,
  the closing speed, the constant-velocity closest approach and its time, the oriented-box TTC (and
  whether there is one within 8 s), both accelerations over the last second, j's size and the share of
  its history that is valid (:mod:`attnimp_sumo.scoring.baselines`);
* the lane-relation rule's level of j, one-hot (0..5; ``baselines.lane_relation_levels``);
* the traffic-light code of the ego's lane at t0 (one-hot), the time since it changed and the distance to
  the end of the ego's lane, and the code of j's lane (one-hot); this is what needs the ``tl_state``
  scene feature beyond the predictor's own inputs (:data:`SCORER_FEATURES`).

Every feature is computed from the scene's history and lane graph, as the predictor's input; the future
is never read. The features are standardised with the mean and standard deviation of the training rows,
and an MLP (two hidden layers of 64, ReLU, dropout; about 8 k parameters, 20 k with ``embeddings``) maps
them to one score, read as the predicted log10 of the simulated traj delta [m].

Labels: y = log10(max(sim_traj_delta, floor)) of agent j's ``loo`` branch (counterfactuals.parquet,
joined on scene_id and removed_ids == [j]). ``floor = "auto"`` is the report's noise floor of the training
counterfactuals: max(99th percentile of their placebo deltas, 1 mm). Loss per batch of scenes:
ListNet (the cross-entropy of softmax(score) over the scene's agents against the target softmax(y / tau)),
averaged over the scenes with an effect above the floor and at least two labelled agents (a scene with no
effect has a uniform target: no ranking signal), plus ``reg_weight`` x the mean squared error of score
against y over every labelled agent (it fixes the level that ListNet leaves free, so scores are comparable
across scenes, and lets the no-effect scenes teach "small").

Training (:func:`train_scorer`): only scenes of the dataset's train split; its scenarios are split into fit
and validation scenarios (per family, ``val_share``, seeded); AdamW over batches of scenes in an order fixed
by (seed, epoch); after every epoch the validation precision@1 and per-scene Spearman against the gains
(delta above the floor, else 0), as the report defines them; the best epoch by their sum (averaged over the
last ``select_window`` epochs) is kept, and training stops after ``patience`` epochs without improvement. The features of each dataset shard are cached
in OUT/cache/ and the training state in OUT/state.pt after every epoch, so a killed run rerun with the same
command skips the finished shards and continues from its last epoch, reaching the same weights.

The checkpoint (:func:`save_scorer`, :func:`load_scorer`) records the predictor it was trained with (a
sha256 of its config and weights, :func:`predictor_digest`) and the dataset features it needs; scoring with
another predictor, or a dataset without one of those features, is refused in one line.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from attnimp_sumo.common.config import checked as _checked
from attnimp_sumo.common.scene import SCENE_FEATURES, Scene
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.scoring.attention import rollout
from attnimp_sumo.scoring.baselines import (
    closest_approach,
    lane_relation_levels,
    score_lane_relation,
    time_to_collision,
)

FORMAT = "attnimp-supervised-scorer"
FORMAT_VERSION = 1
#: Bumped whenever :func:`scene_features` changes what a column means (a cache of another version is rebuilt).
FEATURE_VERSION = 1
#: Scene features the scorer reads itself, beyond the predictor's ``[model] inputs``.
SCORER_FEATURES = ("tl_state",)
NUM_LEVELS = 6
NUM_TL_CODES = 6
HORIZON, DT = 8.0, 0.1
_LOG_EPS_GAMMA, _LOG_EPS_DELTA = 1e-6, 1e-4


@dataclasses.dataclass(frozen=True)
class SupervisedConfig:
    """Settings of ``attnimp train-scorer`` (written to OUT/config.toml, ``[supervised]``).

    floor: "auto" (max(99th percentile of the training placebos' sim traj delta, min_floor)) or a delta [m]
    below which a deletion counts as no effect. tau: temperature of the ListNet target softmax(y / tau)
    [log10 m]. reg_weight: weight of the squared error of the score against y. hidden: MLP widths;
    dropout after each. epochs: at most; patience: epochs without a better validation score before stopping.
    select_window: an epoch's validation score is the mean of (precision@1 + Spearman) over it and the epochs
    before it, this many in all (with a few hundred validation scenes one epoch's value is noisy).
    lr, weight_decay: AdamW. batch_scenes: scenes per step. val_share: share of the train split's scenarios
    (per family) used for validation. seed: split, initial weights, batch order, dropout. lane_lookahead [m]:
    of the lane-relation rule's level feature. embeddings: add the predictor's agent features of j and of the
    ego and the last A2A layer's attention vector g(ego, j) (3 x hidden columns; off by default: in 4-fold
    cross-validation by scenario on the default suite's train split they did not help, see metrics.json).
    """

    floor: float | str = "auto"
    min_floor: float = 1e-3
    tau: float = 0.5
    reg_weight: float = 0.1
    hidden: tuple[int, ...] = (64, 64)
    dropout: float = 0.1
    epochs: int = 300
    patience: int = 40
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_scenes: int = 32
    val_share: float = 0.2
    select_window: int = 5
    seed: int = 0
    lane_lookahead: float = 60.0
    embeddings: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.floor, str):
            if self.floor != "auto":
                raise ValueError(f"supervised.floor: expected \"auto\" or a delta in metres, got {self.floor!r}")
        elif not (isinstance(self.floor, int | float) and 0 < float(self.floor) < 10):
            raise ValueError(f"supervised.floor: expected \"auto\" or a delta in (0, 10) m, got {self.floor!r}")
        if not 0 < self.min_floor < 10:
            raise ValueError(f"supervised.min_floor: expected a delta in (0, 10) m, got {self.min_floor}")
        if self.tau <= 0 or self.reg_weight < 0:
            raise ValueError("supervised.tau must be > 0 and supervised.reg_weight >= 0")
        if not self.hidden or any(int(h) < 1 for h in self.hidden) or not 0 <= self.dropout < 1:
            raise ValueError("supervised.hidden: expected widths >= 1; supervised.dropout in [0, 1)")
        if self.epochs < 1 or self.patience < 1 or self.batch_scenes < 1 or self.select_window < 1:
            raise ValueError("supervised.epochs, .patience, .batch_scenes and .select_window: expected >= 1")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError("supervised.lr must be > 0 and supervised.weight_decay >= 0")
        if not 0 < self.val_share < 1:
            raise ValueError(f"supervised.val_share: expected in (0, 1), got {self.val_share}")


_checked("supervised")(SupervisedConfig)  # type and finiteness of every value first (common.config.checked)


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


# ------------------------------------------------------------------------------------------------ model


class ScorerNet(nn.Module):
    """Standardisation (buffers ``mean``, ``std``) then an MLP: (R, D) features -> (R,) scores."""

    def __init__(self, dim: int, hidden: Sequence[int] = (64, 64), dropout: float = 0.1) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        layers: list[nn.Module] = []
        n_in = dim
        for h in hidden:
            layers += [nn.Linear(n_in, int(h)), nn.ReLU(), nn.Dropout(dropout)]
            n_in = int(h)
        layers.append(nn.Linear(n_in, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp((x - self.mean) / self.std).squeeze(-1)


def num_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


@dataclasses.dataclass
class SupervisedScorer:
    """A trained scorer: its net (eval mode), settings and what it was trained with (the checkpoint dict)."""

    net: ScorerNet
    cfg: SupervisedConfig
    meta: dict[str, Any]
    path: str = ""

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.meta["features"])

    def check_predictor(self, model: Predictor, checkpoint: str | Path) -> None:
        """Refuse, in one line naming both, a predictor other than the one the scorer was trained with."""
        want = self.meta["predictor"]
        got = predictor_digest(model)
        if got != want["digest"]:
            raise ValueError(f"{self.path or 'supervised scorer'}: trained with the predictor {want['path']} (weights "
                             f"sha256 {want['digest'][:12]}...), not with --checkpoint {checkpoint} (weights sha256 "
                             f"{got[:12]}...); score with that predictor or retrain with `attnimp train-scorer "
                             f"--predictor {checkpoint}`")

    def check_dataset(self, dataset: str | Path) -> None:
        check_dataset_features(self.features, dataset, f"the supervised scorer {self.path}".rstrip())

    def score_features(self, xs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Scores (A-1,) float64 of each scene's feature rows (:func:`scene_features`)."""
        if not xs:
            return []
        x = torch.from_numpy(np.concatenate(xs).astype(np.float32))
        self.net.eval()
        with torch.no_grad():
            s = self.net(x).double().numpy() if x.shape[0] else np.zeros(0)
        cut = np.cumsum([len(a) for a in xs])[:-1]
        return list(np.split(s, cut))

    def score(self, predictor: Predictor, scenes: Sequence[Scene], views: Sequence[Any]) -> list[np.ndarray]:
        """``score_supervised`` of each scene: (A-1,) float64, higher = more important (a predicted log10
        sim traj delta [m])."""
        xs = scene_features(predictor, scenes, views, self.cfg.lane_lookahead, self.cfg.embeddings)
        return self.score_features(xs)


def save_scorer(path: str | Path, net: ScorerNet, cfg: SupervisedConfig, meta: dict[str, Any]) -> None:
    """Write a scorer checkpoint atomically (temporary name, then rename)."""
    from attnimp_sumo.common.config import to_dict

    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "feature_version": FEATURE_VERSION,
               "config": to_dict(cfg), "dim": int(net.mean.numel()), "state_dict": net.state_dict(), **meta}
    _atomic_torch_save(payload, Path(path))


def _atomic_torch_save(obj: Any, p: Path) -> None:
    from attnimp_sumo.model.checkpoints import save_plain

    save_plain(obj, p)


def load_scorer(path: str | Path) -> SupervisedScorer:
    """A scorer checkpoint, read strictly: another format, version or feature version, weights that do not
    fit, or NaN weights are refused in one line."""
    from attnimp_sumo.common.config import from_dict
    from attnimp_sumo.model.checkpoints import read_torch_file

    p = Path(path)
    ck = read_torch_file(p, "supervised scorer checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else None
        raise ValueError(f"{p}: not a supervised scorer checkpoint (format {fmt!r}; `attnimp train-scorer` writes "
                         f"{FORMAT!r})")
    if ck.get("format_version") != FORMAT_VERSION or ck.get("feature_version") != FEATURE_VERSION:
        raise ValueError(f"{p}: scorer format/feature version {ck.get('format_version')!r}/"
                         f"{ck.get('feature_version')!r}, this attnimp-sumo reads {FORMAT_VERSION}/{FEATURE_VERSION}; "
                         f"retrain with `attnimp train-scorer`")
    try:
        cfg = from_dict(SupervisedConfig, ck.get("config") or {}, "config")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    state = ck.get("state_dict") or {}
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{p}: scorer holds NaN or infinite weights in {bad[0]}")
    net = ScorerNet(int(ck.get("dim", 0)), cfg.hidden, cfg.dropout)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{p}: weights do not fit the scorer's config ({str(e).splitlines()[0]})") from None
    for key in ("predictor", "features", "feature_names"):
        if key not in ck:
            raise ValueError(f"{p}: scorer checkpoint lacks {key!r}")
    net.eval()
    meta = {k: v for k, v in ck.items() if k not in ("format", "format_version", "feature_version", "config", "dim",
                                                      "state_dict")}
    return SupervisedScorer(net, cfg, meta, str(p))


# ----------------------------------------------------------------------------------------- evaluation


def _avg_rank(a: np.ndarray) -> np.ndarray:
    """1-based average ranks (ties share their mean rank)."""
    order = np.argsort(a, kind="mergesort")
    s = a[order]
    obs = np.r_[True, s[1:] != s[:-1]]
    dense = obs.cumsum()
    count = np.r_[np.flatnonzero(obs), a.size]
    ranks = np.empty(a.size)
    ranks[order] = 0.5 * (count[dense] + count[dense - 1] + 1)
    return ranks


def scene_metrics(score: np.ndarray, gain: np.ndarray) -> tuple[float, float]:
    """(precision@1, Spearman) of one scene as the report defines them (``analysis/stats.py``): p@1 is the
    share of the top-scored agents (ties share) among the largest-gain ones, NaN when every gain is 0;
    Spearman the Pearson of average ranks, NaN with fewer than 3 agents or a constant side."""
    score, gain = np.asarray(score, np.float64), np.clip(np.asarray(gain, np.float64), 0.0, None)
    p1 = math.nan
    if gain.size and gain.max() > 0:
        top = score == score.max()
        p1 = float((top & (gain == gain.max())).sum() / top.sum())
    rho = math.nan
    if score.size >= 3 and np.ptp(score) > 0 and np.ptp(gain) > 0:
        ra, rb = _avg_rank(score), _avg_rank(gain)
        ra, rb = ra - ra.mean(), rb - rb.mean()
        rho = float(np.clip((ra * rb).sum() / math.sqrt((ra * ra).sum() * (rb * rb).sum()), -1.0, 1.0))
    return p1, rho


def ranking_summary(score: np.ndarray, delta: np.ndarray, starts: np.ndarray, floor: float) -> dict[str, Any]:
    """Mean precision@1 and Spearman over scenes (rows of scene k are ``starts[k]:starts[k+1]``), gains =
    delta above ``floor`` else 0, with the number of scenes each is defined on."""
    gain = np.where(delta > floor, delta, 0.0)
    p1s, rhos = [], []
    for k in range(len(starts) - 1):
        a, b = int(starts[k]), int(starts[k + 1])
        p1, rho = scene_metrics(score[a:b], gain[a:b])
        p1s.append(p1)
        rhos.append(rho)
    p1a, rhoa = np.array(p1s), np.array(rhos)

    def mean(v: np.ndarray) -> float | None:
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else None

    return {"p_at_1": mean(p1a), "spearman": mean(rhoa), "scenes_p_at_1": int(np.isfinite(p1a).sum()),
            "scenes_spearman": int(np.isfinite(rhoa).sum()), "scenes": len(starts) - 1}


# ----------------------------------------------------------------------------------------------- labels


def read_counterfactuals(folders: Sequence[str | Path]) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """The leave-one-out labels of counterfactuals folders: (DataFrame scene_id, scenario, agent_id,
    delta [m] (NaN where undefined), folder), the placebo deltas, and each folder's recorded config.

    Refused in one line: a folder without counterfactuals.parquet, a file missing a needed column, a
    ``loo`` branch that removes other than one vehicle, a scene that two folders both hold.
    """
    import pandas as pd

    from attnimp_sumo.common import schemas
    from attnimp_sumo.common.config import read_toml

    need = ("scene_id", "scenario", "branch", "removed_ids", "sim_traj_delta")
    frames, placebos, configs, owner = [], [], {}, {}
    for folder in folders:
        f = Path(folder)
        path = f / "counterfactuals.parquet" if f.is_dir() else f
        if not path.is_file():
            raise ValueError(f"{f}: no counterfactuals.parquet (a folder of `attnimp counterfactual`, finished)")
        try:
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
        except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
            raise ValueError(f"{path}: not a readable Parquet file ({type(e).__name__})") from None
        schemas.require(names, need, path, "a counterfactuals table of `attnimp counterfactual`")
        df = pd.read_parquet(path, columns=list(need))
        for sid in df["scene_id"].unique():
            if sid in owner:
                raise ValueError(f"{path}: scene {sid} is also in {owner[sid]}; give each scene's counterfactuals once")
            owner[sid] = str(path)
        br = df["branch"].astype(str)
        placebos.append(df.loc[br == "placebo", "sim_traj_delta"].to_numpy(np.float64))
        loo = df[(br == "loo") | br.str.startswith("loo:")]
        n_rem = loo["removed_ids"].map(len)
        if (n_rem != 1).any():
            bad = loo[n_rem != 1].iloc[0]
            raise ValueError(f"{path}: the loo branch of scene {bad.scene_id} removes {len(bad.removed_ids)} vehicles, "
                             f"expected exactly one")
        frames.append(pd.DataFrame({"scene_id": loo["scene_id"].astype(str).to_numpy(),
                                    "scenario": loo["scenario"].astype(str).to_numpy(),
                                    "agent_id": loo["removed_ids"].map(lambda r: str(r[0])).to_numpy(),
                                    "delta": loo["sim_traj_delta"].to_numpy(np.float64), "folder": str(path)}))
        cfg_path = path.parent / "config.toml"
        configs[str(path)] = read_toml(cfg_path) if cfg_path.is_file() else {}
    labels = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["scene_id", "scenario", "agent_id", "delta", "folder"])
    if labels.empty:
        raise ValueError(f"{folders[0] if folders else 'counterfactuals'}: no leave-one-out (loo) branch to learn from")
    placebo = np.concatenate(placebos) if placebos else np.zeros(0)
    return labels, placebo, configs


def resolve_floor(cfg: SupervisedConfig, placebo: np.ndarray) -> float:
    """The no-effect floor [m]: a number as given, or "auto": max(99th percentile of the placebos, min_floor)."""
    if cfg.floor != "auto":
        return float(cfg.floor)
    p = placebo[np.isfinite(placebo)]
    return max(float(np.percentile(p, 99)), cfg.min_floor) if p.size else cfg.min_floor


def check_same_scene_config(dataset: str | Path, cf_configs: dict[str, Any]) -> None:
    """Refuse counterfactuals whose recorded [scene] or [horizon] differ from the dataset's (their agent sets
    would not be the dataset's)."""
    from attnimp_sumo.common.config import read_toml

    p = Path(dataset) / "config.toml"
    ds = read_toml(p) if p.is_file() else {}
    for path, cf in cf_configs.items():
        for sec in ("scene", "horizon"):
            a, b = ds.get(sec), cf.get(sec)
            if a is None or b is None or a == b:
                continue
            key = next((k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)), "?")
            raise ValueError(f"{path}: made with [{sec}] {key} = {b.get(key)!r}, the dataset {dataset} with "
                             f"{a.get(key)!r}; their scenes do not agree")


def split_scenarios(scenarios: Sequence[str], share: float, seed: int) -> set[str]:
    """The validation scenarios: per family (the name up to its first '-'), round(share x n) of them (at
    least one of a family with two or more), drawn with ``seed``; at least one overall."""
    fam: dict[str, list[str]] = {}
    for s in sorted(set(scenarios)):
        fam.setdefault(s.split("-")[0], []).append(s)
    rng = np.random.default_rng(seed)
    val: set[str] = set()
    for _, names in sorted(fam.items()):
        k = round(share * len(names))
        if len(names) >= 2:
            k = min(max(k, 1), len(names) - 1)
        if k:
            val |= {names[i] for i in rng.permutation(len(names))[:k]}
    if not val:
        allnames = sorted(set(scenarios))
        val = {allnames[int(rng.integers(len(allnames)))]}
    return val


# ------------------------------------------------------------------------------------------- training


@dataclasses.dataclass
class Rows:
    """Training rows grouped by scene: x (R, D), y (R,) labels, delta (R,) [m], rule (R,) the lane-relation
    score, distance (R,) [m]; starts (S+1,) row offsets of each scene; scene_ids, scenarios (S,)."""

    x: np.ndarray
    y: np.ndarray
    delta: np.ndarray
    rule: np.ndarray
    distance: np.ndarray
    starts: np.ndarray
    scene_ids: list[str]
    scenarios: list[str]

    def select(self, scenes: np.ndarray) -> Rows:
        idx = np.concatenate([np.arange(self.starts[k], self.starts[k + 1]) for k in scenes]) if len(scenes) else \
            np.zeros(0, np.int64)
        sizes = np.diff(self.starts)[scenes]
        return Rows(self.x[idx], self.y[idx], self.delta[idx], self.rule[idx], self.distance[idx],
                    np.r_[0, np.cumsum(sizes)].astype(np.int64), [self.scene_ids[k] for k in scenes],
                    [self.scenarios[k] for k in scenes])


def listnet_loss(score: torch.Tensor, y: torch.Tensor, seg: torch.Tensor, n_seg: int, tau: float,
                 signal: torch.Tensor) -> torch.Tensor:
    """Mean over the segments with ``signal`` of -sum_j softmax(y / tau)_j log softmax(score)_j (per segment)."""
    def log_softmax(v: torch.Tensor) -> torch.Tensor:
        m = torch.full((n_seg,), -math.inf).scatter_reduce(0, seg, v.detach(), "amax", include_self=True)
        z = torch.zeros(n_seg).index_add(0, seg, torch.exp(v - m[seg]))
        return v - (torch.log(z) + m)[seg]

    logq = log_softmax(score)
    p = torch.exp(log_softmax(y / tau))
    per = -torch.zeros(n_seg).index_add(0, seg, p * logq)
    if not bool(signal.any()):
        return score.sum() * 0.0
    return per[signal].mean()


def _batch_loss(net: ScorerNet, rows: Rows, scenes: np.ndarray, floor_y: float, cfg: SupervisedConfig
                ) -> tuple[torch.Tensor, float, float]:
    sizes = np.diff(rows.starts)[scenes]
    idx = np.concatenate([np.arange(rows.starts[k], rows.starts[k + 1]) for k in scenes])
    x = torch.from_numpy(rows.x[idx])
    y = torch.from_numpy(rows.y[idx].astype(np.float32))
    seg = torch.from_numpy(np.repeat(np.arange(len(scenes)), sizes))
    ymax = np.array([rows.y[rows.starts[k]:rows.starts[k + 1]].max() for k in scenes])
    signal = torch.from_numpy((ymax > floor_y + 1e-9) & (sizes >= 2))
    s = net(x)
    rank = listnet_loss(s, y, seg, len(scenes), cfg.tau, signal)
    reg = ((s - y) ** 2).mean()
    return rank + cfg.reg_weight * reg, float(rank.detach()), float(reg.detach())


def predict_rows(net: ScorerNet, x: np.ndarray, chunk: int = 65536) -> np.ndarray:
    net.eval()
    with torch.no_grad():
        out = [net(torch.from_numpy(x[i:i + chunk])).double().numpy() for i in range(0, len(x), chunk)]
    return np.concatenate(out) if out else np.zeros(0)


def fit(rows_fit: Rows, rows_val: Rows, floor: float, cfg: SupervisedConfig, state_path: Path | None = None,
        on_epoch: Callable[[int, dict[str, Any]], None] | None = None, progress: bool = False
        ) -> tuple[ScorerNet, dict[str, Any]]:
    """Train on ``rows_fit``, validate on ``rows_val`` every epoch, keep the best epoch (precision@1 +
    Spearman, averaged over ``select_window`` epochs), stop after ``patience`` epochs without improvement. With ``state_path`` the state is saved
    after every epoch and an existing one is continued (the same weights as an uninterrupted run)."""
    dim = rows_fit.x.shape[1]
    torch.manual_seed(cfg.seed)
    net = ScorerNet(dim, cfg.hidden, cfg.dropout)
    mean = rows_fit.x.mean(0)
    std = rows_fit.x.std(0)
    net.mean.copy_(torch.from_numpy(mean.astype(np.float32)))
    net.std.copy_(torch.from_numpy(np.where(std > 1e-6, std, 1.0).astype(np.float32)))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    floor_y = math.log10(floor)
    history: list[dict[str, Any]] = []
    best, best_epoch, best_state, epoch0 = -math.inf, -1, None, 0
    if state_path is not None and state_path.is_file():
        from attnimp_sumo.model.checkpoints import read_torch_file

        st = read_torch_file(state_path, "scorer training state")
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        history, best, best_epoch, best_state, epoch0 = (st["history"], st["best"], st["best_epoch"], st["best_state"],
                                                         st["epoch"])
    n_fit = len(rows_fit.scene_ids)
    stopped = "epochs"
    for epoch in range(epoch0, cfg.epochs):
        if best_epoch >= 0 and epoch - best_epoch > cfg.patience:
            stopped = "patience"
            break
        t = time.time()
        net.train()
        torch.manual_seed(cfg.seed * 100_003 + epoch)  # dropout of this epoch: the same on a resumed run
        order = np.random.default_rng([cfg.seed, epoch]).permutation(n_fit)
        sums = np.zeros(3)
        steps = 0
        for i in range(0, n_fit, cfg.batch_scenes):
            loss, rk, rg = _batch_loss(net, rows_fit, order[i:i + cfg.batch_scenes], floor_y, cfg)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sums += (float(loss.detach()), rk, rg)
            steps += 1
        val = ranking_summary(predict_rows(net, rows_val.x), rows_val.delta, rows_val.starts, floor)
        rec = {"epoch": epoch + 1, "loss": sums[0] / steps, "rank_loss": sums[1] / steps, "reg_loss": sums[2] / steps,
               "val_p_at_1": val["p_at_1"], "val_spearman": val["spearman"], "seconds": time.time() - t}
        history.append(rec)
        recent = history[-cfg.select_window:]
        sel = float(np.mean([(h["val_p_at_1"] or 0.0) + (h["val_spearman"] or 0.0) for h in recent]))
        rec["val_selection"] = sel
        if sel > best:
            best, best_epoch = sel, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        if progress and ((epoch + 1) % 10 == 0 or epoch == 0):
            import sys

            print(f"train-scorer: epoch {epoch + 1}: loss {rec['loss']:.4f} (rank {rec['rank_loss']:.4f}, reg "
                  f"{rec['reg_loss']:.4f}); val p@1 {val['p_at_1'] or math.nan:.3f}, Spearman "
                  f"{val['spearman'] or math.nan:.3f}; best epoch {best_epoch + 1}", file=sys.stderr)
        if state_path is not None:
            _atomic_torch_save({"net": net.state_dict(), "opt": opt.state_dict(), "history": history, "best": best,
                                "best_epoch": best_epoch, "best_state": best_state, "epoch": epoch + 1}, state_path)
        if on_epoch is not None:
            on_epoch(epoch + 1, rec)
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return net, {"history": history, "best_epoch": best_epoch + 1, "best_selection": best, "stopped": stopped,
                 "resumed_after_epoch": epoch0}


# ----------------------------------------------------------------------------------- the whole command


def _label_rows(scene_ids: np.ndarray, agent_ids: np.ndarray, x: np.ndarray, rule: np.ndarray, dist: np.ndarray,
                labels: Any, floor: float, scenario_of: dict[str, str]) -> Rows:
    """Join cached feature rows with their loo deltas; rows without a finite delta are dropped. A loo agent
    that is not an agent of its scene is refused (the counterfactuals were made from other scenes)."""
    import pandas as pd

    feat = pd.DataFrame({"scene_id": scene_ids, "agent_id": agent_ids, "row": np.arange(len(scene_ids))})
    lab = labels[["scene_id", "agent_id", "delta"]]
    m = lab.merge(feat, on=["scene_id", "agent_id"], how="left")
    miss = m[m["row"].isna()]
    if len(miss):
        r = miss.iloc[0]
        raise ValueError(f"{labels.loc[labels.scene_id == r.scene_id, 'folder'].iloc[0]}: the loo branch of {r.agent_id} "
                         f"in scene {r.scene_id} removes a vehicle that is not an agent of that scene in the dataset "
                         f"({len(miss)} such branches); were they made from another dataset?")
    m = m[np.isfinite(m["delta"].to_numpy())]
    rows = m["row"].to_numpy(np.int64)
    order = np.lexsort((rows,))  # dataset order: scenes as cached, agents in scene order
    rows, delta = rows[order], m["delta"].to_numpy(np.float64)[order]
    sid = scene_ids[rows]
    change = np.r_[True, sid[1:] != sid[:-1]]
    starts = np.r_[np.flatnonzero(change), len(rows)].astype(np.int64)
    scenes = [str(s) for s in sid[change]]
    y = np.log10(np.maximum(delta, floor))
    return Rows(x[rows], y, delta, rule[rows], dist[rows], starts, scenes, [scenario_of[s] for s in scenes])


def _extract(predictor: Predictor, dataset: str | Path, wanted: set[str], cache: Path, cfg: SupervisedConfig,
             batch_size: int, progress: bool) -> dict[str, np.ndarray]:
    """Features of the wanted train-split scenes, one cache file per dataset shard (a finished shard is
    read back, not recomputed)."""
    import sys
    from io import BytesIO

    from tqdm import tqdm

    from attnimp_sumo.common.files import atomic_write_bytes
    from attnimp_sumo.scenes.shards import load_shard, read_index

    index = read_index(dataset)
    index = index[(index["split"] == "train") & index["scene_id"].isin(wanted)]
    cache.mkdir(parents=True, exist_ok=True)
    dim = len(feature_names(predictor.cfg.hidden, predictor.cfg.a2a_layers, cfg.embeddings))
    parts: dict[str, list[np.ndarray]] = {"scene_id": [], "agent_id": [], "x": [], "rule": [], "distance": []}
    with tqdm(total=len(index), unit="scene", desc="features", disable=not progress, file=sys.stderr) as bar:
        for shard, grp in index.groupby("shard", sort=False):
            part = cache / f"{Path(str(shard)).stem}.npz"
            if not part.is_file():
                scenes = [sc for sc in load_shard(Path(dataset) / str(shard)) if sc.scene_id in wanted]
                cols: dict[str, list[np.ndarray]] = {k: [] for k in parts}
                for i in range(0, len(scenes), batch_size):
                    group = scenes[i:i + batch_size]
                    xs = compute_features(predictor, group, cfg.lane_lookahead, cfg.embeddings)
                    for sc, x in zip(group, xs, strict=True):
                        cols["scene_id"].append(np.full(len(x), sc.scene_id, dtype=object))
                        cols["agent_id"].append(np.asarray(sc.agent_ids[1:], dtype=object).astype(str).astype(object))
                        cols["x"].append(x)
                        cols["rule"].append(score_lane_relation(sc, None, cfg.lane_lookahead))
                        cols["distance"].append(np.hypot(*sc.hist_xy[1:, -1].astype(np.float64).T)
                                                if sc.num_agents > 1 else np.zeros(0))
                    bar.update(len(group))
                arrays = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
                buf = BytesIO()
                x = arrays["x"] if arrays["x"].ndim == 2 else np.zeros((0, dim), np.float32)
                np.savez(buf, scene_id=arrays["scene_id"].astype(str), agent_id=arrays["agent_id"].astype(str),
                         x=x.astype(np.float32),
                         rule=arrays["rule"].astype(np.float64), distance=arrays["distance"].astype(np.float64))
                atomic_write_bytes(part, buf.getvalue())
            else:
                bar.update(len(grp))
            with np.load(part, allow_pickle=False) as z:
                for k in parts:
                    parts[k].append(z[k])
    out = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in parts.items()}
    out["x"] = out["x"].astype(np.float32).reshape(-1, dim) if out["x"].size else np.zeros((0, dim), np.float32)
    out["scene_id"] = out["scene_id"].astype(object)
    out["agent_id"] = out["agent_id"].astype(object)
    return out


def plan(dataset: str | Path, counterfactuals: Sequence[str | Path]) -> dict[str, Any]:
    """Check the inputs of :func:`train_scorer` before any work: the labels, which scenes train, what is
    skipped. Refused in one line: counterfactual scenes that are not in the dataset (by id), no scene of the
    train split, a [scene] / [horizon] that differs, fewer than two train scenarios."""
    from attnimp_sumo.scenes.shards import read_index

    index = read_index(dataset)
    labels, placebo, configs = read_counterfactuals(counterfactuals)
    check_same_scene_config(dataset, configs)
    split_of = dict(zip(index["scene_id"].astype(str), index["split"].astype(str), strict=True))
    cf_scenes = list(dict.fromkeys(labels["scene_id"]))
    missing = [s for s in cf_scenes if s not in split_of]
    if missing:
        folder = labels.loc[labels.scene_id == missing[0], "folder"].iloc[0]
        raise ValueError(f"{folder}: {len(missing)} of its {len(cf_scenes)} scenes are not in the dataset {dataset} "
                         f"(e.g. {', '.join(missing[:3])}); give the dataset they were made from")
    skipped: dict[str, int] = {}
    for s in cf_scenes:
        if split_of[s] != "train":
            skipped[split_of[s]] = skipped.get(split_of[s], 0) + 1
    train = [s for s in cf_scenes if split_of[s] == "train"]
    if not train:
        found = ", ".join(f"{k} {v}" for k, v in sorted(skipped.items()))
        raise ValueError(f"{dataset}: none of the {len(cf_scenes)} counterfactual scenes is in the train split "
                         f"(they are: {found}); the supervised scorer trains on the train split only, never on "
                         f"held-out scenes")
    scen = dict(zip(index["scene_id"].astype(str), index["scenario"].astype(str), strict=True))
    scenarios = sorted({scen[s] for s in train})
    if len(scenarios) < 2:
        raise ValueError(f"{dataset}: the train split's counterfactual scenes come from {len(scenarios)} scenario "
                         f"({scenarios[0]}); validation is by scenario, so at least two are needed")
    labels = labels[labels["scene_id"].isin(set(train))].reset_index(drop=True)
    return {"labels": labels, "placebo": placebo, "train_scenes": train, "skipped": skipped,
            "scenario_of": {s: scen[s] for s in train}, "cf_configs": configs}


def train_scorer(predictor: Predictor, predictor_path: str | Path, dataset: str | Path,
                 counterfactuals: Sequence[str | Path], out: Path, cfg: SupervisedConfig, batch_size: int = 8,
                 progress: bool = True, planned: dict[str, Any] | None = None,
                 on_epoch: Callable[[int, dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Extract features (cached per shard in OUT/cache), train (state in OUT/state.pt), write
    OUT/supervised.pt and OUT/metrics.json; remove the cache and state when done. Returns the metrics."""
    import sys

    from attnimp_sumo.common.files import atomic_write_bytes

    t_start = time.time()
    pl = planned or plan(dataset, counterfactuals)
    check_dataset_features(needed_features(predictor.cfg.inputs), dataset, "the supervised scorer")
    floor = resolve_floor(cfg, pl["placebo"])
    wanted = set(pl["train_scenes"])
    feats = _extract(predictor, dataset, wanted, out / "cache", cfg, batch_size, progress)
    t_feat = time.time() - t_start
    rows = _label_rows(feats["scene_id"], feats["agent_id"], feats["x"], feats["rule"], feats["distance"],
                       pl["labels"], floor, pl["scenario_of"])
    val_scen = split_scenarios(rows.scenarios, cfg.val_share, cfg.seed)
    is_val = np.array([s in val_scen for s in rows.scenarios])
    rows_fit, rows_val = rows.select(np.flatnonzero(~is_val)), rows.select(np.flatnonzero(is_val))
    if progress:
        print(f"train-scorer: {len(rows_fit.scene_ids)} fit scenes ({len(rows_fit.y)} agents) of "
              f"{len(set(rows_fit.scenarios))} scenarios, {len(rows_val.scene_ids)} validation scenes "
              f"({len(rows_val.y)} agents) of {len(val_scen)} scenarios; floor {floor:.3g} m; features "
              f"{rows.x.shape[1]} in {t_feat:.0f} s", file=sys.stderr)
    t_fit = time.time()
    net, info = fit(rows_fit, rows_val, floor, cfg, out / "state.pt", on_epoch, progress)
    t_fit = time.time() - t_fit
    val = {"supervised": ranking_summary(predict_rows(net, rows_val.x), rows_val.delta, rows_val.starts, floor),
           "lane_relation": ranking_summary(rows_val.rule, rows_val.delta, rows_val.starts, floor),
           "distance": ranking_summary(-rows_val.distance, rows_val.delta, rows_val.starts, floor)}
    effect = [float((rows.delta[rows.starts[k]:rows.starts[k + 1]] > floor).any()) for k in range(len(rows.scene_ids))]
    names = feature_names(predictor.cfg.hidden, predictor.cfg.a2a_layers, cfg.embeddings)
    from attnimp_sumo.common.files import sha256_file

    meta = {
        "predictor": {"path": str(Path(predictor_path).resolve()), "digest": predictor_digest(predictor),
                      "file_sha256": sha256_file(predictor_path), "a2a_kind": predictor.cfg.a2a_kind},
        "features": list(needed_features(predictor.cfg.inputs)),
        "feature_names": names,
        "training": {"dataset": str(Path(dataset).resolve()), "counterfactuals": [str(Path(c).resolve())
                                                                                 for c in counterfactuals],
                     "floor": floor, "scenes": len(rows.scene_ids), "agents": int(len(rows.y)),
                     "fit_scenarios": sorted(set(rows_fit.scenarios)), "val_scenarios": sorted(val_scen),
                     "best_epoch": info["best_epoch"], "val": val},
    }
    save_scorer(out / "supervised.pt", net, cfg, meta)
    deterministic = {path: c.get("sim", {}).get("deterministic_drivers") for path, c in pl["cf_configs"].items()}
    metrics = {
        "scenes": {"train_split_used": len(rows.scene_ids), "fit": len(rows_fit.scene_ids), "val": len(rows_val.scene_ids),
                   "skipped_not_train": pl["skipped"], "with_effect_above_floor": int(sum(effect))},
        "agents": {"fit": int(len(rows_fit.y)), "val": int(len(rows_val.y))},
        "floor_m": floor, "deterministic_drivers": deterministic,
        "fit_scenarios": sorted(set(rows_fit.scenarios)), "val_scenarios": sorted(val_scen),
        "features": len(names), "parameters": num_parameters(net), "best_epoch": info["best_epoch"],
        "stopped": info["stopped"], "resumed_after_epoch": info["resumed_after_epoch"], "val": val,
        "history": info["history"],
        "seconds": {"features": t_feat, "fit": t_fit, "total": time.time() - t_start},
        "predictor": meta["predictor"],
    }
    atomic_write_bytes(out / "metrics.json", (json.dumps(metrics, indent=1) + "\n").encode())
    (out / "state.pt").unlink(missing_ok=True)
    import shutil

    shutil.rmtree(out / "cache", ignore_errors=True)
    return metrics
