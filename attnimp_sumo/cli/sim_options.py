"""Options shared by the subcommands that branch simulations on a pool or Ray (``counterfactual``, ``cosim``)."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

from attnimp_sumo.cli import args as args_
from attnimp_sumo.common.config import RunnerConfig, SimConfig, load_section


def add_pool_options(p: argparse.ArgumentParser, *, backend_help: str, workers_help: str) -> None:
    """--backend, --address, --workers."""
    p.add_argument("--backend", choices=("local", "ray"), help=backend_help)
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--workers", type=args_.non_negative_int, help=workers_help)


def add_run_options(p: argparse.ArgumentParser, *, sections: str) -> None:
    """--deterministic-drivers, --config (naming its TOML sections), --no-progress."""
    p.add_argument("--deterministic-drivers", action="store_true", help="sigma = 0 for every driver")
    p.add_argument("--pin-randomness", action="store_true",
                   help="also close the other channels through which a deletion re-deals traffic it cannot reach "
                        "([sim] pin_randomness: static rerouting weights, no random edge-weight factor or departure "
                        "offset; docs/DESIGN.md section 5)")
    p.add_argument("--config", metavar="FILE", help=f"TOML with {sections} sections")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def sim_from(data: Mapping[str, Any], args: argparse.Namespace) -> SimConfig:
    """[sim] of the config, with --deterministic-drivers and --pin-randomness applied."""
    sim = load_section(SimConfig, data, "sim")
    if args.deterministic_drivers:
        sim = dataclasses.replace(sim, deterministic_drivers=True)
    if getattr(args, "pin_randomness", False):
        sim = dataclasses.replace(sim, pin_randomness=True)
    return sim


def runner_from(data: Mapping[str, Any], args: argparse.Namespace,
                extra: Iterable[tuple[str, Any]] = ()) -> RunnerConfig:
    """[runner] of the config, with --backend, --address, --workers and ``extra`` (field, value) pairs
    applied where given (not None)."""
    rn = load_section(RunnerConfig, data, "runner")
    for field, value in (("backend", args.backend), ("address", args.address), ("workers", args.workers), *extra):
        if value is not None:
            rn = dataclasses.replace(rn, **{field: value})
    return rn
