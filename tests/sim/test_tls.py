"""Traffic-light state: recorded tables == libsumo's polls, the link table == the net's connections, the
scene arrays checked by hand on tiny-cross, a scenario without lights gives empty tables and zeros, an
old run folder (no tls.parquet) is refused in one line, old shards load with zeros."""

from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import HorizonConfig, RecordConfig, SamplingConfig, SceneConfig, SimConfig
from attnimp_sumo.scenes.build import TlsStates
from attnimp_sumo.scenes.dataset import build_dataset, load_run
from attnimp_sumo.scenes.shards import load_dataset, load_shard
from attnimp_sumo.sim import recorder as record
from attnimp_sumo.sim.session import SumoSession

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"
CROSS, STRAIGHT = TINY / "cross", TINY / "straight"
END = 95.0
SAMPLING = SamplingConfig(warmup=60.0, spacing=10.0, egos_per_t0=2)


@pytest.fixture(scope="module")
def cross(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tls")
    record.simulate(CROSS, 1, tmp / "run", end=END, sampling=SAMPLING, progress=False)
    build_dataset([tmp / "run"], tmp / "data", horizon=HorizonConfig(), scene_cfg=SceneConfig(), progress=False)
    return tmp


def test_recorded_states_equal_libsumo_polled_states(cross):
    tls = pd.read_parquet(cross / "run" / "tls.parquet")
    assert list(tls.columns) == list(schemas.TLS_COLUMNS)
    assert len(tls) == int(round(END / 0.1)) and set(tls.tls_id) == {"c"}
    by_t = dict(zip(np.round(tls.t * 10).astype(int), tls.state, strict=True))
    veh_t = set(np.round(pd.read_parquet(cross / "run" / "vehicles.parquet", columns=["t"]).t * 10).astype(int))
    assert veh_t <= set(by_t)  # the same clock as vehicles.parquet
    polled = {}
    with SumoSession(CROSS / "scenario.sumocfg", seed=1, sim=SimConfig()) as s:
        for _ in range(int(round(END / 0.1))):
            s.step()
            k = int(round(s.time * 10))
            if k in (1, 420, 421, 450, 451, 600, 901, 950):
                polled[k] = s.tls_states(("c",))[0]
    assert polled == {k: by_t[k] for k in polled}
    assert by_t[420] == "rrrGGGgrrrGGGg" and by_t[421] == "rrryyyyrrryyyy" and by_t[451] == "GGgrrrrGGgrrrr"


def test_the_poll_recorder_writes_the_same_tls_tables(cross, tmp_path):
    record.record(CROSS / "scenario.sumocfg", 1, 30.0, tmp_path / "vehicles.parquet",
                  rec=RecordConfig(method="poll"), progress=False)
    a = pd.read_parquet(tmp_path / "tls.parquet")
    b = pd.read_parquet(cross / "run" / "tls.parquet")
    pd.testing.assert_frame_equal(a, b[b.t <= 30.0 + 1e-9].reset_index(drop=True))
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "tls_links.parquet"),
                                  pd.read_parquet(cross / "run" / "tls_links.parquet"))


def test_link_table_matches_the_nets_connections_and_get_controlled_links(cross):
    import libsumo

    links = pd.read_parquet(cross / "run" / "tls_links.parquet")
    assert list(links.columns) == list(schemas.TLS_LINK_COLUMNS) and links.link_index.dtype == np.int32
    got = {(r.tls_id, int(r.link_index), r.incoming, r.outgoing, r.via) for r in links.itertuples()}
    net = ET.parse(CROSS / "cross.net.xml").getroot()
    want = {(c.get("tl"), int(c.get("linkIndex")), f"{c.get('from')}_{c.get('fromLane')}",
             f"{c.get('to')}_{c.get('toLane')}", c.get("via")) for c in net.iter("connection") if c.get("tl")}
    assert got == want and len(links) == 14
    with SumoSession(CROSS / "scenario.sumocfg", seed=1, sim=SimConfig()):
        sumo = {("c", k, *c) for k, conns in enumerate(libsumo.trafficlight.getControlledLinks("c")) for c in conns}
    assert got == sumo


def test_scene_arrays_by_hand(cross):
    run = load_run(cross / "run")
    # the phase change rrrGGGg... -> yyy at 87.1 s -> rrrGGGg at 90.1 s, looked at from t0 = 91.0 s:
    lanes = np.array(["n2c_0", "w2c_0", ":c_2_0", ":c_14_0", "c2w_0"], dtype=object)
    state, since = run.tls.node_arrays(lanes, 910, 20)
    # n2c_0: links 0-2 ("yyy" in phase 3, "rrr" in phase 0); w2c_0: links 10, 11 ("rr", then "GG")
    assert state[0].tolist() == [2] * 11 + [1] * 10 and state[1].tolist() == [1] * 11 + [4] * 10
    # :c_2_0 is link 2's via lane, :c_14_0 its second piece (a split left turn): "y", then "r"
    assert state[2].tolist() == state[3].tolist() == [2] * 11 + [1] * 10
    assert state[4].tolist() == [0] * 21  # an outgoing lane: no signal
    assert since.dtype == np.float32 and since.tolist() == pytest.approx([0.9, 0.9, 0.9, 0.9, 0.0])
    state, _ = run.tls.node_arrays(lanes, 600, 20)  # phase GGgrrrrGGgrrrr: link 2 is "g", green minor
    assert state[2].tolist() == state[3].tolist() == [3] * 21
    # a scene of the dataset at t0 = 60 s: phase GGgrrrrGGgrrrr since 45.1 s
    scenes = [s for s in load_dataset(cross / "data") if s.t0 == 60.0]
    assert scenes
    for s in scenes:
        s.validate()
        assert s.node_tl_state.shape == (s.num_nodes, 21) and s.node_tl_state.dtype == np.int8
        on = s.node_lane == "n2c_0"  # links 0, 1, 2 = "GGg": the most permissive is G
        assert on.any() and (s.node_tl_state[on] == 4).all() and np.allclose(s.node_tl_since[on], 14.9)
        red = np.isin(s.node_lane, ["e2c_0", "e2c_1", "w2c_0", "w2c_1"])  # links 3-6, 10-13: all "r"
        assert (s.node_tl_state[red] == 1).all() and np.allclose(s.node_tl_since[red], 14.9)
        free = ~s.node_tl_controlled
        assert (s.node_tl_state[free] == 0).all() and (s.node_tl_since[free] == 0).all()
        assert ((s.node_tl_state[:, -1] > 0) == s.node_tl_controlled).all()
    assert any(np.isin(s.node_lane, ["w2c_0", "w2c_1"]).any() for s in scenes)


def test_since_is_capped_by_the_look_back_and_the_recording_start():
    tls = pd.DataFrame({"t": np.arange(1, 2001) / 10.0, "tls_id": "a", "state": "G"})
    links = pd.DataFrame({"tls_id": ["a"], "link_index": np.int32([0]), "incoming": ["x_0"], "outgoing": ["y_0"],
                          "via": [""]})
    ts = TlsStates.from_tables(tls, links, 0.1)
    lanes = np.array(["x_0"], dtype=object)
    assert ts.node_arrays(lanes, 300, 20)[1].tolist() == pytest.approx([29.9])  # back to the first row (0.1 s)
    assert ts.node_arrays(lanes, 1500, 20)[1].tolist() == pytest.approx([60.0])  # TL_SINCE_MAX


def test_a_scenario_without_traffic_lights_gives_empty_tables_and_zero_arrays(tmp_path):
    record.simulate(STRAIGHT, 1, tmp_path / "run", end=60.0, sampling=SamplingConfig(warmup=20.0, spacing=10.0),
                    progress=False)
    tls = pd.read_parquet(tmp_path / "run" / "tls.parquet")
    links = pd.read_parquet(tmp_path / "run" / "tls_links.parquet")
    assert len(tls) == 0 and list(tls.columns) == list(schemas.TLS_COLUMNS)
    assert len(links) == 0 and list(links.columns) == list(schemas.TLS_LINK_COLUMNS)
    build_dataset([tmp_path / "run"], tmp_path / "data", horizon=HorizonConfig(), scene_cfg=SceneConfig(),
                  progress=False)
    scenes = load_dataset(tmp_path / "data")
    assert scenes
    for s in scenes:
        assert s.node_tl_state.shape == (s.num_nodes, 21) and not s.node_tl_state.any()
        assert s.node_tl_since.shape == (s.num_nodes,) and not s.node_tl_since.any()


def test_an_old_run_folder_without_tls_parquet_is_refused_in_one_line(cross, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(cross / "run", old)
    (old / "tls.parquet").unlink()
    with pytest.raises(ValueError) as e:
        build_dataset([old], tmp_path / "data", horizon=HorizonConfig(), scene_cfg=SceneConfig(), progress=False)
    msg = str(e.value)
    assert msg == f"{old}: recorded by an older version (no tls.parquet); re-simulate it with `attnimp simulate`"
    assert not (tmp_path / "data").exists()
    r = subprocess.run([sys.executable, "-m", "attnimp_sumo", "dataset", "build", str(old), "--out",
                        str(tmp_path / "data"), "--quiet"], capture_output=True, text=True)
    assert r.returncode != 0
    assert "recorded by an older version (no tls.parquet)" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_shards_without_the_fields_load_with_zeros_and_new_ones_round_trip(cross, tmp_path):
    new = load_dataset(cross / "data")
    assert any(s.node_tl_state.any() for s in new)
    first = sorted((cross / "data").glob("shard-*.npz"))[0]
    arrays = dict(np.load(first))
    del arrays["node_tl_state"], arrays["node_tl_since"]  # a shard written before the fields existed
    np.savez(tmp_path / "old.npz", **arrays)
    old = load_shard(tmp_path / "old.npz")
    assert old and all(s.node_tl_state.shape == (s.num_nodes, s.history_len) and not s.node_tl_state.any()
                       and not s.node_tl_since.any() for s in old)
    for s in old[:3]:
        s.validate()


def test_validate_refuses_bad_traffic_light_arrays(cross):
    import dataclasses

    s = load_dataset(cross / "data")[0]
    with pytest.raises(ValueError, match="node_tl_state"):
        dataclasses.replace(s, node_tl_state=s.node_tl_state.astype(np.int64)).validate()
    with pytest.raises(ValueError, match="node_tl_state"):
        dataclasses.replace(s, node_tl_state=s.node_tl_state[:, :-1]).validate()
    with pytest.raises(ValueError, match="node_tl_since"):
        dataclasses.replace(s, node_tl_since=-np.ones(s.num_nodes, np.float32)).validate()
