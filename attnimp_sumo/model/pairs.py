"""Training on the simulator's counterfactuals: the pool of (factual scene, its branch scenes) and the paired
difference loss (docs/DESIGN.md, training on the simulator's counterfactuals). Torch and numpy; the scenes
come from datasets on disk (``attnimp dataset branches``), never from the simulator.

A *group* is one factual scene and some of its branch scenes: the same history with vehicles deleted at t0,
and the futures every remaining vehicle then drove in the simulation. A training step draws groups at random
(:meth:`BranchPool.draw`); every scene of a group is a plain training sample (LaneGCN's loss against its own
future), and with ``pair_weight`` / ``pair_log_weight`` each (factual, branch) pair adds
:func:`pair_loss`: the model's predicted *change* of the ego's future against the simulated change.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import TrainConfig, read_toml
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model.batch import Batch
from attnimp_sumo.model.network import ModelOutput

#: The branches a group draws from (the controls equal their factual scene; placebos do not change the ego).
TRAIN_BRANCHES = (schemas.LOO, schemas.REMOVE_ALL)


@dataclasses.dataclass
class BranchPool:
    """The factual scenes that have branches, and per factual scene its branch scenes (``TRAIN_BRANCHES``)."""

    factual: list[Scene]
    branches: list[list[Scene]]
    sources: list[str]

    def __len__(self) -> int:
        return len(self.factual)

    @property
    def num_branches(self) -> int:
        return sum(len(b) for b in self.branches)

    def draw(self, rng: np.random.Generator, groups: int, per_group: int) -> tuple[list[Scene], list[tuple[int, int]]]:
        """``groups`` factual scenes drawn without replacement, each followed by ``per_group`` of its branches
        (without replacement; all of them when it has fewer). Returns the scenes and the (factual, branch)
        positions of every pair in that list."""
        pick = rng.choice(len(self.factual), size=min(groups, len(self.factual)), replace=False)
        scenes: list[Scene] = []
        pairs: list[tuple[int, int]] = []
        for g in pick:
            f = len(scenes)
            scenes.append(self.factual[g])
            br = self.branches[g]
            if per_group and br:
                for j in rng.choice(len(br), size=min(per_group, len(br)), replace=False):
                    pairs.append((f, len(scenes)))
                    scenes.append(br[j])
        return scenes, pairs


def factual_dataset_of(branch_dir: str | Path) -> Path:
    """The factual dataset a branch dataset was built from (its config's ``[dataset] factual_dataset``), or one
    ValueError line."""
    p = Path(branch_dir)
    if not (p / "index.parquet").is_file():
        raise ValueError(f"{p}: branch dataset not found (no index.parquet); make one with `attnimp dataset branches`")
    cfg = read_toml(p / "config.toml") if (p / "config.toml").is_file() else {}
    ds = cfg.get("dataset", {})
    if ds.get("kind") != "branches":
        raise ValueError(f"{p}: not a branch dataset (no [dataset] kind = \"branches\" in its config.toml); make one "
                         f"with `attnimp dataset branches`")
    f = Path(str(ds.get("factual_dataset", "")))
    if not (f / "index.parquet").is_file():
        raise ValueError(f"{p}: its factual dataset {f} (config.toml [dataset] factual_dataset) is not there")
    return f


def load_pool(branch_dirs: Sequence[str | Path], split: str = "train", quiet: bool = False) -> BranchPool:
    """The groups of the ``split`` scenes of ``branch_dirs``. A branch whose factual scene is not in its factual
    dataset is refused by id (the pair would be missing its factual half)."""
    from attnimp_sumo.scenes.shards import detach, load_dataset, read_index

    factual: dict[str, Scene] = {}
    groups: dict[str, list[Scene]] = {}
    sources = []
    for d in branch_dirs:
        fdir = factual_dataset_of(d)
        idx = read_index(d)
        if "factual_scene_id" not in idx:
            raise ValueError(f"{d}: its index.parquet has no factual_scene_id (not a branch dataset)")
        idx = idx[(idx["split"] == split) & idx["branch"].isin(TRAIN_BRANCHES)]
        if idx.empty:
            raise ValueError(f"{d}: no {'/'.join(TRAIN_BRANCHES)} branch scene of split {split!r}")
        of = dict(zip(idx["scene_id"], idx["factual_scene_id"], strict=True))
        need = set(of.values())
        listed = set(read_index(fdir)["scene_id"])
        # copies: the factual dataset may be large and the pool needs few of its scenes (views keep whole shards)
        have = {s.scene_id: detach(s) for s in load_dataset(fdir, split=split)
                if s.scene_id in need and s.scene_id in listed}
        missing = sorted(need - set(have))
        if missing:
            raise ValueError(f"{d}: {len(missing)} branch group(s) have no factual scene in {fdir}, e.g. {missing[:3]}")
        factual.update(have)
        for s in load_dataset(d, split=split):
            if s.scene_id in of:
                groups.setdefault(of[s.scene_id], []).append(s)
        sources.append(str(Path(d).resolve()))
    keys = sorted(groups)
    pool = BranchPool([factual[k] for k in keys], [groups[k] for k in keys], sources)
    if not quiet:
        print(f"train: {len(pool)} factual scenes with {pool.num_branches} branch scenes from "
              f"{len(branch_dirs)} branch dataset(s)", file=sys.stderr)
    return pool


def _norm(x: torch.Tensor) -> torch.Tensor:
    """The Euclidean norm over the last axis with a finite gradient at 0."""
    return torch.sqrt((x * x).sum(-1) + 1e-12)


def pair_loss(out: ModelOutput, batch: Batch, pairs: Sequence[tuple[int, int]], cfg: TrainConfig
              ) -> tuple[torch.Tensor, dict[str, float]]:
    """The paired difference term over ``pairs`` (positions of (factual, branch) scenes in ``batch``).

    The ego's simulated change: ``d(t) = gt_branch(t) - gt_factual(t)`` over the steps valid in both.
    The predicted change: the expected trajectory (modes weighted by their probabilities) of the branch
    scene minus the factual's. ``vec`` = smooth-L1 of the two per step, averaged; ``log`` = |log10(eps +
    matched) - log10(eps + mean_t |d(t)|)| with ``matched = sum_k p_k mean_t |branch_k(t) - factual_k(t)|``,
    the factual's probabilities p (the model side's mode-matched delta); ``rank`` (:func:`_rank_term`) ranks the
    branches of each factual scene by those log changes. Returns (pair_weight * vec + pair_log_weight * log +
    pair_rank_weight * rank, {"pair_vec", "pair_log", "pair_rank"} as floats).
    """
    if not pairs:
        z = out.traj.sum() * 0.0
        return z, {"pair_vec": 0.0, "pair_log": 0.0, "pair_rank": 0.0}
    ego = batch.ego_index
    fi = ego[torch.tensor([p[0] for p in pairs])]
    bi = ego[torch.tensor([p[1] for p in pairs])]
    valid = (batch.fut_valid[fi] & batch.fut_valid[bi]).float()  # (P, F)
    steps = valid.sum(1).clamp(min=1.0)
    sim = (batch.fut_xy[bi] - batch.fut_xy[fi]) * valid[..., None]  # (P, F, 2)
    pf = torch.softmax(out.mode_logits[fi].float(), dim=1)  # (P, K)
    pb = torch.softmax(out.mode_logits[bi].float(), dim=1)
    tf, tb = out.traj[fi].float(), out.traj[bi].float()  # (P, K, F, 2)
    mean_f = torch.einsum("pk,pkfd->pfd", pf, tf)
    mean_b = torch.einsum("pk,pkfd->pfd", pb, tb)
    pred = (mean_b - mean_f) * valid[..., None]
    vec = (F.smooth_l1_loss(pred, sim, reduction="none").sum(-1) * valid).sum(1) / steps
    matched = ((_norm(tb - tf) * valid[:, None]).sum(-1) / steps[:, None] * pf.detach()).sum(1)  # (P,)
    sim_d = (_norm(sim) * valid).sum(1) / steps
    eps = cfg.pair_eps
    lp, ls = torch.log10(eps + matched), torch.log10(eps + sim_d)
    log = (lp - ls).abs()
    vec_m, log_m = vec.mean(), log.mean()
    rank_m = _rank_term(lp, ls, [p[0] for p in pairs]) if cfg.pair_rank_weight else lp.sum() * 0.0
    loss = cfg.pair_weight * vec_m + cfg.pair_log_weight * log_m + cfg.pair_rank_weight * rank_m
    return loss, {"pair_vec": float(vec_m.detach()), "pair_log": float(log_m.detach()),
                  "pair_rank": float(rank_m.detach())}


RANK_TEMPERATURE = 0.5  # [decades] of the ranking term's softmax


def _rank_term(lp: torch.Tensor, ls: torch.Tensor, group: Sequence[int]) -> torch.Tensor:
    """ListNet over the branches of each factual scene: the cross-entropy of the softmax of the predicted log
    changes against the softmax of the simulated ones (temperature ``RANK_TEMPERATURE`` decades), averaged
    over the groups with at least two branches whose simulated changes differ (a group where all are equal
    has nothing to rank)."""
    g = torch.tensor(group)
    terms = []
    for k in torch.unique(g):
        sel = g == k
        if int(sel.sum()) < 2 or float(ls[sel].max() - ls[sel].min()) <= 0:
            continue
        target = torch.softmax(ls[sel] / RANK_TEMPERATURE, 0)
        terms.append(-(target * torch.log_softmax(lp[sel] / RANK_TEMPERATURE, 0)).sum()
                     + (target * torch.log(target.clamp(min=1e-12))).sum())  # minus the target's entropy: 0 at best
    return torch.stack(terms).mean() if terms else lp.sum() * 0.0


__all__ = ["BranchPool", "TRAIN_BRANCHES", "factual_dataset_of", "load_pool", "pair_loss"]
