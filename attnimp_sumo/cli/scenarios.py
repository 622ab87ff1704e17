"""``attnimp scenarios``: generate, suite, measure, import, list.

    attnimp scenarios generate --family grid --seed 3 --out DIR [--density light|medium|heavy|dense] [--param lanes=3 ...]
    attnimp scenarios suite --out DIR [--preset default|demo|large|benchmark]
    attnimp scenarios measure SUITE_DIR --runs RUNS_DIR --dataset DATASET_DIR
    attnimp scenarios import PATH.sumocfg --out DIR [--name N] [--begin S] [--end S]
    attnimp scenarios list
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from attnimp_sumo.cli import args as args_
from attnimp_sumo.common.config import read_toml


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scenarios", help="generate urban SUMO scenarios, suites, or import your own .sumocfg",
        description="Scenario folders hold *.net.xml, *.rou.xml, additional files, scenario.sumocfg "
                    "(inputs and time only) and scenario.toml (family, seed, split, params, sha256 of "
                    "every file). Same family, parameters and seed give byte-identical files.",
    )
    ssub = p.add_subparsers(dest="scenarios_cmd", metavar="ACTION")

    g = ssub.add_parser("generate", help="one generated scenario",
                        description="Generate one scenario of a family into --out (a new or empty folder).")
    g.add_argument("--family", default=None, help="grid | spider | rand | arterial (see `scenarios list`)")
    g.add_argument("--seed", default=None, help="integer seed of the network (where random) and demand")
    g.add_argument("--out", required=True, type=Path, help="scenario folder to create")
    g.add_argument("--density", default=None,
                   help="light | medium | heavy | dense (default medium): insertion density 50 | 100 | 160 | 250 "
                        "veh/h/km times the family's scale; dense is the real-city level, tuned per family "
                        "(its own scale, and 2 lanes for spider) to >= 15 agents within 100 m of an ego "
                        "without gridlock (`scenarios list` shows the factors)"),
    g.add_argument("--end", default=None, type=float, help="demand and simulation end [s] (default 900)")
    g.add_argument("--split", default=None, help="train | val | test recorded in scenario.toml (default train)")
    g.add_argument("--param", action="append", default=[], metavar="K=V",
                   help="family parameter (repeatable), e.g. --param lanes=3")
    g.add_argument("--config", type=Path, default=None,
                   help="TOML with a [scenario] table (family, seed, density, end, split) and [params]; "
                        "command-line options win")
    g.set_defaults(func=_generate)

    s = ssub.add_parser("suite", help="a suite of generated scenarios with train/val/test splits (presets "
                                      "default, demo, large, benchmark)",
                        description="Generate a suite: the default preset is every family x seeds 1-6 "
                                    "(per family 1-4 train, 5 val, 6 test); demo is one scenario per "
                                    "family with a short end; large is the training suite: every family x "
                                    "the densities medium, heavy and dense, per family and density 15 train, "
                                    "2 val and 2 test seeds, end 600 s (228 scenarios, ~38,900 train scenes; "
                                    "per family train seeds 101-145, val 201-206, test 301-306, in blocks of "
                                    "medium, heavy, dense); benchmark is large's train and val tiers with "
                                    "fresh test seeds, 3 per family and density (401-409 per family, 36 "
                                    "test runs), the test tier of the benchmark protocol (docs/DESIGN.md). "
                                    "Writes suite.toml.")
    s.add_argument("--out", required=True, type=Path, help="suite folder to create")
    s.add_argument("--preset", default="default", help="default | demo | large | benchmark")
    s.add_argument("--end", default=None, type=float, help="override the preset's end [s]")
    s.add_argument("--density", default=None,
                   help="override the preset's density (not for a preset that mixes densities, like large)")
    s.add_argument("--config", type=Path, default=None, help="TOML with a [suite] table (preset, end, density)")
    s.add_argument("--splits", default=None, metavar="SPLIT[,SPLIT]",
                   help="only the scenarios of these splits, comma-separated (default: all; e.g. test for a "
                        "study of the test tier)")
    s.add_argument("--workers", type=int, default=1, help="scenarios generated at a time (default 1)")
    s.set_defaults(func=_suite)

    m = ssub.add_parser("measure", help="write the measured density of a suite's scenes into its suite.toml",
                        description="Per family x density of the suite: scenarios, runs found in --runs, scenes "
                                    "in --dataset (its index.parquet), mean and median agents per scene (the ego "
                                    "and every vehicle within the dataset's scene radius), mean lane nodes, and "
                                    "the runs' run.toml [traffic] statistics averaged (vehicles, teleport share, "
                                    "mean speed [m/s], stop share, vehicles present per step, lane changes per "
                                    "vehicle). Written into SUITE_DIR/suite.toml as [[measured]] rows (after a "
                                    "[measure] table naming the inputs), replacing earlier ones; printed as a "
                                    "table.")
    m.add_argument("suite_dir", type=Path, metavar="SUITE_DIR", help="suite folder (suite.toml)")
    m.add_argument("--runs", required=True, type=Path,
                   help="folder of the suite's run folders (`attnimp simulate SUITE_DIR --out RUNS_DIR`)")
    m.add_argument("--dataset", required=True, type=Path, help="dataset folder built from those runs (index.parquet)")
    m.set_defaults(func=_measure)

    i = ssub.add_parser("import", help="import an existing SUMO scenario (.sumocfg)",
                        description="Copy the net, route and additional files a .sumocfg names into --out "
                                    "with a clean scenario.sumocfg (outputs and logs dropped; detector "
                                    "outputs redirected to NUL) and scenario.toml (family imported, split "
                                    "test).")
    i.add_argument("sumocfg", type=Path, help="the scenario's .sumocfg")
    i.add_argument("--out", required=True, type=Path, help="scenario folder to create")
    i.add_argument("--name", default=None, help="scenario name (default: the config's or its folder's name)")
    i.add_argument("--begin", default=None, type=float, help="begin [s] (default: the config's, else 0)")
    i.add_argument("--end", default=None, type=float,
                   help="end [s] (default: the config's, else the last departure)")
    i.set_defaults(func=_import)

    n = ssub.add_parser("networks", help="the network hash of every suite preset's entries (the map registry)",
                        description="Every entry of the suite presets with the sha256 of its generated "
                                    ".net.xml (networks only, no demand: about a second each). Checks that no "
                                    "network is in two tiers (train / val / test) of a preset. --write "
                                    "rebuilds the registry sumo_scenarios/networks.json that studies and "
                                    "tests read; --check regenerates and compares it (exit 1 naming the "
                                    "first entry that differs).")
    n.add_argument("--preset", action="append", default=None,
                   help="a preset (repeatable; default: every preset)")
    mode = n.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="rewrite sumo_scenarios/networks.json")
    mode.add_argument("--check", action="store_true", help="compare with sumo_scenarios/networks.json")
    n.set_defaults(func=_networks)

    ls = ssub.add_parser("list", help="families and their parameters",
                         description="List the scenario families, their parameters with defaults, the "
                                     "density levels, the suite presets and the built-in scenarios.")
    ls.set_defaults(func=_list)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _int_seed(text: Any) -> int:
    if text is None:
        raise ValueError("--seed: required (an integer)")
    if isinstance(text, int) and not isinstance(text, bool):
        return text
    try:
        return args_.seed(str(text))
    except argparse.ArgumentTypeError as e:
        raise ValueError(f"--seed: {e}") from None


def _generate(a: argparse.Namespace) -> int:
    import sumo_scenarios
    from sumo_scenarios.families import FAMILIES, parse_param_value

    cfg = read_toml(a.config) if a.config else {}
    sc = cfg.get("scenario", {})
    family = a.family or sc.get("family")
    if family not in FAMILIES:
        raise ValueError(f"--family: expected one of {sorted(FAMILIES)}, got {family!r}")
    params: dict[str, Any] = dict(cfg.get("params", {}))
    for kv in a.param:
        if "=" not in kv:
            raise ValueError(f"--param {kv!r}: expected K=V")
        k, v = kv.split("=", 1)
        params[k.strip()] = parse_param_value(FAMILIES[family], k.strip(), v.strip())
    out = sumo_scenarios.generate(
        family, _int_seed(a.seed if a.seed is not None else sc.get("seed")), a.out,
        a.density or sc.get("density", "medium"),
        end=a.end if a.end is not None else sc.get("end", sumo_scenarios.DEFAULT_END),
        split=a.split or sc.get("split", "train"), **params)
    m = sumo_scenarios.read_manifest(out)["scenario"]
    print(f"{m['name']}: {out}")
    return 0


def _suite(a: argparse.Namespace) -> int:
    import sumo_scenarios

    cfg = read_toml(a.config).get("suite", {}) if a.config else {}
    out = sumo_scenarios.suite(a.out, a.preset if a.preset != "default" else cfg.get("preset", "default"),
                               end=a.end if a.end is not None else cfg.get("end"),
                               density=a.density or cfg.get("density"),
                               splits=[x.strip() for x in a.splits.split(",")] if a.splits is not None else None,
                               workers=a.workers, progress=True)
    rows = sumo_scenarios.read_suite(out)
    counts = {s: sum(r["split"] == s for r in rows) for s in ("train", "val", "test")}
    print(f"{len(rows)} scenarios ({', '.join(f'{k} {v}' for k, v in counts.items())}): {out / 'suite.toml'}")
    return 0


_MEASURE_COLUMNS = (("family", "family", "s"), ("density", "density", "s"), ("scenarios", "scen", "d"),
                    ("runs", "runs", "d"), ("scenes", "scenes", "d"), ("agents_mean", "agents", ".1f"),
                    ("agents_median", "median", ".0f"), ("lane_nodes_mean", "nodes", ".0f"),
                    ("teleport_share", "teleport", ".2%"), ("mean_speed", "v [m/s]", ".2f"),
                    ("stop_share", "stopped", ".1%"), ("mean_present", "present", ".0f"),
                    ("lane_changes_per_vehicle", "lc/veh", ".2f"))


def _measure(a: argparse.Namespace) -> int:
    from attnimp_sumo.sim.suite_runs import measure_suite

    rows = measure_suite(a.suite_dir, a.runs, a.dataset)
    cells = [[h for _, h, _ in _MEASURE_COLUMNS]]
    for r in rows:
        cells.append([format(r[k], f) if k in r else "n/a" for k, _, f in _MEASURE_COLUMNS])
    widths = [max(len(c[i]) for c in cells) for i in range(len(_MEASURE_COLUMNS))]
    for c in cells:
        print("  ".join(v.rjust(w) if i > 1 else v.ljust(w) for i, (v, w) in enumerate(zip(c, widths, strict=True))))
    print(f"{len(rows)} rows written to {a.suite_dir / 'suite.toml'} ([[measured]])")
    return 0


def _import(a: argparse.Namespace) -> int:
    import sumo_scenarios

    out = sumo_scenarios.import_scenario(a.sumocfg, a.out, name=a.name, begin=a.begin, end=a.end)
    m = sumo_scenarios.read_manifest(out)["scenario"]
    print(f"{m['name']}: {out} (begin {m['begin']} s, end {m['end']} s)")
    return 0


def _networks(a: argparse.Namespace) -> int:
    from sumo_scenarios import networks
    from sumo_scenarios.suites import PRESETS

    names = a.preset or list(PRESETS)
    for nm in names:
        if nm not in PRESETS:
            raise ValueError(f"--preset: expected one of {sorted(PRESETS)}, got {nm!r}")
    rows = {nm: networks.preset_rows(nm, progress=True) for nm in names}
    for nm, r in rows.items():
        networks.check_tiers_disjoint(r, f"preset {nm}")
        tiers = {t: len({x["net_sha256"] for x in r if x["split"] == t}) for t in networks.TIERS}
        print(f"{nm}: {len(r)} entries, distinct networks per tier: "
              + ", ".join(f"{t} {k}" for t, k in tiers.items()) + "; no network in two tiers")
    if a.write:
        reg = {} if not networks.REGISTRY.exists() else networks.read_registry()
        reg.update(rows)
        networks.write_registry(reg)
        print(f"written: {networks.REGISTRY}")
    elif a.check:
        reg = networks.read_registry()
        for nm, r in rows.items():
            if reg.get(nm) != r:
                old = {x["name"]: x for x in reg.get(nm, [])}
                bad = next((x["name"] for x in r if old.get(x["name"]) != x), "(entries added or removed)")
                print(f"{networks.REGISTRY}: preset {nm} differs from the generators at {bad}; "
                      f"rebuild it with `attnimp scenarios networks --write`", file=sys.stderr)
                return 1
        print(f"{networks.REGISTRY}: matches the generators")
    return 0


def _list(a: argparse.Namespace) -> int:
    import sumo_scenarios
    from sumo_scenarios.demand import DENSITIES, VEHICLE_MIX
    from sumo_scenarios.importer import builtin_names

    for name, fam in sumo_scenarios.FAMILIES.items():
        print(f"{name}: {fam.description}")
        for k, p in fam.params.items():
            extra = f" (one of {list(p.choices)})" if p.choices else ""
            print(f"    {k} = {p.default!r}: {p.help}{extra}")
    print("densities [veh/h/km of road, times the family's scale]: "
          + ", ".join(f"{k} {v:g}" for k, v in DENSITIES.items()))
    for name, fam in sumo_scenarios.FAMILIES.items():
        tuned = "; ".join(f"{lvl}: x{fam.scale(lvl):g}" + "".join(f", {k} = {v!r}" for k, v in t.params.items())
                          for lvl, t in fam.levels.items())
        print(f"    {name}: x{fam.density_scale:g}" + (f" ({tuned})" if tuned else ""))
    print("vehicle mix: " + ", ".join(f"{vt.id} ({vt.vclass}) {vt.share:.0%}" for vt in VEHICLE_MIX))
    print("suite presets: " + ", ".join(
        f"{k} ({len(p.entries)} scenarios, end {p.end:g} s)" for k, p in sumo_scenarios.PRESETS.items()))
    print("built-in scenarios: " + ", ".join(builtin_names()))
    return 0
