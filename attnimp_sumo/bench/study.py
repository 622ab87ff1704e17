"""``attnimp bench study CONFIG --out DIR``: run (or resume) a study and print each stage's CPU time and share."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = """\
Run the study of CONFIG (a study TOML or a preset: demo, smallest) into --out as `attnimp experiment` does
(a finished folder is only read), then print the CPU time of every stage (the stage's processes, os.wait4,
so stages side by side are not double-counted), its share, its wall time, and the shares of simulation,
re-simulation and scoring (target on a real city: simulation + re-simulation >= 75 %). The same table is
printed at the end of every study and kept in DIR/stage-times.json; a resumed study keeps the times of
the stages it skipped. Timings are printed, never asserted.
"""


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("study", help="a study's stages: CPU time and share of each",
                        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", metavar="CONFIG", help="a study TOML (e.g. attnimp_sumo/configs/my-city.toml) or a preset")
    p.add_argument("--out", required=True, metavar="DIR", help="the study folder (resumed when it exists)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.pipeline import load_study, run_study
    from attnimp_sumo.stages import StageFailed
    from attnimp_sumo.study_stages import StageTimes

    study = load_study(args.config)
    try:
        run_study(study, Path(args.out), log=lambda line: print(line, file=sys.stderr))
    except StageFailed as e:
        print(f"attnimp bench study: {e}", file=sys.stderr)
        return 1
    print(StageTimes(Path(args.out)).table())
    return 0
