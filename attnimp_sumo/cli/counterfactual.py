"""``attnimp counterfactual``: re-simulate scenes with vehicles deleted (the simulated ground truth)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from attnimp_sumo.cli import args as args_
from attnimp_sumo.cli.sim_options import add_pool_options, add_run_options, runner_from, sim_from
from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    SamplingConfig,
    SceneConfig,
    load_section,
    read_config,
)

DESCRIPTION = """\
From the live SUMO simulation at each scene's t0, branch (os.fork: bit-exact) and play the horizon again:
control, control2 (its deltas must be exactly 0), placebo (a vehicle too far to matter), one leave-one-out
branch per agent of the scene (agents within scene.radius, the dataset builder's rule), remove-all, and
the extra sets of --removal-sets. Writes OUT/counterfactuals.parquet (one row per scene and branch: the
ego's horizon in the scene's ego frame and its deltas against control), OUT/summary.json and
OUT/config.toml. Tasks are keyed by (scenario, seed, t0, ego, removal sets) and written as parts, so a
rerun with the same --out resumes and only does what is missing; an --out of another config is refused.

Inputs: run folders of `attnimp simulate` (their scenes.parquet; scene ids join with the scores) or
scenario folders with --scenes N (N branch points sampled by the rule of `attnimp simulate`) or
--scenes-file. --deterministic-drivers sets every driver's sigma to 0, so differences between branches
are causal, not driver noise (it changes the traffic: compare only with a run made the same way).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("counterfactual", help="re-simulate scenes with vehicles deleted (sim ground truth)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="SCENARIO_OR_RUN_DIR")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenes", type=args_.positive_int, metavar="N", help="scenes per input, evenly spread over time: sampled "
                   "from a scenario folder by the rule of `attnimp simulate`, or taken from a run folder's")
    g.add_argument("--scenes-file", metavar="FILE", help="scenes.parquet/csv: scene_id, scenario, seed, t0, ego_id")
    p.add_argument("--wave", type=args_.non_negative_int, metavar="K",
                   help="with --scenes N on run folders: instead of N scenes spread over time, wave K of the run's "
                        "scenes in the order of a hash of their scene id (ranks K*N to (K+1)*N-1): waves 0, 1, ... "
                        "are disjoint, so labels grow wave by wave, each into its own --out")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (resumed when it exists)")
    p.add_argument("--seed", type=args_.seed, help="simulation seed for scenario folders (default: the scenario's)")
    p.add_argument("--end", type=float, metavar="S", help="sample scenes of scenario folders before this time [s] "
                   "(default: the scenario's end)")
    p.add_argument("--removal-sets", metavar="FILE", help="extra removal sets: parquet/csv with scene_id, name, "
                   "removed_ids (branch 'set:<name>')")
    add_pool_options(p, backend_help="local process pool (default) or Ray",
                     workers_help="worker processes (default: the number of cores)")
    p.add_argument("--chunk-scenes", type=args_.non_negative_int, metavar="N", help="at most N scenes per task; a scenario's scenes "
                   "are split in time order so a long scenario spreads over all workers (default 40; 0 = one task "
                   "per scenario)")
    p.add_argument("--timeout", type=float, metavar="S", help="per-task timeout [s] (a task = up to --chunk-scenes "
                   "scenes of one scenario run)")
    p.add_argument("--branch-timeout", type=float, metavar="S", help="per-branch timeout [s]")
    p.add_argument("--branching", choices=("fork", "load"), help="fork (default) or simulation.load of a saved "
                   "state (exact, slower; where fork is unavailable)")
    p.add_argument("--prune", action="store_true",
                   help="pruned branches: remove at t0 every vehicle beyond the reach bound (radius + T * v_max), "
                        "checked per scene against a full control branch (widened, or full, where they differ)")
    p.add_argument("--prune-validate", type=args_.share, metavar="SHARE",
                   help="with --prune: this share of scenes also runs every branch full; summary.json reports "
                        "how the deltas agree")
    add_run_options(p, sections="[sim] [horizon] [scene] [sampling] [counterfactual] [runner]")
    p.set_defaults(func=main)


def settings_from(args: argparse.Namespace):  # noqa: ANN201 - runner.Settings, imported lazily
    from attnimp_sumo.sim.runner import Settings

    data = read_config(args.config, ("sim", "horizon", "scene", "sampling", "counterfactual", "runner"))
    sim = sim_from(data, args)
    cf = load_section(CounterfactualConfig, data, "counterfactual")
    if args.branching:
        cf = dataclasses.replace(cf, branching=args.branching)
    if args.branch_timeout is not None:
        cf = dataclasses.replace(cf, branch_timeout=args.branch_timeout)
    if args.prune:
        cf = dataclasses.replace(cf, prune=True)
    if args.prune_validate is not None:
        cf = dataclasses.replace(cf, prune_validate=args.prune_validate)
    rn = runner_from(data, args, (("task_timeout", args.timeout), ("chunk_scenes", args.chunk_scenes)))
    return Settings(sim, load_section(HorizonConfig, data, "horizon"), load_section(SceneConfig, data, "scene"),
                    load_section(SamplingConfig, data, "sampling"), cf, rn)


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.sim.runner.batch import run_batch

    settings = settings_from(args)
    summary = run_batch(args.inputs, Path(args.out), settings, scenes_n=args.scenes, scenes_file=args.scenes_file,
                        removal_sets_file=args.removal_sets, seed=args.seed, end=args.end, progress=not args.no_progress,
                        wave=args.wave)
    c2 = summary["control_pairs_bit_identical"]
    pl = summary["placebo_ego_changed"]
    print(f"{summary['scenes_done']}/{summary['scenes_total']} scenes, {summary['branches']} branches -> "
          f"{Path(args.out) / 'counterfactuals.parquet'}; control pairs bit-identical: "
          f"{'n/a' if c2 is None else f'{c2:.3f}'}; placebo changed the ego: {'n/a' if pl is None else f'{pl:.3f}'}")
    if summary["scenes_failed"]:
        first = summary["failed"][0]
        print(f"attnimp counterfactual: {summary['scenes_failed']} scene(s) failed; first: {first['scene_id']}: "
              f"{first['error']} (all in summary.json)", file=sys.stderr)
        return 1
    return 0
