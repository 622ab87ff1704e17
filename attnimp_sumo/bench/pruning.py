"""``attnimp bench counterfactual SCENARIO_DIR --prune``: full vs pruned branches, side by side.

On the same scenes (t0, t0 + 10 s, ...; at each the ``--egos`` passenger cars with the most vehicles
within the scene radius), every leave-one-out branch of the scene runs twice from the same live state in
one run: full (``branching.run_forked``) and pruned (``pruning.run_pruned``, its full control branch and
check included). Reported: branches per core-second of each (CPU time of this process and its children),
their ratio, the scene's pruning mode and the share of leave-one-out deltas that agree within 1 mm, with
the largest disagreement. Timings are printed, never asserted.
"""

from __future__ import annotations

import os
import resource
import time
from typing import Any

import numpy as np

from attnimp_sumo.common import schemas


def _cpu() -> float:
    me, ch = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime


def compare(src: Any, sim: Any, horizon: Any, scene_cfg: Any, t0: float, scenes: int, egos: int,
            reach: float = 1.0) -> dict[str, Any]:
    """Measure full vs pruned branches on ``scenes`` branch times x ``egos`` egos; see the module docstring."""
    from attnimp_sumo.common.config import CounterfactualConfig
    from attnimp_sumo.sim import session as simmod
    from attnimp_sumo.sim.branching import Branch, deltas, run_forked
    from attnimp_sumo.sim.counterfactual import SceneSpec, live_scene
    from attnimp_sumo.sim.pruning import AGREE_M, run_pruned

    cfg = CounterfactualConfig(prune=True, prune_reach=reach)
    steps = horizon.future_steps
    horizon_s = steps * sim.step_length
    rows = []
    with simmod.SumoSession(src.sumocfg, seed=src.seed, sim=sim) as s:
        v_max = s.network_max_speed()
        bound = scene_cfg.radius + reach * horizon_s * v_max
        for k in range(scenes):
            s.step_until(t0 + 10.0 * k)
            ids = s.vehicle_ids()
            st = s.poll(ids)
            xy = np.stack([st["x"], st["y"]], axis=1)
            cars = [i for i, v in enumerate(ids) if s.static_of(v)[2] == "passenger"]
            dense = sorted(cars, key=lambda i: (-int((np.hypot(*(xy - xy[i]).T) <= scene_cfg.radius).sum()), ids[i]))
            for i in dense[:egos]:
                spec = SceneSpec(src.scenario, src.seed, s.time, ids[i])
                live = live_scene(s, ids[i], scene_cfg, horizon_s, v_max)
                branches = [Branch(schemas.CONTROL), *(Branch(schemas.LOO, (a,)) for a in live.agent_ids)]
                c, w = _cpu(), time.perf_counter()
                full, _ = run_forked(s, spec, branches, steps, cfg=cfg)
                full_cpu, full_wall = _cpu() - c, time.perf_counter() - w
                c, w = _cpu(), time.perf_counter()
                pruned, _, info = run_pruned(s, spec, live, branches, steps, cfg=cfg, reach=bound)
                pr_cpu, pr_wall = _cpu() - c, time.perf_counter() - w
                d_full = np.array([deltas(full[0], b, live.p0)["sim_traj_delta"] for b in full[1:]])
                d_pr = np.array([deltas(pruned[0], b, live.p0)["sim_traj_delta"] for b in pruned[1:]])
                diff = np.abs(d_full - d_pr)
                rows.append({"t0": spec.t0, "ego": spec.ego_id, "vehicles": len(ids), "branches": len(branches),
                             "mode": info["mode"], "reach_m": info["reach_m"], "pruned": info["pruned"],
                             "full_cpu_s": full_cpu, "pruned_cpu_s": pr_cpu, "full_wall_s": full_wall,
                             "pruned_wall_s": pr_wall, "agree_1mm": float(np.mean(diff <= AGREE_M)) if diff.size else None,
                             "max_disagreement_m": float(diff.max()) if diff.size else 0.0})
    if not rows:
        raise ValueError(f"{src.scenario}: no passenger car in the simulation at t0 = {t0:g} s to branch from")
    n = sum(r["branches"] for r in rows)
    full_cpu, pr_cpu = sum(r["full_cpu_s"] for r in rows), sum(r["pruned_cpu_s"] for r in rows)
    diffs = [r for r in rows if r["agree_1mm"] is not None]
    return {"scenario": src.scenario, "t0": t0, "deterministic_drivers": sim.deterministic_drivers,
            "reach_factor": reach, "load_average": os.getloadavg(), "scenes": rows,
            "branches": n, "full_branches_per_core_s": n / full_cpu if full_cpu else None,
            "pruned_branches_per_core_s": n / pr_cpu if pr_cpu else None,
            "speedup_core": full_cpu / pr_cpu if pr_cpu else None,
            "speedup_wall": sum(r["full_wall_s"] for r in rows) / max(1e-9, sum(r["pruned_wall_s"] for r in rows)),
            "agree_1mm": float(np.average([r["agree_1mm"] for r in diffs], weights=[r["branches"] - 1 for r in diffs]))
            if diffs else None,
            "max_disagreement_m": max((r["max_disagreement_m"] for r in rows), default=0.0)}


def print_result(res: dict[str, Any]) -> None:
    print(f"{res['scenario']} t0 = {res['t0']:g} s, deterministic drivers: {res['deterministic_drivers']}, "
          f"reach factor {res['reach_factor']:g} (load average {res['load_average'][0]:.1f})")
    print(f"{'t0':>7} {'ego':>18} {'veh':>5} {'br':>4} {'mode':>8} {'R [m]':>7} {'pruned':>6} "
          f"{'full CPU':>9} {'pruned CPU':>10} {'agree':>6} {'max dis [m]':>11}")
    for r in res["scenes"]:
        reach = f"{r['reach_m']:.0f}" if r["reach_m"] is not None else "-"
        agree = f"{r['agree_1mm']:.3f}" if r["agree_1mm"] is not None else "-"
        print(f"{r['t0']:7.1f} {r['ego'][:18]:>18} {r['vehicles']:5d} {r['branches']:4d} {r['mode']:>8} "
              f"{reach:>7} {r['pruned']:6d} {r['full_cpu_s']:8.2f}s {r['pruned_cpu_s']:9.2f}s {agree:>6} "
              f"{r['max_disagreement_m']:11.4f}")
    print(f"branches per core-second: full {res['full_branches_per_core_s']:.2f}, pruned "
          f"{res['pruned_branches_per_core_s']:.2f} ({res['speedup_core']:.2f}x; wall {res['speedup_wall']:.2f}x); "
          f"leave-one-out deltas within 1 mm: {res['agree_1mm']}, largest disagreement "
          f"{res['max_disagreement_m']:.4f} m")

