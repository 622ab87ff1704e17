"""``attnimp simulate``: one SUMO run of a scenario folder -> a run folder (recorded traffic, lane graph,
branch points); or every scenario of a suite folder -> a folder of run folders
(:func:`attnimp_sumo.sim.suite_runs.simulate_suite`)."""

from __future__ import annotations

import argparse
import sys

from attnimp_sumo.cli import args as args_
from attnimp_sumo.common.config import (
    HorizonConfig,
    RecordConfig,
    SamplingConfig,
    SimConfig,
    load_section,
    read_config,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="run a scenario in SUMO and record it (vehicles, lanes, branch points)",
        description="Run SCENARIO_DIR (a folder of `attnimp scenarios generate` or `... import`) with SUMO "
                    "(libsumo, step 0.1 s, --thread-rngs >= lanes) and write RUN_DIR: vehicles.parquet (one "
                    "row per vehicle per step: centre x, y, yaw, speed, accel, size, vClass, lane, signals, "
                    "valid), lanes.parquet (the lane graph of the net), scenes.parquet (branch points t0, ego "
                    "sampled by the [sampling] rule), config.toml (resolved [sim] [horizon] [sampling] "
                    "[record]), scenario.toml (copy) and run.toml (counts, timings and a [traffic] table: "
                    "vehicles, teleports, teleport share, mean speed, stop share, vehicles present per step, "
                    "lane changes per vehicle). RUN_DIR appears only when complete. "
                    "Given a suite folder (suite.toml, from `attnimp scenarios suite`), simulates every "
                    "scenario into RUN_DIR/<its folder name>, --workers at a time, each in its own process; "
                    "a scenario whose run folder is complete (run.toml) is skipped, so rerunning the command "
                    "resumes a killed batch; a failing scenario is named and the others go on (exit 1 at the "
                    "end if any failed).",
    )
    p.add_argument("scenario", metavar="SCENARIO_DIR",
                   help="scenario folder (scenario.sumocfg + scenario.toml), or a suite folder (suite.toml)")
    p.add_argument("--seed", required=True, type=args_.seed, help="SUMO's random seed (an integer)")
    p.add_argument("--end", type=str, default=None,
                   help="simulation end [s] (default: the scenario's [scenario] end)")
    p.add_argument("--out", required=True, metavar="RUN_DIR",
                   help="new (or empty) output folder; for a suite folder, the folder of its run folders "
                        "(created if missing; RUN_DIR/<scenario folder> each)")
    p.add_argument("--config", metavar="FILE",
                   help="TOML with [sim] (step_length, thread_rngs, time_to_teleport, deterministic_drivers, "
                        "extra_args), [horizon] (history_steps, future_steps), [sampling] (warmup, spacing, "
                        "egos_per_t0, min_ego_separation, ego_vclasses), [record] (method fcd|poll, "
                        "teleport_margin, compression)")
    p.add_argument("--workers", type=str, default=None,
                   help="suite folder only: simulations at a time, each its own process (default 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)


def _float(text: str, option: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{option}: expected a time in seconds, got {text!r}") from None


def _workers(text: str | None) -> int:
    try:
        n = int(text) if text is not None else 1
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--workers: expected a positive integer, got {text!r}")
    return n


def _simulate(args: argparse.Namespace) -> int:
    from attnimp_sumo.sim.recorder import simulate
    from attnimp_sumo.sim.suite_runs import is_suite

    seed = args.seed
    end = None if args.end is None else _float(args.end, "--end")
    if is_suite(args.scenario):
        return _simulate_suite(args, seed, end)
    if args.workers is not None:
        raise ValueError(f"--workers: only for a suite folder (one with suite.toml); {args.scenario} is none")
    data = read_config(args.config, ("sim", "horizon", "sampling", "record"))
    run = simulate(args.scenario, seed, args.out, end=end, sim=load_section(SimConfig, data, "sim"),
                   horizon=load_section(HorizonConfig, data, "horizon"),
                   sampling=load_section(SamplingConfig, data, "sampling"),
                   rec=load_section(RecordConfig, data, "record"), progress=not args.quiet)
    if run["scenes"] == 0:
        print(f"attnimp simulate: warning: 0 branch points: no ego is valid over a whole window (history + "
              f"future) between [sampling] warmup and --end {run['end']:g} s; `dataset build` will have no scene "
              f"to build (simulate to a later --end, or lower [sampling] warmup)", file=sys.stderr)
    print(f"{args.out}: {run['rows']} vehicle rows ({run['vehicles']} vehicles, {run['teleports']} teleports) "
          f"up to t = {run['last_step']:g} s, {run['scenes']} branch points; "
          f"{run['rows'] / max(1e-9, run['sim_seconds'] + run['convert_seconds']):.0f} vehicle-updates/s",
          file=sys.stderr)
    return 0


def _simulate_suite(args: argparse.Namespace, seed: int, end: float | None) -> int:
    from attnimp_sumo.sim.suite_runs import simulate_suite

    data = read_config(args.config, ("sim", "horizon", "sampling", "record"))  # refused here, not once per run
    for cls, section in ((SimConfig, "sim"), (HorizonConfig, "horizon"), (SamplingConfig, "sampling"),
                         (RecordConfig, "record")):
        load_section(cls, data, section)
    res = simulate_suite(args.scenario, seed, args.out, workers=_workers(args.workers), end=end, config=args.config,
                         progress=not args.quiet)
    for name, why in res.failed.items():
        print(f"attnimp simulate: {name}: {why}", file=sys.stderr)
    print(f"{args.out}: {len(res.done)} simulated, {len(res.skipped)} already complete, {len(res.failed)} failed "
          f"in {res.seconds:.0f} s", file=sys.stderr)
    return 1 if res.failed else 0
