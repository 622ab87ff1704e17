"""``attnimp report``: the correlation report from scores and counterfactuals files."""

from __future__ import annotations

import argparse

from attnimp_sumo.cli import args as args_
from attnimp_sumo.common import config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="the correlation report (HTML + Markdown + PNG + CSV) from scores and counterfactuals",
        description=(
            "Join the scores of `attnimp score` with the branches of `attnimp counterfactual` on the scene and the "
            "removed agent, and write REPORT_DIR/index.html (one self-contained page), report.md, figures/*.png and "
            "tables/*.csv: the paper's Table 1-3 model-side and against the simulation, every scorer against the "
            "simulated ground truth, breakdowns and a gallery. Every correlation has a 95% bootstrap interval over "
            "blocks of scenes ([report] block_seconds) and its number of scenes. --second-truth adds a section setting "
            "this report's headline beside another report's (e.g. deterministic drivers vs driver noise)."),
    )
    p.add_argument("--scores", action="append", required=True, metavar="SCORES_PARQUET",
                   help="a scores.parquet (repeat for several, e.g. one per A2A kind)")
    p.add_argument("--counterfactuals", action="append", required=True, metavar="CF_DIR",
                   help="a counterfactuals folder holding counterfactuals.parquet (repeat for several)")
    p.add_argument("--out", required=True, metavar="REPORT_DIR", help="the report folder (new, empty, or an old report)")
    p.add_argument("--bootstrap", type=int, default=None, help="bootstrap resamples of scenes (default 1000)")
    p.add_argument("--seed", type=args_.non_negative_int, default=None, help="seed of the bootstrap (default 0)")
    p.add_argument("--dataset", default=None, metavar="DATASET_DIR",
                   help="optional: a dataset folder (`attnimp dataset build`) to draw lanes in the gallery")
    p.add_argument("--second-truth", default=None, metavar="REPORT_DIR",
                   help="optional: another report folder of the same scenarios simulated another way (e.g. with driver "
                        "noise); its headline is set beside this one's")
    p.add_argument("--external", action="append", default=None, metavar="FILE",
                   help="optional: an external results table (Parquet/CSV, docs/av2.md): score_<name> per track (joins every "
                        "scorer table) or K trajectories per exported scenario (the robustness and model-vs-sim tables); "
                        "repeat for several; needs --export")
    p.add_argument("--export", default=None, metavar="EXPORT_DIR",
                   help="the `attnimp export-av2` folder whose ids the --external files use")
    p.add_argument("--config", default=None, metavar="FILE", help="TOML with a [report] section (see analysis.report.ReportConfig)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from analysis.report import build_report
    from attnimp_sumo.common.config import ReportConfig

    data = config.read_config(args.config, ("report",))
    cfg = config.load_section(ReportConfig, data, "report")
    over = {k: v for k, v in (("bootstrap", args.bootstrap), ("seed", args.seed)) if v is not None}
    if over:
        cfg = config.from_dict(ReportConfig, {**config.to_dict(cfg), **over}, "report")
    index = build_report(args.scores, args.counterfactuals, args.out, cfg, args.dataset, args.second_truth,
                         args.external, args.export)
    print(f"report: {index}")
    return 0
