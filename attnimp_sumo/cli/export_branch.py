"""``attnimp export-branch``: one counterfactual branch as a SUMO scenario that sumo-gui opens."""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Write DIR: a runnable SUMO scenario of one branch of a scene, for looking at it with SUMO's own tools
(`sumo-gui -c DIR/branch.sumocfg`). The scene's simulation is run as the counterfactual harness runs it
(the study's [sim] config, the run's scenario and seed) up to t0 and its state saved there with full
precision and the random generators; branch.sumocfg loads that state (begin = t0), deletes the --remove
vehicles as it loads (<load-state.remove-vehicles>; none = the control branch), runs to t0 + the horizon
(or --end) with the harness's processing options (seed, step length, thread-rngs, time-to-teleport, extra
args) and names no outputs. DIR also holds copies of the net, route and additional files, state.xml,
branch.toml and README.txt. Under [sim] deterministic_drivers the copied vTypes get sigma="0" (what the
harness sets through libsumo).

Checked by default: the branch is also stepped in the live simulation and DIR is run again; the ego's
track and, after the last step, every vehicle's state must be bit-identical, and the ego's track must equal
the study's counterfactuals.parquet row with the same deletion when there is one, or nothing is written. An unknown scene id lists the nearest existing ones (same
scenario and seed, nearest t0); a vehicle not in the simulation at t0 lists the vehicles nearest the ego.

STUDY_DIR: a study folder (`attnimp demo`/`experiment`: runs/, counterfactuals/), a counterfactuals folder
(`attnimp counterfactual --out`), a run folder (`attnimp simulate --out`) or a scenario folder (any scene
id of its scenario; [sim] from --config or the defaults).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export-branch", help="write one branch of a scene as a SUMO scenario (sumo-gui opens it)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("study", metavar="STUDY_DIR", help="study, counterfactuals, run or scenario folder")
    p.add_argument("scene_id", metavar="SCENE_ID", help="scenario/s<seed>/t<t0 in 0.1 s, 7 digits>/<ego>, as in "
                   "scenes.parquet and counterfactuals.parquet")
    p.add_argument("--remove", action="append", default=[], metavar="VEH_ID",
                   help="a vehicle to delete at t0 (repeat for several; none = the control branch)")
    p.add_argument("--out", required=True, metavar="DIR", help="new or empty folder (an earlier export there is replaced)")
    p.add_argument("--end", type=float, metavar="S", help="the config's end [s] (default: t0 + the horizon, as the harness)")
    p.add_argument("--no-verify", action="store_true", help="skip the replay check (faster; the folder is then unchecked)")
    p.add_argument("--config", metavar="FILE", help="TOML with [sim] [horizon] [scene], for a scenario folder only "
                   "(the other folders bring the config their scenes were made with)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.sim.export import CONFIG, export_branch

    e = export_branch(args.study, args.scene_id, args.remove, args.out, end=args.end, verify=not args.no_verify,
                      config=args.config)
    what = f"removed {', '.join(e.removed)}" if e.removed else "control (nothing removed)"
    if e.check.identical:
        row = {"equal": f", the ego's track is counterfactuals.parquet's {e.check.table_branch} row",
               "no row": " (counterfactuals.parquet has no row with this deletion)",
               "no scene": " (the scene is not in counterfactuals.parquet)"}.get(e.check.table, "")
        checked = (f"checked: the ego over {e.check.steps} steps and the traffic after them equal the harness's "
                   f"branch bit for bit{row}")
    else:
        checked = "not checked (--no-verify)"
    print(f"{e.spec.scene_id}, {what}, {e.begin:g}-{e.end:g} s -> {e.out}; {checked}; "
          f"open with: sumo-gui -c {e.out / CONFIG}")
    return 0
