"""``attnimp demo``: the whole study end to end on the embedded default."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Run the whole study on the embedded default and print where the report is: generate a small suite of
urban scenarios (one per family) and import a short stretch of the embedded Bologna Pasubio scenario,
simulate them, build ego-centric scenes, score every vehicle's importance with the shipped checkpoints
(both A2A kinds), re-simulate about a hundred scenes with every vehicle deleted in turn, and write the
correlation report (OUT/report/index.html, report.md, figures/, tables/).

Each stage runs as its own process and writes atomically; rerunning the same command resumes a killed
demo where it stopped. --smallest runs the same chain on a handful of scenes (what CI runs). Bologna
Pasubio is the study's one scenario entry (pasubio = true); a study of your own scenarios is
`attnimp experiment` with a study TOML (attnimp_sumo/configs/my-city.toml).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole study end to end on the embedded default",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="attnimp-demo", metavar="DIR",
                   help="work folder (default: ./attnimp-demo; resumed when it exists)")
    p.add_argument("--smallest", action="store_true", help="a handful of scenes, one checkpoint (CI's setting)")
    p.add_argument("--train", action="store_true",
                   help="train a small model first (config 'demo') instead of using the shipped checkpoints")
    p.add_argument("--config", metavar="FILE", help="a study TOML ([study] with its [[study.scenario]] entries, "
                   "[sim] [horizon] [sampling] [scene]; see attnimp_sumo/configs/my-city.toml) instead of the preset")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.pipeline import PRESETS, load_study, run_study
    from attnimp_sumo.stages import StageFailed

    study = load_study(args.config) if args.config else PRESETS["smallest" if args.smallest else "demo"]
    t = time.perf_counter()
    try:
        index = run_study(study, Path(args.out), train=args.train)
    except StageFailed as e:
        print(f"attnimp demo: {e}", file=sys.stderr)
        return 1
    print(f"attnimp demo: done in {time.perf_counter() - t:.0f} s; report: {index}")
    return 0
