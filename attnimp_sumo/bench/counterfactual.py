"""``attnimp bench counterfactual SCENARIO_DIR``: the cost of a counterfactual branch, side by side.

On the same scenes (t0, t0 + spacing, ...; at each the passenger car with the most vehicles within the
scene radius whose control branch keeps it for the whole horizon), measured in one run:

- one branch: a forked child (fork, delete, step the horizon, send the ego's track, exit), as the
  harness runs it, wall time seen by the parent;
- the floor: the same horizon stepped in-process with nothing else (once per scene, in the parent), and
  paired per branch: each branch's horizon stepped in-process in a process that owns its memory (after
  an exact ``simulation.load``), so the branch / floor ratio is a median over pairs of identical work;
- the fork alone (a child that exits at once);
- a branch that records every agent's future (``[counterfactual] record_agents``, the training data) vs one
  that records the ego's only, the same branches interleaved;
- naive replay per removal: a fresh simulation from t = 0 to t0, delete, step the horizon (one run);
- in-process ``simulation.loadState`` per removal (in a forked child, so the parent stays exact), and
  how many of its ego tracks differ from the forked ones (it is not exact with random drivers);
- ``simulation.load`` of the saved state per removal (the exact ``--branching load`` fallback);
- the leave-one-out set with 1 vs 2 branches at a time from one simulation (what ``--workers 2`` does for
  a single scenario).
Timings are printed, never asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pickle
import statistics
import time
from pathlib import Path

import numpy as np

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    SceneConfig,
    SimConfig,
    load_section,
    read_config,
)


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("counterfactual", help="cost of a counterfactual branch vs the floor, replay, loadState",
                        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", metavar="SCENARIO_DIR")
    p.add_argument("--t0", type=float, default=900.0, help="first branch time [s] (default 900)")
    p.add_argument("--scenes", type=int, default=2, help="scenes, 10 s apart (default 2)")
    p.add_argument("--branches", type=int, default=12, help="leave-one-out branches per scene (default 12)")
    p.add_argument("--seed", type=int, help="simulation seed (default: the scenario's)")
    p.add_argument("--no-replay", action="store_true", help="skip the naive replay from t = 0")
    p.add_argument("--config", metavar="FILE", help="TOML with [sim] [horizon] [scene] sections")
    p.add_argument("--json", metavar="FILE", help="also write the measurements as JSON")
    p.add_argument("--prune", action="store_true", help="instead: full vs pruned branches on the same scenes "
                   "(branches per core-second, agreement of the deltas; see attnimp_sumo/bench/pruning.py)")
    p.add_argument("--egos", type=int, default=2, help="with --prune: egos per branch time (default 2)")
    p.add_argument("--reach", type=float, default=1.0, help="with --prune: counterfactual.prune_reach (default 1)")
    p.add_argument("--deterministic-drivers", action="store_true", help="sigma = 0 for every driver")
    p.set_defaults(func=main)


def _ms(x: float) -> str:
    return f"{1000 * x:8.1f} ms"


def main(args: argparse.Namespace) -> int:
    from attnimp_sumo.sim import counterfactual as cf
    from attnimp_sumo.sim import session as simmod
    from attnimp_sumo.sim.branching import step_horizon
    from attnimp_sumo.sim.runner import resolve_source

    data = read_config(args.config, ("sim", "horizon", "scene", "counterfactual"))
    sim = load_section(SimConfig, data, "sim")
    horizon = load_section(HorizonConfig, data, "horizon")
    scene_cfg = load_section(SceneConfig, data, "scene")
    cfg = CounterfactualConfig()
    if args.scenes < 1 or args.branches < 2:
        raise ValueError("--scenes must be >= 1 and --branches >= 2")
    if args.deterministic_drivers:
        sim = dataclasses.replace(sim, deterministic_drivers=True)
    src = resolve_source(args.scenario, args.seed)
    steps = horizon.future_steps
    horizon_s = steps * sim.step_length
    last = args.t0 + 10.0 * (args.scenes - 1) + horizon_s
    if last > src.end + 1e-9:
        raise ValueError(f"{args.scenario}: its end is {src.end:g} s, but --t0 {args.t0:g} with --scenes "
                         f"{args.scenes} needs the simulation until {last:g} s (import it with a later --end)")
    if args.prune:
        from attnimp_sumo.bench.pruning import compare, print_result

        res = compare(src, sim, horizon, scene_cfg, args.t0, args.scenes, args.egos, args.reach)
        print_result(res)
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2, default=float))
        return 0
    res: dict = {"scenario": src.scenario, "t0": args.t0, "steps": steps, "scenes": [],
                 "load_average": os.getloadavg()}
    t = time.perf_counter()
    session = simmod.SumoSession(src.sumocfg, seed=src.seed, sim=sim, extra=simmod.EXACT_STATE_OPTIONS).start()
    res["start_s"] = time.perf_counter() - t
    first_loo: tuple[cf.SceneSpec, cf.Branch, cf.BranchTrack] | None = None
    try:
        v_max = session.network_max_speed()
        t = time.perf_counter()
        session.step_until(args.t0)
        res["warmup_s"] = time.perf_counter() - t
        if abs(session.time - args.t0) > 0.5 * sim.step_length:
            raise ValueError(f"{args.scenario}: the simulation ends before t0 = {args.t0} s")
        for k in range(args.scenes):
            t0 = args.t0 + 10.0 * k
            session.step_until(t0)
            sc = _scene(session, cf, simmod, src, t0, scene_cfg, horizon_s, v_max, steps, cfg, args.branches)
            if first_loo is None:
                first_loo = (sc["spec"], sc["branches"][1], sc["tracks"][1])
            res["scenes"].append({k: v for k, v in sc.items() if k not in ("spec", "branches", "tracks")})
    finally:
        session.close()
    if not args.no_replay and first_loo is not None:
        spec, br, tr = first_loo
        t = time.perf_counter()
        with simmod.SumoSession(src.sumocfg, seed=src.seed, sim=sim, extra=simmod.EXACT_STATE_OPTIONS) as s2:
            s2.step_until(spec.t0)
            s2.remove(br.removed_ids)
            rep = step_horizon(s2, spec.ego_id, steps)
        res["naive_replay_s"] = time.perf_counter() - t
        res["naive_replay_equals_fork"] = rep.identical(tr)
    _print(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float))
    return 0


def _scene(session, cf, simmod, src, t0, scene_cfg, horizon_s, v_max, steps, cfg, n_branches) -> dict:  # noqa: ANN001
    """Measure one scene at the session's current time t0 (the session is left at t0 + horizon)."""
    from attnimp_sumo.sim.branching import step_horizon

    ids = session.vehicle_ids()
    st = session.poll(ids)
    xy = np.stack([st["x"], st["y"]], axis=1)
    cars = [i for i, v in enumerate(ids) if session.static_of(v)[2] == "passenger"]
    dense = sorted(cars, key=lambda i: (-int((np.hypot(*(xy - xy[i]).T) <= scene_cfg.radius).sum()), ids[i]))
    for i in dense[:20]:
        spec = cf.SceneSpec(src.scenario, src.seed, t0, ids[i])
        live = cf.live_scene(session, spec.ego_id, scene_cfg, horizon_s, v_max)
        (ctrl,), _ = cf.run_forked(session, spec, [cf.Branch(schemas.CONTROL)], steps, cfg=cfg)
        if not ctrl.arrived and len(live.agent_ids) >= 2:
            break
    else:
        raise ValueError(f"{src.path}: no passenger car at t0 = {t0} s with agents that stays for the horizon")
    branches = [cf.Branch(schemas.CONTROL)] + [cf.Branch(schemas.LOO, (a,)) for a in live.agent_ids[: n_branches - 1]]
    out: dict = {"t0": t0, "vehicles": len(ids), "agents": len(live.agent_ids), "ego": spec.ego_id,
                 "n_branches": len(branches)}
    # fork alone
    fork_s = []
    for _ in range(10):
        t = time.perf_counter()
        pid = os.fork()
        if pid == 0:
            os._exit(0)
        os.waitpid(pid, 0)
        fork_s.append(time.perf_counter() - t)
    out["fork_alone_s"] = statistics.median(fork_s)
    # branches one at a time, then two at a time (same branches: results must agree)
    t = time.perf_counter()
    cpu: list[float] = []
    tracks1, secs1 = cf.run_forked(session, spec, branches, steps, cfg=cfg, concurrency=1, cpu=cpu)
    out["set_1_worker_s"] = time.perf_counter() - t
    out["branch_cpu_s_median"] = statistics.median(cpu)
    t = time.perf_counter()
    tracks2, _ = cf.run_forked(session, spec, branches, steps, cfg=cfg, concurrency=2)
    out["set_2_workers_s"] = time.perf_counter() - t
    out["two_workers_identical"] = all(a.identical(b) for a, b in zip(tracks1, tracks2, strict=True))
    out["branch_s_median"] = statistics.median(secs1)
    # recording every agent's future ([counterfactual] record_agents) vs the ego's only: the same branches,
    # interleaved (ego, all, ego, all) so that both see the same load; medians over every branch of both rounds
    rec: dict[str, list[float]] = {"ego_wall": [], "ego_cpu": [], "all_wall": [], "all_cpu": []}
    same = True
    for _ in range(2):
        for key, ids in (("ego", ()), ("all", live.agent_ids)):
            c: list[float] = []
            trs, ws = cf.run_forked(session, spec, branches, steps, cfg=cfg, agent_ids=ids, concurrency=1, cpu=c)
            rec[f"{key}_wall"] += ws
            rec[f"{key}_cpu"] += c
            same = same and all(a.identical(b) for a, b in zip(trs, tracks1, strict=True))
    for k, v in rec.items():
        out[f"record_{k}_s_median"] = statistics.median(v)
    out["record_all_over_ego_wall"] = out["record_all_wall_s_median"] / max(out["record_ego_wall_s_median"], 1e-9)
    out["record_all_over_ego_cpu"] = out["record_all_cpu_s_median"] / max(out["record_ego_cpu_s_median"], 1e-9)
    out["record_all_ego_identical"] = same
    out["branch_s_all"] = secs1
    out["loo_moved_ego_gt_1mm"] = sum(
        cf.deltas(tracks1[0], tr, np.array([0.0, 0.0]))["sim_traj_delta"] > 1e-3 for tr in tracks1[1:])
    # in-process loadState per removal, in a child so the parent stays on the exact trajectory
    state = Path(f"/tmp/attnimp-bench-state-{os.getpid()}.xml")
    session.save_state(state)
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            session.forget_after_fork()
            got = []
            for b in branches:
                t = time.perf_counter()
                c = time.process_time()
                session.load_state_in_process(state)
                session.remove(b.removed_ids)
                tr = step_horizon(session, spec.ego_id, steps)
                got.append((time.perf_counter() - t, time.process_time() - c, tr))
            loaded, floors = [], []
            for b in branches:  # the exact fallback (--branching load), after the inexact loadState ones
                t = time.perf_counter()
                c = time.process_time()
                session.reload_state(state, t0)
                session.remove(b.removed_ids)
                ts, cs = time.perf_counter(), time.process_time()
                tr = step_horizon(session, spec.ego_id, steps)
                # the stepping alone: this branch's horizon in-process on memory this process owns
                floors.append((time.perf_counter() - ts, time.process_time() - cs))
                loaded.append((time.perf_counter() - t, time.process_time() - c, tr))
            data = pickle.dumps((got, loaded, floors))
        except BaseException as e:  # noqa: BLE001
            data = pickle.dumps(repr(e))
        with os.fdopen(w, "wb") as fh:
            fh.write(data)
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        got = pickle.loads(fh.read())
    os.waitpid(pid, 0)
    state.unlink(missing_ok=True)
    if isinstance(got, str):
        raise RuntimeError(f"loadState child failed: {got}")
    got, loaded, floors = got
    # paired floor: the same branch stepped in-process (after an exact load), one per branch
    out["floor_paired_cpu_s_median"] = statistics.median(c for _, c in floors)
    out["floor_paired_s_median"] = statistics.median(w for w, _ in floors)
    out["branch_over_floor_cpu_paired_median"] = statistics.median(
        b / max(f, 1e-9) for b, (_, f) in zip(cpu, floors, strict=True))
    out["branch_over_floor_wall_paired_median"] = statistics.median(
        b / max(f, 1e-9) for b, (f, _) in zip(secs1, floors, strict=True))
    out["load_s_median"] = statistics.median(x for x, _, _ in loaded)
    out["load_cpu_s_median"] = statistics.median(x for _, x, _ in loaded)
    out["load_tracks_differing"] = sum(not tr.identical(f) for (_, _, tr), f in zip(loaded, tracks1, strict=True))
    out["loadstate_s_median"] = statistics.median(x for x, _, _ in got)
    out["loadstate_cpu_s_median"] = statistics.median(x for _, x, _ in got)
    out["loadstate_tracks_differing"] = sum(not tr.identical(f) for (_, _, tr), f in zip(got, tracks1, strict=True))
    # the floor: the same horizon in-process, nothing else (the parent moves on to t0 + horizon)
    t = time.perf_counter()
    c = time.process_time()
    floor_track = step_horizon(session, spec.ego_id, steps)
    out["floor_s"] = time.perf_counter() - t
    out["floor_cpu_s"] = time.process_time() - c
    out["floor_equals_control"] = floor_track.identical(tracks1[0])
    return {**out, "spec": spec, "branches": branches, "tracks": tracks1}


def _print(res: dict) -> None:
    print(f"attnimp bench counterfactual: {res['scenario']}, horizon {res['steps']} steps, "
          f"load average {res['load_average'][0]:.2f} at start (the cores may be shared: CPU times [cpu] are "
          f"the robust comparison, wall times [wall] include waiting for a core)")
    print(f"  start {res['start_s']:.2f} s, warm-up to t0 = {res['t0']:g} s: {res['warmup_s']:.2f} s wall")
    for s in res["scenes"]:
        fl, flc = s["floor_s"], s["floor_cpu_s"]
        print(f"  scene t0 = {s['t0']:g} s: {s['vehicles']} vehicles, ego {s['ego']} with {s['agents']} agents, "
              f"{s['n_branches']} branches ({s['loo_moved_ego_gt_1mm']} of {s['n_branches'] - 1} deletions moved "
              f"the ego > 1 mm)")
        print(f"    floor (horizon in-process)  wall {_ms(fl)}  cpu {_ms(flc)}   1.00x   (= forked control: "
              f"{s['floor_equals_control']})")
        print(f"    floor, paired (per branch)  wall {_ms(s['floor_paired_s_median'])}  cpu "
              f"{_ms(s['floor_paired_cpu_s_median'])}   (each branch's horizon stepped in-process after an exact load)")
        print(f"    one branch (fork, median)   wall {_ms(s['branch_s_median'])}  cpu {_ms(s['branch_cpu_s_median'])}"
              f"   {s['branch_s_median'] / fl:.2f}x wall, {s['branch_cpu_s_median'] / flc:.2f}x cpu of the parent floor;"
              f" paired: {s['branch_over_floor_wall_paired_median']:.2f}x wall, "
              f"{s['branch_over_floor_cpu_paired_median']:.2f}x cpu")
        print(f"    fork alone (median)         wall {_ms(s['fork_alone_s'])}")
        print(f"    recording every agent       wall {_ms(s['record_all_wall_s_median'])}  cpu "
              f"{_ms(s['record_all_cpu_s_median'])}   {s['record_all_over_ego_wall']:.2f}x wall, "
              f"{s['record_all_over_ego_cpu']:.2f}x cpu of the ego only ({_ms(s['record_ego_wall_s_median']).strip()} "
              f"wall, {_ms(s['record_ego_cpu_s_median']).strip()} cpu; interleaved; ego tracks identical: "
              f"{s['record_all_ego_identical']})")
        print(f"    loadState per removal       wall {_ms(s['loadstate_s_median'])}  cpu "
              f"{_ms(s['loadstate_cpu_s_median'])}   {s['loadstate_cpu_s_median'] / flc:.2f}x cpu; INEXACT: "
              f"{s['loadstate_tracks_differing']} of {s['n_branches']} ego tracks differ from fork")
        print(f"    simulation.load per removal wall {_ms(s['load_s_median'])}  cpu "
              f"{_ms(s['load_cpu_s_median'])}   {s['load_cpu_s_median'] / flc:.2f}x cpu; exact fallback: "
              f"{s['load_tracks_differing']} of {s['n_branches']} ego tracks differ from fork")
        print(f"    {s['n_branches']} branches, 1 at a time     wall {s['set_1_worker_s']:8.2f} s")
        print(f"    {s['n_branches']} branches, 2 at a time     wall {s['set_2_workers_s']:8.2f} s   "
              f"{s['set_1_worker_s'] / s['set_2_workers_s']:.2f}x   (identical: {s['two_workers_identical']})")
    if "naive_replay_s" in res:
        b = statistics.median(s["branch_s_median"] for s in res["scenes"])
        print(f"  naive replay from t = 0 per removal: wall {res['naive_replay_s']:.2f} s = "
              f"{res['naive_replay_s'] / b:.0f}x one branch (same ego track as the fork: "
              f"{res['naive_replay_equals_fork']})")
