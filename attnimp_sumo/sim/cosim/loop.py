"""The co-simulation of one scenario and seed: :class:`CosimLoop` (libsumo here, no torch).

One simulation process per scenario and seed steps SUMO forward and polls every vehicle each step (the
recorder's "poll" values, with SUMO's angle rounded to float32 as its FCD file stores it, so the rows are
the rows ``attnimp simulate`` records). The model runs in its own process
(:mod:`attnimp_sumo.model.scorer_process`, torch, no libsumo), fed batches of scenes through a pipe
(:mod:`attnimp_sumo.sim.cosim.client`).

**What the scene at t0 contains, and when it is built.** The model needs only the history and the map,
but a scene of the dataset also holds the ego's factual 8 s future (``Scene.validate``, and the scores'
``pred_error_delta`` is measured against it), and the egos of a branch point are chosen by the sampling
rule, which asks that the ego stays valid over the whole future. Rather than build a history-only scene
that would differ from the recorded one, each branch point t0 forks a *holder*
(:mod:`attnimp_sumo.sim.cosim.holders`): a copy of the simulation at t0 (``os.fork``, bit-exact, ~5 ms)
that waits on a pipe. The main simulation keeps stepping; at t0 + F (+ the recorder's teleport margin,
so teleport masks are final) its own polls hold the window [t0 - H, t0 + F]: the uninterrupted run *is*
the control branch (fork is exact). The window goes through the recorder's own conversion
(``record.vehicles_table``), the recorder's sampling rule (``record.sample_scenes``) and the dataset
builder (``scenes.build_scene``): one code path, the same scene ids and arrays as ``simulate -> dataset
build``; the traffic lights' states, polled every step like the recorder's (``SumoSession.tls_states``)
and kept ``common.scene.TL_SINCE_MAX`` further back than the window, go through the recorder's
``record.tls_table`` and the builder's ``TlsStates``, so ``node_tl_state`` / ``node_tl_since`` equal the
dataset's too. The scenes go to the scorer while the simulation steps on; when the scores of a t0 are back, the
top-k of ``--scorer`` (``runner.topk_removal_sets``'s rule) are sent to that t0's holder, which forks the
branches from its t0 state with the counterfactual harness (``counterfactual.live_scene`` /
``run_forked`` / ``make_rows``): control (+ control2), placebo, each top-k agent alone (``loo``),
remove_all, ``set:top<k>_<scorer>`` and ``set:bottom<k>_<scorer>`` (the k lowest ranked, a contrast). So
stepping, scoring and branching of different branch points overlap.

**Resuming.** A branch point whose file ``points/...json`` exists (all its scenes have their parts) is
not forked again: its scenes and sets are read back from the parts. Scores already in ``score_parts/``
are reused rather than sent to the scorer, and a scene whose part exists is not branched again.
"""

from __future__ import annotations

import json
import math
import os
import select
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

from attnimp_sumo.common.config import RecordConfig
from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.sampling import candidate_steps, time_ms
from attnimp_sumo.common.scene import TL_SINCE_MAX
from attnimp_sumo.common.schemas import TLS_LINK_COLUMNS
from attnimp_sumo.scenes.build import SceneError, TlsStates, build_scene
from attnimp_sumo.scenes.lanegraph import read_lanes_table
from attnimp_sumo.scenes.segments import LaneSegments
from attnimp_sumo.scenes.shards import shard_bytes
from attnimp_sumo.scenes.tracks import Tracks
from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import recorder as record
from attnimp_sumo.sim import runner as rn
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.cosim import holders as hd
from attnimp_sumo.sim.cosim.client import ScorerClient, ScorerDied
from attnimp_sumo.sim.cosim.deletions import deletions
from attnimp_sumo.sim.cosim.settings import CosimSettings
from attnimp_sumo.sim.cosim.store import point_file, score_part, table_bytes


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


class CosimLoop:
    """Co-simulate one scenario and seed into ``out`` (parts only; ``run.run_cosim`` merges them).

    :meth:`run` steps the simulation to the end, then drains the scorer's and the holders' replies, and
    returns the scenes, their removal sets and the timings. The state of the run is in attributes:
    ``holders`` (branch step k0 -> holder still running), ``waiting`` (request id -> holder whose scenes
    the scorer has), ``queued`` (holders with orders waiting for a free branch worker), ``specs`` and
    ``sets`` (every scene of the run and its removal sets), ``polls`` (the last steps' polls, enough for
    a branch point's window), ``busy`` and ``stats``. ``fault`` (tests): ``{"scorer_die_after": n}`` makes
    the scorer process die after n batches.
    """

    def __init__(self, src: rn.Source, out: str | Path, st: CosimSettings, checkpoint: str,
                 fault: Mapping[str, Any] | None = None) -> None:
        self.src, self.out, self.st, self.checkpoint = src, Path(out), st, checkpoint
        self.cc = st.cosim
        self.dt = st.sim.step_length
        self.dt_ms = time_ms(self.dt)
        self.hh, self.ff = st.horizon.history_steps, st.horizon.future_steps
        self.margin = int(math.ceil(st.record.teleport_margin / self.dt - 1e-9)) + 1
        self.die_after = int((fault or {}).get("scorer_die_after", 0))
        self.cap = self.cc.branch_workers or os.cpu_count() or 1
        self.busy = {"step": 0.0, "build": 0.0, "io": 0.0, "wait": 0.0}
        self.stats = {"branch_points": 0, "holders": 0, "scenes": 0, "scenes_scored": 0, "scenes_reused": 0,
                      "scenes_branched": 0, "scenes_failed": 0, "scenes_skipped": 0, "branches": 0,
                      "branch_seconds": 0.0, "branch_cpu_seconds": 0.0}
        self.specs: list[cf.SceneSpec] = []
        self.sets: dict[str, tuple] = {}
        self.holders: dict[int, hd.Holder] = {}
        self.waiting: dict[int, hd.Holder] = {}
        self.queued: deque[tuple[hd.Holder, list[tuple]]] = deque()
        self.static: dict[str, tuple[float, float, str]] = {}
        self.teleports = record.Teleports()
        self.polls: deque = deque(maxlen=self.hh + self.ff + self.margin + 2)
        self.since_steps = int(round(TL_SINCE_MAX * 1000.0 / self.dt_ms))
        self.tls_polls: deque = deque(maxlen=self.since_steps + self.ff + self.margin + 2)
        self.tls_ids: tuple[str, ...] = ()
        self.tls_links = pd.DataFrame(columns=list(TLS_LINK_COLUMNS))
        self.lanes: pd.DataFrame | None = None
        self.graph: LaneSegments | None = None
        self.scorer: ScorerClient | None = None
        self.next_rid = 0
        self.scorer_dead = False

    # ------------------------------------------------------------------------------------ the run

    def run(self, progress: bool = False) -> dict[str, Any]:
        """Co-simulate; returns :meth:`result`. Raises :class:`ScorerDied` (one line) when the scorer dies."""
        if "torch" in sys.modules:
            raise RuntimeError("cosim: torch is loaded in the process that would fork SUMO; run it in a worker")
        self.graph = self.lane_segments()
        t_wall = time.perf_counter()
        self.scorer = ScorerClient(self.checkpoint, self.st.importance, self.cc.threads, self.die_after)
        try:
            self.simulate(progress)
            self.drain()
        except ScorerDied as e:
            self.scorer_died(e)
        except BaseException:
            self.scorer.close(kill=True)  # an error: nothing more is wanted from it
            raise
        finally:
            for h in list(self.holders.values()):
                hd.kill_holder(h)
            self.scorer.close()
        return self.result(time.perf_counter() - t_wall)

    def lane_segments(self) -> LaneSegments:
        """The scenario's lanes, written as ``lanes/<scenario>-s<seed>.parquet`` and read back as the map."""
        from attnimp_sumo.scenes.lanegraph import write_lanes

        lanes_file = self.out / "lanes" / f"{self.src.scenario}-s{self.src.seed}.parquet"
        write_lanes(simmod.net_file_of(self.src.sumocfg), lanes_file)
        self.lanes = read_lanes_table(lanes_file)
        return LaneSegments.from_frame(self.lanes, self.st.scene.lane_segment_length)

    def simulate(self, progress: bool) -> None:
        """Step to the scenario's end; fork at branch points, build windows that are complete, serve replies."""
        from tqdm import tqdm

        dt = self.dt
        with simmod.SumoSession(self.src.sumocfg, seed=self.src.seed, sim=self.st.sim) as s:
            v_max = s.network_max_speed()
            self.tls_ids = s.tls_ids()
            self.tls_links = record.tls_links_table(s.tls_links(self.tls_ids)).to_pandas()
            begin = s.time
            n_steps = max(0, int(round((self.src.end - begin) / dt)))
            grid = set(candidate_steps(self.st.sampling, dt, n_steps + int(round(begin / dt))))
            bar = tqdm(total=round(n_steps * dt, 1), unit="s", desc=f"cosim {self.src.scenario}", file=sys.stderr,
                       disable=not progress, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]")
            k_end = int(round(begin / dt)) + n_steps
            for i in range(n_steps):
                k = self.step(s)
                if k in grid and k + self.ff <= k_end:
                    self.branch_point(s, k, v_max)
                self.build_complete(k)
                self.service(0.0)
                if i % 50 == 49:
                    bar.update(50 * dt)
                    if s.min_expected() == 0:
                        break
            bar.update(bar.total - bar.n)
            bar.close()
            for k0 in sorted(self.holders):  # the simulation ended: build the windows as they are
                if not self.holders[k0].built:
                    self.build_point(self.holders[k0])

    def step(self, s: simmod.SumoSession) -> int:
        """One simulation step, its vehicles polled into ``polls``; returns the step number k."""
        t = time.perf_counter()
        s.step()
        now = record.note_step(s, self.static, self.teleports)
        ids = s.vehicle_ids()
        if ids:
            self.polls.append((now, ids, s.poll_raw(ids)))
        if self.tls_ids:
            self.tls_polls.append((now, s.tls_states(self.tls_ids)))
        self.busy["step"] += time.perf_counter() - t
        return time_ms(now) // self.dt_ms

    def branch_point(self, s: simmod.SumoSession, k: int, v_max: float) -> None:
        """Step k is a branch point: fork a holder, or replay the point when an earlier run finished it."""
        self.stats["branch_points"] += 1
        pf = point_file(self.out, self.src.scenario, self.src.seed, k)
        if pf.exists():
            self.replay_point(json.loads(pf.read_text()))
        else:
            self.holders[k] = hd.fork_holder(s, k, self.st, v_max, list(self.holders.values()))
            self.stats["holders"] += 1

    def replay_point(self, points: list) -> None:
        """A branch point finished in an earlier run: its scenes and sets, from the parts."""
        cc = self.cc
        for x in points:
            spec = cf.SceneSpec(str(x[0]), int(x[1]), float(x[2]), str(x[3]))
            _, sets = deletions(pq.read_table(score_part(self.out, spec.scene_id)).to_pandas(), cc.scorer,
                                cc.top_k, cc.bottom_k)
            self.sets[spec.scene_id] = sets
            self.specs.append(spec)
            self.stats["scenes"] += 1
            self.stats["scenes_reused"] += 1

    def build_complete(self, k: int) -> None:
        """Build the scenes of every holder whose window [t0 - H, t0 + F + margin] is complete at step k."""
        due = [k0 for k0 in list(self.holders)
               if not self.holders[k0].built and k0 + self.ff + self.margin <= k]
        for k0 in due:
            self.build_point(self.holders[k0])

    # ----------------------------------------------------------------------------- one branch point

    def build_point(self, h: hd.Holder) -> None:
        """The window of ``h.k0`` is complete: its scenes, by the recorder's and the dataset's code."""
        t = time.perf_counter()
        src, st, dt, dt_ms = self.src, self.st, self.dt, self.dt_ms
        h.built = True
        lo, hi = (h.k0 - self.hh) * dt_ms, (h.k0 + self.ff) * dt_ms
        polls = [p for p in self.polls if lo <= time_ms(p[0]) <= hi]
        specs: list[cf.SceneSpec] = []
        if polls:
            df = live_vehicles(polls, self.static, self.teleports, st.record)
            chosen = record.sample_scenes(df, src.scenario, src.seed, step_length=dt, horizon=st.horizon,
                                          sampling=st.sampling)
            chosen = chosen[np.round(chosen["t0"].to_numpy() * 1000 / dt_ms).astype(np.int64) == h.k0]
            tracks = Tracks.from_frame(df, dt) if len(chosen) else None
            tls = self.live_tls(h.k0) if len(chosen) else None
            for r in chosen.itertuples():
                spec = cf.SceneSpec(src.scenario, src.seed, float(r.t0), str(r.ego_id))
                try:
                    h.scenes[spec.scene_id] = build_scene(tracks, self.graph, spec.ego_id, spec.t0,
                                                          scenario=src.scenario, seed=src.seed, horizon=st.horizon,
                                                          scene_cfg=st.scene, step_length=dt, tls=tls)
                except SceneError:
                    self.stats["scenes_skipped"] += 1
                    continue
                specs.append(spec)
        h.specs = specs
        if self.cc.save_scenes and specs:
            atomic_write_bytes(self.out / "scene_shards" / f"{src.scenario}-s{src.seed}-k{h.k0:07d}.npz",
                               shard_bytes([h.scenes[s.scene_id] for s in specs]))
        self.specs.extend(specs)
        self.stats["scenes"] += len(specs)
        self.busy["build"] += time.perf_counter() - t
        self.send_scenes(h)

    def live_tls(self, k0: int) -> TlsStates:
        """The traffic lights' codes from the polls of [t0 - TL_SINCE_MAX, now], as the dataset builds them."""
        lo = (k0 - self.since_steps) * self.dt_ms
        polls = [p for p in self.tls_polls if time_ms(p[0]) >= lo]
        table = record.tls_table(polls, self.tls_ids).to_pandas()
        return TlsStates.from_tables(table, self.tls_links, self.dt, self.lanes)

    def send_scenes(self, h: hd.Holder) -> None:
        """Send the point's scenes that have no scores yet to the scorer (scores written earlier are
        reused); with none to send, order the branches now."""
        t = time.perf_counter()
        todo = []
        for spec in h.specs:
            p = score_part(self.out, spec.scene_id)
            if p.exists():
                h.scores[spec.scene_id] = pq.read_table(p).to_pandas()
                self.stats["scenes_reused"] += 1
            else:
                todo.append(h.scenes[spec.scene_id])
        if todo:
            rid = self.next_rid
            self.next_rid += 1
            self.waiting[rid] = h
            self.scorer.send(rid, todo)
        else:
            self.order_branches(h)
        self.busy["io"] += time.perf_counter() - t

    def has_part(self, spec: cf.SceneSpec) -> bool:
        """Whether the scene's rows (with its removal sets) are written."""
        return rn.part_path(self.out, rn.scene_key(spec, self.sets[spec.scene_id])).exists()

    def order_branches(self, h: hd.Holder) -> None:
        """All scores of a holder's scenes are in: its removal sets, and its orders queued for a branch
        worker (a point with nothing left to branch is finished and its holder let go)."""
        cc = self.cc
        orders = []
        for spec in h.specs:
            loo_ids, sets = deletions(h.scores[spec.scene_id], cc.scorer, cc.top_k, cc.bottom_k)
            self.sets[spec.scene_id] = sets
            if self.has_part(spec):
                continue
            orders.append((spec, tuple(str(a) for a in h.scenes[spec.scene_id].agent_ids[1:]), loo_ids, sets))
        if not orders:
            self.finish_point(h)
            hd.order_holder(h, orders)
        else:
            self.queued.append((h, orders))
        self.release()

    def release(self) -> None:
        """Let queued holders branch, at most ``branch_workers`` at a time (the rest stay paused)."""
        while self.queued and sum(1 for x in self.holders.values() if x.ordered) < self.cap:
            hd.order_holder(*self.queued.popleft())

    def finish_point(self, h: hd.Holder) -> None:
        """Write the point's file once every scene of it has its part (a rerun then skips the point)."""
        if all(self.has_part(s) for s in h.specs):
            atomic_write_bytes(point_file(self.out, self.src.scenario, self.src.seed, h.k0),
                               json.dumps([[s.scenario, s.seed, s.t0, s.ego_id] for s in h.specs]).encode())

    # ------------------------------------------------------------------------------------- replies

    def service(self, timeout: float = 0.0) -> None:
        """Take the replies that are in (scores -> orders; holder results -> parts)."""
        t = time.perf_counter()
        fds = ([] if self.scorer_dead else [self.scorer.fd]) + [h.res_r for h in self.holders.values() if h.ordered]
        ready, _, _ = select.select(fds, [], [], timeout)
        if timeout:
            self.busy["wait"] += time.perf_counter() - t
            t = time.perf_counter()
        if not self.scorer_dead and (self.scorer.fd in ready or self.scorer.proc.poll() is not None):
            self.take_scores()
        for h in list(self.holders.values()):
            if h.res_r in ready:
                self.take_holder_reply(h)
        self.busy["io"] += time.perf_counter() - t

    def take_scores(self) -> None:
        """The scorer's complete replies: each scene's scores written to its part, then the branches ordered."""
        msgs = self.scorer.poll(0.0)
        info = self.scorer.info
        if info and self.cc.scorer not in info["names"]:
            raise ValueError(f"cosim.scorer: {self.cc.scorer!r} is not a scorer of this {info['a2a_kind']} "
                             f"checkpoint (expected one of {', '.join(info['names'])})")
        for msg in msgs:
            h = self.waiting.pop(msg[1])
            if msg[0] == "error":
                raise RuntimeError(f"cosim: the scorer failed on the scenes of t0 = {h.k0 * self.dt:.1f} s: {msg[2]}")
            table = msg[2]
            for sid, grp in table.to_pandas().groupby("scene_id", sort=False):
                part = table.filter(pc.equal(table["scene_id"], sid))
                atomic_write_bytes(score_part(self.out, str(sid)), table_bytes(part))
                h.scores[str(sid)] = grp.reset_index(drop=True)
                self.stats["scenes_scored"] += 1
            self.order_branches(h)

    def take_holder_reply(self, h: hd.Holder) -> None:
        """Read from a holder's reply pipe; at its end, write the point's outcomes as parts."""
        chunk = os.read(h.res_r, 1 << 20)
        if chunk:
            h.take(chunk)
            return
        del self.holders[h.k0]
        os.close(h.res_r)
        os.waitpid(h.pid, 0)
        kind, outcomes, cpu = hd.reply_of(h)
        if kind != "ok":
            outcomes = [cf.SceneOutcome(s, [], error=str(outcomes)) for s in h.specs if not self.has_part(s)]
        self.stats["branch_cpu_seconds"] += cpu
        for o in outcomes:
            rn.write_outcome(self.out, o, self.sets[o.spec.scene_id])
            self.stats["scenes_failed" if o.error else "scenes_branched"] += 1
            self.stats["branches"] += len(o.rows)
            self.stats["branch_seconds"] += float(sum(o.branch_seconds))
        self.finish_point(h)
        self.release()

    def drain(self) -> None:
        """Done stepping: wait for the scorer's and the holders' last replies (at most ``reply_timeout``)."""
        deadline = time.perf_counter() + self.cc.reply_timeout
        while self.holders or self.waiting:
            if time.perf_counter() > deadline:
                raise RuntimeError(f"cosim: no reply from the scorer or a holder within {self.cc.reply_timeout:g} s")
            self.service(0.5)
            if self.waiting:
                self.scorer.check_alive()

    def scorer_died(self, e: ScorerDied) -> None:
        """The scorer died: the branch points already ordered do not need it, so let them finish and keep
        their parts; then raise one line saying the run can be resumed."""
        self.scorer_dead = True
        deadline = time.perf_counter() + self.cc.reply_timeout
        while (self.queued or any(h.ordered for h in self.holders.values())) and time.perf_counter() < deadline:
            self.service(0.5)
        raise ScorerDied(f"{self.src.scenario}/s{self.src.seed}: {e} with {len(self.waiting)} batch(es) of scenes "
                         f"waiting; everything finished is saved in {self.out}: rerun the same command to resume"
                         ) from None

    def result(self, wall: float) -> dict[str, Any]:
        """The scenes (``[(scenario, seed, t0, ego), ...]``), their removal sets, the timings and counts."""
        info = self.scorer.info or {}
        return {"scenario": self.src.scenario, "seed": self.src.seed,
                "scenes": [(s.scenario, s.seed, s.t0, s.ego_id) for s in self.specs],
                "sets": {k: [[n, list(v)] for n, v in sets] for k, sets in self.sets.items()},
                "score_names": info.get("names"), "layers": info.get("layers"), "a2a_kind": info.get("a2a_kind"),
                "timings": {"wall_seconds": wall, **{f"sim_{k}_seconds": v for k, v in self.busy.items()},
                            "scorer_busy_seconds": self.scorer.busy_seconds, "scorer_batches": self.scorer.batches,
                            "scorer_load_seconds": info.get("load_seconds")},
                "stats": self.stats}
