"""``attnimp bench``: benchmarks, each printing ratios measured side by side in one run.

Each benchmark lives in a module ``attnimp_sumo.bench.<name>`` with ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib

BENCH_MODULES = ("sim", "model", "importance", "counterfactual", "cosim", "study")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench", help="benchmarks (ratios measured side by side in one run)",
        description="Benchmarks. Timings are printed, never asserted; each compares against a baseline "
                    "measured in the same run.",
    )
    bsub = p.add_subparsers(dest="bench", metavar="BENCHMARK")
    for name in BENCH_MODULES:
        importlib.import_module(f"attnimp_sumo.bench.{name}").register(bsub)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
