"""``attnimp dataset build``: run folders -> ego-centric scene shards for the model; ``attnimp dataset branches``:
counterfactual branches (recorded with ``record_agents``) -> the same kind of dataset (scenes/branches.py)."""

from __future__ import annotations

import argparse
import json
import sys

from attnimp_sumo.common.config import (
    HorizonConfig,
    SceneConfig,
    load_section,
    read_config,
    to_dict,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dataset", help="build ego-centric scene datasets from recorded runs",
        description="Scene datasets: the scenes of recorded runs as ego-centric arrays (history, future, "
                    "lane graph) in shards on disk.",
    )
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION")
    b = dsub.add_parser(
        "build", help="turn every scene of each run's scenes.parquet into arrays",
        description="Build every scene listed in each RUN_DIR/scenes.parquet (agents within the radius of the "
                    "ego, 21 history + 80 future steps with valid masks, the lane graph within the radius "
                    "with dilated successor edges, all in the ego frame) and write DATASET_DIR: "
                    "shard-NNNNN.npz, index.parquet (scene_id, scenario, split, shard, num_agents, "
                    "num_nodes), config.toml and build_report.json (scenes skipped, by reason). The split "
                    "of each scenario comes from RUN_DIR/scenario.toml ([scenario] split, default test).",
    )
    b.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders written by `attnimp simulate`")
    b.add_argument("--out", required=True, metavar="DATASET_DIR",
                   help="new (or empty) output folder; written beside it under a temporary name, then renamed")
    defaults = "; ".join(f"[{name}] " + ", ".join(f"{k} = {v}" for k, v in to_dict(cfg).items())
                         for name, cfg in (("horizon", HorizonConfig()), ("scene", SceneConfig())))
    b.add_argument("--config", metavar="FILE",
                   help=f"TOML with any of these sections (defaults: {defaults}; [dataset] shard_size = 256). "
                        "Units: steps of the run's step length; radius and lane_segment_length [m]. The dataset's "
                        "config.toml is a valid --config.")
    b.add_argument("--shard-size", type=int, default=None,
                   help="scenes per shard file (default 256, or [dataset] shard_size of --config)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_build)
    br = dsub.add_parser(
        "branches", help="turn counterfactual branches into scenes (training / evaluation data)",
        description="Turn each branch of CF_DIR/counterfactuals.parquet (made by `attnimp counterfactual` with "
                    "[counterfactual] record_agents = true) into a scene: its factual scene from --dataset with "
                    "the deleted agent(s) absent from history and future and every other agent's future as it "
                    "drove in the branch (scenes/branches.py). Scene ids are <factual scene id>#<branch>[:<removed "
                    "id>] (e.g. ...#loo:car3, ...#remove_all, ...#control); each inherits its factual scene's "
                    "split. Writes DATASET_DIR like `dataset build` (shards, index.parquet with factual_scene_id, "
                    "branch, removed_ids, config.toml recording the sources, build_report.json). Branches whose "
                    "factual scene is not in --dataset are skipped and listed in DATASET_DIR/missing_factual.txt.",
    )
    br.add_argument("cf_dirs", nargs="+", metavar="CF_DIR", help="folders written by `attnimp counterfactual`")
    br.add_argument("--dataset", required=True, metavar="FACTUAL_DATASET",
                    help="the dataset built (`attnimp dataset build`) from the same run folders")
    br.add_argument("--out", required=True, metavar="DATASET_DIR",
                    help="new (or empty) output folder; written beside it under a temporary name, then renamed")
    br.add_argument("--branches", default="loo,remove_all,control", metavar="KINDS",
                    help="comma-separated branch kinds: control, control2, placebo, loo, remove_all, set (every "
                         "set:<name>) or set:<name> (default loo,remove_all,control)")
    br.add_argument("--shard-size", type=int, default=None,
                    help="scenes per shard file (default: the factual dataset's shard_size)")
    br.add_argument("--quiet", action="store_true", help="no progress bar")
    br.set_defaults(func=_branches)
    i = dsub.add_parser("info", help="scenes per split and scenario of a dataset",
                        description="Print, per split and scenario, the number of scenes and the mean / max "
                                    "number of agents and lane nodes of a dataset built by `dataset build`.")
    i.add_argument("dataset", metavar="DATASET_DIR")
    i.set_defaults(func=_info)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _build(args: argparse.Namespace) -> int:
    from attnimp_sumo.scenes.dataset import build_dataset

    data = read_config(args.config, ("horizon", "scene", "dataset"))
    horizon = load_section(HorizonConfig, data, "horizon")
    scene_cfg = load_section(SceneConfig, data, "scene")
    ds = data.get("dataset", {})
    # features, and a branch dataset's provenance: what a build wrote, for the record
    unknown = sorted(set(ds) - {"shard_size", "features", *_BRANCH_RECORD})
    if unknown:
        raise ValueError(f"{args.config}: [dataset] unknown key(s) {unknown}; expected shard_size (and features, ignored)")
    shard_size = args.shard_size if args.shard_size is not None else int(ds.get("shard_size", 256))
    report = build_dataset(args.runs, args.out, horizon=horizon, scene_cfg=scene_cfg, shard_size=shard_size,
                           progress=not args.quiet)
    skipped = sum(report["skipped"].values())
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(report["skipped"].items())) or "none"
    print(f"{args.out}: {report['built']} scenes in {report['shards']} shards; skipped {skipped} ({reasons}); "
          f"{report['scenes_per_second']} scenes/s", file=sys.stderr)
    print(json.dumps(report["stats"]))
    return 0


#: The [dataset] keys `dataset branches` writes into its config.toml (ignored by `dataset build --config`).
_BRANCH_RECORD = ("kind", "factual_dataset", "counterfactuals", "branches")


def _branches(args: argparse.Namespace) -> int:
    from attnimp_sumo.scenes.branch_dataset import build_branch_dataset

    report = build_branch_dataset(args.cf_dirs, args.dataset, args.out, branches=args.branches,
                                  shard_size=args.shard_size, progress=not args.quiet)
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(report["branches"].items()))
    skipped = sum(report["skipped"].values())
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(report["skipped"].items())) or "none"
    print(f"{args.out}: {report['built']} branch scenes ({kinds}) of {report['factual_scenes']} factual scenes in "
          f"{report['shards']} shards; skipped {skipped} ({reasons}); "
          f"{report['seconds_per_1000_branches']} s per 1,000 branches", file=sys.stderr)
    miss = report["missing_factual"]
    if miss["scenes"]:
        why = ", ".join(f"{k}: {v}" for k, v in sorted(miss["why"].items()))
        print(f"warning: skipped {miss['branches']} branches of {miss['scenes']} scene(s) whose factual scene is not "
              f"in {args.dataset} ({why}), e.g. {', '.join(miss['first'][:3])}; all listed in "
              f"{args.out}/{miss['file']}", file=sys.stderr)
    return 0


def _info(args: argparse.Namespace) -> int:
    from attnimp_sumo.scenes.shards import read_index

    idx = read_index(args.dataset)
    if idx.empty:
        print(f"{args.dataset}: no scenes")
        return 0
    g = idx.groupby(["split", "scenario"]).agg(
        scenes=("scene_id", "size"), agents_mean=("num_agents", "mean"), agents_max=("num_agents", "max"),
        nodes_mean=("num_nodes", "mean"), nodes_max=("num_nodes", "max"))
    print(g.round(1).to_string())
    return 0
