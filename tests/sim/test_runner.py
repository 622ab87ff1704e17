"""The batch runner and `attnimp counterfactual`: resume after SIGKILL, dead workers, config refusal."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import sumo_scenarios
from attnimp_sumo.cli import main as cli_main
from attnimp_sumo.common.config import CounterfactualConfig, RunnerConfig
from attnimp_sumo.sim import runner, sampler
from tests.sim.test_counterfactual import CF, HORIZON, SAMPLING, SCENE, SIM

SETTINGS = runner.Settings(SIM, HORIZON, SCENE, SAMPLING, CF, RunnerConfig(workers=2, task_retries=1))

CONFIG_TOML = """
[horizon]
future_steps = 30
[scene]
radius = 50.0
max_agents = 8
[sampling]
warmup = 30.0
spacing = 20.0
egos_per_t0 = 2
min_ego_separation = 100.0
"""




@pytest.fixture(scope="session")
def config_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("cf-config") / "cf.toml"
    p.write_text(CONFIG_TOML)
    return p


@pytest.fixture(scope="session")
def reference(grid: Path, tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    """The uninterrupted table of 6 sampled scenes."""
    out = tmp_path_factory.mktemp("cf-ref") / "out"
    runner.run_batch([grid], out, SETTINGS, scenes_n=6, progress=False)
    return pd.read_parquet(out / "counterfactuals.parquet")


def comparable(df: pd.DataFrame) -> pd.DataFrame:
    d = df.copy()
    for c in ("removed_ids", "ego_x", "ego_y", "ego_yaw", "ego_speed", "ego_lanes"):
        d[c] = d[c].map(lambda v: tuple(v))
    return d.reset_index(drop=True)


def test_batch_writes_table_and_summary_and_a_rerun_does_nothing(grid: Path, tmp_path: Path,
                                                                 reference: pd.DataFrame) -> None:
    out = tmp_path / "out"
    s = runner.run_batch([grid], out, SETTINGS, scenes_n=6, progress=False)
    assert s["scenes_done"] == 6 and s["scenes_failed"] == 0 and s["control_pairs_bit_identical"] == 1.0
    assert (out / "summary.json").is_file() and (out / "config.toml").is_file()
    parts = {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*.parquet")}
    assert len(parts) == 6
    s2 = runner.run_batch([grid], out, SETTINGS, scenes_n=6, progress=False)
    assert s2["scenes_done"] == 6
    assert {p: p.stat().st_mtime_ns for p in (out / "parts").glob("*.parquet")} == parts
    pd.testing.assert_frame_equal(comparable(pd.read_parquet(out / "counterfactuals.parquet")), comparable(reference))


def test_scenes_split_into_one_task_each_give_the_one_task_table(grid: Path, tmp_path: Path,
                                                                 reference: pd.DataFrame) -> None:
    """Each chunk simulates from t = 0 to its own first scene: the branches must be the same bits."""
    chunked = dataclasses.replace(SETTINGS, runner=dataclasses.replace(SETTINGS.runner, chunk_scenes=1))
    out = tmp_path / "out"
    s = runner.run_batch([grid], out, chunked, scenes_n=6, progress=False)
    assert s["scenes_done"] == 6 and s["scenes_failed"] == 0
    assert len(list((out / "progress").glob("*-p5.json"))) == 1  # six tasks ran
    pd.testing.assert_frame_equal(comparable(pd.read_parquet(out / "counterfactuals.parquet")), comparable(reference))


def test_chunk_scenes_splits_in_time_order_into_near_equal_chunks() -> None:
    from attnimp_sumo.sim.counterfactual import SceneSpec

    specs = [SceneSpec("a", 1, float(t), f"v{t % 3}") for t in (50, 10, 40, 20, 30, 60, 70)]
    chunks = runner.chunk_scenes(specs, 3)
    assert [len(c) for c in chunks] == [2, 3, 2]
    flat = [s for c in chunks for s in c]
    assert [s.t0 for s in flat] == sorted(s.t0 for s in specs)
    assert runner.chunk_scenes(specs, 0) == [tuple(flat)]
    assert runner.chunk_scenes(specs, 100) == [tuple(flat)]
    assert runner.chunk_scenes([], 5) == []


def _parts(out: Path) -> dict[str, tuple[int, int]]:
    """The part files of a run: name -> (inode, mtime [ns]); a rewritten part (atomic rename) changes both."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sorted((out / "parts").glob("*.parquet"))}


def test_run_killed_with_sigkill_then_resumed_reuses_its_parts_and_gives_exactly_the_uninterrupted_table(
        grid: Path, tmp_path: Path, config_file: Path, reference: pd.DataFrame) -> None:
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "attnimp_sumo", "counterfactual", str(grid), "--scenes", "6", "--out", str(out),
           "--config", str(config_file), "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    want = random.Random(os.getpid()).randint(1, 4)  # parts written before the kill
    wait = 180.0
    deadline = time.monotonic() + wait
    try:
        while len(_parts(out)) < want and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        exited = proc.poll()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the CLI, its pool workers and their branch children
        proc.wait()
    before = _parts(out)
    assert before, ("no part was written before the kill " + (f"(the run exited with {exited})" if exited is not None
                                                               else f"(none within {wait:g} s)"))
    assert len(before) < 6, "the run finished before it could be killed"
    assert not (out / "counterfactuals.parquet").exists()
    rc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rc.returncode == 0, rc.stderr
    after = _parts(out)
    assert len(after) == 6
    # the parts written before the kill were reused: the same files, not recomputed and rewritten
    assert {k: after.get(k) for k in before} == before
    got = pd.read_parquet(out / "counterfactuals.parquet")
    keys = list(zip(got.scene_id, got.branch, got.removed_ids.map(tuple), strict=True))
    assert len(keys) == len(set(keys))
    pd.testing.assert_frame_equal(comparable(got), comparable(reference))


def test_worker_that_dies_is_retried_then_its_scene_recorded_failed_while_the_rest_complete(
        grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    victim = sorted(reference.scene_id.unique())[2]
    s = runner.run_batch([grid], tmp_path / "out", SETTINGS, scenes_n=6, progress=False,
                         fault={"scene_id": victim, "mode": "worker_exit"})
    assert s["scenes_done"] == 5 and s["scenes_failed"] == 1
    (f,) = s["failed"]
    assert f["scene_id"] == victim and "worker died" in f["error"] and "2 attempt" in f["error"]
    got = pd.read_parquet(tmp_path / "out" / "counterfactuals.parquet")
    pd.testing.assert_frame_equal(comparable(got), comparable(reference[reference.scene_id != victim]))


def test_task_past_its_timeout_is_killed_and_without_retries_its_scene_recorded_failed(
        grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    """The local pool enforces runner.task_timeout (tests/sim/test_runner_ray.py: the same on Ray)."""
    victim = sorted(reference.scene_id.unique())[2]  # t0 = 70 s: the first scene of the second task
    fast = dataclasses.replace(SETTINGS, runner=RunnerConfig(workers=2, chunk_scenes=2, task_timeout=15.0,
                                                             task_retries=0))
    t = time.monotonic()
    s = runner.run_batch([grid], tmp_path / "out", fast, scenes_n=6, progress=False,
                         fault={"scene_id": victim, "mode": "worker_hang"})
    assert time.monotonic() - t >= 15.0
    assert s["scenes_done"] == 5 and s["scenes_failed"] == 1
    (f,) = s["failed"]
    assert f == {"scene_id": victim, "error": "worker timed out after 15 s (after 1 attempt(s))"}
    got = pd.read_parquet(tmp_path / "out" / "counterfactuals.parquet")
    pd.testing.assert_frame_equal(comparable(got), comparable(reference[reference.scene_id != victim]))


def test_out_folder_of_another_config_is_refused(grid: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    runner.run_batch([grid], out, SETTINGS, scenes_n=1, progress=False)
    other = dataclasses.replace(SETTINGS, counterfactual=dataclasses.replace(CF, placebo=False))
    with pytest.raises(ValueError, match=r"another config \(\[counterfactual\] differs: placebo\)"):
        runner.run_batch([grid], out, other, scenes_n=1, progress=False)
    # a different worker count or timeout is not another config
    runner.run_batch([grid], out, dataclasses.replace(SETTINGS, runner=RunnerConfig(workers=1)), scenes_n=1,
                     progress=False)


def test_out_folder_with_other_data_is_refused(grid: Path, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds other data"):
        runner.run_batch([grid], tmp_path, SETTINGS, scenes_n=1, progress=False)


def test_bad_scenario_path_is_one_clear_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(["counterfactual", str(tmp_path / "nowhere"), "--scenes", "2", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "nowhere: not a folder" in err


def test_scene_id_that_does_not_match_its_fields_is_one_clear_line(grid: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "scenes.csv"
    pd.DataFrame([{"scene_id": "grid/s2/t0000300/carX", "scenario": "grid", "seed": 2, "t0": 30.0,
                   "ego_id": "car3"}]).to_csv(f, index=False)
    rc = cli_main(["counterfactual", str(grid), "--scenes-file", str(f), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "does not match" in err


def test_unknown_ego_in_scenes_file_fails_that_scene_with_one_line(grid: Path, tmp_path: Path, config_file: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "scenes.csv"
    name = runner.resolve_source(grid).scenario
    seed = int(sumo_scenarios.read_manifest(grid)["scenario"]["seed"])  # a scenario folder runs with its own seed
    pd.DataFrame([{"scene_id": f"{name}/s{seed}/t0000300/ghost", "scenario": name, "seed": seed, "t0": 30.0,
                   "ego_id": "ghost"}]).to_csv(f, index=False)
    rc = cli_main(["counterfactual", str(grid), "--scenes-file", str(f), "--out", str(tmp_path / "o"),
                   "--config", str(config_file), "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "'ghost' is not in the simulation" in err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["scenes_failed"] == 1


def test_removal_sets_file_adds_set_branches(grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    scene = reference[reference.branch == "loo"].scene_id.iloc[0]
    ids = list(reference[(reference.scene_id == scene) & (reference.branch == "loo")].removed_ids.map(list).sum())
    f = tmp_path / "sets.csv"
    pd.DataFrame([{"scene_id": scene, "name": "first", "removed_ids": " ".join(ids[:1])}]).to_csv(f, index=False)
    runner.run_batch([grid], tmp_path / "out", SETTINGS, scenes_n=6, removal_sets_file=f, progress=False)
    got = pd.read_parquet(tmp_path / "out" / "counterfactuals.parquet")
    row = got[got.branch == "set:first"]
    assert len(row) == 1 and list(row.removed_ids.iloc[0]) == ids[:1]
    loo = got[(got.scene_id == scene) & (got.branch == "loo")].iloc[0]
    assert row.sim_traj_delta.iloc[0] == loo.sim_traj_delta


def test_ray_backend_missing_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match="Ray is not installed"):
        runner.make_executor(RunnerConfig(backend="ray"))


def test_counterfactual_config_refuses_unknown_branching() -> None:
    with pytest.raises(ValueError, match="counterfactual.branching"):
        CounterfactualConfig(branching="teleport")


def test_run_folder_scenes_and_agents_agree_with_the_recorder_and_the_scene_builder(
        grid: Path, tmp_path: Path, config_file: Path) -> None:
    from attnimp_sumo.scenes import build as scenes_mod
    from attnimp_sumo.scenes import dataset as dataset_mod

    run_dir = tmp_path / "run"
    assert cli_main(["simulate", str(grid), "--seed", "2", "--out", str(run_dir), "--config", str(config_file),
                     "--quiet"]) == 0
    recorded = pd.read_parquet(run_dir / "scenes.parquet")
    name = str(recorded.scenario.iloc[0])
    live = sampler.sample_live(grid / "scenario.sumocfg", name, 2, 150.0, sim=SIM, horizon=HORIZON, sampling=SAMPLING)
    assert [s.scene_id for s in live] == list(recorded.scene_id)  # the same sampling rule

    out = tmp_path / "cf"
    assert cli_main(["counterfactual", str(run_dir), "--scenes", "4", "--out", str(out), "--config",
                     str(config_file), "--no-progress", "--workers", "1"]) == 0
    got = pd.read_parquet(out / "counterfactuals.parquet")
    chosen = recorded[recorded.scene_id.isin([s.scene_id for s in sampler.spread(live, 4)])]
    assert len(chosen) == 4 and sorted(got.scene_id.unique()) == sorted(chosen.scene_id)  # 4 spread over time
    assert not got[got.branch == "control"].ego_arrived.any()  # recorded egos stay for the whole horizon
    run = dataset_mod.load_run(run_dir)
    for r in chosen.itertuples():
        sc = scenes_mod.build_scene(run.tracks, run.lanes, r.ego_id, r.t0, scenario=name, seed=2, horizon=HORIZON,
                                    scene_cfg=SCENE, step_length=SIM.step_length)
        loo = got[(got.scene_id == r.scene_id) & (got.branch == "loo")].removed_ids.map(lambda v: v[0]).tolist()
        assert loo == list(sc.agent_ids[1:]), r.scene_id
        # the control branch replays the recorded future of the ego (same seed, same config)
        ctrl = got[(got.scene_id == r.scene_id) & (got.branch == "control")].iloc[0]
        assert max(abs(ctrl.ego_x - sc.fut_xy[0, :, 0]).max(), abs(ctrl.ego_y - sc.fut_xy[0, :, 1]).max()) < 1e-3
    # another [sim] would not replay the recording: refused in one line
    other = dataclasses.replace(SETTINGS, sim=dataclasses.replace(SIM, deterministic_drivers=True))
    with pytest.raises(ValueError, match=r"recorded with another \[sim\] \(deterministic_drivers = False\)"):
        runner.run_batch([run_dir], tmp_path / "cf2", other, progress=False)


def test_scenario_whose_sumocfg_names_an_output_file_is_refused(grid: Path, tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(grid, bad)
    cfg = bad / "scenario.sumocfg"
    cfg.write_text(cfg.read_text().replace("</configuration>",
                                           '<output><tripinfo-output value="trips.xml"/></output></configuration>'))
    with pytest.raises(ValueError, match="names an output file"):
        runner.resolve_source(bad)


def test_topk_removal_sets_take_the_best_ranked_agents_of_each_scene() -> None:
    scores = pd.DataFrame([
        {"scene_id": "a", "row_kind": "agent", "agent_id": "x", "rank_distance": 2},
        {"scene_id": "a", "row_kind": "agent", "agent_id": "y", "rank_distance": 1},
        {"scene_id": "a", "row_kind": "agent", "agent_id": "z", "rank_distance": 3},
        {"scene_id": "a", "row_kind": "remove_all", "agent_id": "", "rank_distance": None},
        {"scene_id": "b", "row_kind": "agent", "agent_id": "w", "rank_distance": 1},
    ])
    sets = runner.topk_removal_sets(scores, ["distance"], [1, 2])
    got = {(r.scene_id, r.name): list(r.removed_ids) for r in sets.itertuples()}
    assert got == {("a", "top1_distance"): ["y"], ("a", "top2_distance"): ["y", "x"], ("b", "top1_distance"): ["w"]}
    with pytest.raises(ValueError, match="rank_ttc"):
        runner.topk_removal_sets(scores, ["ttc"], [1])
