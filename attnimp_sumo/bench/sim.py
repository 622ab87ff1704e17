"""``attnimp bench sim``: the recorder against the bare ``sumo`` binary, side by side in one run.

Every measurement runs in its own process (a fork of this one taken before any simulation starts, or
the ``sumo`` binary as a subprocess), on the same scenario, seed, step, ``--thread-rngs`` and end, with no
SUMO output files except the recorder's own FCD. All runs are the same simulation (SUMO is deterministic
for a seed), so they share one count of vehicle-updates (vehicles in the simulation summed over steps),
taken from the bare libsumo run.

Runs:
  binary     the ``sumo`` binary alone (subprocess)                       - the anchor
  binary-fcd the ``sumo`` binary writing the recorder's FCD Parquet itself (same attributes and compression):
             SUMO's own cost of the output the recorder converts; ``fcd`` cannot be faster than this
  libsumo    libsumo stepping in Python, no queries
  fcd        the recorder, method "fcd": SUMO writes FCD Parquet, converted to vehicles.parquet
             (and the traffic lights' states polled every step into tls.parquet)
  poll       the recorder, method "poll": libsumo polls 7 values of every vehicle every step (+ tls)
  fcd-notls  the recorder "fcd" without the traffic lights (the cost of tls.parquet: fcd / fcd-notls)
  poll-notls the recorder "poll" without the traffic lights
  subscribe  libsumo subscriptions to the same 7 values, results fetched every step (no file written)
  naive      ``SumoSession.poll`` of every vehicle every step (a Python loop, 4 calls per vehicle; no file)
Times are wall clock of the whole process work (recorder: SUMO run plus conversion to the finished file)
and CPU time of that process (less disturbed by other load on a shared machine). With ``--repeat N`` the
runs are interleaved N times and the fastest of each is reported.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import RecordConfig, SimConfig, load_section, read_config

RUNS = ("binary", "binary-fcd", "libsumo", "fcd", "poll", "fcd-notls", "poll-notls", "subscribe", "naive")
_RECORDER_RUNS = ("fcd", "poll", "fcd-notls", "poll-notls")
_ABOUT = {
    "binary": "sumo binary (subprocess)",
    "binary-fcd": "sumo binary writing the same FCD",
    "libsumo": "libsumo stepping, no queries",
    "fcd": "recorder: SUMO FCD parquet",
    "poll": "recorder: libsumo polling",
    "fcd-notls": "recorder: FCD, no traffic lights",
    "poll-notls": "recorder: polling, no traffic lights",
    "subscribe": "libsumo subscriptions (fetch only)",
    "naive": "SumoSession.poll loop (fetch only)",
}


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser(
        "sim", help="recorder vs the bare sumo binary: vehicle-updates/s and ratios",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", metavar="SCENARIO_DIR", help="scenario folder (scenario.sumocfg)")
    p.add_argument("--end", type=float, default=600.0, help="simulation end [s] (default 600)")
    p.add_argument("--seed", type=int, default=1, help="SUMO seed (default 1)")
    p.add_argument("--repeat", type=int, default=1, help="interleaved repetitions; the fastest counts (default 1)")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated subset of {','.join(RUNS)}")
    p.add_argument("--config", metavar="FILE", help="TOML with [sim] and [record] (compression)")
    p.set_defaults(func=_bench)


def _child(conn: Any, kind: str, sumocfg: str, seed: int, end: float, sim: SimConfig, rec: RecordConfig,
           tmp: str) -> None:
    try:
        conn.send(_measure(kind, sumocfg, seed, end, sim, rec, tmp))
    except BaseException as e:  # noqa: BLE001 - the parent reports it
        conn.send({"error": f"{type(e).__name__}: {e}"})
    finally:
        conn.close()
        os._exit(0)


def _measure(kind: str, sumocfg: str, seed: int, end: float, sim: SimConfig, rec: RecordConfig,
             tmp: str) -> dict[str, float]:
    from attnimp_sumo.sim import session as simmod

    if kind in ("binary", "binary-fcd"):
        from attnimp_sumo.sim.recorder import fcd_options

        extra = fcd_options(Path(tmp) / "binary-fcd.parquet", rec.compression) if kind == "binary-fcd" else []
        cmd = simmod.sumo_command(sumocfg, seed, sim, ["--end", repr(end), *extra])
        cmd[0] = simmod.sumo_binary()
        env = dict(os.environ, SUMO_HOME=str(Path(cmd[0]).parent.parent))
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        w0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        wall = time.perf_counter() - w0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        return {"wall": wall, "cpu": (r1.ru_utime + r1.ru_stime) - (r0.ru_utime + r0.ru_stime)}
    if kind in _RECORDER_RUNS:
        from attnimp_sumo.sim.recorder import record

        method = kind.split("-")[0]
        folder = Path(tmp) / kind
        w0, c0 = time.perf_counter(), time.process_time()
        res = record(sumocfg, seed, end, folder / "vehicles.parquet", sim=sim,
                     rec=RecordConfig(method=method, teleport_margin=rec.teleport_margin, compression=rec.compression),
                     progress=False, tls=not kind.endswith("-notls"))
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        for f in folder.iterdir():
            f.unlink()
        return {"wall": wall, "cpu": cpu, "updates": res.rows, "sim_wall": res.sim_seconds,
                "convert_wall": res.convert_seconds, "tls_rows": res.tls_rows}
    w0, c0 = time.perf_counter(), time.process_time()
    updates = 0
    with simmod.SumoSession(sumocfg, seed=seed, sim=sim) as s:
        n = int(round((end - s.time) / sim.step_length))
        for _ in range(n):
            s.step()
            if kind == "libsumo":
                updates += s.vehicle_count()
            elif kind == "subscribe":
                s.subscribe_raw(s.events().departed)
                updates += len(s.subscription_results())
            elif kind == "naive":
                ids = s.vehicle_ids()
                updates += int(s.poll(ids)["valid"].sum())
    return {"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0, "updates": updates}


def _run_one(kind: str, sumocfg: str, seed: int, end: float, sim: SimConfig, rec: RecordConfig,
             tmp: str) -> dict[str, float]:
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(child, kind, sumocfg, seed, end, sim, rec, tmp))
    proc.start()
    child.close()
    out = parent.recv()
    proc.join()
    if "error" in out:
        raise RuntimeError(f"bench sim: run {kind!r} failed: {out['error']}")
    return out


def _bench(args: argparse.Namespace) -> int:
    from attnimp_sumo.sim.recorder import check_sumocfg

    runs = [r.strip() for r in args.runs.split(",") if r.strip()]
    bad = [r for r in runs if r not in RUNS]
    if bad:
        raise ValueError(f"--runs: unknown run(s) {bad}; expected some of {list(RUNS)}")
    if args.repeat < 1:
        raise ValueError(f"--repeat: expected >= 1, got {args.repeat}")
    folder = Path(args.scenario)
    sumocfg = folder / "scenario.sumocfg" if folder.is_dir() else folder
    check_sumocfg(sumocfg)
    data = read_config(args.config, ("sim", "record"))
    sim = load_section(SimConfig, data, "sim")
    rec = load_section(RecordConfig, data, "record")
    if "libsumo" not in runs:
        runs.insert(0, "libsumo")  # the vehicle-update count comes from it
    best: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="attnimp-bench-sim-") as tmp:
        for rep in range(args.repeat):
            for kind in runs:
                print(f"bench sim: [{rep + 1}/{args.repeat}] {kind} ...", file=sys.stderr, flush=True)
                m = _run_one(kind, str(sumocfg), args.seed, args.end, sim, rec, tmp)
                if kind not in best:
                    best[kind] = m
                else:
                    best[kind] = {k: min(v, m.get(k, v)) for k, v in best[kind].items()}
    updates = int(best["libsumo"]["updates"])
    for kind in (*_RECORDER_RUNS, "subscribe", "naive"):
        if kind in best and int(best[kind]["updates"]) != updates:
            print(f"bench sim: warning: {kind} counted {int(best[kind]['updates'])} updates, libsumo {updates}",
                  file=sys.stderr)
    steps = int(round(args.end / sim.step_length))
    print(f"bench sim: {sumocfg} seed {args.seed}, t <= {args.end:g} s ({steps} steps), {updates} vehicle-updates "
          f"(mean {updates / max(1, steps):.0f} vehicles/step), best of {args.repeat}")
    anchor = best.get("binary")
    head = f"{'run':<10} {'what':<36} {'wall [s]':>9} {'cpu [s]':>8} {'updates/s':>10} {'x binary':>9} {'x bin cpu':>9}"
    print(head)
    print("-" * len(head))
    for kind in runs:
        m = best[kind]
        rate = updates / m["wall"]
        rw = f"{anchor['wall'] / m['wall']:.2f}" if anchor else "-"
        rc = f"{anchor['cpu'] / m['cpu']:.2f}" if anchor and m["cpu"] > 0 else "-"
        print(f"{kind:<10} {_ABOUT[kind]:<36} {m['wall']:>9.2f} {m['cpu']:>8.2f} {rate:>10.0f} {rw:>9} {rc:>9}")
    for kind in _RECORDER_RUNS:
        if kind in best:
            m = best[kind]
            print(f"{kind}: SUMO run {m['sim_wall']:.2f} s + conversion to vehicles.parquet {m['convert_wall']:.2f} s")
    if "binary-fcd" in best and anchor:
        bf = best["binary-fcd"]
        print(f"SUMO's own FCD writing: the binary with the recorder's FCD output runs at "
              f"{anchor['wall'] / bf['wall']:.2f}x the bare binary (wall; {anchor['cpu'] / max(bf['cpu'], 1e-9):.2f}x cpu)")
        if "fcd" in best:
            m = best["fcd"]
            print(f"recorder fcd against the binary writing the same FCD: {bf['wall'] / m['wall']:.2f}x wall, "
                  f"{bf['cpu'] / max(m['cpu'], 1e-9):.2f}x cpu (the rest: libsumo in Python, the traffic "
                  f"lights, the conversion to vehicles.parquet)")
    for kind in ("fcd", "poll"):
        if kind in best and f"{kind}-notls" in best:
            on, off = best[kind], best[f"{kind}-notls"]
            print(f"traffic lights ({kind}): {int(on['tls_rows'])} tls rows; with / without = "
                  f"{on['wall'] / off['wall']:.3f} wall, {on['cpu'] / max(off['cpu'], 1e-9):.3f} cpu "
                  f"({on['cpu'] - off['cpu']:+.2f} s cpu)")
    return 0
