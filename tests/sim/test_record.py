"""The recorder: centre and yaw as SUMO has them, FCD equal to polling, teleports invalid, branch points."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.common.config import HorizonConfig, RecordConfig, SamplingConfig, SimConfig
from attnimp_sumo.common.geometry import sumo_angle_to_yaw
from attnimp_sumo.common.scene import make_scene_id
from attnimp_sumo.common.schemas import VEHICLE_COLUMNS
from attnimp_sumo.sim.recorder import record, sample_scenes
from attnimp_sumo.sim.session import SumoSession

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"
PASUBIO = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "data" / "bologna-pasubio"


def _record(tmp_path: Path, name: str, end: float, method: str = "fcd", seed: int = 1,
            sim: SimConfig | None = None, cfg: Path | None = None) -> pd.DataFrame:
    out = tmp_path / f"{name}-{method}.parquet"
    record(cfg or TINY / name / "scenario.sumocfg", seed, end, out, sim=sim, rec=RecordConfig(method=method),
           progress=False)
    return pd.read_parquet(out)


def _polled(cfg: Path, seed: int, end: float, sim: SimConfig | None = None) -> pd.DataFrame:
    """SUMO's raw values polled live every step, independently of the recorder."""
    rows = []
    with SumoSession(cfg, seed=seed, sim=sim) as s:
        while s.time < end - 1e-6:
            s.step()
            ids = s.vehicle_ids()
            raw = s.poll_raw(ids)
            for i, vid in enumerate(ids):
                length = s.static_of(vid)[0]
                rows.append((s.time, vid, *raw["pos"][i], raw["angle"][i], raw["speed"][i], raw["accel"][i],
                             raw["lane_id"][i], raw["lane_pos"][i], raw["signals"][i], length))
    return pd.DataFrame(rows, columns=["t", "vehicle_id", "fx", "fy", "angle", "speed", "accel", "lane_id",
                                       "lane_pos", "signals", "length"])


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("straight")
    return _record(tmp, "straight", 40.0), _polled(TINY / "straight" / "scenario.sumocfg", 1, 40.0)


def _joined(rec: pd.DataFrame, pol: pd.DataFrame) -> pd.DataFrame:
    m = rec.merge(pol, on=["t", "vehicle_id"], how="outer", indicator=True, suffixes=("", "_p"))
    assert (m["_merge"] == "both").all(), "recorded and polled rows differ in (t, vehicle)"
    return m


def test_recorded_table_has_the_contract_columns_and_types(straight):
    rec, _ = straight
    assert tuple(rec.columns) == VEHICLE_COLUMNS
    assert rec["speed"].dtype == np.float32 and rec["x"].dtype == np.float64 and rec["signals"].dtype == np.int32
    assert rec["valid"].all() and set(rec["vclass"]) == {"passenger", "truck"}


def test_centre_is_front_bumper_minus_half_length_along_heading_on_straight_road(straight):
    m = _joined(*straight)
    yaw = np.asarray(sumo_angle_to_yaw(m["angle"].to_numpy()))
    np.testing.assert_allclose(m["x"], m["fx"] - 0.5 * m["length_p"] * np.cos(yaw), atol=1e-5, rtol=0)
    np.testing.assert_allclose(m["y"], m["fy"] - 0.5 * m["length_p"] * np.sin(yaw), atol=1e-5, rtol=0)
    trucks = m[m.vclass == "truck"]
    assert len(trucks) and np.allclose(trucks["length"], 12.0)


def test_east_going_road_has_yaw_zero_and_north_going_road_yaw_half_pi(straight):
    rec, _ = straight
    east = rec[rec.lane_id.str.startswith("east_")]
    north = rec[rec.lane_id.str.startswith("north_")]
    assert len(east) > 100 and len(north) > 100
    np.testing.assert_allclose(east["yaw"], 0.0, atol=1e-6)
    np.testing.assert_allclose(north["yaw"], math.pi / 2, atol=1e-6)
    # the centre of a 12 m truck is 6 m behind its front bumper: on the east road, x = front x - 6
    truck = east[east.vclass == "truck"].iloc[5]
    assert truck["lane_pos"] - truck["x"] == pytest.approx(6.0, abs=1e-3)  # the east road starts at x = 0


def test_vehicle_on_arc_has_yaw_tangent_to_the_arc(tmp_path):
    rec = _record(tmp_path, "curve", 60.0)
    # entirely on the arc (front at least one length in): the centre is the midpoint of a chord of the arc
    on_arc = rec[(rec.lane_id == "arc_0") & (rec.lane_pos > rec.length + 0.5) & (rec.lane_pos < 150)]
    assert len(on_arc) > 50 and (on_arc.vclass == "truck").any()
    cx, cy = 100.0, 100.0  # the arc's centre (sumo_scenarios/tiny/src/curve.edg.xml)
    polar = np.arctan2(on_arc.y - cy, on_arc.x - cx)
    tangent = polar + math.pi / 2  # counter-clockwise travel (east, then turning north)
    err = np.angle(np.exp(1j * (on_arc.yaw.to_numpy() - tangent)))
    assert np.abs(err).max() < 0.01
    # and not merely pointing somewhere between east and north: the yaw turns with the arc
    assert on_arc.yaw.min() < 0.3 and on_arc.yaw.max() > 1.2


def test_fcd_recording_equals_libsumo_polling_to_float32_on_a_signalised_junction(tmp_path):
    cfg = TINY / "cross" / "scenario.sumocfg"
    m = _joined(_record(tmp_path, "cross", 50.0, seed=4), _polled(cfg, 4, 50.0))
    for col in ("speed", "accel", "lane_pos"):
        assert (m[col].to_numpy(np.float32) == m[f"{col}_p"].to_numpy().astype(np.float32)).all(), col
    assert (m["lane_id"] == m["lane_id_p"]).all() and (m["signals"] == m["signals_p"]).all()
    assert m["lane_id"].str.startswith(":c_").any()  # turning vehicles inside the junction were compared too
    yaw = np.asarray(sumo_angle_to_yaw(m["angle"].to_numpy()))
    f32 = np.spacing(np.abs(m["x"]).astype(np.float32)).astype(np.float64) + 1e-6
    assert (np.abs(m["x"] - (m["fx"] - 0.5 * m["length_p"] * np.cos(yaw))) <= f32).all()
    assert (np.abs(np.angle(np.exp(1j * (m["yaw"] - yaw)))) <= 1e-6).all()


def test_poll_recorder_writes_the_same_table_as_the_fcd_recorder(tmp_path):
    a = _record(tmp_path, "cross", 40.0, "fcd", seed=2)
    b = _record(tmp_path, "cross", 40.0, "poll", seed=2)
    assert len(a) == len(b) and (a.vehicle_id == b.vehicle_id).all() and (a.t == b.t).all()
    np.testing.assert_allclose(a[["x", "y", "yaw"]], b[["x", "y", "yaw"]], atol=1e-5, rtol=0)
    assert (a.lane_id == b.lane_id).all() and (a.speed == b.speed).all()


def test_fcd_recording_equals_polling_on_the_first_30_s_of_pasubio(tmp_path):
    for f in ("pasubio_buslanes.net.xml", "pasubio.rou.xml", "pasubio_vtypes.add.xml", "pasubio_bus_stops.add.xml",
              "pasubio_busses.rou.xml", "pasubio_tls.add.xml"):
        shutil.copy(PASUBIO / f, tmp_path / f)
    cfg = tmp_path / "scenario.sumocfg"
    cfg.write_text('<configuration><input><net-file value="pasubio_buslanes.net.xml"/><route-files '
                   'value="pasubio.rou.xml"/><additional-files value="pasubio_vtypes.add.xml,'
                   'pasubio_bus_stops.add.xml,pasubio_busses.rou.xml,pasubio_tls.add.xml"/></input></configuration>')
    m = _joined(_record(tmp_path, "pasubio", 30.0, cfg=cfg), _polled(cfg, 1, 30.0))
    assert len(m) > 1000
    assert (m["speed"].to_numpy(np.float32) == m["speed_p"].to_numpy().astype(np.float32)).all()
    assert (m["lane_id"] == m["lane_id_p"]).all()
    yaw = np.asarray(sumo_angle_to_yaw(m["angle"].to_numpy()))
    np.testing.assert_allclose(m["y"], m["fy"] - 0.5 * m["length_p"] * np.sin(yaw), atol=1e-4, rtol=0)


# ------------------------------------------------------------------------------------ teleports


def _blocked_road(tmp_path: Path) -> Path:
    """The curve net with a car parked on the approach for 1000 s: followers get stuck and teleport."""
    shutil.copy(TINY / "curve" / "curve.net.xml", tmp_path / "curve.net.xml")
    (tmp_path / "blocked.rou.xml").write_text(
        '<routes><vType id="car" vClass="passenger" length="5" sigma="0"/><route id="r" edges="in arc out"/>'
        '<vehicle id="blocker" type="car" route="r" depart="0" departSpeed="max">'
        '<stop lane="in_0" endPos="90" duration="1000"/></vehicle>'
        '<flow id="f" type="car" route="r" begin="2" end="40" period="6" departSpeed="max"/></routes>')
    cfg = tmp_path / "scenario.sumocfg"
    cfg.write_text('<configuration><input><net-file value="curve.net.xml"/><route-files value="blocked.rou.xml"/>'
                   '</input></configuration>')
    return cfg


def test_rows_around_a_teleport_are_invalid_and_the_rest_valid(tmp_path):
    cfg = _blocked_road(tmp_path)
    rec = _record(tmp_path, "blocked", 40.0, sim=SimConfig(time_to_teleport=5.0), cfg=cfg)
    f0 = rec[rec.vehicle_id == "f.0"].sort_values("t")
    jump = np.flatnonzero(np.hypot(np.diff(f0.x), np.diff(f0.y)) > 5.0)  # the teleport: a jump past the blocker
    assert jump.size == 1
    t_jump = f0.t.iloc[jump[0] + 1]
    bad = f0[~f0.valid]
    assert bad.t.min() == pytest.approx(t_jump - 1.0) and bad.t.max() == pytest.approx(t_jump + 1.0)
    assert f0[(f0.t < t_jump - 1.05) | (f0.t > t_jump + 1.05)].valid.all()
    assert rec[rec.vehicle_id == "blocker"].valid.all()


def test_vehicle_that_teleports_is_never_an_ego_over_the_jump(tmp_path):
    cfg = _blocked_road(tmp_path)
    rec = _record(tmp_path, "blocked", 40.0, sim=SimConfig(time_to_teleport=5.0), cfg=cfg)
    scenes = sample_scenes(rec, "blocked", 1, step_length=0.1, horizon=HorizonConfig(10, 20),
                           sampling=SamplingConfig(warmup=2.0, spacing=0.5, egos_per_t0=10, min_ego_separation=0))
    assert len(scenes)
    for s in scenes.itertuples():
        win = rec[(rec.vehicle_id == s.ego_id) & (rec.t > s.t0 - 1.0 - 1e-6) & (rec.t < s.t0 + 2.0 + 1e-6)]
        assert len(win) == 31 and win.valid.all()


# ------------------------------------------------------------------------------------ branch points


def test_scene_egos_are_present_and_valid_over_the_whole_window(tmp_path):
    rec = _record(tmp_path, "cross", 90.0, seed=5)
    horizon = HorizonConfig(20, 80)
    sampling = SamplingConfig(warmup=20.0, spacing=10.0, egos_per_t0=3, min_ego_separation=40.0)
    scenes = sample_scenes(rec, "tiny-cross", 5, step_length=0.1, horizon=horizon, sampling=sampling)
    assert len(scenes) >= 5
    assert set(scenes.t0) <= {20.0 + 10.0 * i for i in range(10)}
    for t0, grp in scenes.groupby("t0"):
        assert len(grp) <= 3
        at = rec[np.isclose(rec.t, t0)].set_index("vehicle_id").loc[list(grp.ego_id)]
        d = np.hypot(at.x.to_numpy()[:, None] - at.x.to_numpy(), at.y.to_numpy()[:, None] - at.y.to_numpy())
        assert (d[np.triu_indices(len(grp), 1)] >= 40.0).all()
    for s in scenes.itertuples():
        assert s.scene_id == make_scene_id("tiny-cross", 5, s.t0, s.ego_id)
        win = rec[(rec.vehicle_id == s.ego_id) & (rec.t > s.t0 - 2.0 - 1e-6) & (rec.t < s.t0 + 8.0 + 1e-6)]
        assert len(win) == 101 and win.valid.all() and (win.vclass == "passenger").all()


def _two_cars() -> pd.DataFrame:
    """Car "stays" is present 0.1..20 s; car "leaves" arrives at 5 s; a truck is present throughout."""
    rows = []
    for k in range(1, 201):
        t = k / 10
        rows.append((t, "stays", 10.0 * t, 0.0, "passenger", True))
        rows.append((t, "truck", 10.0 * t, 50.0, "truck", True))
        if t <= 5.0:
            rows.append((t, "leaves", 10.0 * t, 500.0, "passenger", True))
    return pd.DataFrame(rows, columns=["t", "vehicle_id", "x", "y", "vclass", "valid"])


def test_vehicle_that_arrives_inside_the_future_and_a_truck_are_not_egos():
    scenes = sample_scenes(_two_cars(), "syn", 0, step_length=0.1, horizon=HorizonConfig(10, 20),
                           sampling=SamplingConfig(warmup=1.0, spacing=1.0, min_ego_separation=0.0))
    # "leaves": present 0.1..5.0 s, so a window [t0 - 1, t0 + 2] fits for t0 = 2, 3 only
    assert list(scenes[scenes.ego_id == "leaves"].t0) == [2.0, 3.0]
    # "stays": first row at 0.1 s, so t0 - 1 >= 0.1 -> t0 from 2 s; t0 + 2 <= 20 -> t0 up to 18 s
    assert list(scenes[scenes.ego_id == "stays"].t0) == [float(t) for t in range(2, 19)]
    assert "truck" not in set(scenes.ego_id)


def test_sampler_is_seeded_same_seed_same_scenes():
    df = _two_cars()
    sampling = SamplingConfig(warmup=1.0, spacing=1.0, egos_per_t0=1, min_ego_separation=0.0)
    a = sample_scenes(df, "syn", 7, step_length=0.1, horizon=HorizonConfig(10, 20), sampling=sampling)
    b = sample_scenes(df, "syn", 7, step_length=0.1, horizon=HorizonConfig(10, 20), sampling=sampling)
    assert a.equals(b)
    picks = {s: tuple(sample_scenes(df, "syn", s, step_length=0.1, horizon=HorizonConfig(10, 20),
                                    sampling=sampling).ego_id) for s in range(6)}
    assert len(set(picks.values())) > 1  # at t0 = 2, 3 both cars are eligible and the seed picks one
