"""``attnimp export-av2`` (neither torch nor libsumo) and ``attnimp predict-av2`` (torch: the shipped predictors
on an export, written as the external-results table)."""

from __future__ import annotations

import argparse

from attnimp_sumo.cli import args as args_

EXPORT_DESCRIPTION = """\
Write every scene of a study folder (`attnimp demo` / `attnimp experiment`, made with `[counterfactual]
record_agents = true`) as an Argoverse 2 motion-forecasting scenario (av2 0.3.6: scenario Parquet + map JSON
from SUMO's lane shapes and widths), the ego the focal track, 10 Hz, 21 history + 80 future steps, beside
its exact perturbation sets: remove-non-causal (every vehicle whose own deletion moved the ego by at most
the report's noise floor, deleted at once), remove-causal (the vehicles above the floor) and one
leave-one-out scenario per vehicle, each with the simulator's re-simulated future. The two sets are
re-simulated first into STUDY_DIR/counterfactuals-sets (an `attnimp counterfactual` run: resumable, rerun
the same command after a kill). Also writes index.parquet, labels.parquet (per track: the simulated effect
[m], relation class, floor, causal), README.md (the datasheet) and export.json. Format: docs/av2.md.
"""

PREDICT_DESCRIPTION = """\
Run a predictor checkpoint on every scenario of an export-av2 folder and write its K trajectories of the
focal track (the ego) per scenario as the external predictions table of docs/av2.md (scenario_id,
predictor, mode, probability, x, y in the map's frame), for `attnimp report --external`: the shipped
predictors go through the same robustness table as anyone's.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-av2", help="a study's scenes and exact perturbation sets as Argoverse 2 scenarios",
                       description=EXPORT_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", metavar="STUDY_DIR", help="a study folder (attnimp demo / experiment)")
    p.add_argument("--out", required=True, metavar="DIR", help="the export folder (new or empty)")
    p.add_argument("--map-radius", type=float, default=150.0, metavar="M",
                   help="lanes with a point within this distance [m] of the ego at t0 go into the map (default 150)")
    p.add_argument("--no-resimulate", action="store_true",
                   help="do not re-simulate the removal sets (remove-causal / remove-non-causal scenarios are then "
                        "only exported when STUDY_DIR/counterfactuals-sets already holds them)")
    p.add_argument("--workers", type=args_.positive_int, default=None, metavar="N",
                   help="worker processes of the re-simulation (default: the number of cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_export)

    q = sub.add_parser("predict-av2", help="a checkpoint's predictions on an export-av2 folder (external table)",
                       description=PREDICT_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    q.add_argument("export", metavar="EXPORT_DIR")
    q.add_argument("--checkpoint", required=True, metavar="PT", help="a predictor checkpoint (attnimp train)")
    q.add_argument("--name", default=None, help="the predictor's name in the table (default: the checkpoint's stem)")
    q.add_argument("--out", required=True, metavar="FILE", help="the predictions table (.parquet)")
    q.add_argument("--threads", type=args_.positive_int, default=1, help="torch threads (default 1)")
    q.add_argument("--kinds", default="all", metavar="K[,K...]",
                   help="only these scenario kinds: factual, remove_noncausal, remove_causal, loo, or robustness "
                        "(the first three: what the robustness table reads; the shipped predictors' own deletion "
                        "effects come from `attnimp score`, so a study predicts no loo scenario with them); "
                        "default all")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=run_predict)
    register_run(sub)


def run_export(args: argparse.Namespace) -> int:
    from attnimp_sumo.av2.export import export_study

    rep = export_study(args.study, args.out, map_radius=args.map_radius, resimulate=not args.no_resimulate,
                       workers=args.workers, progress=not args.no_progress)
    c = rep["scenarios"]
    print(f"export-av2: {c['factual']} factual, {c['remove_noncausal']} remove-non-causal, {c['remove_causal']} "
          f"remove-causal, {c['loo']} leave-one-out scenarios -> {args.out} (floor {rep['floor_m']:.3g} m; "
          f"datasheet {args.out}/README.md)")
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from attnimp_sumo.model.predict_av2 import KINDS, ROBUSTNESS_KINDS, predict_export

    torch.set_num_threads(args.threads)
    name = args.name or Path(args.checkpoint).stem
    kinds = {"all": KINDS, "robustness": ROBUSTNESS_KINDS}.get(args.kinds) or tuple(
        k.strip() for k in args.kinds.split(",") if k.strip())
    n = predict_export(args.export, args.checkpoint, args.out, name, progress=not args.no_progress, kinds=kinds)
    print(f"predict-av2: {n} scenarios predicted by {name} -> {args.out}")
    return 0


RUN_DESCRIPTION = """\
Apply an external Scorer or Predictor (attnimp_sumo.api; named module:attribute or path/to/file.py:attribute,
a class or factory is called without arguments) to every scenario of an export-av2 folder and write its
external-results table (docs/av2.md) for `attnimp report --external FILE --export EXPORT_DIR`.
"""


def register_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run-external", help="an external scorer / predictor on an export-av2 folder",
                       description=RUN_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("export", metavar="EXPORT_DIR")
    p.add_argument("--model", required=True, metavar="SPEC", help="module:attribute or file.py:attribute")
    p.add_argument("--out", required=True, metavar="FILE", help="the table to write (.parquet or .csv)")
    p.set_defaults(func=run_external)


def run_external(args: argparse.Namespace) -> int:
    from attnimp_sumo.api import load_object, run

    obj = load_object(args.model)
    n = run(args.export, obj, args.out)
    print(f"run-external: {n} rows of {obj.name} -> {args.out}")
    return 0
