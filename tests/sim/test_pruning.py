"""Pruned branches (``counterfactual.prune``): checked per scene against the full control, recorded,
validated against full branches, resumable; on the tiny cross with deterministic and noisy drivers."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.sim import runner
from attnimp_sumo.sim.pruning import validated

CROSS = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny" / "cross"
DET = SimConfig(deterministic_drivers=True)


def settings(sim: SimConfig = DET, **cf) -> runner.Settings:
    return runner.Settings(sim, HorizonConfig(), SceneConfig(), SamplingConfig(),
                           CounterfactualConfig(**cf), RunnerConfig(workers=1))


def run(tmp: Path, name: str, st: runner.Settings, scenes: int = 3) -> dict:
    return runner.run_batch([CROSS], tmp / name, st, scenes_n=scenes, end=95.0, progress=False)


def table(tmp: Path, name: str):
    return pq.read_table(tmp / name / "counterfactuals.parquet").to_pandas()


def test_pruned_branches_equal_full_ones_with_deterministic_drivers(tmp_path) -> None:
    full = run(tmp_path, "full", settings())
    pruned = run(tmp_path, "pruned", settings(prune=True, prune_validate=1.0))
    assert full["scenes_done"] == pruned["scenes_done"] == 3
    p = pruned["pruning"]
    assert p["scenes_pruned"] + p["scenes_widened"] + p["scenes_full"] == 3
    assert p["scenes_pruned"] >= 1 and p["vehicles_pruned_mean"] > 0
    v = pruned["pruning_validation"]
    assert v["scenes"] == 3 and v["deltas"] > 30 and v["agree_within_1mm"] == 1.0 and v["disagreements"] == []
    a, b = table(tmp_path, "full"), table(tmp_path, "pruned")
    assert list(a.scene_id) == list(b.scene_id) and list(a.branch) == list(b.branch)
    ctrl = a.branch == "control"  # the table's control is the full branch itself
    assert all((x == y).all() for x, y in zip(a.ego_x[ctrl], b.ego_x[ctrl], strict=True))
    assert (abs(a.sim_traj_delta - b.sim_traj_delta) <= 1e-3).all()
    assert "pruning" not in full  # off by default


def test_a_scene_whose_pruned_control_differs_is_widened_or_run_full_and_recorded(tmp_path) -> None:
    # a bound of (almost) the scene radius removes vehicles about to reach the ego: the check must catch it
    st = settings(SimConfig(), prune=True, prune_reach=1e-3, prune_widen=1)
    s = run(tmp_path, "tight", st)
    p = s["pruning"]
    assert p["scenes_pruned"] + p["scenes_widened"] + p["scenes_full"] == s["scenes_done"] == 3
    assert p["scenes_widened"] + p["scenes_full"] >= 1
    parts = [pq.read_schema(f).metadata for f in (tmp_path / "tight" / "parts").glob("*.parquet")]
    import json

    infos = [json.loads(m[b"attnimp"])["prune"] for m in parts]
    base = SceneConfig().radius + 1e-3 * 8.0 * 13.89
    for i in infos:
        if i["mode"] == "widened":
            assert i["reach_m"] > base and i["tries"] == 2
        if i["mode"] == "full":
            assert i["reach_m"] is None and i["pruned"] == 0
    # whatever the mode, every control pair is exact and the control is the full branch
    assert s["control_pairs_bit_identical"] == 1.0


def test_a_resumed_pruned_run_gives_the_uninterrupted_table(tmp_path) -> None:
    st = settings(prune=True)
    run(tmp_path, "once", st)
    run(tmp_path, "twice", st)
    parts = sorted((tmp_path / "twice" / "parts").glob("*.parquet"))
    parts[0].unlink()  # as if the run had died before this scene was written
    parts[-1].unlink()
    s = run(tmp_path, "twice", st)
    assert s["scenes_done"] == 3
    assert pq.read_table(tmp_path / "once" / "counterfactuals.parquet").equals(
        pq.read_table(tmp_path / "twice" / "counterfactuals.parquet"))


def test_the_validation_sample_is_a_fixed_share_of_scene_ids() -> None:
    ids = [f"grid-s1/s1/t{t:07d}/car{i}" for t in range(600, 1600, 10) for i in range(10)]
    assert not any(validated(i, 0.0) for i in ids) and all(validated(i, 1.0) for i in ids)
    share = sum(validated(i, 0.2) for i in ids) / len(ids)
    assert 0.15 < share < 0.25
    assert [validated(i, 0.2) for i in ids] == [validated(i, 0.2) for i in ids]


def test_pruning_needs_fork_and_a_positive_reach() -> None:
    with pytest.raises(ValueError, match="prune"):
        CounterfactualConfig(prune=True, branching="load")
    with pytest.raises(ValueError, match="prune_reach"):
        CounterfactualConfig(prune_reach=0.0)
    with pytest.raises(ValueError, match="prune_validate"):
        CounterfactualConfig(prune_validate=1.5)
    assert dataclasses.asdict(CounterfactualConfig())["prune"] is False


def test_a_branch_that_fails_in_the_pruned_holder_is_the_same_failure_record(tmp_path) -> None:
    st = settings(prune=True, branch_retries=0)
    victim = runner.resolve_source(CROSS).scenario
    s = runner.run_batch([CROSS], tmp_path / "f", st, scenes_n=1, end=95.0, progress=False,
                         fault={"branch": "loo", "mode": "exit"})
    assert victim and s["scenes_failed"] == 1 and s["scenes_done"] == 0
    err = s["failed"][0]["error"]
    assert err.startswith("branch loo") and "exited with code 3" in err and "(after 1 attempt(s))" in err
