"""``attnimp experiment CONFIG``: the paper-scale study, one resumable command."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Run a study described by a TOML file ([study] [sim] [horizon] [sampling] [scene] [counterfactual]; see
attnimp_sumo/configs/experiment.toml for the paper-scale one): scenarios, simulation, scenes, scores of
every checkpoint, every leave-one-out branch of every scene, and the report. Stages write atomically and
the counterfactual stage resumes per task, so rerunning the same command continues a killed study.

Scenarios of your own: [[study.scenario]] tables (name, path = a .sumocfg or a scenario folder, relative
to the TOML's folder, or builtin:bologna-pasubio; begin, end [s]; seeds = [..] or seed; split = train |
val | test), beside or instead of the generated suite (suite_preset = "" for none); see
attnimp_sumo/configs/my-city.toml. Every entry is checked before anything runs (a missing file, a net
that is no <net>, routes without vehicles, a duplicate name: one line naming the entry and the file).
With --train the model is fitted on the train split of every scenario first. The joined tables in a
notebook: analysis.study.open_study(DIR).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="the paper-scale study from a TOML file, resumable",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", metavar="CONFIG", help="a study TOML (e.g. attnimp_sumo/configs/my-city.toml), or a "
                   "preset name (demo, smallest)")
    p.add_argument("--out", required=True, metavar="DIR", help="work folder (resumed when it exists)")
    p.add_argument("--train", action="store_true",
                   help="train the [study] train_config on the train split first (instead of the checkpoints)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.pipeline import load_study, run_study
    from attnimp_sumo.stages import StageFailed

    t = time.perf_counter()
    try:
        index = run_study(load_study(args.config), Path(args.out), train=args.train)
    except StageFailed as e:
        print(f"attnimp experiment: {e}", file=sys.stderr)
        return 1
    print(f"attnimp experiment: done in {time.perf_counter() - t:.0f} s; report: {index}")
    return 0
