"""Real-city density: the dense level, the [traffic] statistics of a run, the mixed-density ``large`` suite,
simulating a whole suite (resumable, failures named) and measuring a suite's scenes into its suite.toml."""

from __future__ import annotations

import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import sumo_scenarios
from attnimp_sumo.cli import main as cli_main
from attnimp_sumo.common.config import SamplingConfig
from attnimp_sumo.sim import recorder
from attnimp_sumo.sim.suite_runs import simulate_suite
from attnimp_sumo.sim.traffic_stats import traffic_stats
from sumo_scenarios import suites as suite_mod
from sumo_scenarios.demand import DENSITIES
from sumo_scenarios.families import FAMILIES

END = 200.0  # [s] short runs: enough to see the demand fill the net


def _vehicles(folder: Path) -> int:
    return len(ET.parse(folder / "routes.rou.xml").getroot().findall("vehicle"))


# ----------------------------------------------------------------------------------------- the dense level


def test_dense_level_generates_more_demand_and_simulates_with_traffic_stats(tmp_path: Path) -> None:
    heavy = sumo_scenarios.generate("arterial", 3, tmp_path / "heavy", "heavy", end=END)
    dense = sumo_scenarios.generate("arterial", 3, tmp_path / "dense", "dense", end=END)
    m = sumo_scenarios.read_manifest(dense)
    assert m["scenario"]["name"] == "arterial-s3-dense"
    assert m["params"]["insertion_density"] == pytest.approx(DENSITIES["dense"] * FAMILIES["arterial"].scale("dense"))
    assert _vehicles(dense) > 1.2 * _vehicles(heavy)
    run = recorder.simulate(dense, 1, tmp_path / "run", progress=False,
                            sampling=SamplingConfig(warmup=30.0, spacing=30.0))
    on_disk = tomllib.loads((tmp_path / "run" / "run.toml").read_text())
    tr = on_disk["traffic"]
    assert tr == run["traffic"]
    assert tr["vehicles"] == run["vehicles"] and tr["teleports"] == run["teleports"] == 0
    assert tr["steps"] == round(END / 0.1)
    assert tr["mean_present"] == pytest.approx(run["rows"] / tr["steps"], abs=1e-3)
    assert 0 < tr["stop_share"] < 1 and 0 < tr["mean_speed"] < 14  # queues, but the corridor moves
    assert tr["lane_changes"] > 0  # the 2+2-lane corridor sees lane changes


def test_dense_level_defaults_name_only_given_params_and_leave_the_other_levels_alone() -> None:
    spider = FAMILIES["spider"]
    tuned = spider.levels["dense"].params
    assert tuned and spider.defaults("dense") == {k: p.default for k, p in spider.params.items()} | tuned
    for level in ("light", "medium", "heavy"):  # the shipped levels: family defaults, family scale
        for fam in FAMILIES.values():
            assert fam.defaults(level) == {k: p.default for k, p in fam.params.items()}
            assert fam.scale(level) == fam.density_scale
    from sumo_scenarios.generate import scenario_name

    assert scenario_name("spider", 7, "dense", spider.defaults("dense")) == "spider-s7-dense"
    assert scenario_name("spider", 7, "dense", {k: p.default for k, p in spider.params.items()}).startswith(
        "spider-s7-dense-p")  # the medium defaults differ from the dense ones
    assert DENSITIES["light"] == 50.0 and DENSITIES["medium"] == 100.0 and DENSITIES["heavy"] == 160.0


def test_cli_generate_accepts_dense_and_writes_the_level_params(tmp_path: Path) -> None:
    out = tmp_path / "sp"
    rc = cli_main(["scenarios", "generate", "--family", "spider", "--seed", "2", "--density", "dense", "--end", "60",
                   "--out", str(out)])
    assert rc == 0
    m = sumo_scenarios.read_manifest(out)
    assert m["scenario"]["name"] == "spider-s2-dense"
    for k, v in FAMILIES["spider"].levels["dense"].params.items():
        assert m["params"][k] == v


# ----------------------------------------------------------------------------------------- traffic stats


def _hand_made() -> pd.DataFrame:
    """Four vehicles over steps k = 1..5 (dt 0.1 s), rows in time order as the recorder writes them."""
    rows = [  # vehicle, k, lane, speed, valid
        ("a", 1, "e1_0", 0.0, True), ("a", 2, "e1_0", 5.0, True), ("a", 3, "e1_1", 5.0, True),  # a lane change
        ("a", 4, ":j_0_0", 0.05, True), ("a", 5, "e2_0", 10.0, True),  # through a junction: no lane change
        ("b", 1, "e1_1", 1.0, True), ("b", 2, "e1_0", 2.0, True),  # a lane change
        ("b", 3, "e1_0", 3.0, False), ("b", 4, "e1_1", 4.0, True),  # invalid (teleport) row: no pair
        ("c", 1, "e3_0", 0.0, True), ("c", 3, "e3_1", 0.0, True),  # not consecutive steps: no pair
        ("d", 1, "e1_0", 3.0, True), ("d", 2, "e4_0", 3.0, True),  # edge to edge, junction not sampled
    ]
    df = pd.DataFrame(rows, columns=["vehicle_id", "k", "lane_id", "speed", "valid"])
    df["t"] = df["k"] * 0.1
    df["speed"] = df["speed"].astype(np.float32)
    return df.sort_values(["k", "vehicle_id"], kind="stable").drop(columns="k").reset_index(drop=True)


def test_traffic_stats_of_a_hand_made_table(tmp_path: Path) -> None:
    df = _hand_made()
    got = traffic_stats(df, step_length=0.1)
    # valid speeds: a 0, 5, 5, 0.05, 10; b 1, 2, 4; c 0, 0; d 3, 3 -> 12 rows, sum 33.05, 4 below 0.1 m/s
    assert got == {"vehicles": 4, "teleports": 1, "teleported_vehicles": 1, "teleport_share": 0.25,
                   "mean_speed": round(33.05 / 12, 4), "stop_share": round(4 / 12, 5), "steps": 5,
                   "mean_present": 13 / 5, "lane_changes": 2, "lane_changes_per_vehicle": 0.5}
    # the recorder's counts win: 5 departed (one never recorded), 2 teleport events, 6 steps simulated
    got = traffic_stats(df, step_length=0.1, n_vehicles=5, teleports=2, steps=6)
    assert (got["vehicles"], got["teleports"], got["teleported_vehicles"], got["teleport_share"]) == (5, 2, 1, 0.2)
    assert (got["steps"], got["mean_present"], got["lane_changes_per_vehicle"]) == (6, round(13 / 6, 3), 0.4)
    path = tmp_path / "vehicles.parquet"
    df.to_parquet(path)
    assert traffic_stats(path, step_length=0.1) == traffic_stats(df, step_length=0.1)


# ----------------------------------------------------------------------------------------- suites


def test_large_suite_mixes_densities_with_disjoint_seed_ranges_per_family() -> None:
    pre = suite_mod.PRESETS["large"]
    assert pre.end == 600.0
    train = [e for e in pre.entries if e.split == "train"]
    assert len(train) * 216 >= 35_000  # train scenes at the default sampling of a 600 s run
    assert {e.family for e in pre.entries} == set(FAMILIES) and "bologna-pasubio" not in {e.family for e in pre.entries}
    ranges = {"train": range(101, 146), "val": range(201, 207), "test": range(301, 307)}
    for fam in FAMILIES:
        mine = [e for e in pre.entries if e.family == fam]
        assert len({e.seed for e in mine}) == len(mine)  # no seed twice in a family: splits are disjoint
        for split, seeds in ranges.items():
            assert sorted(e.seed for e in mine if e.split == split) == list(seeds)
            for dens in suite_mod.LARGE_DENSITIES:
                assert sum(e.split == split and e.density == dens for e in mine) == len(seeds) // 3
    default_seeds = {e.seed for e in suite_mod.PRESETS["default"].entries}
    assert not default_seeds & {e.seed for e in pre.entries}
    assert all(e.density is None for p in ("default", "demo") for e in suite_mod.PRESETS[p].entries)


def test_mixed_suite_names_folders_by_density_and_keeps_a_plain_suite_toml_as_before(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mixed = suite_mod.Preset((suite_mod.SuiteEntry("arterial", 1, "train", "medium"),
                              suite_mod.SuiteEntry("arterial", 2, "val", "dense"),
                              suite_mod.SuiteEntry("arterial", 3, "test", "heavy")), end=60.0)
    plain = suite_mod.Preset((suite_mod.SuiteEntry("arterial", 1, "train"),), end=60.0)
    monkeypatch.setitem(suite_mod.PRESETS, "mixed3", mixed)
    monkeypatch.setitem(suite_mod.PRESETS, "plain1", plain)
    out = sumo_scenarios.suite(tmp_path / "mixed", preset="mixed3")
    rows = sumo_scenarios.read_suite(out)
    assert [(r["name"], r["dir"], r["split"], r["density"]) for r in rows] == [
        ("arterial-s1", "arterial-s1", "train", "medium"), ("arterial-s2-dense", "arterial-s2-dense", "val", "dense"),
        ("arterial-s3-heavy", "arterial-s3-heavy", "test", "heavy")]
    for r in rows:
        assert sumo_scenarios.read_manifest(r["path"])["params"]["density"] == r["density"]
    assert tomllib.loads((out / "suite.toml").read_text())["suite"]["density"] == "mixed"
    with pytest.raises(ValueError, match="--density.*mixes"):
        sumo_scenarios.suite(tmp_path / "again", preset="mixed3", density="heavy")
    out = sumo_scenarios.suite(tmp_path / "plain", preset="plain1")
    version = tomllib.loads((out / "suite.toml").read_text())["suite"]["sumo_version"]
    assert (out / "suite.toml").read_text() == (
        f'[suite]\npreset = "plain1"\ndensity = "medium"\nend = 60.0\nsumo_version = "{version}"\n\n'
        '[[scenario]]\nname = "arterial-s1"\nfamily = "arterial"\nseed = 1\nsplit = "train"\ndir = "arterial-s1"\n')


# ----------------------------------------------------------------------------------------- a whole suite


@pytest.fixture(scope="module")
def suite_runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A 3-scenario suite (one corrupted) simulated through the CLI with 2 workers."""
    base = tmp_path_factory.mktemp("suite_runs")
    mp = pytest.MonkeyPatch()
    mp.setitem(suite_mod.PRESETS, "three", suite_mod.Preset((
        suite_mod.SuiteEntry("arterial", 1, "train", "medium"), suite_mod.SuiteEntry("arterial", 2, "test", "dense"),
        suite_mod.SuiteEntry("grid", 1, "val", "heavy")), end=90.0))
    try:
        suite = sumo_scenarios.suite(base / "suite", preset="three")
    finally:
        mp.undo()
    (suite / "grid-s1-heavy" / "routes.rou.xml").write_text("<routes><vehicle id=")  # corrupted
    runs = base / "runs"
    cfg = base / "sim.toml"
    cfg.write_text("[sampling]\nwarmup = 30.0\nspacing = 20.0\n")
    rc = cli_main(["simulate", str(suite), "--seed", "1", "--out", str(runs), "--workers", "2", "--quiet",
                   "--config", str(cfg)])
    return {"suite": suite, "runs": runs, "rc": rc, "cfg": cfg}


def test_suite_simulate_runs_every_scenario_and_names_the_failing_one(
        suite_runs: dict, capsys: pytest.CaptureFixture) -> None:
    runs = suite_runs["runs"]
    assert suite_runs["rc"] == 1  # one scenario failed
    for d in ("arterial-s1", "arterial-s2-dense"):
        run = tomllib.loads((runs / d / "run.toml").read_text())
        assert run["seed"] == 1 and run["scenes"] > 0 and "traffic" in run
    assert not (runs / "grid-s1-heavy").exists()
    res = simulate_suite(suite_runs["suite"], 1, runs, workers=2, progress=False, config=suite_runs["cfg"])
    assert sorted(res.skipped) == ["arterial-s1", "arterial-s2-dense"] and res.done == []
    assert list(res.failed) == ["grid-s1-heavy"] and "routes.rou.xml" in res.failed["grid-s1-heavy"]


def test_suite_simulate_resumes_a_killed_batch_and_refuses_a_run_of_another_seed(
        suite_runs: dict, tmp_path: Path) -> None:
    import shutil

    runs = tmp_path / "runs"
    shutil.copytree(suite_runs["runs"], runs)
    before = (runs / "arterial-s1" / "run.toml").stat().st_mtime_ns
    shutil.rmtree(runs / "arterial-s2-dense")  # as if the batch was killed before this one finished
    res = simulate_suite(suite_runs["suite"], 1, runs, workers=1, progress=False, config=suite_runs["cfg"])
    assert res.done == ["arterial-s2-dense"] and res.skipped == ["arterial-s1"]
    assert (runs / "arterial-s1" / "run.toml").stat().st_mtime_ns == before
    res = simulate_suite(suite_runs["suite"], 2, runs, progress=False, config=suite_runs["cfg"])
    assert "seed 1, not 2" in res.failed["arterial-s1"] and res.done == []


def test_workers_is_refused_for_a_scenario_folder(suite_runs: dict, capsys: pytest.CaptureFixture,
                                                  tmp_path: Path) -> None:
    rc = cli_main(["simulate", str(suite_runs["suite"] / "arterial-s1"), "--seed", "1", "--out", str(tmp_path / "r"),
                   "--workers", "2"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and "--workers" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------------------- measure


def test_measure_writes_rows_per_family_and_density_and_is_idempotent(
        suite_runs: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import shutil

    suite = tmp_path / "suite"
    shutil.copytree(suite_runs["suite"], suite)
    before = (suite / "suite.toml").read_text()
    ds = tmp_path / "ds"
    ds.mkdir()
    pd.DataFrame({"scene_id": ["a", "b", "c", "d", "e"],
                  "scenario": ["arterial-s1", "arterial-s1", "arterial-s2-dense", "arterial-s2-dense", "bologna-pasubio"],
                  "num_agents": [4, 8, 15, 20, 27], "num_nodes": [100, 110, 150, 170, 230]}).to_parquet(ds / "index.parquet")
    (ds / "config.toml").write_text("[scene]\nradius = 100.0\n")
    assert cli_main(["scenarios", "measure", str(suite), "--runs", str(suite_runs["runs"]), "--dataset", str(ds)]) == 0
    out = capsys.readouterr().out
    assert "arterial" in out and "dense" in out and "17.5" in out
    first = (suite / "suite.toml").read_text()
    assert first.startswith(before)  # the suite's own rows are kept byte for byte
    data = tomllib.loads(first)
    assert data["measure"]["radius"] == 100.0
    rows = {(r["family"], r["density"]): r for r in data["measured"]}
    assert list(rows) == [("arterial", "medium"), ("arterial", "dense"), ("grid", "heavy")]
    med, dense, grid = rows[("arterial", "medium")], rows[("arterial", "dense")], rows[("grid", "heavy")]
    assert (med["scenarios"], med["runs"], med["scenes"], med["agents_mean"], med["agents_median"],
            med["lane_nodes_mean"]) == (1, 1, 2, 6.0, 6.0, 105.0)
    assert (dense["scenes"], dense["agents_mean"], dense["agents_median"]) == (2, 17.5, 17.5)
    run = tomllib.loads((suite_runs["runs"] / "arterial-s2-dense" / "run.toml").read_text())["traffic"]
    assert dense["mean_speed"] == pytest.approx(run["mean_speed"]) and dense["stop_share"] == pytest.approx(run["stop_share"])
    assert (grid["runs"], grid["scenes"]) == (0, 0) and "agents_mean" not in grid and "mean_speed" not in grid
    assert cli_main(["scenarios", "measure", str(suite), "--runs", str(suite_runs["runs"]), "--dataset", str(ds)]) == 0
    assert (suite / "suite.toml").read_text() == first
    assert [r["name"] for r in sumo_scenarios.read_suite(suite)] == ["arterial-s1", "arterial-s2-dense", "grid-s1-heavy"]


def test_a_suite_of_some_splits_generates_only_their_scenarios_in_the_presets_order_with_two_workers(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    three = suite_mod.Preset((suite_mod.SuiteEntry("arterial", 1, "train"), suite_mod.SuiteEntry("arterial", 2, "test"),
                              suite_mod.SuiteEntry("arterial", 3, "val"), suite_mod.SuiteEntry("arterial", 4, "test")),
                             end=60.0)
    monkeypatch.setitem(suite_mod.PRESETS, "three_splits", three)
    out = sumo_scenarios.suite(tmp_path / "t", preset="three_splits", splits=["test", "val"], workers=2)
    rows = sumo_scenarios.read_suite(out)
    assert [(r["name"], r["split"]) for r in rows] == [("arterial-s2", "test"), ("arterial-s3", "val"),
                                                     ("arterial-s4", "test")]
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["arterial-s2", "arterial-s3", "arterial-s4"]
    assert tomllib.loads((out / "suite.toml").read_text())["suite"]["splits"] == ["val", "test"]
    with pytest.raises(ValueError, match="--splits: expected some of train, val, test, got tset"):
        sumo_scenarios.suite(tmp_path / "u", preset="three_splits", splits=["tset"])
    with pytest.raises(ValueError, match="--workers"):
        sumo_scenarios.suite(tmp_path / "w", preset="three_splits", workers=0)
