"""Branches of a live simulation: fork (or reload) it at t0, delete vehicles, step the horizon, bring back
the ego's track (no torch).

``fork`` branching (:func:`run_forked`) forks the process that holds the simulation: bit-exact, a few ms.
Each child removes its branch's vehicles before the first future step, steps only the horizon, records
the ego (and, when asked, the scene's agents), sends a compact result through a pipe and leaves with
``os._exit`` (no SUMO output, no Python cleanup); children die with their parent. ``load`` branching
(:func:`run_loaded`) restarts the simulation from a state saved with full precision and the random
generators (``simulation.load``; exact, slower; for machines without fork). A child that dies or hangs
past ``counterfactual.branch_timeout`` is retried ``branch_retries`` times, then :class:`BranchFailed`.
See docs/DESIGN.md, "Exactness of branches".
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pickle
import select
import signal
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from attnimp_sumo.common.config import CounterfactualConfig
from attnimp_sumo.common.geometry import angle_between
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.sim import session as simmod


@dataclasses.dataclass(frozen=True)
class Branch:
    """One branch of a scene: ``name`` in ``counterfactual.BRANCH_ORDER`` or ``set:<name>``; the vehicles
    it deletes."""

    name: str
    removed_ids: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class BranchTrack:
    """The ego over the horizon in a branch, world frame, float64, one entry per step it was present.

    x, y [m] (centre), yaw [rad], speed [m/s]: (n,) with n <= F; lanes: n lane ids; arrived: the ego
    left the simulation before the last future step. agents: optional {vehicle id: (n_a, 4) array of
    x, y, yaw, speed} for the scene's agents (``record_agents``; steps absent hold NaN rows are dropped).
    leader: optional (n, 4) x, y, yaw, speed of the ego's leader at t0 (``LiveScene.leader_id``) after each
    step the ego was recorded, NaN rows while that vehicle is absent (deleted, arrived, not yet back).
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    lanes: tuple[str, ...]
    arrived: bool
    agents: dict[str, np.ndarray] | None = None
    leader: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(self.x.shape[0])

    def identical(self, other: BranchTrack) -> bool:
        """Bit-identical (positions, yaw, speed, lanes, arrival)."""
        return (self.arrived == other.arrived and self.lanes == other.lanes
                and all(np.array_equal(getattr(self, f), getattr(other, f)) for f in ("x", "y", "yaw", "speed")))


class BranchFailed(RuntimeError):
    """A branch child died, hung or raised, also after its retries."""


def step_horizon(session: simmod.SumoSession, ego_id: str, steps: int,
                 agent_ids: Sequence[str] = (), leader: str = "") -> BranchTrack:
    """Step ``steps`` times from now, recording the ego (and ``agent_ids`` when given, and the vehicle
    ``leader`` when given) after each step. Recording only reads the simulation (it never changes it)."""
    length = session.static_of(ego_id)[0]
    xs, ys, yaws, sps, lanes = [], [], [], [], []
    rows: list[np.ndarray] = []  # (len(agent_ids), 4) per step: x, y, yaw, speed (NaN while absent)
    lead: list[np.ndarray] = []  # (4,) per step: the leader's x, y, yaw, speed (NaN while absent)
    arrived = False
    for _ in range(steps):
        session.step()
        if ego_id in session.arrived():
            arrived = True
            break
        x, y, yaw, sp, lane = session.ego_state(ego_id, length)
        xs.append(x)
        ys.append(y)
        yaws.append(yaw)
        sps.append(sp)
        lanes.append(lane)
        if agent_ids:
            rows.append(session.poll_centres(agent_ids)[0])
        if leader:
            lead.append(session.poll_centres((leader,))[0][0])
    agents = ({a: (np.stack([r[i] for r in rows]) if rows else np.zeros((0, 4))) for i, a in enumerate(agent_ids)}
              if agent_ids else None)
    lead_arr = (np.stack(lead) if lead else np.zeros((0, 4))) if leader else None
    return BranchTrack(np.array(xs, dtype=np.float64), np.array(ys, dtype=np.float64), np.array(yaws, dtype=np.float64),
                 np.array(sps, dtype=np.float64), tuple(lanes), arrived, agents, lead_arr)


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


def _child(session: simmod.SumoSession, w: int, spec: Any, branch: Branch, steps: int,
           agent_ids: Sequence[str], fault: Fault | None, attempt: int, leader: str = "") -> None:
    """Body of a forked branch: never returns (``os._exit``)."""
    code = 0
    try:
        die_with_parent()
        session.forget_after_fork()
        _apply_fault(fault, spec.scene_id, branch.name, attempt)
        session.remove(branch.removed_ids)
        payload = pickle.dumps(("ok", step_horizon(session, spec.ego_id, steps, agent_ids, leader)), protocol=5)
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


def run_forked(session: simmod.SumoSession, spec: Any, branches: Sequence[Branch], steps: int, *,
               cfg: CounterfactualConfig, agent_ids: Sequence[str] = (), concurrency: int = 1,
               fault: Fault | None = None, on_branch: Callable[[], None] | None = None,
               cpu: list[float] | None = None, retries: list[dict[str, Any]] | None = None,
               leader: str = "") -> tuple[list[BranchTrack], list[float]]:
    """Run ``branches`` as forked children of the live simulation, at most ``concurrency`` at a time.

    A child that dies, raises or outlives ``cfg.branch_timeout`` is killed, reaped and retried
    ``cfg.branch_retries`` times; then :class:`BranchFailed` names the branch and the error.
    Returns the tracks in the order of ``branches`` and each branch's wall time [s]; ``cpu``, when
    given, receives each branch child's CPU time [s] (user + system, page copies included); ``retries``,
    when given, a record of every failed attempt that was retried or gave up (what, when, attempt, error).
    ``leader``: a vehicle whose track every branch also records (:attr:`BranchTrack.leader`).
    """
    pending = [(i, 0) for i in range(len(branches))]
    pending.reverse()
    running: dict[int, _Running] = {}
    tracks: list[BranchTrack | None] = [None] * len(branches)
    secs = [0.0] * len(branches)
    try:
        while pending or running:
            while pending and len(running) < max(1, concurrency):
                i, attempt = pending.pop()
                r, w = os.pipe()
                pid = os.fork()
                if pid == 0:  # child
                    os.close(r)
                    _child(session, w, spec, branches[i], steps, agent_ids, fault, attempt, leader)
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
                    _retry_or_fail(job, err, branches, cfg, pending, retries)
                elif on_branch:
                    on_branch()
            now = time.perf_counter()
            for fd, job in list(running.items()):
                if fd not in ready and now >= job.deadline:
                    del running[fd]
                    _kill(job)
                    _retry_or_fail(job, f"timed out after {cfg.branch_timeout:g} s", branches, cfg, pending, retries)
    finally:
        for job in running.values():
            _kill(job)
    return [t for t in tracks if t is not None], secs


def _kill(job: _Running) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(job.pid, signal.SIGKILL)
    os.waitpid(job.pid, 0)
    os.close(job.fd)


def _decode(job: _Running, status: int, tracks: list[BranchTrack | None]) -> str:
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
                   pending: list[tuple[int, int]], retries: list[dict[str, Any]] | None = None) -> None:
    if retries is not None:
        b = branches[job.index]
        retries.append({"what": "branch", "branch": b.name, "removed_ids": list(b.removed_ids),
                        "attempt": job.attempt + 1, "error": err, "time": time.time(),
                        "retried": job.attempt < cfg.branch_retries})
    if job.attempt < cfg.branch_retries:
        pending.append((job.index, job.attempt + 1))
        return
    raise BranchFailed(f"branch {branches[job.index].name} {list(branches[job.index].removed_ids)}: {err} "
                       f"(after {job.attempt + 1} attempt(s))")


def run_loaded(session: simmod.SumoSession, spec: Any, branches: Sequence[Branch], steps: int, *,
               state_file: Path, agent_ids: Sequence[str] = (), fault: Fault | None = None,
               on_branch: Callable[[], None] | None = None, leader: str = "") -> tuple[list[BranchTrack], list[float]]:
    """Run ``branches`` one after another in this process, each restarted from ``state_file`` (saved at
    the scene's t0 with :data:`sim.EXACT_STATE_OPTIONS`) by ``simulation.load`` (``load`` mode)."""
    tracks, secs = [], []
    for b in branches:
        t = time.perf_counter()
        session.reload_state(state_file, spec.t0)
        _apply_fault(fault if fault and fault.get("mode") == "raise" else None, spec.scene_id, b.name, 0)
        session.remove(b.removed_ids)
        tracks.append(step_horizon(session, spec.ego_id, steps, agent_ids, leader))
        secs.append(time.perf_counter() - t)
        if on_branch:
            on_branch()
    return tracks, secs


def _lane_runs(lanes: Sequence[str]) -> list[str]:
    out: list[str] = []
    for lane in lanes:
        if not out or out[-1] != lane:
            out.append(lane)
    return out


#: [m] of the ego's path after t0 whose travel time is the arrival delay's clock (docs/DESIGN.md, Deltas).
ARRIVAL_DISTANCE = 50.0


def time_to_travel(track: BranchTrack, p0: np.ndarray, dt: float, distance: float = ARRIVAL_DISTANCE) -> float:
    """[s] after t0 at which the ego's centre has travelled ``distance`` [m] along its path (the summed step
    lengths of the centre from ``p0``; linear within the step), NaN when it does not within its track (the
    horizon ran out, or it left the simulation first)."""
    if track.steps == 0:
        return math.nan
    x = np.concatenate([[p0[0]], track.x])
    y = np.concatenate([[p0[1]], track.y])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    k = int(np.searchsorted(s, distance, side="left"))
    if k >= s.size:
        return math.nan
    if k == 0:
        return 0.0
    frac = (distance - s[k - 1]) / (s[k] - s[k - 1])
    return float((k - 1 + frac) * dt)


def arrival_delay(t_control: float, t_branch: float, horizon_s: float) -> float:
    """[s] the branch's time to travel :data:`ARRIVAL_DISTANCE` minus the control's (positive: the deletion
    delayed the ego). A branch that does not get there within the horizon counts as getting there at the
    horizon ``horizon_s`` (censored: a lower bound of the change); 0 when neither gets there."""
    tc = horizon_s if math.isnan(t_control) else t_control
    tb = horizon_s if math.isnan(t_branch) else t_branch
    return float(tb - tc)


def _first_difference(a: np.ndarray, b: np.ndarray) -> int:
    """The first step (1-based) at which two (n, k) track arrays differ bit for bit (NaN rows, an absent
    vehicle, equal to each other), a longer track's extra steps included; 0 when they never differ."""
    n = min(len(a), len(b))
    if n:
        same = (a[:n] == b[:n]) | (np.isnan(a[:n]) & np.isnan(b[:n]))
        bad = np.flatnonzero(~same.reshape(n, -1).all(axis=1))
        if bad.size:
            return int(bad[0]) + 1
    return n + 1 if len(a) != len(b) else 0


def divergence_step(control: BranchTrack, branch: BranchTrack) -> int:
    """The first future step (1-based) at which the ego's state (position, yaw, speed, lane, presence) in
    ``branch`` differs from ``control`` bit for bit; 0 when it never does."""
    a = np.column_stack([control.x, control.y, control.yaw, control.speed])
    b = np.column_stack([branch.x, branch.y, branch.yaw, branch.speed])
    k = _first_difference(a, b)
    lanes = next((i + 1 for i, (p, q) in enumerate(zip(control.lanes, branch.lanes, strict=False)) if p != q), 0)
    if lanes and (k == 0 or lanes < k):
        k = lanes
    if k == 0 and control.arrived != branch.arrived:
        k = min(control.steps, branch.steps) + 1
    return k


def leader_divergence_step(control: BranchTrack, branch: BranchTrack) -> int:
    """The first future step (1-based) at which the track of the ego's leader at t0 differs (bit for bit,
    presence included) from the control's; 0 when it never does or no leader was recorded."""
    if control.leader is None or branch.leader is None:
        return 0
    return _first_difference(control.leader, branch.leader)


def deltas(control: BranchTrack, branch: BranchTrack, p0: np.ndarray, dt: float = 0.1,
           horizon_steps: int | None = None) -> dict[str, Any]:
    """Deltas of ``branch`` against ``control`` over their common steps (module docstring of
    :mod:`attnimp_sumo.sim.counterfactual`), the arrival delay and the divergence steps.

    ``p0`` (2,) the ego centre at t0 [m]; ``dt`` [s] the step; ``horizon_steps`` the horizon F (default: the
    longer track's length) for the censoring of the arrival delay. With no common step the displacement
    metrics are NaN.
    """
    n = min(control.steps, branch.steps)
    f = max(control.steps, branch.steps) if horizon_steps is None else horizon_steps
    tc, tb = time_to_travel(control, p0, dt), time_to_travel(branch, p0, dt)
    out: dict[str, Any] = {"common_steps": n, "ego_t50": tb, "sim_arrival_delay": arrival_delay(tc, tb, f * dt),
                           "ego_diverge_step": divergence_step(control, branch),
                           "leader_diverge_step": leader_divergence_step(control, branch)}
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
