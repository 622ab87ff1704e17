"""Counterfactual re-simulation: one scene -> branches of the live simulation -> ego deltas (no torch).

One simulation process per scenario runs forward through that scenario's scenes in time order. At each
scene's t0 it branches (docs/DESIGN.md, Simulation-side removal; Exactness of branches):

- ``control`` and ``control2``: nothing removed (their deltas must be exactly 0: the proof of exactness);
- ``placebo``: one vehicle that cannot reach the ego's neighbourhood within the horizon at the network's
  top speed limit (distance > radius + T * v_max); when none exists the scene records that;
- ``loo``: one branch per agent of the scene (agents chosen with :func:`types.select_agents` on the live
  state, the same rule as the dataset builder, so the sets agree with the scores);
- ``remove_all``: every agent of the scene removed;
- ``set:<name>``: extra removal sets (e.g. the top-k of a scorer).

Removal happens at t0, before the first future step. ``fork`` branching forks the process that holds the
simulation (bit-exact); each child steps only the horizon, records the ego, sends a compact result
through a pipe and leaves with ``os._exit`` (no SUMO output, no Python cleanup). ``load`` branching
restarts the simulation from a state saved with full precision and the random generators
(``simulation.load``; exact, slower; for machines without fork).

Randomness (measured here, beyond docs/DESIGN.md): ``--thread-rngs`` >= lanes gives each lane its own random
stream, but the vehicles *on one lane* still share it, drawing in turn each step. Deleting a vehicle
re-deals the driver noise (sigma) of every vehicle on its lane from the next step on, however far away:
on Bologna Pasubio the placebo moved the ego in 5 of 30 scenes, and in a traced one (t0 = 145 s) all 11
vehicles that diverged at once were on the placebo's 483 m lane, 213 m from the ego (those behind it at
step 1, those ahead at step 2). With ``--deterministic-drivers`` (sigma = 0) the placebo moved the ego in
0 of 30. So with driver noise, a leave-one-out delta of a vehicle that shares a lane with the ego holds a
non-causal part; a placebo that shares the ego's lane measures its size, and the report's noise floor
is set from the placebos.

Deltas of a branch B against control C over their common steps n (the ego may arrive before T):
sim_traj_delta = mean_k |C_k - B_k| [m], sim_final_disp = |C_n - B_n| [m], sim_max_disp [m],
sim_angular_delta = |angle(C_n - p0) - angle(B_n - p0)| wrapped to [0, pi] [rad],
sim_speed_mad = mean_k |v_C - v_B| [m/s], lane_seq_changed (the sequences of distinct lanes differ).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pickle
import select
import signal
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.common.geometry import angle_between, wrap_angle_left
from attnimp_sumo.common.scene import make_scene_id, select_agents
from attnimp_sumo.sim import session as simmod

BRANCH_ORDER = ("control", "control2", "placebo", "loo", "remove_all")



@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """A branch point: (scenario, seed, t0 [s], ego). ``scene_id`` = ``types.make_scene_id(...)``."""

    scenario: str
    seed: int
    t0: float
    ego_id: str

    @property
    def scene_id(self) -> str:
        return make_scene_id(self.scenario, self.seed, self.t0, self.ego_id)


@dataclasses.dataclass(frozen=True)
class Branch:
    """One branch of a scene: ``name`` in ``BRANCH_ORDER`` or ``set:<name>``; the vehicles it deletes."""

    name: str
    removed_ids: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Track:
    """The ego over the horizon in a branch, world frame, float64, one entry per step it was present.

    x, y [m] (centre), yaw [rad], speed [m/s]: (n,) with n <= F; lanes: n lane ids; arrived: the ego
    left the simulation before the last future step. agents: optional {vehicle id: (n_a, 4) array of
    x, y, yaw, speed} for the scene's agents (``record_agents``; steps absent hold NaN rows are dropped).
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    lanes: tuple[str, ...]
    arrived: bool
    agents: dict[str, np.ndarray] | None = None

    @property
    def steps(self) -> int:
        return int(self.x.shape[0])

    def identical(self, other: Track) -> bool:
        """Bit-identical (positions, yaw, speed, lanes, arrival)."""
        return (self.arrived == other.arrived and self.lanes == other.lanes
                and all(np.array_equal(getattr(self, f), getattr(other, f)) for f in ("x", "y", "yaw", "speed")))


@dataclasses.dataclass
class SceneOutcome:
    """What one scene produced: rows (one per branch, :data:`common.schemas.COUNTERFACTUALS`) or an error.

    placebo_id: the placebo vehicle ("" when none was far enough). seconds: wall time of the scene's
    branches [s]. branch_seconds: wall time per branch [s].
    """

    spec: SceneSpec
    rows: list[dict[str, Any]]
    error: str = ""
    placebo_id: str = ""
    num_agents: int = 0
    seconds: float = 0.0
    branch_seconds: list[float] = dataclasses.field(default_factory=list)


class BranchFailed(RuntimeError):
    """A branch child died, hung or raised, also after its retries."""


# ------------------------------------------------------------------------------------------ deltas


def _lane_runs(lanes: Sequence[str]) -> list[str]:
    out: list[str] = []
    for lane in lanes:
        if not out or out[-1] != lane:
            out.append(lane)
    return out


def deltas(control: Track, branch: Track, p0: np.ndarray) -> dict[str, Any]:
    """Deltas of ``branch`` against ``control`` over their common steps (module docstring).

    ``p0`` (2,) the ego centre at t0 [m]. With no common step the metrics are NaN.
    """
    n = min(control.steps, branch.steps)
    out: dict[str, Any] = {"common_steps": n}
    if n == 0:
        out.update(sim_traj_delta=math.nan, sim_final_disp=math.nan, sim_max_disp=math.nan,
                   sim_angular_delta=math.nan, sim_speed_mad=math.nan, lane_seq_changed=False)
        return out
    d = np.hypot(control.x[:n] - branch.x[:n], control.y[:n] - branch.y[:n])
    ac = math.atan2(control.y[n - 1] - p0[1], control.x[n - 1] - p0[0])
    ab = math.atan2(branch.y[n - 1] - p0[1], branch.x[n - 1] - p0[0])
    out.update(
        sim_traj_delta=float(d.mean()), sim_final_disp=float(d[-1]), sim_max_disp=float(d.max()),
        sim_angular_delta=float(angle_between(ac - ab)),
        sim_speed_mad=float(np.abs(control.speed[:n] - branch.speed[:n]).mean()),
        lane_seq_changed=_lane_runs(control.lanes[:n]) != _lane_runs(branch.lanes[:n]),
    )
    return out


def to_ego_frame(track: Track, p0: np.ndarray, yaw0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The track in the scene's ego frame (origin p0 [m], +x along yaw0 [rad]): x, y [m], yaw [rad]."""
    c, s = math.cos(yaw0), math.sin(yaw0)
    dx, dy = track.x - p0[0], track.y - p0[1]
    yaw = wrap_angle_left(track.yaw - yaw0)
    return c * dx + s * dy, -s * dx + c * dy, yaw


def agent_columns(track: Track, agent_ids: Sequence[str], p0: np.ndarray, yaw0: float) -> dict[str, Any]:
    """The scene's agents over the branch's steps in the ego frame (``record_agents``): agent_ids,
    agent_x, agent_y [m], agent_valid (one list per agent; absent or deleted steps are 0 and invalid)."""
    c, s = math.cos(yaw0), math.sin(yaw0)
    xs, ys, vs = [], [], []
    for a in agent_ids:
        arr = (track.agents or {}).get(a, np.zeros((0, 4)))
        ok = np.isfinite(arr[:, 0])
        dx, dy = np.where(ok, arr[:, 0] - p0[0], 0.0), np.where(ok, arr[:, 1] - p0[1], 0.0)
        xs.append(np.where(ok, c * dx + s * dy, 0.0).astype(np.float32))
        ys.append(np.where(ok, -s * dx + c * dy, 0.0).astype(np.float32))
        vs.append(ok)
    return {"agent_ids": list(agent_ids), "agent_x": xs, "agent_y": ys, "agent_valid": vs}


def make_rows(spec: SceneSpec, branches: Sequence[Branch], tracks: Sequence[Track],
              p0: np.ndarray, yaw0: float) -> list[dict[str, Any]]:
    """One row per branch (:data:`common.schemas.COUNTERFACTUALS`); ``branches[0]`` must be the control."""
    control = tracks[0]
    rows = []
    for b, tr in zip(branches, tracks, strict=True):
        ex, ey, eyaw = to_ego_frame(tr, p0, yaw0)
        rows.append({
            "scene_id": spec.scene_id, "scenario": spec.scenario, "seed": spec.seed, "t0": spec.t0,
            "ego_id": spec.ego_id, "branch": b.name, "removed_ids": list(b.removed_ids),
            **deltas(control, tr, p0), "ego_arrived": tr.arrived, "identical_to_control": control.identical(tr),
            "ego_x": ex.astype(np.float32), "ego_y": ey.astype(np.float32), "ego_yaw": eyaw.astype(np.float32),
            "ego_speed": tr.speed.astype(np.float32), "ego_lanes": list(tr.lanes),
        })
    return rows


# ------------------------------------------------------------------------------------- the horizon


def step_horizon(session: simmod.SumoSession, ego_id: str, steps: int,
                 agent_ids: Sequence[str] = ()) -> Track:
    """Step ``steps`` times from now, recording the ego (and ``agent_ids`` when given) after each step."""
    length = session.static_of(ego_id)[0]
    xs, ys, yaws, sps, lanes = [], [], [], [], []
    rec: dict[str, list[np.ndarray]] = {a: [] for a in agent_ids}
    arrived = False
    for _ in range(steps):
        session.step()
        if ego_id in simmod.arrived_ids():
            arrived = True
            break
        x, y, yaw, sp, lane = simmod.ego_state(ego_id, length)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)
        sps.append(sp)
        lanes.append(lane)
        if agent_ids:
            st = session.poll(agent_ids)
            for i, a in enumerate(agent_ids):
                v = st["valid"][i]
                rec[a].append(np.array([st["x"][i], st["y"][i], st["yaw"][i], st["speed"][i]] if v else [np.nan] * 4))
    agents = {a: np.array(v).reshape(-1, 4) for a, v in rec.items()} if agent_ids else None
    return Track(np.array(xs, dtype=np.float64), np.array(ys, dtype=np.float64), np.array(yaws, dtype=np.float64),
                 np.array(sps, dtype=np.float64), tuple(lanes), arrived, agents)


# Test hook (never set by the CLI): {"scene_id": ..., "branch": ..., "mode": "exit" | "kill" | "hang" |
# "raise", "times": how many attempts fail (default: all)} makes that branch's child misbehave.
Fault = Mapping[str, Any]


def _apply_fault(fault: Fault | None, scene_id: str, branch: str, attempt: int) -> None:
    if not fault or fault.get("scene_id", scene_id) != scene_id or fault.get("branch", branch) != branch:
        return
    if attempt >= int(fault.get("times", 1 << 30)):
        return
    mode = fault.get("mode", "exit")
    if mode == "exit":
        os._exit(3)
    if mode == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if mode == "hang":
        while True:
            time.sleep(1.0)
    if mode == "raise":
        raise RuntimeError("injected fault")


def die_with_parent() -> None:
    """Linux: the child gets SIGKILL when its parent dies (a killed worker leaves no orphan branches)."""
    parent = os.getppid()
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl
        os._exit(4)


def _child(session: simmod.SumoSession, w: int, spec: SceneSpec, branch: Branch, steps: int,
           agent_ids: Sequence[str], fault: Fault | None, attempt: int) -> None:
    """Body of a forked branch: never returns (``os._exit``)."""
    code = 0
    try:
        die_with_parent()
        session.forget_after_fork()
        _apply_fault(fault, spec.scene_id, branch.name, attempt)
        session.remove(branch.removed_ids)
        payload = pickle.dumps(("ok", step_horizon(session, spec.ego_id, steps, agent_ids)), protocol=5)
    except BaseException:  # noqa: BLE001 - everything goes back to the parent as text
        payload = pickle.dumps(("error", traceback.format_exc(limit=4)))
        code = 1
    try:
        view = memoryview(payload)
        while view:
            n = os.write(w, view)
            view = view[n:]
    finally:
        os._exit(code)


@dataclasses.dataclass
class _Running:
    index: int
    attempt: int
    pid: int
    fd: int
    deadline: float
    started: float
    buf: bytearray = dataclasses.field(default_factory=bytearray)


def run_forked(session: simmod.SumoSession, spec: SceneSpec, branches: Sequence[Branch], steps: int, *,
               cfg: CounterfactualConfig, agent_ids: Sequence[str] = (), concurrency: int = 1,
               fault: Fault | None = None, on_branch: Callable[[], None] | None = None,
               cpu: list[float] | None = None) -> tuple[list[Track], list[float]]:
    """Run ``branches`` as forked children of the live simulation, at most ``concurrency`` at a time.

    A child that dies, raises or outlives ``cfg.branch_timeout`` is killed, reaped and retried
    ``cfg.branch_retries`` times; then :class:`BranchFailed` names the branch and the error.
    Returns the tracks in the order of ``branches`` and each branch's wall time [s]; ``cpu``, when
    given, receives each branch child's CPU time [s] (user + system, page copies included).
    """
    pending = [(i, 0) for i in range(len(branches))]
    pending.reverse()
    running: dict[int, _Running] = {}
    tracks: list[Track | None] = [None] * len(branches)
    secs = [0.0] * len(branches)
    try:
        while pending or running:
            while pending and len(running) < max(1, concurrency):
                i, attempt = pending.pop()
                r, w = os.pipe()
                pid = os.fork()
                if pid == 0:  # child
                    os.close(r)
                    _child(session, w, spec, branches[i], steps, agent_ids, fault, attempt)
                os.close(w)
                now = time.perf_counter()
                running[r] = _Running(i, attempt, pid, r, now + cfg.branch_timeout, now)
            timeout = max(0.0, min(x.deadline for x in running.values()) - time.perf_counter())
            ready, _, _ = select.select(list(running), [], [], timeout)
            for fd in ready:
                job = running[fd]
                chunk = os.read(fd, 1 << 20)
                if chunk:
                    job.buf += chunk
                    continue
                del running[fd]
                os.close(fd)
                _, status, usage = os.wait4(job.pid, 0)
                err = _decode(job, status, tracks)
                secs[job.index] = time.perf_counter() - job.started
                if cpu is not None and not err:
                    cpu.append(usage.ru_utime + usage.ru_stime)
                if err:
                    _retry_or_fail(job, err, branches, cfg, pending)
                elif on_branch:
                    on_branch()
            now = time.perf_counter()
            for fd, job in list(running.items()):
                if fd not in ready and now >= job.deadline:
                    del running[fd]
                    _kill(job)
                    _retry_or_fail(job, f"timed out after {cfg.branch_timeout:g} s", branches, cfg, pending)
    finally:
        for job in running.values():
            _kill(job)
    return [t for t in tracks if t is not None], secs


def _kill(job: _Running) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(job.pid, signal.SIGKILL)
    os.waitpid(job.pid, 0)
    os.close(job.fd)


def _decode(job: _Running, status: int, tracks: list[Track | None]) -> str:
    """Store the child's track; return an error text ("" when fine)."""
    if job.buf:
        try:
            kind, payload = pickle.loads(bytes(job.buf))
        except Exception as e:  # noqa: BLE001 - truncated or garbled result
            return f"unreadable result ({type(e).__name__})"
        if kind == "ok":
            tracks[job.index] = payload
            return ""
        return "raised: " + str(payload).strip().splitlines()[-1]
    if os.WIFSIGNALED(status):
        return f"child killed by signal {os.WTERMSIG(status)} ({signal.Signals(os.WTERMSIG(status)).name})"
    return f"child exited with code {os.waitstatus_to_exitcode(status)} and no result"


def _retry_or_fail(job: _Running, err: str, branches: Sequence[Branch], cfg: CounterfactualConfig,
                   pending: list[tuple[int, int]]) -> None:
    if job.attempt < cfg.branch_retries:
        pending.append((job.index, job.attempt + 1))
        return
    raise BranchFailed(f"branch {branches[job.index].name} {list(branches[job.index].removed_ids)}: {err} "
                       f"(after {job.attempt + 1} attempt(s))")


def run_loaded(session: simmod.SumoSession, spec: SceneSpec, branches: Sequence[Branch], steps: int, *,
               state_file: Path, agent_ids: Sequence[str] = (), fault: Fault | None = None,
               on_branch: Callable[[], None] | None = None) -> tuple[list[Track], list[float]]:
    """Run ``branches`` one after another in this process, each restarted from ``state_file`` (saved at
    the scene's t0 with :data:`sim.EXACT_STATE_OPTIONS`) by ``simulation.load`` (``load`` mode)."""
    tracks, secs = [], []
    for b in branches:
        t = time.perf_counter()
        simmod.reload_from_state(session, state_file, spec.t0)
        _apply_fault(fault if fault and fault.get("mode") == "raise" else None, spec.scene_id, b.name, 0)
        session.remove(b.removed_ids)
        tracks.append(step_horizon(session, spec.ego_id, steps, agent_ids))
        secs.append(time.perf_counter() - t)
        if on_branch:
            on_branch()
    return tracks, secs


# ------------------------------------------------------------------------------------- one scenario


@dataclasses.dataclass(frozen=True)
class LiveScene:
    """The scene at t0 on the live state: ego pose, agents (nearest first) and the placebo vehicle."""

    p0: np.ndarray
    yaw0: float
    agent_ids: tuple[str, ...]
    placebo_id: str


def live_scene(session: simmod.SumoSession, ego_id: str, scene_cfg: SceneConfig, horizon_s: float,
               v_max: float) -> LiveScene:
    """Agents of the scene now (``types.select_agents`` on vehicle centres) and a placebo vehicle: the
    nearest vehicle farther than ``radius + horizon_s * v_max`` [m] ("" when there is none)."""
    ids = tuple(sorted(session.vehicle_ids()))  # ties in distance broken by vehicle id, as the scene builder does
    if ego_id not in ids:
        raise ValueError(f"ego {ego_id!r} is not in the simulation at t = {session.time:.1f} s")
    st = session.poll(ids)
    k = ids.index(ego_id)
    p0 = np.array([st["x"][k], st["y"][k]])
    others = np.array([i for i in range(len(ids)) if i != k], dtype=np.int64)
    xy = np.stack([st["x"][others], st["y"][others]], axis=1) if len(others) else np.zeros((0, 2))
    sel = select_agents(p0, xy, scene_cfg.radius, scene_cfg.max_agents)
    agents = tuple(ids[others[j]] for j in sel)
    d = np.hypot(xy[:, 0] - p0[0], xy[:, 1] - p0[1]) if len(others) else np.zeros(0)
    far = np.flatnonzero(d > scene_cfg.radius + horizon_s * v_max)
    placebo = ""
    if far.size:
        names = np.array([ids[others[j]] for j in far])
        placebo = str(names[np.lexsort((names, d[far]))[0]])
    return LiveScene(p0, float(st["yaw"][k]), agents, placebo)


def scene_branches(live: LiveScene, cfg: CounterfactualConfig,
                   extra_sets: Iterable[tuple[str, Sequence[str]]] = ()) -> list[Branch]:
    """The branches of a scene in table order (control first)."""
    out = [Branch("control")]
    if cfg.control2:
        out.append(Branch("control2"))
    if cfg.placebo and live.placebo_id:
        out.append(Branch("placebo", (live.placebo_id,)))
    if cfg.leave_one_out:
        out += [Branch("loo", (a,)) for a in live.agent_ids]
    if cfg.remove_all and live.agent_ids:
        out.append(Branch("remove_all", live.agent_ids))
    out += [Branch(f"set:{name}", tuple(ids)) for name, ids in extra_sets]
    return out


def run_scenario(sumocfg: str | Path, seed: int, scenes: Sequence[SceneSpec], *,
                 sim: SimConfig, horizon: HorizonConfig, scene_cfg: SceneConfig, cfg: CounterfactualConfig,
                 removal_sets: Mapping[str, Sequence[tuple[str, Sequence[str]]]] | None = None,
                 concurrency: int = 1, fault: Fault | None = None,
                 on_scene: Callable[[SceneOutcome], None] | None = None,
                 on_start: Callable[[SceneSpec, int], None] | None = None,
                 on_branch: Callable[[], None] | None = None) -> list[SceneOutcome]:
    """Run one simulation of ``sumocfg`` forward through ``scenes`` (all of this scenario and seed) in
    time order and branch at each; return (and pass to ``on_scene`` as each completes) the outcomes.

    A scene whose ego is absent at t0 or whose branches fail becomes an outcome with ``error``; the run
    continues. ``on_start(spec, n_branches)`` is called when a scene's branches are known.
    """
    removal_sets = removal_sets or {}
    steps = horizon.future_steps
    horizon_s = steps * sim.step_length
    load = cfg.branching == "load"
    extra = simmod.EXACT_STATE_OPTIONS if load else ()
    outcomes: list[SceneOutcome] = []
    order = sorted(scenes, key=lambda s: (s.t0, s.ego_id))
    with tempfile.TemporaryDirectory(prefix="attnimp-cf-") as tmp, \
            simmod.SumoSession(sumocfg, seed=seed, sim=sim, extra=extra) as session:
        v_max = simmod.network_max_speed()
        # load mode: the forward run only saves a state per t0 (a forward run continued after a reload
        # drifts from the uninterrupted one); the branches are loaded from those states afterwards.
        prepared: list[tuple[SceneSpec, LiveScene, Path, float]] = []
        for spec in order:
            t_start = time.perf_counter()
            session.step_until(spec.t0)
            state_file = Path(tmp) / f"state-{round(spec.t0 * 10)}.xml"
            if abs(session.time - spec.t0) > 0.5 * sim.step_length:
                live: LiveScene | SceneOutcome = SceneOutcome(
                    spec, [], error=f"t0 = {spec.t0} s is beyond the simulation's end")
            else:
                try:
                    live = live_scene(session, spec.ego_id, scene_cfg, horizon_s, v_max)
                except ValueError as e:
                    live = SceneOutcome(spec, [], error=str(e))
            if not load or isinstance(live, SceneOutcome):
                out = live if isinstance(live, SceneOutcome) else _run_scene(
                    session, spec, live, steps, cfg, removal_sets.get(spec.scene_id, ()), concurrency,
                    fault, None, on_start, on_branch)
                out.seconds = time.perf_counter() - t_start
                outcomes.append(out)
                if on_scene:
                    on_scene(out)
                continue
            if not state_file.exists():
                simmod.save_state(state_file)
            prepared.append((spec, live, state_file, time.perf_counter() - t_start))
        for spec, live, state_file, spent in prepared:
            t_start = time.perf_counter()
            out = _run_scene(session, spec, live, steps, cfg, removal_sets.get(spec.scene_id, ()), concurrency,
                             fault, state_file, on_start, on_branch)
            out.seconds = spent + time.perf_counter() - t_start
            outcomes.append(out)
            if on_scene:
                on_scene(out)
    return outcomes


def _run_scene(session: simmod.SumoSession, spec: SceneSpec, live: LiveScene, steps: int,
               cfg: CounterfactualConfig, extra_sets: Sequence[tuple[str, Sequence[str]]], concurrency: int,
               fault: Fault | None, state_file: Path | None,
               on_start: Callable[[SceneSpec, int], None] | None,
               on_branch: Callable[[], None] | None) -> SceneOutcome:
    branches = scene_branches(live, cfg, extra_sets)
    if on_start:
        on_start(spec, len(branches))
    record = live.agent_ids if cfg.record_agents else ()
    try:
        if state_file is None:
            tracks, secs = run_forked(session, spec, branches, steps, cfg=cfg, agent_ids=record,
                                      concurrency=concurrency, fault=fault, on_branch=on_branch)
        else:
            tracks, secs = run_loaded(session, spec, branches, steps, state_file=state_file,
                                      agent_ids=record, fault=fault, on_branch=on_branch)
    except BranchFailed as e:
        return SceneOutcome(spec, [], error=str(e), placebo_id=live.placebo_id, num_agents=len(live.agent_ids))
    rows = make_rows(spec, branches, tracks, live.p0, live.yaw0)
    if cfg.record_agents:
        for row, tr in zip(rows, tracks, strict=True):
            row.update(agent_columns(tr, live.agent_ids, live.p0, live.yaw0))
    return SceneOutcome(spec, rows, placebo_id=live.placebo_id, num_agents=len(live.agent_ids),
                        branch_seconds=secs)


# ------------------------------------------------------------------------------------ scene sampling




