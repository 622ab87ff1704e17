"""Training the scene scorer: batches of labelled scenes, the loss, the optimiser, the epoch loop with
validation and early stopping (:func:`fit`) and :func:`train_scene_scorer` (resumable)."""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.config import ModelConfig
from attnimp_sumo.model import supervised as sup
from attnimp_sumo.model.batch import Batch, collate
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.scene_scorer.checkpoint import (
    _plain,
    check_scene_settings,
    save_scene_scorer,
    scene_settings,
)
from attnimp_sumo.model.scene_scorer.config import NAME, SceneScorerConfig
from attnimp_sumo.model.scene_scorer.labels import Labelled, load_labelled, placebo_rates, placebo_warning
from attnimp_sumo.model.scene_scorer.network import SceneScorerNet, build_net, num_parameters

# ------------------------------------------------------------------------------------------- training


def _batch(lab: Labelled, ks: Sequence[int]) -> tuple[Batch, torch.Tensor, np.ndarray]:
    """Collate labelled scenes ks: (batch, global batch indices of their labelled agents, row indices)."""
    picked = [lab.agents_of(int(k)) for k in ks]
    batch = collate([lab.scenes[p] for p, _, _ in picked])
    off = batch.agent_offset.numpy()
    idx = np.concatenate([off[i] + loc for i, (_, loc, _) in enumerate(picked)])
    rows = np.concatenate([np.arange(sl.start, sl.stop) for _, _, sl in picked])
    return batch, torch.from_numpy(idx.astype(np.int64)), rows


def batch_loss(net: SceneScorerNet, lab: Labelled, ks: Sequence[int], floor_y: float, cfg: SceneScorerConfig
               ) -> tuple[torch.Tensor, float, float]:
    """ListNet over the scenes with an effect + reg_weight x squared error, as ``supervised._batch_loss``."""
    batch, idx, rows = _batch(lab, ks)
    sizes = np.array([lab.rows.starts[k + 1] - lab.rows.starts[k] for k in ks])
    y = torch.from_numpy(lab.rows.y[rows].astype(np.float32))
    seg = torch.from_numpy(np.repeat(np.arange(len(ks)), sizes))
    ymax = np.array([lab.rows.y[lab.rows.starts[k]:lab.rows.starts[k + 1]].max() for k in ks])
    signal = torch.from_numpy((ymax > floor_y + 1e-9) & (sizes >= 2))
    s = net(batch)[idx]
    rank = sup.listnet_loss(s, y, seg, len(ks), cfg.tau, signal)
    reg = ((s - y) ** 2).mean()
    return rank + cfg.reg_weight * reg, float(rank.detach()), float(reg.detach())


def predict(net: SceneScorerNet, lab: Labelled, ks: Sequence[int], batch_scenes: int = 16) -> np.ndarray:
    """Scores of the labelled rows of scenes ks, in row order."""
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(ks), batch_scenes):
            batch, idx, _ = _batch(lab, ks[i:i + batch_scenes])
            out.append(net(batch)[idx].double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def _optimizer(net: SceneScorerNet, cfg: SceneScorerConfig) -> torch.optim.Optimizer:
    groups = [{"params": net.head_parameters(), "lr": cfg.lr}]
    if not cfg.freeze_trunk:
        groups.append({"params": net.trunk_parameters(), "lr": cfg.trunk_lr if cfg.trunk == "predictor" else cfg.lr})
    else:
        for p in net.trunk_parameters():
            p.requires_grad_(False)
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)


class Log:
    """Progress lines to stderr (unless quiet) and, always, appended to a log file."""

    def __init__(self, path: Path | None, echo: bool) -> None:
        self.path, self.echo = path, echo

    def __call__(self, line: str) -> None:
        if self.echo:
            print(line, file=sys.stderr)
        if self.path is not None:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")


def fit(net: SceneScorerNet, lab: Labelled, fit_ks: np.ndarray, val_ks: np.ndarray, floor: float,
        cfg: SceneScorerConfig, state_path: Path | None = None, log: Callable[[str], None] = lambda s: None,
        on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Train ``net`` in place (see the module docstring); the best epoch's weights are loaded at the end.
    With ``state_path`` the state is saved every ``save_every_steps`` steps and after every epoch, and an
    existing one is continued (the same weights as an uninterrupted run). ``on_step(epoch, step)`` is
    called after every saved step (tests kill a run there)."""
    opt = _optimizer(net, cfg)
    floor_y = math.log10(floor)
    history: list[dict[str, Any]] = []
    best, best_epoch, best_state, epoch0, step0, sums0 = -math.inf, -1, None, 0, 0, [0.0, 0.0, 0.0]
    if state_path is not None and state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        history, best, best_epoch, best_state = st["history"], st["best"], st["best_epoch"], st["best_state"]
        epoch0, step0, sums0 = st["epoch"], st["step"], list(st["sums"])
    val_rows = np.concatenate([np.arange(lab.rows.starts[k], lab.rows.starts[k + 1]) for k in val_ks])
    val_starts = np.r_[0, np.cumsum([lab.rows.starts[k + 1] - lab.rows.starts[k] for k in val_ks])].astype(np.int64)

    def save(epoch: int, step: int, sums: list[float]) -> None:
        if state_path is not None:
            sup._atomic_torch_save({"net": net.state_dict(), "opt": opt.state_dict(), "history": _plain(history),
                                    "best": float(best), "best_epoch": int(best_epoch), "best_state": best_state,
                                    "epoch": int(epoch), "step": int(step), "sums": [float(x) for x in sums]},
                                   state_path)

    stopped = "epochs"
    resumed = {"epoch": epoch0, "step": step0}
    n_fit = len(fit_ks)
    steps_per_epoch = math.ceil(n_fit / cfg.batch_scenes)
    for epoch in range(epoch0, cfg.epochs):
        if best_epoch >= 0 and epoch - best_epoch > cfg.patience:
            stopped = "patience"
            break
        t = time.time()
        order = fit_ks[np.random.default_rng([cfg.seed, epoch]).permutation(n_fit)]
        first = step0 if epoch == epoch0 else 0
        sums = list(sums0) if epoch == epoch0 else [0.0, 0.0, 0.0]
        for step in range(first, steps_per_epoch):
            net.train()
            torch.manual_seed(cfg.seed * 1_000_003 + epoch * 10_007 + step)  # dropout: the same when resumed
            loss, rk, rg = batch_loss(net, lab, order[step * cfg.batch_scenes:(step + 1) * cfg.batch_scenes],
                                      floor_y, cfg)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], cfg.grad_clip)
            opt.step()
            sums = [sums[0] + float(loss.detach()), sums[1] + rk, sums[2] + rg]
            if (step + 1) % cfg.save_every_steps == 0 and step + 1 < steps_per_epoch:
                save(epoch, step + 1, sums)
                log(f"train-scorer: epoch {epoch + 1} step {step + 1}/{steps_per_epoch}: loss "
                    f"{sums[0] / (step + 1):.4f}")
                if on_step is not None:
                    on_step(epoch, step + 1)
        val = sup.ranking_summary(predict(net, lab, val_ks, cfg.batch_scenes), lab.rows.delta[val_rows], val_starts,
                                  floor)
        rec = {"epoch": epoch + 1, "loss": sums[0] / steps_per_epoch, "rank_loss": sums[1] / steps_per_epoch,
               "reg_loss": sums[2] / steps_per_epoch, "val_p_at_1": val["p_at_1"], "val_spearman": val["spearman"],
               "seconds": time.time() - t}
        history.append(rec)
        recent = history[-cfg.select_window:]
        sel = float(np.mean([(h["val_p_at_1"] or 0.0) + (h["val_spearman"] or 0.0) for h in recent]))
        rec["val_selection"] = sel
        if sel > best:
            best, best_epoch = sel, epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        log(f"train-scorer: epoch {epoch + 1}: loss {rec['loss']:.4f} (rank {rec['rank_loss']:.4f}, reg "
            f"{rec['reg_loss']:.4f}); val p@1 {val['p_at_1'] or math.nan:.3f}, Spearman "
            f"{val['spearman'] or math.nan:.3f}; best epoch {best_epoch + 1} ({rec['seconds']:.0f} s, "
            f"{(n_fit - first * cfg.batch_scenes) / max(rec['seconds'], 1e-9):.2f} fit scenes/s with validation)")
        save(epoch + 1, 0, [0.0, 0.0, 0.0])
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return {"history": history, "best_epoch": best_epoch + 1, "best_selection": best, "stopped": stopped,
            "resumed_at": resumed}


def train_scene_scorer(predictor: Predictor | None, predictor_path: str | Path | None, model_cfg: ModelConfig,
                       dataset: str | Path, counterfactuals: Sequence[str | Path], out: Path,
                       cfg: SceneScorerConfig, progress: bool = True, planned: dict[str, Any] | None = None,
                       on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Load the labelled train-split scenes, train (state in OUT/state.pt, log in OUT/train.log), write
    OUT/scene_scorer.pt and OUT/metrics.json (validation beside the lane rule and distance); remove the
    state when done. Returns the metrics."""
    from attnimp_sumo.common.files import atomic_write_bytes, sha256_file

    t_start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    log = Log(out / "train.log", progress)
    pl = planned or sup.plan(dataset, counterfactuals)
    settings = scene_settings(dataset)
    check_scene_settings({"inputs": list(model_cfg.inputs)}, dataset, "the scene scorer")
    hist = settings["horizon"].get("history_steps")
    if hist is not None and int(hist) + 1 != model_cfg.history_steps:
        raise ValueError(f"{dataset}: scenes of {int(hist) + 1} history steps ([horizon] history_steps = {hist}), the "
                         f"scorer's trunk reads {model_cfg.history_steps} ([model] history_steps)")
    rates = placebo_rates(counterfactuals, cfg.min_floor)
    warn = placebo_warning(rates, cfg.max_placebo_rate)
    if warn:
        print(f"train-scorer: {warn}", file=sys.stderr)  # always shown, --quiet or not
        Log(out / "train.log", False)(warn)
    floor = sup.resolve_floor(cfg, pl["placebo"])  # type: ignore[arg-type]  # duck-typed: floor, min_floor
    lab = load_labelled(dataset, pl, floor, cfg.lane_lookahead, progress)
    val_scen = sup.split_scenarios(lab.rows.scenarios, cfg.val_share, cfg.seed)
    is_val = np.array([s in val_scen for s in lab.rows.scenarios])
    fit_ks, val_ks = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    net = build_net(model_cfg, cfg, predictor)
    log(f"train-scorer: scene scorer (trunk {cfg.trunk}{', frozen' if cfg.freeze_trunk else ''}; "
        f"{num_parameters(net)} parameters): {len(fit_ks)} fit scenes ({int(sum(np.diff(lab.rows.starts)[fit_ks]))} "
        f"agents) of {len(set(lab.rows.scenarios) - val_scen)} scenarios, {len(val_ks)} validation scenes of "
        f"{len(val_scen)} scenarios; floor {floor:.3g} m -> {out}")
    t_fit = time.time()
    info = fit(net, lab, fit_ks, val_ks, floor, cfg, out / "state.pt", log, on_step)
    t_fit = time.time() - t_fit
    rv = lab.rows.select(val_ks)
    val = {NAME: sup.ranking_summary(predict(net, lab, val_ks, cfg.batch_scenes), rv.delta, rv.starts, floor),
           "lane_relation": sup.ranking_summary(rv.rule, rv.delta, rv.starts, floor),
           "distance": sup.ranking_summary(-rv.distance, rv.delta, rv.starts, floor)}
    deterministic = {path: c.get("sim", {}).get("deterministic_drivers") for path, c in pl["cf_configs"].items()}
    training = {"dataset": str(Path(dataset).resolve()),
                "counterfactuals": [str(Path(c).resolve()) for c in counterfactuals], "floor": floor,
                "scenes": len(lab.rows.scene_ids), "agents": int(len(lab.rows.y)),
                "fit_scenarios": sorted(set(lab.rows.scenarios) - val_scen), "val_scenarios": sorted(val_scen),
                "best_epoch": info["best_epoch"], "val": val, "deterministic_drivers": deterministic,
                "placebo": rates,
                "predictor": None if predictor_path is None else {
                    "path": str(Path(predictor_path).resolve()), "file_sha256": sha256_file(predictor_path)}}
    meta = {"scene": {**settings, "inputs": list(model_cfg.inputs)}, "training": training}
    save_scene_scorer(out / "scene_scorer.pt", net, meta)
    effect = [float((lab.rows.delta[lab.rows.starts[k]:lab.rows.starts[k + 1]] > floor).any())
              for k in range(len(lab.rows.scene_ids))]
    metrics = {
        "kind": "scene", "trunk": cfg.trunk, "freeze_trunk": cfg.freeze_trunk,
        "scenes": {"train_split_used": len(lab.rows.scene_ids), "fit": int(len(fit_ks)), "val": int(len(val_ks)),
                   "skipped_not_train": pl["skipped"], "with_effect_above_floor": int(sum(effect))},
        "agents": {"fit": int(sum(np.diff(lab.rows.starts)[fit_ks])), "val": int(len(rv.y))},
        "floor_m": floor, "deterministic_drivers": deterministic, "placebo": rates, "placebo_warning": warn,
        "fit_scenarios": training["fit_scenarios"], "val_scenarios": training["val_scenarios"],
        "parameters": num_parameters(net), "trainable_parameters": num_parameters(net, trainable=True),
        "best_epoch": info["best_epoch"], "stopped": info["stopped"], "resumed_at": info["resumed_at"], "val": val,
        "history": info["history"], "seconds": {"fit": t_fit, "total": time.time() - t_start},
    }
    atomic_write_bytes(out / "metrics.json", (json.dumps(_plain(metrics), indent=1) + "\n").encode())
    (out / "state.pt").unlink(missing_ok=True)
    return metrics
