"""``attnimp train``: fit the predictor on a dataset's train split, validating every epoch."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from attnimp_sumo.common.files import refuse_occupied

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def resolve_config(name: str) -> Path:
    """A config file path, or the name of a shipped one (``lanegcn``, ``transformer``, ``demo``)."""
    p = Path(name)
    if p.is_file():
        return p
    shipped = CONFIG_DIR / f"{name}.toml"
    if shipped.is_file():
        return shipped
    names = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.toml")))
    raise ValueError(f"{name}: config file not found (nor a shipped config: {names})")


def evenly_spaced(items: list, n: int) -> list:
    """At most ``n`` of ``items`` spread evenly over the list (every scenario represented); 0 = all."""
    if n <= 0 or len(items) <= n:
        return items
    return [items[(i * len(items)) // n] for i in range(n)]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train the trajectory predictor",
        description="Train the LaneGCN-style predictor (A2A kind lanegcn or transformer, from [model] of the "
                    "config) on the train split of a dataset, validating on its val split after every epoch. "
                    "Writes OUT/last.pt (with optimizer state, for --resume), OUT/best.pt (lowest validation "
                    "ego minFDE6), OUT/metrics.json (per-epoch history) and OUT/config.toml (the resolved "
                    "[model] and [train]). A fixed train.seed gives the same run.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--config", default="lanegcn", metavar="FILE",
                   help="TOML with [model] and [train] sections, or a shipped config name "
                        "(lanegcn, transformer, demo)")
    p.add_argument("--out", required=True, metavar="DIR", help="new (or empty) output folder")
    p.add_argument("--dataset", default=None, metavar="DATASET_DIR", help="overrides [train] dataset")
    p.add_argument("--branches", nargs="+", default=None, metavar="BRANCH_DATASET",
                   help="overrides [train] branch_datasets: branch datasets (`attnimp dataset branches`) of the "
                        "simulator's counterfactuals, mixed into every step ([train] branch_groups, "
                        "branches_per_group, pair_weight)")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="overrides [train] init_checkpoint: start from these weights (a path or a shipped name)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt (same config)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (1 is fastest for these small tensors on a shared CPU)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def native_bfloat16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX): the first line of flags of
    ``cpuinfo`` says. True where it cannot be read (not Linux): no warning without evidence."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.partition(":")[2].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        return True
    return True


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.common.config import ModelConfig, TrainConfig
    from attnimp_sumo.model.checkpoints import check_inputs
    from attnimp_sumo.model.pairs import factual_dataset_of, load_pool
    from attnimp_sumo.model.train import fit, resolve_init
    from attnimp_sumo.scenes.shards import detach, load_dataset, read_index

    cfg_path = resolve_config(args.config)
    data = cfgmod.read_config(cfg_path, ("model", "train"))
    model_cfg = cfgmod.load_section(ModelConfig, data, "model")
    train_cfg = cfgmod.load_section(TrainConfig, data, "train")
    if args.dataset:
        train_cfg = dataclasses.replace(train_cfg, dataset=str(Path(args.dataset).resolve()))
    if args.branches:
        train_cfg = dataclasses.replace(train_cfg, branch_datasets=tuple(str(Path(b).resolve()) for b in args.branches))
    if args.init:
        train_cfg = dataclasses.replace(train_cfg, init_checkpoint=str(args.init))
    if not train_cfg.dataset:
        raise ValueError(f"{cfg_path}: [train] dataset is empty; give --dataset DATASET_DIR")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        refuse_occupied(out)
    from attnimp_sumo.common.files import LOCK, lock_folder, refuse_held

    if out.is_dir():
        refuse_held(out)  # a live training run on this folder: refused naming its process
    existing = sorted(q.name for q in out.iterdir() if q.name != LOCK) if out.is_dir() else []
    if args.resume:
        if not (out / "last.pt").is_file():
            raise ValueError(f"{out}: nothing to resume (no last.pt)")
        old = cfgmod.read_toml(out / "config.toml") if (out / "config.toml").is_file() else {}
        # compared as configs, so a field added since (its default is the old behaviour) does not block a resume
        if old and (cfgmod.load_section(ModelConfig, old, "model") != model_cfg
                    or cfgmod.load_section(TrainConfig, old, "train") != train_cfg):
            raise ValueError(f"{out}/config.toml: differs from the config given now; resume needs the same config")
    elif existing:
        refuse_occupied(out, hint=" (a training run: add --resume to continue it)" if "last.pt" in existing else "")
    if args.threads < 1:
        raise ValueError(f"--threads: expected >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    if train_cfg.precision == "bfloat16" and not native_bfloat16():
        print("train: warning: [train] precision = \"bfloat16\" on a CPU without native bfloat16 (no avx512_bf16 "
              "or amx_bf16 in /proc/cpuinfo): autocast then trains several times slower than float32 (8x on an "
              "AVX2 CPU, `attnimp bench model --precision float32` measures it); set precision = \"float32\"",
              file=sys.stderr)

    index = read_index(train_cfg.dataset)
    check_inputs(model_cfg, train_cfg.dataset)
    for b in train_cfg.branch_datasets:
        factual_dataset_of(b)  # a branch dataset whose factual dataset is there, or one line
        check_inputs(model_cfg, b)
    if train_cfg.init_checkpoint:
        resolve_init(train_cfg.init_checkpoint)
    if train_cfg.branch_groups and not train_cfg.branch_datasets:
        raise ValueError(f"{cfg_path}: [train] branch_groups = {train_cfg.branch_groups} but no branch dataset; give "
                         f"--branches BRANCH_DATASET... (made by `attnimp dataset branches`)")
    splits = set(index["split"])
    if train_cfg.train_split not in splits:
        raise ValueError(f"{train_cfg.dataset}: no scenes of split {train_cfg.train_split!r} (has {sorted(splits)})")
    train = load_dataset(train_cfg.dataset, split=train_cfg.train_split)
    val = load_dataset(train_cfg.dataset, split=train_cfg.val_split) if train_cfg.val_split in splits else []
    if 0 < train_cfg.max_train_scenes < len(train):  # copies, so the unused shards are freed
        train = [detach(s) for s in evenly_spaced(train, train_cfg.max_train_scenes)]
    if 0 < train_cfg.max_val_scenes < len(val):
        val = [detach(s) for s in evenly_spaced(val, train_cfg.max_val_scenes)]
    h, f = train[0].history_len, train[0].future_len
    if (h, f) != (model_cfg.history_steps, model_cfg.future_steps):
        raise ValueError(f"{train_cfg.dataset}: scenes have {h} history / {f} future steps, [model] expects "
                         f"{model_cfg.history_steps} / {model_cfg.future_steps}")
    pool = load_pool(train_cfg.branch_datasets, split=train_cfg.train_split) if train_cfg.branch_datasets else None
    out.mkdir(parents=True, exist_ok=True)
    lock = lock_folder(out)  # held until this process ends: a second `train` on this folder is refused
    if not args.resume and any(q.name != LOCK for q in out.iterdir()):
        refuse_occupied(out)  # another run started here meanwhile
    cfgmod.write_config(out / "config.toml", {"model": model_cfg, "train": train_cfg})
    print(f"train: {len(train)} train / {len(val)} val scenes from {train_cfg.dataset}; a2a_kind "
          f"{model_cfg.a2a_kind}; {train_cfg.epochs} epochs -> {out}", file=sys.stderr)
    try:
        summary = fit(model_cfg, train_cfg, train, val, out, resume=args.resume, progress=not args.quiet, pool=pool)
    finally:
        (out / LOCK).unlink(missing_ok=True)
        os.close(lock)
    last = summary["history"][-1] if summary["history"] else {}
    print(f"train: done in {summary['elapsed_s']:.0f} s, {summary['epochs_done']} epochs; best validation "
          f"score {summary['best']:.3f}; last {', '.join(f'{k}={v:.3f}' for k, v in last.items() if isinstance(v, float))}"
          f"; checkpoints {out / 'best.pt'}, {out / 'last.pt'}", file=sys.stderr)
    return 0
