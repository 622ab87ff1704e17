"""Co-simulation: the predictor in the loop with libsumo, deleting the vehicles it ranks highest (no torch).

One simulation process per scenario and seed steps SUMO forward and polls every vehicle each step (the
recorder's "poll" values, with SUMO's angle rounded to float32 as its FCD file stores it, so the rows are
the rows ``attnimp simulate`` records). The model runs in its own process
(:mod:`attnimp_sumo.model.scorer_process`, torch, no libsumo), fed batches of scenes through a pipe.

**What the scene at t0 contains, and when it is built.** The model needs only the history and the map,
but a scene of the dataset also holds the ego's factual 8 s future (``Scene.validate``, and the scores'
``pred_error_delta`` is measured against it), and the egos of a branch point are chosen by the sampling
rule, which asks that the ego stays valid over the whole future. Rather than build a history-only scene
that would differ from the recorded one, each branch point t0 forks a *holder*: a copy of the simulation
at t0 (``os.fork``, bit-exact, ~5 ms) that waits on a pipe. The main simulation keeps stepping; at
t0 + F (+ the recorder's teleport margin, so teleport masks are final) its own polls hold the window
[t0 - H, t0 + F]: the uninterrupted run *is* the control branch (fork is exact). The window goes through
the recorder's own conversion (``record.vehicles_table``), the recorder's sampling rule
(``record.sample_scenes``) and the dataset builder (``scenes.build_scene``): one code path, the same scene
ids and arrays as ``simulate -> dataset build``. The scenes go to the scorer while the simulation steps on;
when the scores of a t0 are back, the top-k of ``--scorer`` (``runner.topk_removal_sets``'s rule) are sent
to that t0's holder, which forks the branches from its t0 state with the counterfactual harness
(``counterfactual.live_scene`` / ``run_forked`` / ``make_rows``): control (+ control2), placebo, each top-k
agent alone (``loo``), remove_all, ``set:top<k>_<scorer>`` and ``set:bottom<k>_<scorer>`` (the k lowest ranked,
a contrast). So stepping, scoring and branching of different branch points overlap.

**Outputs** (``--out DIR``): ``scores.parquet`` (the columns of ``attnimp score``), ``counterfactuals.parquet``
and ``summary.json`` (the columns of ``attnimp counterfactual``, merged by ``runner.merge``), ``scenes.parquet``
(the branch points), ``cosim.json`` (timings and busy shares of each side) and ``config.toml``. ``attnimp
report --scores DIR/scores.parquet --counterfactuals DIR`` reads it unchanged. Parts: ``parts/`` (the
runner's store: one file per scene and removal sets), ``score_parts/`` (one scores table per scene) and
``points/`` (one file per finished branch point): a rerun with the same ``--out`` replays the simulation
(deterministic) and forks, scores and branches only what is missing; scores already written are reused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import pickle
import select
import struct
import subprocess
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import (
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    RecordConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
    to_dict,
    write_config,
)
from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.sampling import candidate_steps, time_ms
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.scenes.build import SceneError, build_scene
from attnimp_sumo.scenes.lanegraph import read_lanes_table
from attnimp_sumo.scenes.segments import LaneSegments
from attnimp_sumo.scenes.shards import shard_bytes
from attnimp_sumo.scenes.tracks import Tracks
from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import recorder as record
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.cosim import holders as hd
from attnimp_sumo.sim.runner import batch as rn

SCORE_PARTS = "score_parts"
POINTS = "points"




@dataclasses.dataclass(frozen=True)
class CosimSettings:
    """Everything a co-simulation task needs (picklable, sent to runner workers)."""

    sim: SimConfig
    horizon: HorizonConfig
    scene: SceneConfig
    sampling: SamplingConfig
    counterfactual: CounterfactualConfig
    record: RecordConfig
    cosim: CosimConfig
    importance: Mapping[str, Any]
    runner: RunnerConfig


class ScorerDied(RuntimeError):
    """The scorer process ended while scenes were waiting for it (the run can be resumed)."""


# ------------------------------------------------------------------------------------- the scorer


class ScorerClient:
    """The scorer process (``python -m attnimp_sumo.model.scorer_process``) seen from the simulation side.

    ``send`` never blocks for long (the scorer drains its input on a thread); ``poll`` reads whatever
    replies are complete. ``busy_seconds`` sums the scorer's own compute time per batch [s].
    """

    def __init__(self, checkpoint: str | Path, importance: Mapping[str, Any], threads: int,
                 die_after: int = 0) -> None:
        cmd = [sys.executable, "-m", "attnimp_sumo.model.scorer_process", "--checkpoint", str(checkpoint),
               "--importance", json.dumps(dict(importance)), "--threads", str(int(threads))]
        if die_after:
            cmd += ["--die-after", str(int(die_after))]
        env = dict(os.environ)
        if threads:
            env.setdefault("OMP_NUM_THREADS", str(threads))
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, bufsize=0,
                                     close_fds=True)
        self.fd = self.proc.stdout.fileno()
        self._buf = bytearray()
        self.info: dict[str, Any] | None = None
        self.busy_seconds = 0.0
        self.batches = 0
        self.started = time.perf_counter()

    def send(self, rid: int, scenes: Sequence[Scene]) -> None:
        data = pickle.dumps(("score", rid, list(scenes)), protocol=5)
        try:
            self.proc.stdin.write(struct.pack("<Q", len(data)) + data)
        except (BrokenPipeError, OSError):
            self.check_alive(force=True)

    def poll(self, timeout: float = 0.0) -> list[tuple]:
        """Complete replies (``("scores", rid, table, busy)`` or ``("error", rid, text)``); raises
        :class:`ScorerDied` when the process is gone and ValueError when it refused the checkpoint."""
        out = []
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if ready:
            chunk = os.read(self.fd, 1 << 20)
            if not chunk:
                self.check_alive(force=True)
            self._buf += chunk
        while len(self._buf) >= 8:
            n = struct.unpack("<Q", self._buf[:8])[0]
            if len(self._buf) < 8 + n:
                break
            msg = pickle.loads(bytes(self._buf[8: 8 + n]))
            del self._buf[: 8 + n]
            if msg[0] == "ready":
                self.info = msg[1]
            elif msg[0] == "fatal":
                raise ValueError(msg[2])
            else:
                if msg[0] == "scores":
                    table = pa.ipc.open_stream(msg[2]).read_all()
                    self.busy_seconds += float(msg[3])
                    self.batches += 1
                    msg = ("scores", msg[1], table, float(msg[3]))
                out.append(msg)
        return out

    def check_alive(self, force: bool = False) -> None:
        rc = self.proc.poll()
        if rc is None and force:
            rc = self.proc.wait(timeout=10)
        if rc is not None:
            how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
            raise ScorerDied(f"the scorer process died ({how})")

    def close(self, kill: bool = False) -> None:
        """Ask the scorer to finish and wait for it (``kill``: end it now)."""
        if kill and self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(Exception):
            data = pickle.dumps(None)
            self.proc.stdin.write(struct.pack("<Q", len(data)) + data)
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        with contextlib.suppress(Exception):
            self.proc.stdout.close()


# ----------------------------------------------------------------------------------- removal sets


def deletions(scores: pd.DataFrame, scorer: str, k: int, bottom: bool
              ) -> tuple[tuple[str, ...], tuple[tuple[str, tuple[str, ...]], ...]]:
    """(the top-k agent ids, the removal sets) of one scene's scores: ``top<k>_<scorer>`` as
    :func:`runner.topk_removal_sets` makes it (none when the scene has fewer than k agents) and, with
    ``bottom``, ``bottom<k>_<scorer>`` = the k agents of the largest ranks. Sets sorted by name."""
    col = f"rank_{scorer}"
    agents = scores[scores["row_kind"] == "agent"]
    if col not in agents.columns:
        raise ValueError(f"cosim.scorer: no column {col!r} in the scores (scorers: "
                         f"{sorted(c[5:] for c in agents.columns if c.startswith('rank_'))})")
    ranked = agents.dropna(subset=[col]).sort_values([col, "agent_id"])
    ids = [str(a) for a in ranked["agent_id"]]
    sets = [(str(r["name"]), tuple(str(x) for x in r["removed_ids"]))
            for r in rn.topk_removal_sets(scores, [scorer], [k]).to_dict("records")]
    if bottom and len(ids) >= k:
        sets.append((f"bottom{k}_{scorer}", tuple(ids[-k:])))
    return tuple(ids[:k]), tuple(sorted(sets))


# ------------------------------------------------------------------------------------- live scenes


def live_vehicles(polls: Sequence[tuple[float, tuple[str, ...], dict[str, list]]],
                  static: Mapping[str, tuple[float, float, str]], teleports: Any, rec: RecordConfig) -> pd.DataFrame:
    """Polled steps (``SumoSession.poll_raw``) -> the rows ``attnimp simulate`` records for them.

    The recorder's own conversion (``record.vehicles_table``); with ``rec.method == "fcd"`` SUMO's angle
    is first rounded to float32, as SUMO's FCD file stores it, so the yaw and centre equal the recording's.
    """
    raw = record.raw_from_polls(list(polls))
    if rec.method == "fcd":
        raw["angle"] = pa.array(raw["angle"].to_numpy().astype(np.float32).astype(np.float64))
    return record.vehicles_table(raw, dict(static), teleports, rec.teleport_margin).to_pandas()


def _score_part(out: Path, scene_id: str) -> Path:
    return out / SCORE_PARTS / f"{hashlib.sha256(scene_id.encode()).hexdigest()[:20]}.parquet"


def _point_file(out: Path, scenario: str, seed: int, k0: int) -> Path:
    return out / POINTS / f"{scenario}-s{seed}-k{k0:07d}.json"


def _table_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


# ----------------------------------------------------------------------------------- one scenario


def run_source(src: rn.Source, out: str | Path, st: CosimSettings, checkpoint: str, *, progress: bool = False,
               fault: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Co-simulate one scenario and seed into ``out`` (parts only; :func:`run_cosim` merges).

    Returns the scenes (``[(scenario, seed, t0, ego), ...]``), their removal sets and the timings.
    ``fault`` (tests): ``{"scorer_die_after": n}`` makes the scorer process die after n batches.
    """
    from tqdm import tqdm

    if "torch" in sys.modules:
        raise RuntimeError("cosim: torch is loaded in the process that would fork SUMO; run it in a worker")
    out = Path(out)
    sim, hz, cc, rec = st.sim, st.horizon, st.cosim, st.record
    dt = sim.step_length
    dt_ms = time_ms(dt)
    hh, ff = hz.history_steps, hz.future_steps
    margin = int(math.ceil(rec.teleport_margin / dt - 1e-9)) + 1
    lanes_file = out / "lanes" / f"{src.scenario}-s{src.seed}.parquet"
    from attnimp_sumo.scenes.lanegraph import write_lanes

    write_lanes(simmod.net_file_of(src.sumocfg), lanes_file)
    graph = LaneSegments.from_frame(read_lanes_table(lanes_file), st.scene.lane_segment_length)

    t_wall = time.perf_counter()
    busy = {"step": 0.0, "build": 0.0, "io": 0.0, "wait": 0.0}
    stats = {"branch_points": 0, "holders": 0, "scenes": 0, "scenes_scored": 0, "scenes_reused": 0,
             "scenes_branched": 0, "scenes_failed": 0, "scenes_skipped": 0, "branches": 0,
             "branch_seconds": 0.0, "branch_cpu_seconds": 0.0}
    all_specs: list[cf.SceneSpec] = []
    all_sets: dict[str, tuple] = {}
    holders: dict[int, hd.Holder] = {}   # k0 -> holder still running
    waiting: dict[int, hd.Holder] = {}   # request id -> holder whose scenes are being scored
    static: dict[str, tuple[float, float, str]] = {}
    teleports = record.Teleports()
    buf: deque = deque(maxlen=hh + ff + margin + 2)
    scorer = ScorerClient(checkpoint, st.importance, cc.threads, int((fault or {}).get("scorer_die_after", 0)))
    rid_next = [0]
    scorer_dead: list[bool] = []
    queued: deque = deque()  # (holder, orders) waiting for a free branch worker
    cap = cc.branch_workers or os.cpu_count() or 1

    def sets_for(h: hd.Holder) -> None:
        """All scores of a holder's scenes are in: write the branch orders."""
        orders = []
        for spec in h.specs:
            sc = h.scores[spec.scene_id]
            loo_ids, sets = deletions(sc, cc.scorer, cc.top_k, cc.bottom_k)
            all_sets[spec.scene_id] = sets
            if rn.part_path(out, rn.scene_key(spec, sets)).exists():
                continue
            orders.append((spec, tuple(str(a) for a in h.scenes[spec.scene_id].agent_ids[1:]), loo_ids, sets))
        if not orders:
            _finish_point(h)
            hd.order_holder(h, orders)
        else:
            queued.append((h, orders))
        release()

    def release() -> None:
        """Let queued holders branch, at most ``branch_workers`` at a time (the rest stay paused)."""
        while queued and sum(1 for x in holders.values() if x.ordered) < cap:
            hd.order_holder(*queued.popleft())

    def _finish_point(h: hd.Holder) -> None:
        if all(rn.part_path(out, rn.scene_key(s, all_sets[s.scene_id])).exists() for s in h.specs):
            atomic_write_bytes(_point_file(out, src.scenario, src.seed, h.k0),
                               json.dumps([[s.scenario, s.seed, s.t0, s.ego_id] for s in h.specs]).encode())

    def build(h: hd.Holder) -> None:
        """The window of ``h.k0`` is complete: its scenes, by the recorder's and the dataset's code."""
        t = time.perf_counter()
        h.built = True
        lo, hi = (h.k0 - hh) * dt_ms, (h.k0 + ff) * dt_ms
        polls = [p for p in buf if lo <= time_ms(p[0]) <= hi]
        specs: list[cf.SceneSpec] = []
        if polls:
            df = live_vehicles(polls, static, teleports, rec)
            chosen = record.sample_scenes(df, src.scenario, src.seed, step_length=dt, horizon=hz,
                                          sampling=st.sampling)
            chosen = chosen[np.round(chosen["t0"].to_numpy() * 1000 / dt_ms).astype(np.int64) == h.k0]
            tracks = Tracks.from_frame(df, dt) if len(chosen) else None
            for r in chosen.itertuples():
                spec = cf.SceneSpec(src.scenario, src.seed, float(r.t0), str(r.ego_id))
                try:
                    h.scenes[spec.scene_id] = build_scene(tracks, graph, spec.ego_id, spec.t0, scenario=src.scenario,
                                                          seed=src.seed, horizon=hz, scene_cfg=st.scene, step_length=dt)
                except SceneError:
                    stats["scenes_skipped"] += 1
                    continue
                specs.append(spec)
        h.specs = specs
        if cc.save_scenes and specs:
            atomic_write_bytes(out / "scene_shards" / f"{src.scenario}-s{src.seed}-k{h.k0:07d}.npz",
                               shard_bytes([h.scenes[s.scene_id] for s in specs]))
        all_specs.extend(specs)
        stats["scenes"] += len(specs)
        busy["build"] += time.perf_counter() - t
        t = time.perf_counter()
        todo = []
        for spec in specs:
            p = _score_part(out, spec.scene_id)
            if p.exists():
                h.scores[spec.scene_id] = pq.read_table(p).to_pandas()
                stats["scenes_reused"] += 1
            else:
                todo.append(h.scenes[spec.scene_id])
        if todo:
            rid = rid_next[0]
            rid_next[0] += 1
            waiting[rid] = h
            scorer.send(rid, todo)
        else:
            sets_for(h)
        busy["io"] += time.perf_counter() - t

    def replay_done(points: list) -> None:
        """A branch point finished in an earlier run: its scenes and sets, from the parts."""
        for x in points:
            spec = cf.SceneSpec(str(x[0]), int(x[1]), float(x[2]), str(x[3]))
            _, sets = deletions(pq.read_table(_score_part(out, spec.scene_id)).to_pandas(), cc.scorer, cc.top_k,
                                cc.bottom_k)
            all_sets[spec.scene_id] = sets
            all_specs.append(spec)
            stats["scenes"] += 1
            stats["scenes_reused"] += 1

    def service(timeout: float = 0.0) -> None:
        """Take the replies that are in (scores -> orders; holder results -> parts)."""
        t = time.perf_counter()
        fds = ([] if scorer_dead else [scorer.fd]) + [h.res_r for h in holders.values() if h.ordered]
        ready, _, _ = select.select(fds, [], [], timeout)
        if timeout:
            busy["wait"] += time.perf_counter() - t
            t = time.perf_counter()
        if not scorer_dead and (scorer.fd in ready or scorer.proc.poll() is not None):
            msgs = scorer.poll(0.0)
            if scorer.info and cc.scorer not in scorer.info["names"]:
                raise ValueError(f"cosim.scorer: {cc.scorer!r} is not a scorer of this {scorer.info['a2a_kind']} "
                                 f"checkpoint (expected one of {', '.join(scorer.info['names'])})")
            for msg in msgs:
                h = waiting.pop(msg[1])
                if msg[0] == "error":
                    raise RuntimeError(f"cosim: the scorer failed on the scenes of t0 = {h.k0 * dt:.1f} s: {msg[2]}")
                df = msg[2].to_pandas()
                for sid, grp in df.groupby("scene_id", sort=False):
                    part = msg[2].filter(pc.equal(msg[2]["scene_id"], sid))
                    atomic_write_bytes(_score_part(out, str(sid)), _table_bytes(part))
                    h.scores[str(sid)] = grp.reset_index(drop=True)
                    stats["scenes_scored"] += 1
                sets_for(h)
        for h in list(holders.values()):
            if h.res_r not in ready:
                continue
            chunk = os.read(h.res_r, 1 << 20)
            if chunk:
                h.buf += chunk
                continue
            del holders[h.k0]
            os.close(h.res_r)
            os.waitpid(h.pid, 0)
            try:
                kind, outcomes, cpu = pickle.loads(bytes(h.buf)) if h.buf else ("error", "the holder died", 0.0)
            except Exception as e:  # noqa: BLE001 - a garbled reply fails the point's scenes
                kind, outcomes, cpu = "error", f"unreadable holder reply ({type(e).__name__})", 0.0
            if kind != "ok":
                outcomes = [cf.SceneOutcome(s, [], error=str(outcomes)) for s in h.specs
                            if not rn.part_path(out, rn.scene_key(s, all_sets[s.scene_id])).exists()]
            stats["branch_cpu_seconds"] += cpu
            for o in outcomes:
                rn.write_outcome(out, o, all_sets[o.spec.scene_id])
                stats["scenes_failed" if o.error else "scenes_branched"] += 1
                stats["branches"] += len(o.rows)
                stats["branch_seconds"] += float(sum(o.branch_seconds))
            _finish_point(h)
            release()
        busy["io"] += time.perf_counter() - t

    try:
        with simmod.SumoSession(src.sumocfg, seed=src.seed, sim=sim) as s:
            v_max = simmod.network_max_speed()
            begin = s.time
            n_steps = max(0, int(round((src.end - begin) / dt)))
            grid = set(candidate_steps(st.sampling, dt, n_steps + int(round(begin / dt))))
            bar = tqdm(total=round(n_steps * dt, 1), unit="s", desc=f"cosim {src.scenario}", file=sys.stderr,
                       disable=not progress, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]")
            k_end = int(round(begin / dt)) + n_steps
            for i in range(n_steps):
                t = time.perf_counter()
                s.step()
                now = record.note_step(s, static, teleports)
                ids = s.vehicle_ids()
                if ids:
                    buf.append((now, ids, s.poll_raw(ids)))
                busy["step"] += time.perf_counter() - t
                k = time_ms(now) // dt_ms
                if k in grid and k + ff <= k_end:
                    stats["branch_points"] += 1
                    pf = _point_file(out, src.scenario, src.seed, k)
                    if pf.exists():
                        replay_done(json.loads(pf.read_text()))
                    else:
                        holders[k] = hd.fork_holder(s, k, st, v_max, list(holders.values()))
                        stats["holders"] += 1
                for k0 in [k0 for k0 in list(holders) if not holders[k0].built and k0 + ff + margin <= k]:
                    build(holders[k0])
                service(0.0)
                if i % 50 == 49:
                    bar.update(50 * dt)
                    if s.min_expected() == 0:
                        break
            bar.update(bar.total - bar.n)
            bar.close()
            for k0 in sorted(holders):
                if not holders[k0].built:
                    build(holders[k0])
        deadline = time.perf_counter() + cc.reply_timeout
        while holders or waiting:
            if time.perf_counter() > deadline:
                raise RuntimeError(f"cosim: no reply from the scorer or a holder within {cc.reply_timeout:g} s")
            service(0.5)
            if waiting:
                scorer.check_alive()
    except ScorerDied as e:
        # the branch points already ordered do not need the scorer: let them finish and keep their parts
        scorer_dead.append(True)
        deadline = time.perf_counter() + cc.reply_timeout
        while (queued or any(h.ordered for h in holders.values())) and time.perf_counter() < deadline:
            service(0.5)
        raise ScorerDied(f"{src.scenario}/s{src.seed}: {e} with {len(waiting)} batch(es) of scenes waiting; "
                         f"everything finished is saved in {out}: rerun the same command to resume") from None
    except BaseException:
        scorer.close(kill=True)  # an error: nothing more is wanted from it
        raise
    finally:
        for h in list(holders.values()):
            hd.kill_holder(h)
        scorer.close()

    wall = time.perf_counter() - t_wall
    return {"scenario": src.scenario, "seed": src.seed,
            "scenes": [(s.scenario, s.seed, s.t0, s.ego_id) for s in all_specs],
            "sets": {k: [[n, list(v)] for n, v in sets] for k, sets in all_sets.items()},
            "score_names": (scorer.info or {}).get("names"), "layers": (scorer.info or {}).get("layers"),
            "a2a_kind": (scorer.info or {}).get("a2a_kind"),
            "timings": {"wall_seconds": wall, **{f"sim_{k}_seconds": v for k, v in busy.items()},
                        "scorer_busy_seconds": scorer.busy_seconds, "scorer_batches": scorer.batches,
                        "scorer_load_seconds": (scorer.info or {}).get("load_seconds")},
            "stats": stats}


def _task(src: rn.Source, out: str, st: CosimSettings, checkpoint: str,
          fault: Mapping[str, Any] | None) -> dict[str, Any]:
    """Worker body of a runner executor (pebble or Ray): one scenario and seed."""
    return run_source(src, out, st, checkpoint, progress=False, fault=fault)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_cosim(inputs: Sequence[str | Path], out: str | Path, st: CosimSettings, checkpoint: str | Path, *,
              seed: int | None = None, end: float | None = None, progress: bool = True,
              fault: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``attnimp cosim``: co-simulate scenario folders into ``out`` (resumed when it exists); returns the
    run summary (also ``out/cosim.json``).

    One input on the local backend runs in this process (when torch is not loaded here); several inputs,
    or ``runner.backend = "ray"``, run one task per scenario and seed on the runner's executor.
    Raises :class:`ScorerDied` (one line) when the scorer process dies; rerunning resumes.
    """
    t_wall = time.perf_counter()
    out = Path(out)
    ckpt = Path(checkpoint).resolve()
    if not ckpt.is_file():
        raise ValueError(f"{ckpt}: checkpoint not found")
    if not inputs:
        raise ValueError("cosim: give at least one SCENARIO_DIR")
    sources = [rn.resolve_source(p, seed) for p in inputs]
    for s in sources:
        if s.scenes is not None:
            raise ValueError(f"{s.path}: a run folder; cosim steps a scenario folder (its run.toml names it)")
    if end is not None:
        if end <= 0:
            raise ValueError(f"--end: expected a positive time [s], got {end}")
        sources = [dataclasses.replace(s, end=min(s.end, end)) for s in sources]
    names = [(s.scenario, s.seed) for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"two inputs are the same scenario and seed: {sorted(n for n in names if names.count(n) > 1)}")
    if st.runner.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--backend ray: Ray is not installed (pip install 'attnimp-sumo[distributed]')") from None
    cosim_sec = {k: v for k, v in to_dict(st.cosim).items() if k not in ("threads", "reply_timeout", "save_scenes", "branch_workers")}
    inputs_sec = {"paths": [s.path for s in sources], "seeds": [s.seed for s in sources],
                  "ends": [s.end for s in sources], "checkpoint_sha256": _sha(ckpt),
                  "record": to_dict(st.record), "importance": dict(st.importance), "cosim": cosim_sec}
    sections = {"sim": st.sim, "horizon": st.horizon, "scene": st.scene, "sampling": st.sampling,
                "counterfactual": st.counterfactual, "record": st.record, "importance": dict(st.importance),
                "cosim": st.cosim, "runner": st.runner,
                "inputs": {**inputs_sec, "checkpoint": str(ckpt)}}
    rn.check_out(out, sections)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "config.toml", sections)
    (out / "parts").mkdir(exist_ok=True)
    for f in (out / "parts").glob("*.failed.json"):  # failures of earlier runs are retried
        f.unlink()

    if st.runner.backend == "local" and len(sources) == 1 and "torch" not in sys.modules:
        results = [run_source(sources[0], out, st, str(ckpt), progress=progress, fault=fault)]
    else:
        workers = min(st.runner.workers or os.cpu_count() or 1, len(sources))
        executor = rn.make_executor(dataclasses.replace(st.runner, workers=workers))
        try:
            futs = [executor.submit(_task, s, str(out), st, str(ckpt), fault) for s in sources]
            results = []
            for f in futs:
                try:
                    results.append(f.result())
                except (ScorerDied, ValueError):
                    raise
                except Exception as e:  # noqa: BLE001 - a dead worker: one line, the parts stay
                    raise ScorerDied(f"cosim worker failed: {rn._describe(e, st.runner.task_timeout)}; "
                                     f"rerun the same command to resume") from None
        finally:
            executor.close()
    return finish(out, results, time.perf_counter() - t_wall)


def finish(out: Path, results: Sequence[dict[str, Any]], wall: float) -> dict[str, Any]:
    """Merge the parts of ``results`` (the scenes of each task) into the run's tables and ``cosim.json``."""
    specs = [cf.SceneSpec(*x) for r in results for x in r["scenes"]]
    sets = {k: tuple((n, tuple(v)) for n, v in s) for r in results for k, s in r["sets"].items()}
    cf_summary = rn.merge(out, specs, sets, wall_seconds=wall)
    tables = [pq.read_table(_score_part(out, s.scene_id)) for s in sorted(specs, key=lambda s: s.scene_id)
              if _score_part(out, s.scene_id).exists()]
    info = next((r for r in results if r.get("score_names")), None)
    if tables:
        scores = pa.concat_tables([t.replace_schema_metadata(None) for t in tables])
    elif info:
        scores = schemas.scores(info["score_names"], info["layers"]).empty_table()
    else:
        scores = None
    if scores is not None:
        atomic_write_bytes(out / "scores.parquet", _table_bytes(scores))
    scene_rows = sorted(((s.scene_id, s.scenario, s.seed, s.t0, s.ego_id) for s in specs), key=lambda r: (r[3], r[4]))
    atomic_write_bytes(out / "scenes.parquet", _table_bytes(pa.Table.from_pylist(
        [dict(zip(("scene_id", "scenario", "seed", "t0", "ego_id"), r, strict=True)) for r in scene_rows],
        schema=schemas.SCENES)))
    tm = [r["timings"] for r in results]
    sum_ = {k: float(sum(t.get(k) or 0.0 for t in tm)) for k in
            ("wall_seconds", "sim_step_seconds", "sim_build_seconds", "sim_io_seconds", "sim_wait_seconds",
             "scorer_busy_seconds")}
    st_ = {k: sum(r["stats"][k] for r in results) for k in results[0]["stats"]} if results else {}
    w = max(sum_["wall_seconds"], 1e-9)
    summary = {
        "scenes": len(specs), "scenes_done": cf_summary["scenes_done"], "scenes_failed": cf_summary["scenes_failed"],
        "wall_seconds": wall, "scenes_per_second": len(specs) / wall if wall > 0 else None,
        "busy_share": {
            "sim_stepping": sum_["sim_step_seconds"] / w,
            "sim_scene_building": sum_["sim_build_seconds"] / w,
            "sim_io": sum_["sim_io_seconds"] / w,
            "sim_waiting_at_end": sum_["sim_wait_seconds"] / w,
            "scorer": sum_["scorer_busy_seconds"] / w,
            "branches": st_.get("branch_seconds", 0.0) / w,
        },
        "stats": st_, "per_source": [{k: r[k] for k in ("scenario", "seed", "timings", "stats")} for r in results],
        "counterfactual_summary": {k: cf_summary[k] for k in ("control_pairs_bit_identical", "placebo_ego_changed",
                                                              "branches")},
        "a2a_kind": info["a2a_kind"] if info else None,
    }
    atomic_write_bytes(out / "cosim.json", json.dumps(summary, indent=2).encode())
    return summary
