"""``attnimp dataset build``: run folders -> ego-centric scene shards for the model."""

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
    unknown = sorted(set(ds) - {"shard_size", "features"})  # features: what a build wrote, for the record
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
