"""The libsumo session and ``attnimp simulate``: run folder, thread RNGs, no stray outputs, bad input."""

from __future__ import annotations

import json
import os
import shutil
import tomllib
from pathlib import Path

import libsumo
import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.cli import main
from attnimp_sumo.common.config import SimConfig
from attnimp_sumo.common.schemas import RUN_FILES
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.session import SumoSession

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"


def _copy(name: str, dst: Path) -> Path:
    shutil.copytree(TINY / name, dst)
    return dst


# ------------------------------------------------------------------------------------ session


def test_thread_rngs_cover_every_lane_of_a_3000_lane_grid_and_sumo_accepts_them(tmp_path):
    from sumo_scenarios import _sumo

    _sumo.run([_sumo.binary("netgenerate"), "--grid", "--grid.number", "12", "--default.lanenumber", "2",
               "--grid.length", "100", "--no-turnarounds", "true", "-o", "g.net.xml"], tmp_path, "netgenerate")
    n_lanes = simmod.count_lanes(tmp_path / "g.net.xml")
    assert n_lanes > 3000
    (tmp_path / "t.rou.xml").write_text('<routes><trip id="a" depart="0" from="A0A1" to="L11L10"/>'
                                        '<trip id="b" depart="0" from="L0L1" to="A11A10"/></routes>')
    cfg = tmp_path / "g.sumocfg"
    cfg.write_text('<configuration><input><net-file value="g.net.xml"/><route-files value="t.rou.xml"/>'
                   '</input></configuration>')
    with SumoSession(cfg, seed=1, sim=SimConfig()) as s:
        assert int(s.command[s.command.index("--thread-rngs") + 1]) >= n_lanes
        for _ in range(30):
            s.step()
        assert set(s.vehicle_ids()) == {"a", "b"}
    explicit = SumoSession(cfg, seed=1, sim=SimConfig(thread_rngs=5000))
    assert explicit.command[explicit.command.index("--thread-rngs") + 1] == "5000"


def test_a_second_live_session_is_refused():
    cfg = TINY / "straight" / "scenario.sumocfg"
    with SumoSession(cfg, seed=1), pytest.raises(RuntimeError, match="already open"):
        SumoSession(cfg, seed=2).start()


def test_session_writes_no_files_unless_asked(tmp_path, monkeypatch):
    folder = _copy("straight", tmp_path / "scen")
    before = sorted(p.name for p in folder.iterdir())
    monkeypatch.chdir(tmp_path)
    with SumoSession(folder / "scenario.sumocfg", seed=1) as s:
        s.step_until(10.0)
    assert sorted(p.name for p in folder.iterdir()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scen"]


def test_departures_give_each_vehicle_once_with_its_static_values():
    seen: list[str] = []
    with SumoSession(TINY / "straight" / "scenario.sumocfg", seed=1) as s:
        for _ in range(300):
            s.step()
            seen += s.events().departed
        static = s.statics_of(seen)
    assert len(seen) == len(set(seen)) > 10
    assert {static[v] for v in seen if v.startswith("east_cars")} == {(5.0, 1.8, "passenger")}
    assert {static[v] for v in seen if v.startswith("north_trucks")} == {(12.0, 2.5, "truck")}


def test_raw_poll_gives_the_same_centre_as_the_session_poll():
    with SumoSession(TINY / "curve" / "scenario.sumocfg", seed=3) as s:
        s.step_until(40.0)
        ids = s.vehicle_ids()
        raw, st = s.poll_raw(ids), s.poll(ids)
        length = np.array([s.static_of(v)[0] for v in ids])
    yaw = np.radians(90.0 - np.array(raw["angle"]))
    fx, fy = np.array(raw["pos"]).T
    np.testing.assert_allclose(st["x"], fx - 0.5 * length * np.cos(yaw), atol=1e-9)
    np.testing.assert_allclose(st["y"], fy - 0.5 * length * np.sin(yaw), atol=1e-9)
    assert list(st["lane_id"]) == raw["lane_id"]


def _late_type_scenario(folder: Path) -> Path:
    """The straight road with cars (sigma 0.5) every 5 s from 0 to 300 s and, defined after them in the
    route file, a type ``late`` (sigma 0.5) departing from 302 s: SUMO reads routes 200 s ahead, so
    ``late`` is unknown when the session starts and only a reset at departure can zero its sigma."""
    folder.mkdir()
    shutil.copy(TINY / "straight" / "straight.net.xml", folder)
    rows = ['<vType id="car" vClass="passenger" length="5.0" sigma="0.5"/>', '<route id="r" edges="east"/>']
    rows += [f'<vehicle id="early{i}" type="car" route="r" depart="{5 * i}" departSpeed="max"/>' for i in range(61)]
    rows += ['<vType id="late" vClass="passenger" length="5.0" sigma="0.5"/>']
    rows += [f'<vehicle id="late{i}" type="late" route="r" depart="{302 + 5 * i}" departSpeed="max"/>' for i in range(20)]
    (folder / "late.rou.xml").write_text("<routes>\n" + "\n".join(rows) + "\n</routes>\n")
    cfg = folder / "scenario.sumocfg"
    cfg.write_text('<configuration><input><net-file value="straight.net.xml"/><route-files value="late.rou.xml"/>'
                   '</input></configuration>')
    return cfg


def _vehicle_sigmas() -> dict[str, float]:
    return {v: float(libsumo.vehicle.getImperfection(v)) for v in libsumo.vehicle.getIDList()}


def _step_checking_sigma(s: SumoSession, until: float) -> tuple[float, set[str]]:
    """Step to ``until`` [s]; the largest sigma of any vehicle after any step, and the vehicles departed."""
    worst, departed = 0.0, set()
    while s.time < until - 0.05:
        s.step()
        departed |= set(s.events().departed)
        worst = max(worst, *_vehicle_sigmas().values(), 0.0)
    return worst, departed


def test_deterministic_drivers_give_sigma_0_after_start_departures_a_fork_and_a_load(tmp_path):
    cfg = _late_type_scenario(tmp_path / "late")
    noisy_state = tmp_path / "noisy-state.xml"
    with SumoSession(cfg, seed=1, extra=simmod.EXACT_STATE_OPTIONS) as s:  # with noise: the checks below can fail
        _step_checking_sigma(s, 250.0)
        for v in s.vehicle_ids():  # each vehicle its own type (as setImperfection gives it), sigma 0.5
            libsumo.vehicle.setImperfection(v, 0.5)
        s.save_state(noisy_state)
        worst, departed = _step_checking_sigma(s, 320.0)
        assert worst == 0.5 and any(v.startswith("late") for v in departed)
    with SumoSession(cfg, seed=1, sim=SimConfig(deterministic_drivers=True), extra=simmod.EXACT_STATE_OPTIONS) as s:
        types = libsumo.vehicletype.getIDList()
        assert "car" in types and "late" not in types
        assert {t: libsumo.vehicletype.getImperfection(t) for t in types} == dict.fromkeys(types, 0.0), "after start"
        worst, departed = _step_checking_sigma(s, 250.0)
        assert len(departed) > 40 and worst == 0.0, "after departures"
        assert "late" in libsumo.vehicletype.getIDList()  # read by now, with its file's sigma
        state = tmp_path / "state.xml"
        s.save_state(state)
        # a forked child (as branching forks): its copy of the simulation, stepped past the late departures
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: report and leave without any cleanup
            try:
                s.forget_after_fork()
                at_fork = max(_vehicle_sigmas().values())
                worst, departed = _step_checking_sigma(s, 330.0)
                payload = {"at_fork": at_fork, "worst": worst, "late": sorted(v for v in departed if "late" in v)}
            except BaseException as e:  # noqa: BLE001 - back to the parent as text
                payload = {"error": repr(e)}
            try:
                os.write(w, json.dumps(payload).encode())
            finally:
                os._exit(0)
        os.close(w)
        with os.fdopen(r, "rb") as fh:
            child = json.loads(fh.read() or b'{"error": "no result"}')
        os.waitpid(pid, 0)
        assert "error" not in child, child
        assert child["at_fork"] == 0.0 and child["late"] and child["worst"] == 0.0, ("after a fork", child)
        # a load: the state and the files are read afresh (every type and every vehicle reset), also a
        # state whose vehicles were saved with their noise
        for st in (noisy_state, state):
            s.reload_state(st, 250.0)
            types = libsumo.vehicletype.getIDList()
            assert s.time == pytest.approx(250.0) and _vehicle_sigmas() and "late" in types
            assert max(_vehicle_sigmas().values()) == 0.0, ("after a load", st.name)
            assert {t: libsumo.vehicletype.getImperfection(t) for t in types} == dict.fromkeys(types, 0.0), st.name
        worst, departed = _step_checking_sigma(s, 330.0)
        assert any(v.startswith("late") for v in departed) and worst == 0.0, "after departures after a load"


# ------------------------------------------------------------------------------------ attnimp simulate


def _simulate(capsys, *argv: str) -> tuple[int, str]:
    code = main(["simulate", *argv, "--quiet"])
    return code, capsys.readouterr().err.strip()


def test_simulate_writes_exactly_the_run_folder_contract(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[sampling]\nwarmup = 15.0\nmin_ego_separation = 30.0\n")
    out = tmp_path / "run"
    code, err = _simulate(capsys, str(TINY / "cross"), "--seed", "2", "--end", "40", "--config", str(cfg),
                          "--out", str(out))
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == sorted(RUN_FILES)
    run = tomllib.loads((out / "run.toml").read_text())
    assert run["scenario_dir"] == str((TINY / "cross").absolute()) and run["scenario"] == "tiny-cross"
    assert run["seed"] == 2 and run["end"] == 40.0
    conf = tomllib.loads((out / "config.toml").read_text())
    assert {"sim", "horizon", "sampling", "record"} <= set(conf) and conf["sampling"]["warmup"] == 15.0
    assert (out / "scenario.toml").read_bytes() == (TINY / "cross" / "scenario.toml").read_bytes()
    veh = pd.read_parquet(out / "vehicles.parquet")
    assert veh.t.max() == pytest.approx(40.0) and veh.t.min() > 0
    scenes = pd.read_parquet(out / "scenes.parquet")
    assert len(scenes) and (scenes.t0 >= 15.0).all() and (scenes.t0 <= 32.0).all()
    lanes = pd.read_parquet(out / "lanes.parquet")
    assert set(veh.lane_id) <= set(lanes.lane_id)


def _assert_refused(tmp_path: Path, code: int, err: str, *needles: str) -> None:
    assert code == 2
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    assert not (tmp_path / "run").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run")], "a half-written staging folder"


def test_missing_sumocfg_is_one_line_and_nothing_written(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    (folder / "scenario.sumocfg").unlink()
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "scenario.sumocfg", "not found")


def test_malformed_sumocfg_is_one_line(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    (folder / "scenario.sumocfg").write_text("<configuration><input>")
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "scenario.sumocfg", "not valid XML")


def test_missing_net_file_is_one_line_naming_it(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    (folder / "straight.net.xml").unlink()
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "net-file", "straight.net.xml", "does not exist")


def test_malformed_net_file_is_one_line_naming_it(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    net = folder / "straight.net.xml"
    net.write_bytes(net.read_bytes()[:500])
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "straight.net.xml", "not valid XML")


def test_malformed_route_file_is_one_line_naming_it(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    rou = folder / "straight.rou.xml"
    rou.write_text(rou.read_text().replace("</routes>", "<flow id='x'"))
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "straight.rou.xml", "not valid XML")


def test_route_on_an_unknown_edge_is_one_line(tmp_path, capsys):
    folder = _copy("straight", tmp_path / "scen")
    rou = folder / "straight.rou.xml"
    rou.write_text(rou.read_text().replace('edges="east"', 'edges="nowhere"'))
    code, err = _simulate(capsys, str(folder), "--seed", "1", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "nowhere")


def test_non_integer_seed_is_one_line(tmp_path, capsys):
    code, err = _simulate(capsys, str(TINY / "straight"), "--seed", "1.5", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "--seed", "integer")


def test_end_before_any_vehicle_departs_is_one_line(tmp_path, capsys):
    # the first vehicle of the straight road departs at 1 s
    code, err = _simulate(capsys, str(TINY / "straight"), "--seed", "1", "--end", "0.5", "--out",
                          str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "--end", "no vehicle")


def test_end_not_after_begin_is_one_line(tmp_path, capsys):
    code, err = _simulate(capsys, str(TINY / "straight"), "--seed", "1", "--end", "0", "--out", str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "--end")


def test_out_folder_holding_other_data_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    code, err = _simulate(capsys, str(TINY / "straight"), "--seed", "1", "--end", "5", "--out", str(out))
    assert code == 2 and len(err.splitlines()) == 1 and str(out) in err
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]


def test_a_bare_sumocfg_points_to_the_importer(tmp_path, capsys):
    code, err = _simulate(capsys, str(TINY / "straight" / "scenario.sumocfg"), "--seed", "1", "--out",
                          str(tmp_path / "run"))
    _assert_refused(tmp_path, code, err, "scenarios import")
