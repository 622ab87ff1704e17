"""Counterfactual re-simulation: one scene -> branches of the live simulation -> ego deltas (no torch).

One simulation process per scenario runs forward through that scenario's scenes in time order. At each
scene's t0 it branches (docs/DESIGN.md, Simulation-side removal; Exactness of branches):

- ``control`` and ``control2``: nothing removed (their deltas must be exactly 0: the proof of exactness);
- ``placebo``: one vehicle that cannot reach the ego's neighbourhood within the horizon at the network's
  top speed limit (distance > radius + T * v_max); when none exists the scene records that;
- ``loo``: one branch per agent of the scene (agents chosen with :func:`types.select_agents` on the live
  state, the same rule as the dataset builder, so the sets agree with the scores), or with
  ``loo_sample < 1`` the ``loo_nearest`` nearest of them and a hashed sample of the rest
  (:func:`loo_agents`: training data for the predictor);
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
is set from the placebos. Beyond driver noise (docs/DESIGN.md section 5): rerouting devices share edge weights
averaged from every vehicle's speed (``[sim] pin_randomness`` makes them static), and a deletion travels back
through a queue one vehicle per step and into the strategic lane choice of vehicles whose route it is on
(``counterfactual.placebo_off_route`` keeps the placebo off the routes ahead of the ego and its agents).

Deltas of a branch B against control C over their common steps n (the ego may arrive before T):
sim_traj_delta = mean_k |C_k - B_k| [m], sim_final_disp = |C_n - B_n| [m], sim_max_disp = max_k |C_k - B_k| [m],
sim_angular_delta = |angle(C_n - p0) - angle(B_n - p0)| wrapped to [0, pi] [rad],
sim_speed_mad = mean_k |v_C - v_B| [m/s], lane_seq_changed (the sequences of distinct lanes differ).
The arrival delay (``branching.arrival_delay``): sim_arrival_delay = t50(B) - t50(C) [s], where t50 (column
ego_t50, the branch's own) is the time after t0 at which the ego's centre has travelled
``branching.ARRIVAL_DISTANCE`` = 50 m along its path; a branch whose ego does not get there within the
horizon (or leaves the simulation first) counts as getting there at T (censored: the delay is then a lower
bound of the change, and 0 when neither gets there). The divergence steps (1-based, 0 = never):
ego_diverge_step, the first step at which the ego differs from the control bit for bit, and
leader_diverge_step, the same for the ego's leader at t0 (leader_id, SUMO's ``getLeader`` at t0 within
``LEADER_LOOKAHEAD``; "" when none): a deletion that changes the leader before the ego acts through it
(``scoring.mechanisms.THROUGH_VEHICLE``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.common.geometry import wrap_angle_left
from attnimp_sumo.common.scene import make_scene_id, select_agents
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.branching import (
    Branch,
    BranchFailed,
    BranchTrack,
    Fault,
    deltas,
    run_forked,
    run_loaded,
)
from attnimp_sumo.sim.pruning import run_pruned

BRANCH_ORDER = schemas.BRANCH_ORDER
#: [m] how far ahead the ego's leader at t0 is looked for (``SumoSession.leader_of``).
LEADER_LOOKAHEAD = 100.0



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






@dataclasses.dataclass
class SceneOutcome:
    """What one scene produced: rows (one per branch, :data:`common.schemas.COUNTERFACTUALS`) or an error.

    placebo_id: the placebo vehicle ("" when none was far enough). seconds: wall time of the scene's
    branches [s]. branch_seconds: wall time per branch [s]. retries: every branch attempt that died or hung
    (``branching.run_forked``), retried or not. prune: how the scene ran with ``counterfactual.prune``
    (``pruning.run_pruned``; empty otherwise).
    """

    spec: SceneSpec
    rows: list[dict[str, Any]]
    error: str = ""
    placebo_id: str = ""
    num_agents: int = 0
    seconds: float = 0.0
    branch_seconds: list[float] = dataclasses.field(default_factory=list)
    retries: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    prune: dict[str, Any] = dataclasses.field(default_factory=dict)




# ------------------------------------------------------------------------------------------ deltas






def to_ego_frame(track: BranchTrack, p0: np.ndarray, yaw0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The track in the scene's ego frame (origin p0 [m], +x along yaw0 [rad]): x, y [m], yaw [rad]."""
    c, s = math.cos(yaw0), math.sin(yaw0)
    dx, dy = track.x - p0[0], track.y - p0[1]
    yaw = wrap_angle_left(track.yaw - yaw0)
    return c * dx + s * dy, -s * dx + c * dy, yaw


def agent_columns(track: BranchTrack, agent_ids: Sequence[str], p0: np.ndarray, yaw0: float) -> dict[str, Any]:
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


def make_rows(spec: SceneSpec, branches: Sequence[Branch], tracks: Sequence[BranchTrack],
              p0: np.ndarray, yaw0: float, *, dt: float = 0.1, horizon_steps: int | None = None,
              leader_id: str = "") -> list[dict[str, Any]]:
    """One row per branch (:data:`common.schemas.COUNTERFACTUALS`); ``branches[0]`` must be the control.
    ``dt`` [s] the step, ``horizon_steps`` F, ``leader_id`` the ego's leader at t0 (its tracks in ``tracks``)."""
    control = tracks[0]
    rows = []
    for b, tr in zip(branches, tracks, strict=True):
        ex, ey, eyaw = to_ego_frame(tr, p0, yaw0)
        d = deltas(control, tr, p0, dt, horizon_steps)
        if math.isnan(d["ego_t50"]):
            d["ego_t50"] = None  # null, not NaN: tables compare equal (a resumed run's to an uninterrupted one's)
        rows.append({
            "scene_id": spec.scene_id, "scenario": spec.scenario, "seed": spec.seed, "t0": spec.t0,
            "ego_id": spec.ego_id, "branch": b.name, "removed_ids": list(b.removed_ids),
            **d, "leader_id": leader_id,
            "ego_arrived": tr.arrived, "identical_to_control": control.identical(tr),
            "ego_x": ex.astype(np.float32), "ego_y": ey.astype(np.float32), "ego_yaw": eyaw.astype(np.float32),
            "ego_speed": tr.speed.astype(np.float32), "ego_lanes": list(tr.lanes),
        })
    return rows


# ------------------------------------------------------------------------------------- the horizon
























# ------------------------------------------------------------------------------------- one scenario


@dataclasses.dataclass(frozen=True)
class LiveScene:
    """The scene at t0 on the live state: ego pose, agents (nearest first) and the placebo vehicle."""

    p0: np.ndarray
    yaw0: float
    agent_ids: tuple[str, ...]
    placebo_id: str
    others: tuple[str, ...] = ()  # every other vehicle present at t0 ...
    distances: np.ndarray | None = None  # ... and its centre distance to the ego [m] (for pruning)
    leader_id: str = ""  # SUMO's leader of the ego at t0 (LEADER_LOOKAHEAD), "" when none


def live_scene(session: simmod.SumoSession, ego_id: str, scene_cfg: SceneConfig, horizon_s: float,
               v_max: float, off_route: bool = False) -> LiveScene:
    """Agents of the scene now (``types.select_agents`` on vehicle centres) and a placebo vehicle: the
    nearest vehicle farther than ``radius + horizon_s * v_max`` [m] ("" when there is none); with
    ``off_route`` (``counterfactual.placebo_off_route``) also on none of the edges still ahead on the routes
    of the ego and the scene's agents (:func:`placebo_blocked_edges`)."""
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
    if off_route and far.size:
        blocked = placebo_blocked_edges(session, (ego_id, *agents))
        edge = {int(j): session.route_ahead(ids[others[j]])[:1] for j in far}  # the edge each is on
        far = np.array([j for j in far if not (edge[int(j)] and edge[int(j)][0] in blocked)], dtype=np.int64)
    placebo = ""
    if far.size:
        names = np.array([ids[others[j]] for j in far])
        placebo = str(names[np.lexsort((names, d[far]))[0]])
    return LiveScene(p0, float(st["yaw"][k]), agents, placebo, tuple(ids[j] for j in others), d,
                     session.leader_of(ego_id, LEADER_LOOKAHEAD))


def placebo_blocked_edges(session: simmod.SumoSession, vehicle_ids: Sequence[str]) -> set[str]:
    """The edges still ahead on the routes of ``vehicle_ids`` (the ego and the scene's agents). A vehicle on
    one of them is no placebo (docs/DESIGN.md section 5): SUMO's drivers react within one step to the
    vehicle ahead, so a deletion travels back through a queue one vehicle per step, faster than any
    vehicle; and their strategic lane choice reads the occupancy of the lanes along their route up to
    3 km ahead. Both reach beyond radius + T * v_max."""
    out: set[str] = set()
    for v in vehicle_ids:
        out.update(session.route_ahead(v))
    return out


def sample_draw(scene_id: str, vehicle_id: str) -> float:
    """A number in [0, 1) fixed by (scene id, vehicle id): the leave-one-out sample's coin."""
    h = hashlib.sha256(f"{scene_id}\x1f{vehicle_id}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0 ** 64


def loo_agents(agent_ids: Sequence[str], cfg: CounterfactualConfig, scene_id: str = "") -> tuple[str, ...]:
    """The agents (nearest first, as :func:`select_agents` orders them) that get a leave-one-out branch:
    all of them, or with ``cfg.loo_sample < 1`` the ``cfg.loo_nearest`` nearest and each other one whose
    :func:`sample_draw` is below ``cfg.loo_sample``."""
    if not cfg.loo_sampled:
        return tuple(agent_ids)
    return tuple(a for i, a in enumerate(agent_ids)
                 if i < cfg.loo_nearest or sample_draw(scene_id, a) < cfg.loo_sample)


def scene_branches(live: LiveScene, cfg: CounterfactualConfig,
                   extra_sets: Iterable[tuple[str, Sequence[str]]] = (), scene_id: str = "") -> list[Branch]:
    """The branches of a scene in table order (control first); ``scene_id`` seeds the leave-one-out
    sample (``cfg.loo_sample``)."""
    out = [Branch(schemas.CONTROL)]
    if cfg.control2:
        out.append(Branch(schemas.CONTROL2))
    if cfg.placebo and live.placebo_id:
        out.append(Branch(schemas.PLACEBO, (live.placebo_id,)))
    if cfg.leave_one_out:
        out += [Branch(schemas.LOO, (a,)) for a in loo_agents(live.agent_ids, cfg, scene_id)]
    if cfg.remove_all and live.agent_ids:
        out.append(Branch(schemas.REMOVE_ALL, live.agent_ids))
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
    from attnimp_sumo.common.files import process_temp_dir

    with process_temp_dir("attnimp-cf-") as tmp, \
            simmod.SumoSession(sumocfg, seed=seed, sim=sim, extra=extra) as session:
        v_max = session.network_max_speed()
        reach = scene_cfg.radius + cfg.prune_reach * horizon_s * v_max  # the pruning bound R [m]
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
                    live = live_scene(session, spec.ego_id, scene_cfg, horizon_s, v_max, cfg.placebo_off_route)
                except ValueError as e:
                    live = SceneOutcome(spec, [], error=str(e))
            if not load or isinstance(live, SceneOutcome):
                out = live if isinstance(live, SceneOutcome) else _run_scene(
                    session, spec, live, steps, cfg, removal_sets.get(spec.scene_id, ()), concurrency,
                    fault, None, on_start, on_branch, reach, sim.step_length)
                out.seconds = time.perf_counter() - t_start
                outcomes.append(out)
                if on_scene:
                    on_scene(out)
                continue
            if not state_file.exists():
                session.save_state(state_file)
            prepared.append((spec, live, state_file, time.perf_counter() - t_start))
        for spec, live, state_file, spent in prepared:
            t_start = time.perf_counter()
            out = _run_scene(session, spec, live, steps, cfg, removal_sets.get(spec.scene_id, ()), concurrency,
                             fault, state_file, on_start, on_branch, dt=sim.step_length)
            out.seconds = spent + time.perf_counter() - t_start
            outcomes.append(out)
            if on_scene:
                on_scene(out)
    return outcomes


def _run_scene(session: simmod.SumoSession, spec: SceneSpec, live: LiveScene, steps: int,
               cfg: CounterfactualConfig, extra_sets: Sequence[tuple[str, Sequence[str]]], concurrency: int,
               fault: Fault | None, state_file: Path | None,
               on_start: Callable[[SceneSpec, int], None] | None,
               on_branch: Callable[[], None] | None, reach: float = 0.0, dt: float = 0.1) -> SceneOutcome:
    present = set(session.vehicle_ids())
    for name, ids in extra_sets:  # a typo in a removal set would read as "no effect": the scene fails instead
        missing = [v for v in ids if v not in present]
        if missing:
            return SceneOutcome(spec, [], error=f"removal set {name!r} names vehicle {missing[0]!r}, which is not "
                                                f"in the simulation at t0 = {spec.t0:g} s", placebo_id=live.placebo_id,
                                num_agents=len(live.agent_ids))
    branches = scene_branches(live, cfg, extra_sets, spec.scene_id)
    if on_start:
        on_start(spec, len(branches))
    record = live.agent_ids if cfg.record_agents else ()
    retries: list[dict[str, Any]] = []
    prune: dict[str, Any] = {}
    try:
        if state_file is None and cfg.prune:
            tracks, secs, prune = run_pruned(session, spec, live, branches, steps, cfg=cfg, reach=reach,
                                             agent_ids=record, concurrency=concurrency, fault=fault,
                                             on_branch=on_branch, retries=retries, leader=live.leader_id)
        elif state_file is None:
            tracks, secs = run_forked(session, spec, branches, steps, cfg=cfg, agent_ids=record,
                                      concurrency=concurrency, fault=fault, on_branch=on_branch, retries=retries,
                                      leader=live.leader_id)
        else:
            tracks, secs = run_loaded(session, spec, branches, steps, state_file=state_file,
                                      agent_ids=record, fault=fault, on_branch=on_branch, leader=live.leader_id)
    except BranchFailed as e:
        return SceneOutcome(spec, [], error=str(e), placebo_id=live.placebo_id, num_agents=len(live.agent_ids),
                            retries=retries)
    rows = make_rows(spec, branches, tracks, live.p0, live.yaw0, dt=dt, horizon_steps=steps, leader_id=live.leader_id)
    if cfg.record_agents:
        for row, tr in zip(rows, tracks, strict=True):
            row.update(agent_columns(tr, live.agent_ids, live.p0, live.yaw0))
    return SceneOutcome(spec, rows, placebo_id=live.placebo_id, num_agents=len(live.agent_ids),
                        branch_seconds=secs, retries=retries, prune=prune)
