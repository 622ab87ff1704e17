"""Training the supervised scorer: rows grouped by scene (:class:`Rows`), the ListNet + squared-error loss,
the epoch loop with validation and early stopping (:func:`fit`), the feature cache and
:func:`train_scorer`, the whole ``attnimp train-scorer`` command (resumable)."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.supervised.config import SupervisedConfig
from attnimp_sumo.model.supervised.features import (
    check_dataset_features,
    compute_features,
    feature_names,
    needed_features,
    predictor_digest,
)
from attnimp_sumo.model.supervised.labels import (
    check_same_scene_config,
    read_counterfactuals,
    resolve_floor,
    split_scenarios,
)
from attnimp_sumo.model.supervised.network import ScorerNet, _atomic_torch_save, num_parameters, save_scorer
from attnimp_sumo.scoring.baselines import (
    score_lane_relation,
)
from attnimp_sumo.scoring.ranking import ranking_summary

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
