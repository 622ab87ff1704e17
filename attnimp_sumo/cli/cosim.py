"""``attnimp cosim``: the predictor in the loop with libsumo, deleting the vehicles it ranks highest."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from attnimp_sumo.cli import args as args_
from attnimp_sumo.cli.sim_options import add_pool_options, add_run_options, runner_from, sim_from
from attnimp_sumo.common.config import (
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    ImportanceConfig,
    RecordConfig,
    SamplingConfig,
    SceneConfig,
    load_section,
    read_config,
)

DESCRIPTION = """\
Step each SCENARIO_DIR in libsumo; at every branch point (every --every seconds after sampling.warmup,
up to --egos egos chosen by the rule of `attnimp simulate`) build each ego's scene from the live
simulation (the same code and the same arrays as `attnimp dataset build` on the recording of this run),
have the predictor of --checkpoint score it in its own process (torch never enters the simulation
process), and branch the simulation at t0 (os.fork, bit-exact): control, control2, placebo, each of the
--top-k agents ranked highest by --scorer alone (branch "loo"), remove_all, the top-k together
(set:top<k>_<scorer>) and the k lowest ranked together (set:bottom<k>_<scorer>, unless --no-bottom-k).

While the scorer works and a branch point's holder (a forked copy of the simulation at t0) runs its
branches, the simulation steps on. Writes OUT/scores.parquet (the columns of `attnimp score`),
OUT/counterfactuals.parquet and OUT/summary.json (those of `attnimp counterfactual`), OUT/scenes.parquet,
OUT/cosim.json (scenes/s and how busy each side was) and OUT/config.toml; then
`attnimp report --scores OUT/scores.parquet --counterfactuals OUT` reads it. A rerun with the same --out
resumes: finished branch points are skipped, scores already written are reused.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("cosim", help="co-simulation: score live scenes and delete the top-ranked vehicles",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="SCENARIO_DIR")
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a checkpoint of `attnimp train`")
    p.add_argument("--out", required=True, metavar="DIR", help="results folder (resumed when it exists)")
    p.add_argument("--scorer", help="the scorer whose ranks choose the deletions (default attention_last)")
    p.add_argument("--top-k", type=args_.positive_int, metavar="K", help="delete the K highest ranked, each alone and together "
                   "(default 3)")
    p.add_argument("--no-bottom-k", action="store_true", help="no contrast branch of the K lowest ranked")
    p.add_argument("--every", type=float, metavar="S", help="seconds between branch points (sampling.spacing)")
    p.add_argument("--egos", type=args_.positive_int, metavar="N", help="egos per branch point (sampling.egos_per_t0)")
    p.add_argument("--seed", type=args_.seed, help="simulation seed (default: the scenario's)")
    p.add_argument("--end", type=float, metavar="S", help="stop the simulation at this time [s] "
                   "(default: the scenario's end)")
    add_pool_options(p, backend_help="local (default) or Ray: one task per scenario",
                     workers_help="worker processes for several inputs (default: the cores)")
    p.add_argument("--threads", type=args_.non_negative_int, help="torch threads of the scorer process (default 1)")
    add_run_options(p, sections="[sim] [horizon] [scene] [sampling] [record] [counterfactual] [importance] "
                    "[cosim] [runner]")
    p.set_defaults(func=main)


def settings_from(args: argparse.Namespace):  # noqa: ANN201 - cosim.CosimSettings, imported lazily
    """The settings of ``--config`` and the options; every section checked here, before any process starts."""
    from attnimp_sumo.sim.cosim.settings import CosimSettings

    data = read_config(args.config, ("sim", "horizon", "scene", "sampling", "counterfactual", "record", "cosim", "importance", "runner"))
    sim = sim_from(data, args)
    sampling = load_section(SamplingConfig, data, "sampling")
    if args.every is not None:
        sampling = dataclasses.replace(sampling, spacing=args.every)
    if args.egos is not None:
        sampling = dataclasses.replace(sampling, egos_per_t0=args.egos)
    cc = load_section(CosimConfig, data, "cosim")
    for field, value in (("scorer", args.scorer), ("top_k", args.top_k), ("threads", args.threads)):
        if value is not None:
            cc = dataclasses.replace(cc, **{field: value})
    if args.no_bottom_k:
        cc = dataclasses.replace(cc, bottom_k=False)
    rn = runner_from(data, args)
    importance = load_section(ImportanceConfig, data, "importance")  # a typo fails here, not in the scorer
    return CosimSettings(sim, load_section(HorizonConfig, data, "horizon"), load_section(SceneConfig, data, "scene"),
                         sampling, load_section(CounterfactualConfig, data, "counterfactual"),
                         load_section(RecordConfig, data, "record"), cc, importance, rn)


def main(args: argparse.Namespace) -> int:
    import math
    import zipfile

    from attnimp_sumo.sim.cosim.run import ScorerDied, run_cosim

    st = settings_from(args)
    if args.end is not None and (not math.isfinite(args.end) or args.end <= st.sampling.warmup):
        raise ValueError(f"--end {args.end:g}: expected a time after [sampling] warmup ({st.sampling.warmup:g} s): no "
                         f"branch point comes before it")
    ck = Path(args.checkpoint)
    if ck.is_file() and not zipfile.is_zipfile(ck):  # (a shipped name is resolved by the scorer process)
        raise ValueError(f"{ck}: not a torch checkpoint (`attnimp train` writes one)")
    try:
        s = run_cosim(args.inputs, Path(args.out), st, args.checkpoint, seed=args.seed, end=args.end,
                      progress=not args.no_progress)
    except ScorerDied as e:
        print(f"attnimp cosim: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 1
    b = s["busy_share"]
    print(f"{s['scenes_done']}/{s['scenes']} scenes, {s['counterfactual_summary']['branches']} branches in "
          f"{s['wall_seconds']:.1f} s ({s['scenes_per_second'] or 0:.2f} scenes/s) -> {Path(args.out)}; busy: "
          f"simulation {b['sim_stepping'] + b['sim_scene_building'] + b['sim_io']:.0%}, scorer {b['scorer']:.0%}, "
          f"branches {b['branches']:.0%}")
    if s["scenes_failed"]:
        print(f"attnimp cosim: {s['scenes_failed']} scene(s) failed (see {Path(args.out) / 'summary.json'})",
              file=sys.stderr)
        return 1
    return 0
