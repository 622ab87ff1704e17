"""Ego-centric scenes: frame, masks, agent selection, lane graph, storage, bad input."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.cli import main as cli_main
from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.scene import VCLASS_CODES, Scene, make_scene_id
from attnimp_sumo.scenes import build as sc
from attnimp_sumo.scenes import shards as sh
from attnimp_sumo.scenes.segments import LaneSegments, dilated_successors
from attnimp_sumo.scenes.tracks import Tracks
from tests import scene_fixtures as fx

REPO = Path(__file__).resolve().parents[2]
H = HorizonConfig()
CFG = SceneConfig(lane_segment_length=10.0)


def build(vehicles: pd.DataFrame, ego: str = "ego", t0: float = fx.T0, cfg: SceneConfig = CFG,
          lanes: pd.DataFrame | None = None) -> Scene:
    lanes = fx.straight_two_lane_road_with_junction() if lanes is None else lanes
    return sc.build_scene(vehicles, lanes, ego, t0, scenario="synthetic", seed=1, horizon=H, scene_cfg=cfg,
                          step_length=fx.DT)


def agent(scene: Scene, vid: str) -> int:
    hits = np.flatnonzero(scene.agent_ids == vid)
    assert hits.size == 1, f"{vid} not an agent of {list(scene.agent_ids)}"
    return int(hits[0])


def assert_scenes_equal(a: Scene, b: Scene) -> None:
    for f in dataclasses.fields(Scene):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, dict):
            assert sorted(x) == sorted(y), f.name
            for k in x:
                assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), f"{f.name}[{k}]"
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f"{f.name}: {x.dtype} vs {y.dtype}"
            assert x.shape == y.shape and np.array_equal(x, y), f.name
        else:
            assert type(x) is type(y) and x == y, f.name


# ------------------------------------------------------------------------------------ ego frame


def test_ego_is_at_origin_heading_plus_x_and_its_future_runs_along_plus_x():
    s = build(fx.leader_ahead_of_ego())
    assert s.agent_ids[0] == "ego" and s.scene_id == make_scene_id("synthetic", 1, fx.T0, "ego")
    assert s.history_len == 21 and s.future_len == 80
    assert np.allclose(s.hist_xy[0, -1], 0.0) and s.hist_yaw[0, -1] == 0.0
    k = np.arange(1, 81)
    assert np.allclose(s.fut_xy[0, :, 0], 10.0 * k * fx.DT, atol=1e-3)
    assert np.allclose(s.fut_xy[0, :, 1], 0.0, atol=1e-3)
    assert np.allclose(s.hist_xy[0, 0], [-20.0, 0.0], atol=1e-3)
    assert math.isclose(s.heading, fx.ROAD_ANGLE, abs_tol=1e-9)
    assert np.allclose(s.origin, fx.to_world(fx.S_EGO, -fx.LANE_WIDTH / 2), atol=1e-9)


def test_leader_in_front_of_ego_is_at_positive_x_and_zero_y():
    s = build(fx.leader_ahead_of_ego())
    i = agent(s, "leader")
    assert np.allclose(s.hist_xy[i, -1], [20.0, 0.0], atol=1e-3)
    assert abs(s.hist_yaw[i, -1]) < 1e-5
    assert s.agent_type[i] == VCLASS_CODES["truck"]
    assert np.allclose(s.agent_size[i], [12.0, 2.5])
    assert s.agent_lane[i] == "e0_0" and s.agent_lane[0] == "e0_0"


def test_vehicle_heading_the_other_way_has_yaw_pi_and_sits_to_the_left():
    s = build(fx.leader_ahead_of_ego())
    i = agent(s, "oncoming")
    assert abs(abs(float(s.hist_yaw[i, -1])) - math.pi) < 1e-5
    assert np.allclose(s.hist_xy[i, -1], [40.0, fx.LANE_WIDTH], atol=1e-3)
    assert s.fut_xy[i, -1, 0] < s.hist_xy[i, -1, 0]  # it drives towards -x


# ------------------------------------------------------------------------------------ masks


def test_vehicle_that_arrives_after_t0_is_not_an_agent():
    s = build(fx.vehicle_arrives_mid_window())
    assert "late" not in set(s.agent_ids)


def test_vehicle_that_arrives_mid_history_is_masked_before_it_with_zeros_not_nan():
    s = build(fx.vehicle_arrives_mid_window())
    i = agent(s, "joiner")
    # joiner appears at t0 - 1 s: history index 10 of 0..20.
    assert not s.hist_valid[i, :10].any() and s.hist_valid[i, 10:].all() and s.fut_valid[i].all()
    assert np.all(s.hist_xy[i, :10] == 0.0) and np.all(s.hist_yaw[i, :10] == 0.0)
    assert np.all(s.hist_speed[i, :10] == 0.0)
    for name in ("hist_xy", "hist_yaw", "hist_speed", "fut_xy", "fut_yaw"):
        assert np.isfinite(getattr(s, name)).all(), name


def test_vehicle_that_leaves_is_masked_after_it_left():
    s = build(fx.vehicle_leaves_mid_window())
    i = agent(s, "leaver")
    # present up to t0 + 2 s = future index 19 (future index j is t0 + (j + 1) dt).
    assert s.fut_valid[i, :20].all() and not s.fut_valid[i, 20:].any()
    assert np.all(s.fut_xy[i, 20:] == 0.0)
    assert s.hist_valid[i].all()


def test_teleport_rows_are_masked_and_their_jump_never_appears():
    s = build(fx.vehicle_teleports_after_t0())
    i = agent(s, "stuck")
    fut_t = fx.T0 + fx.DT * np.arange(1, 81)
    bad = (fut_t > fx.T0 + 3.0 - 1e-9) & (fut_t < fx.T0 + 4.0 + 1e-9)
    assert not s.fut_valid[i, bad].any() and s.fut_valid[i, ~bad].all()
    assert np.abs(s.fut_xy[i]).max() < 100.0  # the 5 km jump is not in the arrays


# ------------------------------------------------------------------------------ agent selection


def test_vehicle_beyond_radius_is_not_an_agent():
    s = build(fx.leader_ahead_of_ego())
    assert set(s.agent_ids) == {"ego", "leader", "oncoming"}  # far_behind is 150 m away


def test_max_agents_keeps_the_nearest_in_order_of_distance():
    s = build(fx.crowd_around_ego(12), cfg=dataclasses.replace(CFG, max_agents=5))
    assert list(s.agent_ids) == ["ego", "car00", "car01", "car02", "car03"]
    assert np.all(np.diff(np.hypot(*s.hist_xy[:, -1].T)) > 0)


def test_radius_limits_the_agents_of_a_crowd():
    s = build(fx.crowd_around_ego(30), cfg=dataclasses.replace(CFG, radius=26.0))
    assert list(s.agent_ids) == ["ego"] + [f"car{i:02d}" for i in range(5)]  # 5, 10, ... 25 m


# ------------------------------------------------------------------------------------ one code path


def test_row_order_and_live_arrays_give_the_same_scene_as_the_recorded_table():
    df = fx.leader_ahead_of_ego()
    ref = build(df)
    shuffled = df.sample(frac=1.0, random_state=0).reset_index(drop=True)
    assert_scenes_equal(ref, build(shuffled))
    live = Tracks.from_arrays(
        t=df["t"].to_numpy(), vehicle_id=df["vehicle_id"].to_numpy(), x=df["x"].to_numpy(),
        y=df["y"].to_numpy(), yaw=df["yaw"].to_numpy(), speed=df["speed"].to_numpy(),
        length=df["length"].to_numpy(), width=df["width"].to_numpy(), vclass=df["vclass"].to_numpy(),
        lane_id=df["lane_id"].to_numpy(), valid=df["valid"].to_numpy(), step_length=fx.DT)
    graph = LaneSegments.from_frame(fx.straight_two_lane_road_with_junction(), CFG.lane_segment_length)
    s = sc.build_scene(live, graph, "ego", fx.T0, scenario="synthetic", seed=1, horizon=H, scene_cfg=CFG,
                       step_length=fx.DT)
    assert_scenes_equal(ref, s)


def test_states_polled_step_by_step_give_the_same_scene_as_the_recorded_table():
    df = fx.vehicle_arrives_mid_window()
    ids = sorted(df["vehicle_id"].unique())  # the live side polls a fixed id list; absent ones are invalid
    polls = []
    for t, g in df.groupby("t"):
        g = g.set_index("vehicle_id").reindex(ids)
        present = g["x"].notna().to_numpy()
        polls.append((t, ids, {"x": g["x"].fillna(0).to_numpy(), "y": g["y"].fillna(0).to_numpy(),
                               "yaw": g["yaw"].fillna(0).to_numpy(), "speed": g["speed"].fillna(0).to_numpy(),
                               "lane_id": g["lane_id"].fillna("").to_numpy(), "valid": present}))
    static = {v: (5.0, 1.8, "passenger") for v in ids}
    live = fx.tracks_from_polls(polls, static, fx.DT)
    s = sc.build_scene(live, fx.straight_two_lane_road_with_junction(), "ego", fx.T0, scenario="synthetic",
                       seed=1, horizon=H, scene_cfg=CFG, step_length=fx.DT)
    assert_scenes_equal(build(df), s)


def test_tracks_restricted_to_the_window_give_the_same_scene_as_the_whole_run():
    df = fx.leader_ahead_of_ego()
    lo, hi = fx.T0 - H.history_steps * fx.DT - 1e-6, fx.T0 + H.future_steps * fx.DT + 1e-6
    assert_scenes_equal(build(df), build(df[(df.t >= lo) & (df.t <= hi)]))


# ------------------------------------------------------------------------------------ lane graph


def lane_nodes(s: Scene, lane: str) -> np.ndarray:
    return np.flatnonzero(s.node_lane == lane)


def test_lanes_without_vehicles_are_excluded_and_the_junction_lane_is_flagged():
    s = build(fx.leader_ahead_of_ego())
    assert "e0_2" not in set(s.node_lane)
    j = lane_nodes(s, ":j_0_0")
    assert j.size == 1 and s.node_is_junction[j].all() and s.node_tl_controlled[j].all()
    assert not s.node_is_junction[lane_nodes(s, "e0_1")].any()


def test_lane_nodes_lie_on_the_centrelines_in_the_ego_frame_within_radius():
    s = build(fx.leader_ahead_of_ego())
    own, left = lane_nodes(s, "e0_0"), lane_nodes(s, "e0_1")
    assert np.allclose(s.node_ctr[own, 1], 0.0, atol=1e-3)
    assert np.allclose(s.node_ctr[left, 1], fx.LANE_WIDTH, atol=1e-3)
    assert np.allclose(s.node_vec[own], [10.0, 0.0], atol=1e-3)  # 200 m lane -> 20 segments of 10 m
    # clipped to R: the ego is at s = 143 m, so e0 keeps the segments from 40 m on.
    assert own.size == 16 and s.node_ctr[:, 0].max() <= CFG.radius + CFG.lane_segment_length
    assert np.allclose(s.node_speed_limit, 13.89) and np.allclose(s.node_width, fx.LANE_WIDTH)


def test_successor_edges_cross_from_a_lanes_last_segment_into_its_successor_lane():
    s = build(fx.leader_ahead_of_ego())
    suc = {tuple(e) for e in s.suc_edges[1]}
    e0, j, e1 = lane_nodes(s, "e0_0"), lane_nodes(s, ":j_0_0"), lane_nodes(s, "e1_0")
    assert (e0[-1], j[0]) in suc and (j[-1], e1[0]) in suc
    assert all((a, b) in suc for a, b in zip(e0[:-1], e0[1:], strict=True))
    left = lane_nodes(s, "e0_1")
    assert not any(a == left[-1] for a, _ in suc)  # e0_1 has no successor lane
    crossing = [(a, b) for a, b in suc if s.node_lane[a] != s.node_lane[b]]
    assert sorted(crossing) == sorted([(e0[-1], j[0]), (j[-1], e1[0])])


def test_dilated_scale_two_equals_two_hops_of_scale_one_and_so_on():
    s = build(fx.leader_ahead_of_ego())
    one = s.suc_edges[1]
    nxt: dict[int, set[int]] = {}
    for a, b in one:
        nxt.setdefault(int(a), set()).add(int(b))
    reach = {(int(a), int(b)) for a, b in one}
    for hops in range(2, 33):
        reach = {(a, c) for a, b in reach for c in nxt.get(b, ())}
        if hops in s.suc_edges:
            assert {tuple(map(int, e)) for e in s.suc_edges[hops]} == reach, hops
    assert sorted(s.suc_edges) == sorted(CFG.dilation_scales)
    assert len(s.suc_edges[2]) > 0 and len(s.suc_edges[32]) == 0  # 32 hops of 10 m leave the 100 m disc


def test_left_and_right_edges_connect_each_node_to_the_beside_node_of_the_neighbour_lane():
    s = build(fx.leader_ahead_of_ego())
    own, left = lane_nodes(s, "e0_0"), lane_nodes(s, "e0_1")
    assert sorted(map(tuple, s.left_edges.tolist())) == sorted(zip(own.tolist(), left.tolist(), strict=True))
    assert sorted(map(tuple, s.right_edges.tolist())) == sorted(zip(left.tolist(), own.tolist(), strict=True))
    gap = s.node_ctr[s.left_edges[:, 1]] - s.node_ctr[s.left_edges[:, 0]]
    assert np.allclose(gap, [0.0, fx.LANE_WIDTH], atol=1e-3)


def test_dilated_successors_of_a_chain_with_a_fork():
    # 0 -> 1 -> 2 -> 3 and 1 -> 4 -> 5
    e = np.array([[0, 1], [1, 2], [2, 3], [1, 4], [4, 5]])
    d = dilated_successors(e, 6, (1, 2, 3))
    assert {tuple(x) for x in d[2].tolist()} == {(0, 2), (0, 4), (1, 3), (1, 5)}
    assert {tuple(x) for x in d[3].tolist()} == {(0, 3), (0, 5)}


# ------------------------------------------------------------------------------------ storage


def test_save_then_load_is_identical_array_for_array(tmp_path):
    scenes = [build(fx.leader_ahead_of_ego()), build(fx.vehicle_arrives_mid_window()),
              build(fx.vehicle_leaves_mid_window(), t0=fx.T0 + 0.5)]
    p = tmp_path / "shard.npz"
    p.write_bytes(sh.shard_bytes(scenes))
    back = sh.load_shard(p)
    assert len(back) == 3
    for a, b in zip(scenes, back, strict=True):
        assert_scenes_equal(a, b)
        b.validate()


def test_a_shard_with_mismatched_offsets_or_pickled_objects_is_refused(tmp_path):
    import io
    p = tmp_path / "shard.npz"
    p.write_bytes(sh.shard_bytes([build(fx.leader_ahead_of_ego())]))
    d = dict(np.load(p))
    d["agent_offsets"] = d["agent_offsets"] + np.array([0, 1])
    buf = io.BytesIO()
    np.savez(buf, **d)
    p.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="corrupt shard"):
        sh.load_shard(p)
    d = dict(np.load(tmp_path / "shard.npz"))
    d["scene_id"] = np.array(["x"], dtype=object)
    np.savez(tmp_path / "evil.npz", **d)
    with pytest.raises(ValueError, match="not a readable scene shard"):
        sh.load_shard(tmp_path / "evil.npz")


# ------------------------------------------------------------------------------------ bad input


def test_unknown_ego_is_one_clear_error():
    with pytest.raises(sc.SceneError, match="'nobody' never appears") as e:
        build(fx.leader_ahead_of_ego(), ego="nobody")
    assert e.value.reason == "unknown_ego"


def test_ego_that_leaves_before_the_horizon_is_refused_with_its_valid_step_count():
    with pytest.raises(sc.SceneError, match="valid on 41 of 101 steps") as e:
        build(fx.vehicle_leaves_mid_window(), ego="leaver")
    assert e.value.reason == "ego_invalid_in_window"


def test_ego_absent_at_t0_is_refused():
    with pytest.raises(sc.SceneError, match="not present at t0") as e:
        build(fx.vehicle_arrives_mid_window(), ego="late")
    assert e.value.reason == "ego_absent_at_t0"


def test_vehicles_table_missing_a_column_is_one_line():
    with pytest.raises(ValueError, match=r"missing column\(s\) \['valid'\]"):
        build(fx.leader_ahead_of_ego().drop(columns=["valid"]))


def test_two_rows_of_one_vehicle_at_one_step_are_refused():
    df = fx.leader_ahead_of_ego()
    with pytest.raises(ValueError, match="two rows at one time step"):
        build(pd.concat([df, df.iloc[:1]], ignore_index=True))


# ------------------------------------------------------------------------------------ dataset build


def write_run(path, vehicles: pd.DataFrame, egos: list[tuple[str, float]], *, name: str = "synth-s1",
              split: str | None = "train", skip: str | None = None):
    path.mkdir(parents=True)
    files = {
        "vehicles.parquet": lambda p: vehicles.to_parquet(p, index=False),
        "lanes.parquet": lambda p: fx.straight_two_lane_road_with_junction().to_parquet(p, index=False),
        "scenes.parquet": lambda p: pd.DataFrame(
            [dict(scene_id=make_scene_id(name, 1, t0, e), scenario=name, seed=1, t0=t0, ego_id=e)
             for e, t0 in egos]).to_parquet(p, index=False),
        "config.toml": lambda p: p.write_text("[sim]\nstep_length = 0.1\n"),
        "scenario.toml": lambda p: p.write_text(
            f'[scenario]\nname = "{name}"\n' + (f'split = "{split}"\n' if split else "")),
        "run.toml": lambda p: p.write_text(f'scenario = "{name}"\nseed = 1\n'),
        "tls.parquet": lambda p: schemas.TLS.empty_table().to_pandas().to_parquet(p, index=False),
        "tls_links.parquet": lambda p: schemas.TLS_LINKS.empty_table().to_pandas().to_parquet(p, index=False),
    }
    for fname, write in files.items():
        if fname != skip:
            write(path / fname)
    return path


def test_dataset_build_writes_shards_index_split_and_counts_skipped_scenes(tmp_path):
    run_a = write_run(tmp_path / "a", fx.leader_ahead_of_ego(),
                      [("ego", fx.T0), ("leader", fx.T0 + 1.0), ("ego", 14.0)])
    run_b = write_run(tmp_path / "b", fx.vehicle_leaves_mid_window(), [("ego", fx.T0), ("leaver", fx.T0)],
                      name="synth-s2", split=None)
    out = tmp_path / "ds"
    rc = cli_main(["dataset", "build", str(run_a), str(run_b), "--out", str(out), "--shard-size", "1", "--quiet"])
    assert rc == 0
    idx = sh.read_index(out)
    assert tuple(idx.columns) == schemas.INDEX_COLUMNS
    assert list(idx["split"]) == ["train", "train", "test"]
    import json
    rep = json.loads((out / "build_report.json").read_text())
    assert rep["built"] == 3
    assert rep["skipped"] == {"ego_invalid_in_window": 1, "window_outside_recording": 1}  # leaver; ego at 14 s
    assert (out / "config.toml").is_file() and len(list(out.glob("shard-*.npz"))) == 3
    train = sh.load_dataset(out, split="train")
    assert [s.ego_id for s in train] == ["ego", "leader"]
    expected = sc.build_scene(fx.leader_ahead_of_ego(), fx.straight_two_lane_road_with_junction(), "ego", fx.T0,
                              scenario="synth-s1", seed=1, horizon=H, scene_cfg=SceneConfig(), step_length=fx.DT)
    assert_scenes_equal(train[0], expected)
    assert [len(x) for x in sh.iter_shards(out, split="test")] == [1]
    assert list(idx["num_agents"]) == [s.num_agents for s in sh.load_dataset(out)]
    # the dataset's config.toml is a valid --config and rebuilds the same scenes
    again = tmp_path / "ds2"
    assert cli_main(["dataset", "build", str(run_a), str(run_b), "--out", str(again), "--quiet",
                     "--config", str(out / "config.toml")]) == 0
    for a, b in zip(sh.load_dataset(out), sh.load_dataset(again), strict=True):
        assert_scenes_equal(a, b)


def test_run_folder_missing_a_file_is_refused_in_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "a", fx.leader_ahead_of_ego(), [("ego", fx.T0)], skip="lanes.parquet")
    rc = cli_main(["dataset", "build", str(run), "--out", str(tmp_path / "ds"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "missing lanes.parquet" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "ds").exists()


def test_out_folder_holding_other_data_is_refused_and_left_alone(tmp_path, capsys):
    run = write_run(tmp_path / "a", fx.leader_ahead_of_ego(), [("ego", fx.T0)])
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    rc = cli_main(["dataset", "build", str(run), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "holds other data" in err and len(err.splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_bad_split_in_scenario_toml_and_unknown_config_key_are_one_line(tmp_path, capsys):
    run = write_run(tmp_path / "a", fx.leader_ahead_of_ego(), [("ego", fx.T0)], split="holdout")
    assert cli_main(["dataset", "build", str(run), "--out", str(tmp_path / "ds"), "--quiet"]) == 2
    assert "split: expected train, val or test, got 'holdout'" in capsys.readouterr().err
    good = write_run(tmp_path / "b", fx.leader_ahead_of_ego(), [("ego", fx.T0)])
    cfg = tmp_path / "c.toml"
    cfg.write_text("[scene]\nradius = 50.0\nlane_length = 3.0\n")
    assert cli_main(["dataset", "build", str(good), "--out", str(tmp_path / "ds"), "--config", str(cfg)]) == 2
    assert "unknown key(s) ['lane_length']" in capsys.readouterr().err


def test_corrupt_scenes_parquet_is_one_line_naming_the_file(tmp_path, capsys):
    run = write_run(tmp_path / "a", fx.leader_ahead_of_ego(), [("ego", fx.T0)])
    (run / "scenes.parquet").write_bytes(b"not parquet")
    assert cli_main(["dataset", "build", str(run), "--out", str(tmp_path / "ds"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "scenes.parquet: not a readable Parquet file" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds.*"))


# ---------------------------------------------------------------------------- a real tiny SUMO run


@pytest.fixture(scope="module")
def cross_dataset(tmp_path_factory):
    """`attnimp simulate`'s run folder of the tiny signalised cross (40 s, a branch point every 5 s) and
    the dataset `attnimp dataset build` makes of it."""
    root = tmp_path_factory.mktemp("cross")
    run = root / "run"
    cfg = root / "sim.toml"
    cfg.write_text("[sampling]\nwarmup = 5.0\nspacing = 5.0\nmin_ego_separation = 0.0\n")
    assert cli_main(["simulate", str(REPO / "sumo_scenarios" / "tiny" / "cross"), "--seed", "1", "--end", "40",
                     "--out", str(run), "--config", str(cfg), "--quiet"]) == 0
    assert cli_main(["dataset", "build", str(run), "--out", str(root / "ds"), "--quiet"]) == 0
    return run, root / "ds"


def test_every_sampled_scene_of_a_real_run_is_built_and_marked_with_the_scenarios_split(cross_dataset):
    run, ds = cross_dataset
    import json
    wanted = pd.read_parquet(run / "scenes.parquet")
    idx = sh.read_index(ds)
    assert len(wanted) >= 8 and list(idx["scene_id"]) == list(wanted["scene_id"])
    assert set(idx["split"]) == {"test"}  # tiny-cross's scenario.toml says split = "test"
    assert json.loads((ds / "build_report.json").read_text())["skipped"] == {}


def test_real_run_agents_and_ego_future_match_the_recording(cross_dataset):
    run, ds = cross_dataset
    veh = pd.read_parquet(run / "vehicles.parquet")
    step = np.rint(veh["t"].to_numpy() / 0.1).astype(int)
    by_step = veh.set_index(["vehicle_id", step]).sort_index()
    for s in sh.load_dataset(ds):
        k0 = round(s.t0 / 0.1)
        now = veh[step == k0]
        ego = now[now.vehicle_id == s.ego_id].iloc[0]
        d = np.hypot(now.x - ego.x, now.y - ego.y)
        inside = now[(d <= 100.0) & (now.vehicle_id != s.ego_id)]
        assert set(s.agent_ids[1:]) == set(inside.vehicle_id), s.scene_id
        # the ego's future, transformed here independently: world -> ego frame
        fut = veh[(veh.vehicle_id == s.ego_id) & (step > k0) & (step <= k0 + 80)].sort_values("t")
        c, si = math.cos(ego.yaw), math.sin(ego.yaw)
        dx, dy = fut.x.to_numpy() - ego.x, fut.y.to_numpy() - ego.y
        assert np.allclose(s.fut_xy[0, :, 0], c * dx + si * dy, atol=1e-3)
        assert np.allclose(s.fut_xy[0, :, 1], -si * dx + c * dy, atol=1e-3)
        assert s.agent_lane[0] == ego.lane_id
        # every valid agent step maps back to its recorded centre: world = R(heading) @ local + origin
        rot = np.array([[c, -si], [si, c]])
        ai, ki = np.nonzero(s.fut_valid)
        world = s.fut_xy[ai, ki].astype(np.float64) @ rot.T + s.origin
        rec = by_step.loc[list(zip(s.agent_ids[ai], k0 + 1 + ki, strict=True))]
        assert np.allclose(world, rec[["x", "y"]].to_numpy(), atol=1e-3)
        # the ego sits on a segment of its own lane
        own = s.node_lane == ego.lane_id
        assert own.any() and np.hypot(*s.node_ctr[own].T).min() <= 0.5 * 6.0 + 1.0, s.scene_id


def test_real_cross_lane_graph_follows_the_nets_connections(cross_dataset):
    run, ds = cross_dataset
    lanes = pd.read_parquet(run / "lanes.parquet").set_index("lane_id")
    checked = 0
    for s in sh.load_dataset(ds):
        e = s.suc_edges[1]
        cross = e[s.node_lane[e[:, 0]] != s.node_lane[e[:, 1]]]
        pairs = {(s.node_lane[u], s.node_lane[v]) for u, v in cross}
        for a, b in pairs:
            assert b in set(lanes.loc[a, "successors"]), (a, b)
        # every connection whose lane end and lane start lie well inside the radius is an edge
        world = s.origin
        for a, row in lanes.iterrows():
            end = np.array([row.shape_x[-1], row.shape_y[-1]])
            for b in row.successors:
                start = np.array([lanes.loc[b, "shape_x"][0], lanes.loc[b, "shape_y"][0]])
                if max(np.hypot(*(end - world)), np.hypot(*(start - world))) < 90.0:
                    assert (a, b) in pairs, (s.scene_id, a, b)
                    checked += 1
        for u, v in s.left_edges:
            assert s.node_lane[v] == lanes.loc[s.node_lane[u], "left"]
        for u, v in s.right_edges:
            assert s.node_lane[v] == lanes.loc[s.node_lane[u], "right"]
        assert s.node_is_junction.sum() == sum(str(n).startswith(":") for n in s.node_lane)
    assert checked > 0
