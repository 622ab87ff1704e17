"""Training of the predictor: LaneGCN's loss, the loop, checkpoints with strict loading.

Loss (LaneGCN ``PredLoss``), over every agent with at least one valid future step: the best mode is
the one whose position at the agent's last valid future step is closest to the truth; regression =
smooth-L1 of the best mode over the valid steps; classification (``cls_loss``) = LaneGCN's max-margin, for
each other mode k with ``d_k - d_best > cls_ignore`` and ``d_best < cls_threshold``:
``max(0, margin - (s_best - s_k))``, or cross-entropy of the mode scores with the best mode as the class.

One optimisation step is :func:`train_step` (the loop and ``attnimp bench model`` share it).

Checkpoint (a ``torch.save`` dict): ``format`` = "attnimp-predictor", ``format_version``
(:data:`FORMAT_VERSION`), ``model_config``, ``train_config``, ``state_dict``, ``optimizer``,
``scheduler``, ``epoch`` (completed), ``metrics`` (the last validation), ``best`` (best validation
ego minFDE6 [m]) and ``history`` (per-epoch metrics). :func:`load_checkpoint` refuses anything else
with one line.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from attnimp_sumo.common import config as cfgmod
from attnimp_sumo.common.config import ModelConfig, TrainConfig
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model.batch import Batch, collate
from attnimp_sumo.model.checkpoints import dataset_networks, read_checkpoint, save_checkpoint
from attnimp_sumo.model.network import ModelOutput, Predictor, build_model
from attnimp_sumo.model.pairs import BranchPool, pair_loss

SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints"

# ------------------------------------------------------------------------------------------------- loss


def prediction_loss(out: ModelOutput, batch: Batch, cfg: TrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """LaneGCN's loss (see the module docstring): returns (loss, {"cls", "reg", "loss"} as floats)."""
    valid = batch.fut_valid  # (A, F)
    f = valid.shape[1]
    # last valid step of each agent: valid + a tiny ramp makes argmax pick the last True
    ramp = valid.float() + 0.1 * torch.arange(f, dtype=torch.float32) / f
    last_val, last = ramp.max(1)
    has = last_val > 1.0
    traj, logits, gt, valid = out.traj[has], out.mode_logits[has], batch.fut_xy[has], valid[has]
    last = last[has]
    rows = torch.arange(traj.shape[0])
    end = traj[rows, :, last]  # (A', K, 2)
    dist = (end - gt[rows, last][:, None, :]).norm(dim=-1)  # (A', K)
    min_dist, best = dist.min(1)
    if cfg.cls_loss == "cross_entropy":  # every agent: the best mode is the class
        cls = F.cross_entropy(logits, best) if rows.numel() else logits.sum() * 0.0
    else:  # max-margin between the best mode and the clearly worse ones
        mgn = logits[rows, best][:, None] - logits  # (A', K)
        sel = (min_dist < cfg.cls_threshold)[:, None] & (dist - min_dist[:, None] > cfg.cls_ignore)
        mgn = mgn[sel]
        cls = (cfg.cls_margin - mgn[mgn < cfg.cls_margin]).sum() / max(1, int(sel.sum()))
    # regression: smooth-L1 on the best mode, valid steps only
    reg_err = F.smooth_l1_loss(traj[rows, best][valid], gt[valid], reduction="sum")
    reg = reg_err / max(1, int(valid.sum()))
    loss = cfg.cls_weight * cls + cfg.reg_weight * reg
    return loss, {"loss": float(loss.detach()), "cls": float(cls.detach()), "reg": float(reg.detach())}


# ---------------------------------------------------------------------------------------------- metrics


def displacement_metrics(traj: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                         horizon: int, miss_threshold: float = 2.0) -> dict[str, float]:
    """minADE_K, minFDE_K, ADE_1, FDE_1 [m] and miss rate at step ``horizon`` (1-based: 30 = 3.0 s) over the
    agents valid at that step; ADE is the mean over their valid steps up to it. traj (A, K, F, 2), logits
    (A, K), gt (A, F, 2), valid (A, F). Returns also ``count`` (agents scored)."""
    h = horizon
    ok = valid[:, h - 1]
    traj, logits, gt, v = traj[ok, :, :h], logits[ok], gt[ok, :h], valid[ok, :h].float()
    n = int(ok.sum())
    if n == 0:
        return {"minADE": math.nan, "minFDE": math.nan, "ADE1": math.nan, "FDE1": math.nan, "miss": math.nan,
                "count": 0}
    err = (traj - gt[:, None]).norm(dim=-1)  # (n, K, h)
    ade = (err * v[:, None]).sum(-1) / v.sum(-1)[:, None]  # (n, K)
    fde = err[:, :, -1]
    top = logits.argmax(1)
    rows = torch.arange(n)
    min_fde = fde.min(1).values
    return {
        "minADE": float(ade.min(1).values.mean()), "minFDE": float(min_fde.mean()),
        "ADE1": float(ade[rows, top].mean()), "FDE1": float(fde[rows, top].mean()),
        "miss": float((min_fde > miss_threshold).float().mean()), "count": n,
    }


@torch.no_grad()
def validate(model: Predictor, scenes: Sequence[Scene], cfg: TrainConfig, batch_size: int) -> dict[str, float]:
    """Mean loss and the ego's minADE6 / minFDE6 at the full horizon over ``scenes``."""
    model.eval()
    tot, n, ego = 0.0, 0, {"minADE": [], "minFDE": [], "ADE1": [], "FDE1": []}
    for i in range(0, len(scenes), batch_size):
        b = collate(scenes[i: i + batch_size])
        out = model(b)
        tot += prediction_loss(out, b, cfg)[1]["loss"] * b.num_scenes
        n += b.num_scenes
        e = b.ego_index
        m = displacement_metrics(out.traj[e], out.mode_logits[e], b.fut_xy[e], b.fut_valid[e], b.fut_xy.shape[1])
        for k in ego:
            ego[k].append(m[k] * m["count"])
    return {"val_loss": tot / max(1, n), "val_ego_minADE6": sum(ego["minADE"]) / max(1, n),
            "val_ego_minFDE6": sum(ego["minFDE"]) / max(1, n), "val_ego_ADE1": sum(ego["ADE1"]) / max(1, n),
            "val_ego_FDE1": sum(ego["FDE1"]) / max(1, n), "val_scenes": n}


# ------------------------------------------------------------------------------------------------ loop


def _scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig, steps_per_epoch: int) -> Any:
    total = cfg.epochs * steps_per_epoch
    if cfg.lr_schedule == "cosine":
        fin = cfg.lr_final_factor

        def factor(step: int) -> float:
            return fin + (1 - fin) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(1, total)))
    elif cfg.lr_schedule == "step":
        bounds = [e * steps_per_epoch for e in cfg.lr_step_epochs]

        def factor(step: int) -> float:
            return 0.1 ** sum(step >= b for b in bounds)
    else:
        def factor(step: int) -> float:
            return 1.0
    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def train_step(model: Predictor, opt: torch.optim.Optimizer, batch: Batch, cfg: TrainConfig,
               pairs: Sequence[tuple[int, int]] = ()) -> dict[str, float]:
    """Forward (under bfloat16 autocast when ``cfg.precision`` says so), loss (plus the paired difference term
    over ``pairs`` when ``cfg.pair_weight`` or ``cfg.pair_log_weight`` is set), backward, clip, Adam step."""
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision == "bfloat16"):
        out = model(batch)
    loss, stats = prediction_loss(out, batch, cfg)
    if pairs and (cfg.pair_weight or cfg.pair_log_weight or cfg.pair_rank_weight):
        extra, pstats = pair_loss(out, batch, pairs, cfg)
        loss = loss + extra
        stats = {**stats, **pstats, "loss": float(loss.detach())}
    opt.zero_grad()
    loss.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    return stats


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The scene order of one epoch: a permutation fixed by (seed, epoch)."""
    return np.random.default_rng([seed, epoch]).permutation(n)


def resolve_init(name: str) -> Path:
    """``train.init_checkpoint``: a path, or the name of a shipped checkpoint (``lanegcn``, ``transformer``)."""
    p = Path(name)
    if p.is_file():
        return p
    shipped = SHIPPED / f"{name.removesuffix('.pt')}.pt"
    if shipped.is_file() and "/" not in name:
        return shipped
    raise ValueError(f"train.init_checkpoint: {name} is neither a file nor a shipped checkpoint "
                     f"({', '.join(sorted(q.stem for q in SHIPPED.glob('*.pt') if q.stem != 'supervised'))})")


def fit(model_cfg: ModelConfig, train_cfg: TrainConfig, train_scenes: Sequence[Scene],
        val_scenes: Sequence[Scene], out_dir: str | Path, resume: bool = False,
        progress: bool = True, pool: BranchPool | None = None) -> dict[str, Any]:
    """Train, validating after every epoch; writes ``last.pt`` and ``best.pt`` (lowest validation ego
    minFDE6, or training loss when there is no validation split) and ``metrics.json`` in ``out_dir``.

    ``pool``: the groups of ``train_cfg.branch_datasets`` (:func:`attnimp_sumo.model.pairs.load_pool`); each
    step adds ``branch_groups`` of them, drawn by (seed, epoch, step) so a resumed run draws the same.
    With ``resume``, continue from ``out_dir/last.pt`` (its model and train config must equal these).
    Returns the final summary (also in metrics.json).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not train_scenes:
        raise ValueError("train: the training split is empty")
    if (train_cfg.branch_datasets or train_cfg.branch_groups) and pool is None:
        raise ValueError("train: [train] branch_datasets / branch_groups are set; fit needs their pool "
                         "(pairs.load_pool)")
    nets = (dataset_networks(train_cfg.dataset, train_cfg.train_split, train_cfg.val_split)
            if train_cfg.dataset else None)  # recorded in every checkpoint: the maps it saw
    torch.manual_seed(train_cfg.seed)
    model = build_model(model_cfg, seed=train_cfg.seed)
    if train_cfg.init_checkpoint and not resume:
        init, _ = read_checkpoint(resolve_init(train_cfg.init_checkpoint), expected=model_cfg)
        model.load_state_dict(init.state_dict())
    opt = torch.optim.Adam(model.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    per_step = train_cfg.main_per_step
    steps = math.ceil(len(train_scenes) / per_step)
    sched = _scheduler(opt, train_cfg, steps)
    start, best, history, elapsed0, partial = 0, math.inf, [], 0.0, None
    if resume:
        last = out / "last.pt"
        model_l, ck = read_checkpoint(last, expected=model_cfg)
        try:  # compared as configs: a field added since (its default is the old behaviour) does not block it
            same = cfgmod.from_dict(TrainConfig, ck.get("train_config") or {}, "train_config") == train_cfg
        except ValueError:
            same = False
        if not same:
            raise ValueError(f"{last}: was trained with another [train] config; resume needs the same one")
        model.load_state_dict(model_l.state_dict())
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start, best, history = int(ck["epoch"]), float(ck["best"]), list(ck["history"])
        elapsed0 = float(history[-1]["elapsed_s"]) if history else 0.0
        partial = ck.get("partial")
        if partial:
            elapsed0 = float(partial["elapsed_s"])
    t_start = time.perf_counter() - elapsed0
    stopped_early = bool(history) and history[-1].get("stop_reason") == "plateau"
    if stopped_early:  # a run that ended on a plateau is finished; resuming it trains no further
        tqdm.write(f"train: {out / 'last.pt'} stopped on a plateau after epoch {start}; nothing to resume")
    for epoch in range(start, train_cfg.epochs if not stopped_early else start):
        model.train()
        order = epoch_order(len(train_scenes), train_cfg.seed, epoch)
        sums = {"loss": 0.0, "cls": 0.0, "reg": 0.0, "pair_vec": 0.0, "pair_log": 0.0, "pair_rank": 0.0}
        n, first = 0, 0
        if partial and epoch == start:  # a mid-epoch resume: the steps done are skipped, their sums kept
            sums, n, first = {**sums, **partial["sums"]}, int(partial["n"]), int(partial["step"])
        saved_at = time.perf_counter()
        bar = tqdm(range(first, steps), desc=f"epoch {epoch + 1}/{train_cfg.epochs}", disable=not progress,
                   leave=False, unit="batch", initial=first, total=steps)
        for s in bar:
            idx = order[s * per_step: (s + 1) * per_step]
            scenes = [train_scenes[i] for i in idx]
            pairs: list[tuple[int, int]] = []
            if pool is not None:
                extra, pairs = pool.draw(np.random.default_rng([train_cfg.seed, epoch, s, 1]),
                                         train_cfg.branch_groups, train_cfg.branches_per_group)
                pairs = [(a + len(scenes), b + len(scenes)) for a, b in pairs]
                scenes += extra
            batch = collate(scenes)
            stats = train_step(model, opt, batch, train_cfg, pairs)
            sched.step()
            if not math.isfinite(stats["loss"]):
                raise ValueError(f"train: the loss became {stats['loss']} at epoch {epoch + 1} step {s + 1}; "
                                 f"lower train.lr")
            for k in sums:
                sums[k] += stats.get(k, 0.0) * len(scenes)
            n += len(scenes)
            bar.set_postfix(loss=f"{sums['loss'] / n:.3f}")
            if train_cfg.checkpoint_every > 0 and time.perf_counter() - saved_at >= train_cfg.checkpoint_every \
                    and s + 1 < steps:
                save_checkpoint(out / "last.pt", model, train_cfg, opt, sched, epoch, history[-1] if history else {},
                                best, history, partial={"step": s + 1, "sums": sums, "n": n,
                                                        "elapsed_s": time.perf_counter() - t_start},
                                networks=nets)
                saved_at = time.perf_counter()
        bar.close()
        rec: dict[str, Any] = {"epoch": epoch + 1, **{f"train_{k}": v / n for k, v in sums.items()},
                               "lr": sched.get_last_lr()[0]}
        if val_scenes:
            rec.update(validate(model, val_scenes, train_cfg, max(train_cfg.batch_size, 32)))
            score = rec["val_ego_minFDE6"]
        else:
            score = rec["train_loss"]
        rec["elapsed_s"] = time.perf_counter() - t_start
        history.append(rec)
        is_best = score < best
        if score < best - train_cfg.min_improvement or not history[:-1]:
            rec["plateau_epochs"] = 0
        else:
            rec["plateau_epochs"] = int(history[-2].get("plateau_epochs", 0)) + 1
        best = min(best, score)
        timed_out = train_cfg.time_limit > 0 and rec["elapsed_s"] >= train_cfg.time_limit
        plateau = train_cfg.patience > 0 and rec["plateau_epochs"] >= train_cfg.patience
        stop = (timed_out or plateau) and epoch + 1 < train_cfg.epochs
        rec["stopped_early"] = stop
        rec["stop_reason"] = ("plateau" if plateau else "time_limit") if stop else ""
        save_checkpoint(out / "last.pt", model, train_cfg, opt, sched, epoch + 1, rec, best, history, networks=nets)
        if is_best:
            save_checkpoint(out / "best.pt", model, train_cfg, None, None, epoch + 1, rec, best, history,
                            networks=nets)
        msg = " ".join(f"{k}={v:.4g}" for k, v in rec.items() if isinstance(v, float))
        tqdm.write(f"epoch {epoch + 1}: {msg}{' (best)' if is_best else ''}")
        if stop:
            stopped_early = True
            why = (f"no improvement of the validation score by {train_cfg.min_improvement} for "
                   f"{train_cfg.patience} epochs" if rec["stop_reason"] == "plateau"
                   else f"time limit of {train_cfg.time_limit:.0f} s reached")
            tqdm.write(f"train: {why}; stopped after epoch {epoch + 1}")
            break
    summary = {"epochs_done": len(history), "best": best, "stopped_early": stopped_early,
               "elapsed_s": history[-1]["elapsed_s"] if history else 0.0, "history": history,
               "train_scenes": len(train_scenes), "val_scenes": len(val_scenes)}
    cfgmod.atomic_write_bytes(out / "metrics.json", json.dumps(summary, indent=2).encode())
    return summary
