"""``attnimp evaluate``: a checkpoint's displacement metrics next to simple baselines."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from attnimp_sumo.common.config import EvaluateConfig
from attnimp_sumo.common.files import check_writable, refuse_occupied


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="displacement metrics of a checkpoint vs constant-velocity baselines",
        description="minADE6, minFDE6, ADE1, FDE1 and miss rate (minFDE6 > 2 m) at 3 s and 8 s, for the ego "
                    "and for all agents (valid-masked), of a checkpoint and of constant-velocity (cv), "
                    "constant-acceleration (ca) and constant-speed-along-lane (cv_lane) baselines on the same "
                    "scenes. Prints a table; writes OUT/metrics.json and OUT/config.toml.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a .pt written by `attnimp train`")
    p.add_argument("--dataset", required=True, metavar="DATASET_DIR", help="a dataset folder")
    p.add_argument("--split", default=None, help="dataset split (default: test, or [evaluate] split)")
    p.add_argument("--max-scenes", type=int, default=None, help="first N scenes of the split (0 = all)")
    p.add_argument("--out", required=True, metavar="DIR", help="new (or empty) output folder")
    p.add_argument("--config", default=None, metavar="FILE", help="TOML with an [evaluate] section")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.model.checkpoints import check_inputs, read_checkpoint
    from attnimp_sumo.model.evaluate import evaluate_scenes, format_table
    from attnimp_sumo.scenes.shards import load_dataset

    data = cfgmod.read_config(args.config, ("evaluate",))
    cfg = cfgmod.load_section(EvaluateConfig, data, "evaluate")
    if args.split is not None:
        cfg = dataclasses.replace(cfg, split=args.split)
    if args.max_scenes is not None:
        cfg = dataclasses.replace(cfg, max_scenes=args.max_scenes)
    out = Path(args.out)
    refuse_occupied(out)
    check_writable(out)
    torch.set_num_threads(max(1, args.threads))
    model, ck = read_checkpoint(args.checkpoint)
    check_inputs(model.cfg, args.dataset)
    scenes = load_dataset(args.dataset, split=cfg.split)
    if cfg.max_scenes:
        scenes = scenes[: cfg.max_scenes]
    if not scenes:
        raise ValueError(f"{args.dataset}: no scenes in split {cfg.split!r}")
    result = evaluate_scenes(model, scenes, cfg.batch_size, baselines=cfg.baselines, progress=not args.quiet)
    result.update({"checkpoint": str(Path(args.checkpoint).resolve()), "dataset": str(Path(args.dataset).resolve()),
                   "split": cfg.split, "a2a_kind": model.cfg.a2a_kind})
    out.mkdir(parents=True, exist_ok=True)
    cfgmod.atomic_write_bytes(out / "metrics.json", json.dumps(result, indent=2).encode())
    cfgmod.write_config(out / "config.toml", {"evaluate": cfg, "model": model.cfg,
                                              "run": {"checkpoint": result["checkpoint"], "dataset": result["dataset"]}})
    print(f"{args.checkpoint} ({model.cfg.a2a_kind}) on {len(scenes)} scenes of {args.dataset} [{cfg.split}]:")
    print(format_table(result))
    print(f"evaluate: wrote {out / 'metrics.json'}", file=sys.stderr)
    return 0
