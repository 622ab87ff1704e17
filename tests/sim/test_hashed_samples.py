"""The hashed samples (the leave-one-out sample ``loo_sample`` and the pruning validation ``prune_validate``)
are the same in every process: checked in fresh interpreters with different ``PYTHONHASHSEED`` (Python's
salted ``hash()`` would pass a test of two calls in one process, and fail here), and end to end: two
``attnimp counterfactual`` runs with ``loo_sample = 0.5``, chunked differently, run the same branches."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from tests.sim.test_runner import CONFIG_TOML

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import json
from attnimp_sumo.common.config import CounterfactualConfig
from attnimp_sumo.sim.counterfactual import loo_agents
from attnimp_sumo.sim.pruning import validated
cfg = CounterfactualConfig(loo_sample=0.5, loo_nearest=1)
ids = [f"veh{i}" for i in range(40)]
scenes = [f"grid-s{i}-t{10 * i}-ego{i}" for i in range(60)]
print(json.dumps({"loo": [list(loo_agents(ids, cfg, s)) for s in scenes],
                  "val": [validated(s, 0.3) for s in scenes]}))
"""


def _in_fresh_process(hashseed: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONHASHSEED": hashseed}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout)


def test_the_hashed_samples_are_the_same_in_fresh_processes_of_other_hash_seeds():
    a, b = _in_fresh_process("1"), _in_fresh_process("2")
    assert a == b
    # and they are samples: some agents and scenes in, some out
    sizes = {len(x) for x in a["loo"]}
    assert min(sizes) < 40 and max(sizes) > 1 and 0 < sum(a["val"]) < len(a["val"])


LOO_CONFIG = CONFIG_TOML + """
[counterfactual]
loo_sample = 0.5
control2 = false
placebo = false
remove_all = false
record_agents = true
"""


def _loo_branches(grid: Path, out: Path, hashseed: str, *chunking: str) -> tuple[set, set, set]:
    """(scene, removed id) of every leave-one-out branch, (scene, agent) of every agent and the scenes,
    from `attnimp counterfactual` run in a fresh process with ``hashseed`` and ``chunking`` options."""
    import pandas as pd

    cfg = out.parent / "loo.toml"
    cfg.write_text(LOO_CONFIG)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONHASHSEED": hashseed}
    r = subprocess.run([sys.executable, "-m", "attnimp_sumo", "counterfactual", str(grid), "--scenes", "4",
                        "--out", str(out), "--config", str(cfg), "--no-progress", *chunking],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    df = pd.read_parquet(out / "counterfactuals.parquet")
    loo = {(s, ids[0]) for s, b, ids in zip(df.scene_id, df.branch, df.removed_ids, strict=True) if b == "loo"}
    agents = {(s, a) for s, ids in zip(df.scene_id, df.agent_ids, strict=True) for a in ids}
    return loo, agents, set(df.scene_id)


def test_loo_sample_chooses_the_same_branches_in_every_chunking_and_process(grid: Path, tmp_path: Path) -> None:
    one, agents, scenes = _loo_branches(grid, tmp_path / "one-task", "1", "--workers", "1", "--chunk-scenes", "0")
    split, agents2, scenes2 = _loo_branches(grid, tmp_path / "one-scene-per-task", "2", "--workers", "2",
                                   "--chunk-scenes", "1")
    assert scenes == scenes2 and len(scenes) == 4 and agents == agents2
    assert one == split
    assert 0 < len(one) < len(agents) and one <= agents  # a sample: some agents, not all


def test_hashed_waves_are_disjoint_cover_the_run_and_keep_time_order() -> None:
    from attnimp_sumo.common.sampling import hashed_wave

    scenes = [f"cross/s1/t{t:07d}/car{t % 7}" for t in range(0, 3000, 50)]  # 60, in time order
    waves = [hashed_wave(scenes, 25, k, str) for k in range(3)]
    assert [len(w) for w in waves] == [25, 25, 10]
    assert sorted(x for w in waves for x in w) == sorted(scenes)
    assert all(w == sorted(w, key=scenes.index) for w in waves)
    assert hashed_wave(scenes, 25, 0, str) != scenes[:25]  # a hash order, not the time order
    assert hashed_wave(scenes, 25, 3, str) == []


def test_counterfactual_wave_runs_disjoint_scenes_of_a_run_folder(tmp_path: Path, capsys) -> None:
    import pandas as pd

    from attnimp_sumo.cli import main

    cross = ROOT / "sumo_scenarios" / "tiny" / "cross"
    cfg = tmp_path / "cf.toml"
    cfg.write_text("[sampling]\nwarmup = 10.0\nspacing = 5.0\negos_per_t0 = 1\n[scene]\nradius = 40.0\nmax_agents = 3\n"
                   "[counterfactual]\nleave_one_out = false\nremove_all = false\ncontrol2 = false\n")
    assert main(["simulate", str(cross), "--seed", "1", "--end", "60", "--out", str(tmp_path / "run"),
                 "--config", str(cfg), "--quiet"]) == 0
    run_scenes = set(pd.read_parquet(tmp_path / "run" / "scenes.parquet")["scene_id"])
    got = []
    for k in (0, 1):
        out = tmp_path / f"w{k}"
        assert main(["counterfactual", str(tmp_path / "run"), "--scenes", "2", "--wave", str(k), "--out", str(out),
                     "--config", str(cfg), "--workers", "1", "--no-progress"]) == 0
        got.append(set(pd.read_parquet(out / "counterfactuals.parquet")["scene_id"]))
    assert len(got[0]) == len(got[1]) == 2 and not got[0] & got[1] and got[0] | got[1] <= run_scenes
    capsys.readouterr()
    assert main(["counterfactual", str(tmp_path / "run"), "--wave", "1", "--out", str(tmp_path / "x"),
                 "--config", str(cfg), "--no-progress"]) == 2
    assert "--wave K needs --scenes N" in capsys.readouterr().err
    assert main(["counterfactual", str(cross), "--scenes", "2", "--wave", "0", "--out", str(tmp_path / "y"),
                 "--config", str(cfg), "--no-progress"]) == 2
    assert "--wave takes the scenes of run folders" in capsys.readouterr().err


def test_the_pruning_validation_sample_is_independent_of_the_waves() -> None:
    from attnimp_sumo.common.sampling import hashed_wave
    from attnimp_sumo.sim.pruning import validated

    runs = [[f"grid-s{r}/s1/t{t:07d}/car{t % 11}" for t in range(600, 6000, 25)] for r in range(100)]
    wave0 = [s for run in runs for s in hashed_wave(run, 20, 0, str)]  # the smallest unsalted hashes per run
    assert len(wave0) == 2000
    share = sum(validated(s, 0.02) for s in wave0) / len(wave0)
    assert share < 0.04, share  # 2 % expected; the unsalted hash gave ~45 % here
