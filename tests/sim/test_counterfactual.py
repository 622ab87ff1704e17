"""The counterfactual harness on a tiny generated grid: exactness, placebo, faults, early arrival."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.sim import branching as br
from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import sampler
from attnimp_sumo.sim import session as simmod

SIM = SimConfig()
HORIZON = HorizonConfig(history_steps=20, future_steps=30)
SCENE = SceneConfig(radius=50.0, max_agents=8)
SAMPLING = SamplingConfig(warmup=30.0, spacing=20.0, egos_per_t0=2, min_ego_separation=100.0)
CF = CounterfactualConfig(branch_timeout=30.0)

_CACHE: dict[str, Path] = {}


def make_grid(base: Path) -> Path:
    """A 3x3 signalised grid (even blocks, a traffic light at every junction) with 150 s of medium demand
    (about 36 vehicles); made once per session."""
    if "grid" not in _CACHE:
        import sumo_scenarios

        _CACHE["grid"] = Path(sumo_scenarios.generate("grid", 3, base / "grid", end=150.0, x_number=3, y_number=3,
                                                      block_length=150.0, attach_length=60.0, block_jitter=0.0,
                                                      tls_share=1.0, right_before_left_share=0.0))
    return _CACHE["grid"]




@pytest.fixture(scope="session")
def grid_scenes(grid: Path) -> list[cf.SceneSpec]:
    return sampler.sample_live(grid / "scenario.sumocfg", "grid", 2, 150.0, sim=SIM, horizon=HORIZON, sampling=SAMPLING)


@pytest.fixture(scope="session")
def fork_outcomes(grid: Path, grid_scenes: list[cf.SceneSpec]) -> list[cf.SceneOutcome]:
    return cf.run_scenario(grid / "scenario.sumocfg", 2, grid_scenes, sim=SIM, horizon=HORIZON, scene_cfg=SCENE, cfg=CF)


def run(grid: Path, scenes: list[cf.SceneSpec], **kw: object) -> list[cf.SceneOutcome]:
    cfg = kw.pop("cfg", CF)
    return cf.run_scenario(grid / "scenario.sumocfg", 2, scenes, sim=kw.pop("sim", SIM), horizon=HORIZON,
                           scene_cfg=SCENE, cfg=cfg, **kw)  # type: ignore[arg-type]


def track(x: list[float], y: list[float], speed: list[float] | None = None, lanes: tuple[str, ...] | None = None,
          arrived: bool = False) -> cf.BranchTrack:
    n = len(x)
    return cf.BranchTrack(np.array(x, float), np.array(y, float), np.zeros(n), np.array(speed or [1.0] * n, float),
                    lanes or ("a",) * n, arrived)


# ------------------------------------------------------------------------------------- deltas (pure)


def test_branch_shifted_sideways_by_one_metre_has_unit_deltas() -> None:
    c = track([1, 2, 3, 4], [0, 0, 0, 0])
    b = track([1, 2, 3, 4], [1, 1, 1, 1])
    d = cf.deltas(c, b, np.zeros(2))
    assert d["sim_traj_delta"] == pytest.approx(1.0)
    assert d["sim_final_disp"] == pytest.approx(1.0) and d["sim_max_disp"] == pytest.approx(1.0)
    assert d["sim_angular_delta"] == pytest.approx(math.atan2(1, 4))
    assert d["common_steps"] == 4 and not d["lane_seq_changed"]


def test_ego_arriving_early_in_branch_is_compared_over_common_steps() -> None:
    c = track([1, 2, 3, 4], [0, 0, 0, 0], speed=[1, 1, 1, 1], lanes=("a", "a", "b", "c"))
    b = track([1, 2], [0, 3], speed=[1, 3], lanes=("a", "x"), arrived=True)
    d = cf.deltas(c, b, np.zeros(2))
    assert d["common_steps"] == 2
    assert d["sim_traj_delta"] == pytest.approx(1.5) and d["sim_final_disp"] == pytest.approx(3.0)
    assert d["sim_speed_mad"] == pytest.approx(1.0)
    assert d["lane_seq_changed"]


def test_ego_frame_puts_the_start_at_origin_and_heading_along_x() -> None:
    yaw0 = 0.7
    p0 = np.array([10.0, -5.0])
    s = np.arange(1, 4, dtype=float)
    tr = cf.BranchTrack(p0[0] + s * math.cos(yaw0), p0[1] + s * math.sin(yaw0), np.full(3, yaw0), np.ones(3), ("a",) * 3, False)
    x, y, yaw = cf.to_ego_frame(tr, p0, yaw0)
    np.testing.assert_allclose(x, s, atol=1e-12)
    np.testing.assert_allclose(y, 0.0, atol=1e-12)
    np.testing.assert_allclose(yaw, 0.0, atol=1e-12)


def test_time_to_travel_fifty_metres_interpolates_within_the_step_and_is_nan_short_of_it() -> None:
    # 20 m per 0.1 s step from the origin: 50 m is reached half way through the third step
    fast = track([20, 40, 60, 80], [0, 0, 0, 0])
    assert br.time_to_travel(fast, np.zeros(2), 0.1) == pytest.approx(0.25)
    # the path length, not the distance from p0: a zig-zag of 30 m legs reaches 50 m in the second leg
    zig = track([30, 30], [0, 30])
    assert br.time_to_travel(zig, np.zeros(2), 0.1) == pytest.approx(0.1 + 0.1 * 20 / 30)
    assert math.isnan(br.time_to_travel(track([1, 2, 3], [0, 0, 0]), np.zeros(2), 0.1))


def test_arrival_delay_is_censored_at_the_horizon() -> None:
    assert br.arrival_delay(3.0, 4.5, 8.0) == pytest.approx(1.5)  # the deletion delayed the ego
    assert br.arrival_delay(3.0, 2.0, 8.0) == pytest.approx(-1.0)
    assert br.arrival_delay(3.0, math.nan, 8.0) == pytest.approx(5.0)  # a lower bound: at least 5 s later
    assert br.arrival_delay(math.nan, 6.0, 8.0) == pytest.approx(-2.0)
    assert br.arrival_delay(math.nan, math.nan, 8.0) == 0.0
    c, b = track([20, 40, 60, 80], [0] * 4), track([10, 20, 30, 40], [0] * 4)
    d = cf.deltas(c, b, np.zeros(2), dt=0.1, horizon_steps=80)
    assert d["ego_t50"] != d["ego_t50"] and d["sim_arrival_delay"] == pytest.approx(8.0 - 0.25)


def test_divergence_steps_are_the_first_step_that_differs_bit_for_bit() -> None:
    c = track([1, 2, 3, 4], [0, 0, 0, 0], lanes=("a", "a", "b", "b"))
    assert br.divergence_step(c, c) == 0
    assert br.divergence_step(c, track([1, 2, 3, 4.000001], [0, 0, 0, 0], lanes=("a", "a", "b", "b"))) == 4
    assert br.divergence_step(c, track([1, 2, 3, 4], [0, 0, 0, 0], lanes=("a", "b", "b", "b"))) == 2
    assert br.divergence_step(c, track([1, 2], [0, 0], lanes=("a", "a"), arrived=True)) == 3  # gone after step 2
    lead = np.array([[5.0, 0, 0, 1], [6.0, 0, 0, 1], [np.nan] * 4])
    moved = lead.copy()
    moved[1, 0] = 6.5
    lc = dataclasses.replace(c, leader=lead)
    assert br.leader_divergence_step(lc, dataclasses.replace(c, leader=lead.copy())) == 0  # NaN rows are equal
    assert br.leader_divergence_step(lc, dataclasses.replace(c, leader=moved)) == 2
    assert br.leader_divergence_step(lc, dataclasses.replace(c, leader=np.full((3, 4), np.nan))) == 1  # deleted
    assert br.leader_divergence_step(c, c) == 0  # no leader recorded
    d = cf.deltas(lc, dataclasses.replace(c, leader=moved, x=np.array([1, 2, 3.5, 4.0])), np.zeros(2))
    assert d["ego_diverge_step"] == 3 and d["leader_diverge_step"] == 2


# ---------------------------------------------------------------------------------- on the live sim


def test_two_control_branches_are_bit_identical_on_every_scene(fork_outcomes: list[cf.SceneOutcome]) -> None:
    assert len(fork_outcomes) >= 6
    for o in fork_outcomes:
        assert not o.error, o.error
        rows = {r["branch"]: r for r in o.rows}
        c2 = rows["control2"]
        assert c2["identical_to_control"], o.spec.scene_id
        assert c2["sim_traj_delta"] == 0.0 and c2["sim_max_disp"] == 0.0 and c2["sim_speed_mad"] == 0.0
        assert np.array_equal(rows["control"]["ego_x"], c2["ego_x"])


def test_some_leave_one_out_moves_the_ego_and_removed_ids_are_the_scene_agents(
        fork_outcomes: list[cf.SceneOutcome]) -> None:
    moved = [r for o in fork_outcomes for r in o.rows if r["branch"] == "loo" and r["sim_traj_delta"] > 1e-3]
    assert moved, "no deletion moved any ego on the test grid"
    for o in fork_outcomes:
        loo = [r["removed_ids"][0] for r in o.rows if r["branch"] == "loo"]
        assert len(loo) == o.num_agents and o.spec.ego_id not in loo
        allrow = [r for r in o.rows if r["branch"] == "remove_all"]
        assert (allrow[0]["removed_ids"] == loo) if loo else not allrow


def test_divergence_steps_and_the_leader_on_the_live_sim(fork_outcomes: list[cf.SceneOutcome]) -> None:
    rows = [r for o in fork_outcomes for r in o.rows]
    assert all((r["ego_diverge_step"] == 0) == r["identical_to_control"] for r in rows)
    assert all(r["ego_diverge_step"] == 0 and r["leader_diverge_step"] == 0 and r["sim_arrival_delay"] == 0.0
               for r in rows if r["branch"] in ("control", "control2"))
    led = [o for o in fork_outcomes if o.rows and o.rows[0]["leader_id"]]
    assert led  # some ego has a leader at t0 ...
    for o in led:  # ... and deleting that leader changes its track at the first step
        hit = [r for r in o.rows if r["branch"] == "loo" and r["removed_ids"] == [o.rows[0]["leader_id"]]]
        assert all(r["leader_diverge_step"] == 1 for r in hit)
    moved = [r for r in rows if r["branch"] == "loo" and r["ego_diverge_step"] > 0]
    assert moved and all(r["common_steps"] > 0 for r in moved)


def test_placebo_is_beyond_reach_and_leaves_the_ego_unchanged(grid: Path,
                                                              fork_outcomes: list[cf.SceneOutcome]) -> None:
    placebos = [r for o in fork_outcomes for r in o.rows if r["branch"] == "placebo"]
    assert placebos
    assert all(r["identical_to_control"] for r in placebos)
    o = next(o for o in fork_outcomes if o.placebo_id)
    with simmod.SumoSession(grid / "scenario.sumocfg", seed=2, sim=SIM) as s:
        s.step_until(o.spec.t0)
        st = s.poll([o.spec.ego_id, o.placebo_id])
        reach = SCENE.radius + HORIZON.future_steps * SIM.step_length * s.network_max_speed()
    assert math.hypot(st["x"][0] - st["x"][1], st["y"][0] - st["y"][1]) > reach


def test_the_ego_horizon_starts_next_to_the_origin_in_the_ego_frame(fork_outcomes: list[cf.SceneOutcome]) -> None:
    for o in fork_outcomes:
        c = o.rows[0]
        assert c["branch"] == "control" and len(c["ego_x"]) == c["common_steps"] == HORIZON.future_steps
        first_speed = float(c["ego_speed"][0])
        assert abs(float(c["ego_y"][0])) < 0.5 and -0.5 <= float(c["ego_x"][0]) <= first_speed * 0.1 + 0.5


def test_load_branching_gives_the_same_rows_as_fork(grid: Path, grid_scenes: list[cf.SceneSpec],
                                                    fork_outcomes: list[cf.SceneOutcome]) -> None:
    scenes = grid_scenes[:5]
    loaded = run(grid, scenes, cfg=dataclasses.replace(CF, branching="load"))
    for a, b in zip(fork_outcomes[:5], loaded, strict=True):
        assert a.spec == b.spec and not b.error
        assert [r["branch"] for r in a.rows] == [r["branch"] for r in b.rows]
        for ra, rb in zip(a.rows, b.rows, strict=True):
            assert ra["removed_ids"] == rb["removed_ids"]
            assert ra["sim_traj_delta"] == rb["sim_traj_delta"]
            assert np.array_equal(ra["ego_x"], rb["ego_x"]) and np.array_equal(ra["ego_speed"], rb["ego_speed"])


def test_ego_that_arrives_before_the_horizon_ends_is_recorded_with_its_common_steps(grid: Path) -> None:
    # a vehicle that leaves the grid 1.5 s after some t0 (arrival times from one forward run)
    steps = HORIZON.future_steps
    depart: dict[str, float] = {}
    with simmod.SumoSession(grid / "scenario.sumocfg", seed=2, sim=SIM) as s:
        while s.time < 140.0 and s.min_expected():
            s.step()
            for v in s.events().departed:
                depart[v] = s.time
            gone = [v for v in s.arrived() if s.time - depart.get(v, s.time) > 5.0]
            if gone:
                leaving, t0 = gone[0], round(s.time - 1.5, 1)
                break
        else:
            pytest.fail("no vehicle leaves the test grid")
    (o,) = run(grid, [cf.SceneSpec("grid", 2, t0, leaving)])
    assert not o.error
    ctrl = o.rows[0]
    assert ctrl["ego_arrived"] and 0 < ctrl["common_steps"] < steps and len(ctrl["ego_x"]) == ctrl["common_steps"]
    assert all(r["common_steps"] <= ctrl["common_steps"] for r in o.rows)


def test_unknown_ego_is_a_one_line_error_and_the_other_scenes_complete(grid: Path,
                                                                       grid_scenes: list[cf.SceneSpec]) -> None:
    bad = cf.SceneSpec("grid", 2, grid_scenes[0].t0, "no-such-car")
    outs = run(grid, [bad, grid_scenes[1]])
    err = next(o for o in outs if o.spec == bad).error
    assert "no-such-car" in err and "\n" not in err
    assert not next(o for o in outs if o.spec == grid_scenes[1]).error


@pytest.mark.parametrize("mode", ["exit", "kill", "raise"])
def test_branch_child_that_dies_once_is_retried_and_gives_the_same_rows(
        grid: Path, grid_scenes: list[cf.SceneSpec], fork_outcomes: list[cf.SceneOutcome], mode: str) -> None:
    spec = grid_scenes[0]
    (o,) = run(grid, [spec], fault={"scene_id": spec.scene_id, "branch": "control2", "mode": mode, "times": 1})
    assert not o.error
    ref = fork_outcomes[0]
    assert [r["sim_traj_delta"] for r in o.rows] == [r["sim_traj_delta"] for r in ref.rows]


def test_branch_child_that_keeps_dying_fails_its_scene_with_the_error_while_the_rest_complete(
        grid: Path, grid_scenes: list[cf.SceneSpec]) -> None:
    a, b = grid_scenes[:2]
    outs = run(grid, [a, b], fault={"scene_id": a.scene_id, "branch": "control", "mode": "kill"})
    assert "signal 9" in outs[0].error and "2 attempt" in outs[0].error and not outs[0].rows
    assert not outs[1].error and outs[1].rows


def test_hung_branch_is_timed_out(grid: Path, grid_scenes: list[cf.SceneSpec]) -> None:
    spec = grid_scenes[0]
    cfg = dataclasses.replace(CF, branch_timeout=1.0, branch_retries=0)
    (o,) = run(grid, [spec], cfg=cfg, fault={"scene_id": spec.scene_id, "branch": "placebo", "mode": "hang"})
    assert "timed out after 1 s" in o.error


STRAIGHT = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny" / "straight" / "scenario.sumocfg"


def _placebo_moved(sim: SimConfig, t0s: tuple[float, ...]) -> tuple[set[str], set[str], list[cf.SceneOutcome]]:
    """Every vehicle of tiny-straight (seed 1) at ``t0s`` as an ego, with control2 and placebo branches only:
    the scene ids, those whose placebo moved the ego, and the outcomes."""
    specs = []
    with simmod.SumoSession(STRAIGHT, seed=1, sim=sim) as s:
        for t0 in t0s:
            s.step_until(t0)
            specs += [cf.SceneSpec("tiny-straight", 1, t0, v) for v in sorted(s.vehicle_ids())]
    cfg = dataclasses.replace(CF, leave_one_out=False, remove_all=False)
    outs = cf.run_scenario(STRAIGHT, 1, specs, sim=sim, horizon=HORIZON, scene_cfg=SCENE, cfg=cfg)
    for o in outs:
        assert not o.error, o.error
        assert next(r for r in o.rows if r["branch"] == "control2")["identical_to_control"], o.spec.scene_id
    moved = {o.spec.scene_id for o in outs for r in o.rows if r["branch"] == "placebo"
             and not r["identical_to_control"]}
    return {o.spec.scene_id for o in outs if o.placebo_id}, moved, outs


def test_deterministic_drivers_leave_the_ego_identical_where_the_noisy_placebo_moves_it() -> None:
    """On a straight road the placebo (beyond reach) shares the ego's lane, so its lane's random stream:
    deleting it re-deals the ego's driver noise (module docstring of sim.counterfactual). With sigma = 0
    there is no noise to re-deal: the same scenes' placebos leave the ego bit-identical."""
    t0s = (40.0, 60.0)
    _, noisy_moved, _ = _placebo_moved(SIM, t0s)
    det_scenes, det_moved, outs = _placebo_moved(dataclasses.replace(SIM, deterministic_drivers=True), t0s)
    assert len(noisy_moved) >= 5, f"with noise the placebo moved the ego in only {len(noisy_moved)} scenes"
    both = noisy_moved & det_scenes  # the same scene (ego, t0) has a placebo under both
    assert len(both) >= 5, both
    assert not det_moved, (f"with deterministic drivers the placebo moved the ego in {len(det_moved)} scenes, "
                           f"e.g. {sorted(det_moved)[:3]}")
    assert sum(r["branch"] == "placebo" for o in outs for r in o.rows) == len(det_scenes) > 20


def test_removal_set_branch_removes_the_set_together(grid: Path, fork_outcomes: list[cf.SceneOutcome]) -> None:
    o = next(o for o in fork_outcomes if o.num_agents >= 2)
    loo = [r["removed_ids"][0] for r in o.rows if r["branch"] == "loo"]
    (got,) = run(grid, [o.spec], removal_sets={o.spec.scene_id: [("top2", loo[:2])]})
    setrow = got.rows[-1]
    assert setrow["branch"] == "set:top2" and setrow["removed_ids"] == loo[:2]


def test_recorded_agents_show_the_deleted_agent_absent_in_its_branch(grid: Path,
                                                                     fork_outcomes: list[cf.SceneOutcome]) -> None:
    o = next(o for o in fork_outcomes if o.num_agents >= 2)
    (got,) = run(grid, [o.spec], cfg=dataclasses.replace(CF, record_agents=True))
    ctrl = got.rows[0]
    assert ctrl["agent_ids"] == [r["removed_ids"][0] for r in got.rows if r["branch"] == "loo"]
    assert ctrl["agent_valid"][0][0]  # the nearest agent is there after the first step of the control
    loo = next(r for r in got.rows if r["branch"] == "loo")
    k = ctrl["agent_ids"].index(loo["removed_ids"][0])
    assert not loo["agent_valid"][k].any() and not loo["agent_x"][k].any()


def test_no_vehicle_far_enough_means_no_placebo_branch_and_it_is_recorded(grid: Path,
                                                                          grid_scenes: list[cf.SceneSpec]) -> None:
    wide = dataclasses.replace(SCENE, radius=2000.0)  # every vehicle is within reach of the ego
    (o,) = cf.run_scenario(grid / "scenario.sumocfg", 2, grid_scenes[:1], sim=SIM, horizon=HORIZON, scene_cfg=wide,
                           cfg=dataclasses.replace(CF, leave_one_out=False))
    assert not o.error and o.placebo_id == ""
    assert [r["branch"] for r in o.rows] == ["control", "control2", "remove_all"]


def test_pin_randomness_adds_its_options_last_and_is_recorded(grid: Path) -> None:
    from attnimp_sumo.sim import randomness

    cfg = grid / "scenario.sumocfg"
    plain = simmod.sumo_command(cfg, 1, SimConfig(extra_args=("--a", "1")))
    pinned = simmod.sumo_command(cfg, 1, SimConfig(pin_randomness=True, extra_args=("--a", "1")))
    assert pinned == plain + list(randomness.PIN_OPTIONS)  # after extra_args: the pins win
    assert "--device.rerouting.adaptation-interval" not in plain
    rec = randomness.randomness_record(SimConfig(deterministic_drivers=True, pin_randomness=True))
    assert rec["pin_randomness"] and rec["sumo_options"] == list(randomness.PIN_OPTIONS)
    assert any("rerouting" in p for p in rec["pinned"]) and any("sigma" in p for p in rec["pinned"])
    assert not rec["placebo_off_route"] and randomness.randomness_record(SimConfig(), True)["placebo_off_route"]
    assert not randomness.randomness_record(SimConfig())["sumo_options"]
    with simmod.SumoSession(cfg, seed=2, sim=SimConfig(pin_randomness=True)) as s:  # SUMO accepts the options
        s.step_until(5.0)


class _FakeSession:
    """What live_scene reads of a session: ego at the origin, an agent, two far vehicles."""

    pos = {"ego": (0.0, 0.0), "near": (10.0, 0.0), "far_on_route": (500.0, 0.0), "far_off": (600.0, 0.0)}
    routes = {"ego": ("e0", "e1", "e_far"), "near": ("e0", "e1"), "far_on_route": ("e_far", "e9"),
              "far_off": ("x1",)}

    time = 10.0

    def vehicle_ids(self) -> tuple[str, ...]:
        return tuple(self.pos)

    def poll(self, ids):  # noqa: ANN001, ANN201
        return {"x": np.array([self.pos[i][0] for i in ids]), "y": np.array([self.pos[i][1] for i in ids]),
                "yaw": np.zeros(len(ids))}

    def route_ahead(self, vid: str) -> tuple[str, ...]:
        return self.routes[vid]

    def leader_of(self, vid: str, distance: float) -> str:
        return "near"


def test_an_off_route_placebo_skips_vehicles_on_the_routes_ahead_of_the_ego_and_its_agents() -> None:
    s = _FakeSession()
    plain = cf.live_scene(s, "ego", SCENE, 8.0, 14.0)
    assert plain.placebo_id == "far_on_route" and plain.leader_id == "near" and plain.agent_ids == ("near",)
    off = cf.live_scene(s, "ego", SCENE, 8.0, 14.0, off_route=True)
    assert off.placebo_id == "far_off"
    assert cf.placebo_blocked_edges(s, ("ego", "near")) == {"e0", "e1", "e_far"}


def test_a_removal_set_and_remove_all_delete_every_vehicle_they_list(grid: Path,
                                                                      fork_outcomes: list[cf.SceneOutcome]) -> None:
    """Every listed vehicle is absent at every recorded step of its branch (not only the first one)."""
    o = max(fork_outcomes, key=lambda o: o.num_agents)
    loo = [r["removed_ids"][0] for r in o.rows if r["branch"] == "loo"]
    assert len(loo) >= 3, "the grid's busiest scene has too few agents for this test"
    (got,) = run(grid, [o.spec], cfg=dataclasses.replace(CF, record_agents=True),
                 removal_sets={o.spec.scene_id: [("three", loo[:3])]})
    ctrl = got.rows[0]
    for branch in ("remove_all", "set:three"):
        row = next(r for r in got.rows if r["branch"] == branch)
        assert len(row["removed_ids"]) >= 3, (branch, row["removed_ids"])
        for vid in row["removed_ids"]:
            k = ctrl["agent_ids"].index(vid)
            assert ctrl["agent_valid"][k].any(), (branch, vid)  # it is there in the control...
            assert not row["agent_valid"][k].any(), (branch, vid)  # ...and nowhere in the branch


def test_a_removal_set_naming_a_vehicle_not_there_fails_its_scene_with_the_reason(
        grid: Path, fork_outcomes: list[cf.SceneOutcome]) -> None:
    o = next(o for o in fork_outcomes if o.num_agents >= 1)
    loo = [r["removed_ids"][0] for r in o.rows if r["branch"] == "loo"]
    (got,) = run(grid, [o.spec], removal_sets={o.spec.scene_id: [("typo", [loo[0], "car-typo"])]})
    assert got.rows == [] and "'car-typo'" in got.error and "removal set 'typo'" in got.error


def test_a_killed_runs_temporary_folder_is_removed_by_the_next_run(grid: Path, grid_scenes: list[cf.SceneSpec],
                                                                    tmp_path: Path, monkeypatch) -> None:
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = tmp_path / f"attnimp-cf-{dead.pid}-abc"
    stale.mkdir()
    live = tmp_path / f"attnimp-cf-{os.getpid()}-other"  # a live process's: kept
    live.mkdir()
    run(grid, grid_scenes[:1], cfg=dataclasses.replace(CF, leave_one_out=False))
    assert not stale.exists() and live.exists()
    assert sorted(q.name for q in tmp_path.iterdir()) == [live.name]  # its own folder is gone too
