"""``attnimp bench cosim SCENARIO_DIR``: the co-simulation against the offline pipeline, same deletions.

In one run, on the same scenario, seed, end and branch points:

- ``attnimp cosim`` (simulation, live scenes, scorer process, holders' branches overlapping);
- the offline pipeline doing the same deletions: ``attnimp simulate`` -> ``attnimp dataset build`` ->
  ``attnimp score`` -> ``attnimp counterfactual`` with the same removal sets (the top-k of the offline scores
  each alone and together, the bottom-k together; its own leave-one-out off), stage by stage.

Each stage is its own process (full process figures: wall time and children's CPU time). Prints scenes
per second, the cosim's busy shares (from its cosim.json) and each offline stage's share of the pipeline's
wall time, and checks that the two give bit-identical deltas for every common deletion. Timings are
printed, never asserted.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("cosim", help="co-simulation vs the offline pipeline doing the same deletions",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", metavar="SCENARIO_DIR")
    p.add_argument("--checkpoint", metavar="CKPT", help="predictor (default: a small random one, made here)")
    p.add_argument("--end", type=float, default=150.0, help="simulation end [s] (default 150)")
    p.add_argument("--every", type=float, default=10.0, help="seconds between branch points (default 10)")
    p.add_argument("--egos", type=int, default=2, help="egos per branch point (default 2)")
    p.add_argument("--top-k", type=int, default=3, help="deletions: top-k alone and together (default 3)")
    p.add_argument("--seed", type=int, help="simulation seed (default: the scenario's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the scorer / attnimp score (default 1)")
    p.add_argument("--keep", metavar="DIR", help="keep the outputs in DIR (default: a temporary folder)")
    p.add_argument("--json", metavar="FILE", help="also write the measurements as JSON")
    p.set_defaults(func=main)


def _run(cmd: list[str]) -> tuple[float, float]:
    """Run one stage; (wall [s], CPU of the children [s])."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        err = (r.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ValueError(f"bench cosim: `{' '.join(cmd[2:5])} ...` failed: {err}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="attnimp-bench-cosim-") as t:
        work = Path(args.keep) if args.keep else Path(t)
        work.mkdir(parents=True, exist_ok=True)
        res = _bench(args, work)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def _bench(args: argparse.Namespace, work: Path) -> dict[str, Any]:
    import pandas as pd

    from attnimp_sumo.sim.cosim.run import deletions

    py = [sys.executable, "-m", "attnimp_sumo"]
    ckpt = args.checkpoint
    if not ckpt:
        ckpt = str(work / "random.pt")
        code = ("from attnimp_sumo.common.config import ModelConfig; from attnimp_sumo.model.network import build_model; from attnimp_sumo.model.checkpoints import "
                f"save_checkpoint; save_checkpoint({ckpt!r}, build_model(ModelConfig(), seed=0))")
        subprocess.run([sys.executable, "-c", code], check=True)
    from attnimp_sumo.common.config import read_toml

    seed_v = args.seed if args.seed is not None else int(
        read_toml(Path(args.scenario) / "scenario.toml").get("scenario", {}).get("seed", 0))
    seed = ["--seed", str(seed_v)]
    cfg = work / "bench.toml"
    cfg.write_text(f"[sampling]\nspacing = {args.every!r}\negos_per_t0 = {args.egos}\n"
                   "[importance]\n[counterfactual]\nleave_one_out = false\n")
    # cosim (its own leave-one-out is the top-k only, whatever [counterfactual] says)
    wall_c, cpu_c = _run(py + ["cosim", args.scenario, "--checkpoint", ckpt, "--out", str(work / "cosim"),
                               "--end", str(args.end), "--top-k", str(args.top_k), "--threads", str(args.threads),
                               "--config", str(cfg), "--no-progress", *seed])
    cs = json.loads((work / "cosim" / "cosim.json").read_text())
    # the offline pipeline, stage by stage
    stages: dict[str, tuple[float, float]] = {}
    stages["simulate"] = _run(py + ["simulate", args.scenario, "--out", str(work / "run"), "--end", str(args.end),
                                    "--config", str(cfg), "--quiet", *seed])
    stages["dataset"] = _run(py + ["dataset", "build", str(work / "run"), "--out", str(work / "data"), "--quiet"])
    stages["score"] = _run(py + ["score", "--checkpoint", ckpt, "--dataset", str(work / "data"), "--out",
                                 str(work / "scores.parquet"), "--quiet", "--threads", str(args.threads)])
    scores = pd.read_parquet(work / "scores.parquet")
    rows = []
    for sid, grp in scores.groupby("scene_id"):
        top, sets = deletions(grp, "attention_last", args.top_k, True)
        rows += [{"scene_id": sid, "name": n, "removed_ids": list(ids)} for n, ids in sets]
        rows += [{"scene_id": sid, "name": f"one{r}_attention_last", "removed_ids": [a]} for r, a in enumerate(top, 1)]
    pd.DataFrame(rows, columns=["scene_id", "name", "removed_ids"]).to_parquet(work / "sets.parquet")
    stages["counterfactual"] = _run(py + ["counterfactual", str(work / "run"), "--out", str(work / "cf"),
                                          "--removal-sets", str(work / "sets.parquet"), "--config", str(cfg),
                                          "--workers", "1", "--no-progress"])
    wall_o = sum(w for w, _ in stages.values())
    cpu_o = sum(c for _, c in stages.values())
    n = cs["scenes"]
    same = _compare(work / "cosim" / "counterfactuals.parquet", work / "cf" / "counterfactuals.parquet")
    b = cs["busy_share"]
    print(f"scenario {args.scenario}, end {args.end:g} s, every {args.every:g} s, {args.egos} egos, top-{args.top_k}: "
          f"{n} scenes, {cs['counterfactual_summary']['branches']} branches")
    print(f"cosim    wall {wall_c:7.2f} s  cpu* {cpu_c:6.2f} s  {n / wall_c:6.2f} scenes/s (process wall, "
          f"imports included; {cs['scenes_per_second']:.2f} scenes/s inside the run)")
    print(f"         busy share of its wall: sim stepping {b['sim_stepping']:.0%}, scene building "
          f"{b['sim_scene_building']:.0%}, sim io {b['sim_io']:.0%}, sim waiting at end {b['sim_waiting_at_end']:.0%}; "
          f"scorer {b['scorer']:.0%}; branches {b['branches']:.0%}")
    print(f"offline  wall {wall_o:7.2f} s  cpu* {cpu_o:6.2f} s  {n / wall_o:6.2f} scenes/s   (*cpu: reaped descendants only; the forkserver pool of `counterfactual` is not counted)")
    print("         share of its wall: " + ", ".join(f"{k} {w / wall_o:.0%} ({w:.2f} s)" for k, (w, _) in stages.items()))
    print(f"cosim / offline scenes/s: {wall_o / wall_c:.2f}x;  identical deltas: {same['identical']}/{same['common']} "
          f"common deletions")
    return {"scenes": n, "cosim": {"wall": wall_c, "cpu": cpu_c, "busy_share": b},
            "offline": {k: {"wall": w, "cpu": c} for k, (w, c) in stages.items()}, "compare": same}


def _compare(ours_path: Path, theirs_path: Path) -> dict[str, int]:
    """Deletions common to both tables (loo = the offline set of one), and how many have identical deltas."""
    import numpy as np
    import pandas as pd

    from attnimp_sumo.common import schemas

    ours, theirs = pd.read_parquet(ours_path), pd.read_parquet(theirs_path)
    ours = ours.assign(removed=ours.removed_ids.map(tuple), kind=ours.branch.replace({schemas.LOO: "one"}))
    theirs = theirs.assign(removed=theirs.removed_ids.map(tuple),
                           kind=theirs.branch.where(~theirs.branch.str.startswith("set:one"), "one"))
    m = ours.merge(theirs, on=["scene_id", "kind", "removed"], suffixes=("", "_off"))
    cols = ["sim_traj_delta", "sim_final_disp", "sim_max_disp", "sim_speed_mad", "common_steps", "lane_seq_changed"]
    same = np.ones(len(m), dtype=bool)
    for c in cols:
        same &= (m[c].fillna(-1) == m[f"{c}_off"].fillna(-1)).to_numpy()
    return {"common": int(len(m)), "identical": int(same.sum()), "cosim_rows": int(len(ours))}
