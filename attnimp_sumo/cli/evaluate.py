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
                    "scenes. Prints a table; writes OUT/metrics.json and OUT/config.toml. With --counterfactuals, "
                    "also the counterfactual metrics on the simulator's branches of those scenes (leave-one-out and "
                    "remove-all): the prediction of each deletion scene against the ego's simulated future after "
                    "the deletion (ADE1, minADE6, minFDE6 vs the factual ones), and how the model's change of the "
                    "ego's prediction tracks the simulated change (Pearson raw and log10, per-scene Spearman and "
                    "precision@1, AUROC over the placebo noise floor), over all and per population; writes "
                    "OUT/counterfactuals.json and OUT/counterfactual_branches.parquet (one row per branch).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a .pt written by `attnimp train`")
    p.add_argument("--dataset", required=True, metavar="DATASET_DIR", help="a dataset folder")
    p.add_argument("--split", default=None, help="dataset split (default: test, or [evaluate] split)")
    p.add_argument("--max-scenes", type=int, default=None, help="first N scenes of the split (0 = all)")
    p.add_argument("--sample", type=int, default=0, metavar="N",
                   help="evaluate N scenes of the split spread evenly over it (every scenario represented; 0 = all)")
    p.add_argument("--out", required=True, metavar="DIR", help="new (or empty) output folder")
    p.add_argument("--config", default=None, metavar="FILE", help="TOML with an [evaluate] section")
    p.add_argument("--counterfactuals", nargs="+", default=None, metavar="CF_DIR",
                   help="folders of `attnimp counterfactual` made on this dataset's scenes (branch points, drivers "
                        "and horizon as the dataset's)")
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
    if args.sample < 0:
        raise ValueError(f"--sample: expected >= 0, got {args.sample}")
    if args.sample:
        from attnimp_sumo.cli.train import evenly_spaced

        scenes = evenly_spaced(scenes, args.sample)
    if not scenes:
        raise ValueError(f"{args.dataset}: no scenes in split {cfg.split!r}")
    branches = None
    if args.counterfactuals:
        from attnimp_sumo.model.cf_eval import read_branches

        branches = read_branches(args.counterfactuals, {s.scene_id for s in scenes})
        if not branches.by_scene:
            raise ValueError(f"--counterfactuals: no loo / remove_all branch of the {len(scenes)} evaluated scenes in "
                             f"{', '.join(args.counterfactuals)} (made on another dataset or split?)")
    result = evaluate_scenes(model, scenes, cfg.batch_size, baselines=cfg.baselines, progress=not args.quiet)
    result.update({"checkpoint": str(Path(args.checkpoint).resolve()), "dataset": str(Path(args.dataset).resolve()),
                   "split": cfg.split, "a2a_kind": model.cfg.a2a_kind, "sample": args.sample})
    cf = records = None
    if branches is not None:  # computed before anything is written: a failure leaves no half-written folder
        from attnimp_sumo.model.cf_eval import evaluate_counterfactuals, format_summary

        cf, records = evaluate_counterfactuals(model, scenes, branches, cfg.batch_size, progress=not args.quiet)
        cf.update({"checkpoint": result["checkpoint"], "dataset": result["dataset"], "split": cfg.split})
    out.mkdir(parents=True, exist_ok=True)
    if cf is not None:
        cfgmod.atomic_write_bytes(out / "counterfactuals.json", json.dumps(cf, indent=2).encode())
        from attnimp_sumo.model.cf_eval import branch_records_bytes

        cfgmod.atomic_write_bytes(out / "counterfactual_branches.parquet", branch_records_bytes(records))
    cfgmod.write_config(out / "config.toml", {"evaluate": cfg, "model": model.cfg,
                                              "run": {"checkpoint": result["checkpoint"], "dataset": result["dataset"],
                                                      "sample": args.sample,
                                                      "counterfactuals": [str(Path(c).resolve()) for c in
                                                                          args.counterfactuals or ()]}})
    cfgmod.atomic_write_bytes(out / "metrics.json", json.dumps(result, indent=2).encode())  # last: the folder is done
    print(f"{args.checkpoint} ({model.cfg.a2a_kind}) on {len(scenes)} scenes of {args.dataset} [{cfg.split}]:")
    print(format_table(result))
    if cf is not None:
        print(format_summary(cf))
        if cf["unmatched_branches"]:
            print(f"evaluate: {cf['unmatched_branches']} branch(es) remove a vehicle that is not an agent of the "
                  f"dataset's scene (counterfactuals made with another [scene]?): not evaluated", file=sys.stderr)
    print(f"evaluate: wrote {out / 'metrics.json'}", file=sys.stderr)
    return 0
