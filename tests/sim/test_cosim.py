"""Co-simulation: live scenes == recorded scenes, deletions == the scores' top-k, cosim == offline pipeline,
a dying scorer is one line and the run resumes. One small run of tiny-cross shared by the tests."""

from __future__ import annotations

import dataclasses
import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from attnimp_sumo.common.config import (
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    ImportanceConfig,
    RecordConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.sim.cosim.run import CosimSettings, deletions, run_cosim

CROSS = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny" / "cross"
END = 95.0
SAMPLING = SamplingConfig(warmup=60.0, spacing=10.0, egos_per_t0=2)
PATHS = ("in-process", "executor")
METRICS = ["sim_traj_delta", "sim_final_disp", "sim_max_disp", "sim_angular_delta", "sim_speed_mad",
           "lane_seq_changed", "common_steps", "ego_arrived", "identical_to_control"]


def _settings(**cosim) -> CosimSettings:
    return CosimSettings(SimConfig(), HorizonConfig(), SceneConfig(), SAMPLING, CounterfactualConfig(),
                         RecordConfig(), CosimConfig(save_scenes=True, **cosim),
                         ImportanceConfig(saliency_probes=2),
                         RunnerConfig(workers=1))


def _checkpoint(path: Path) -> Path:
    """A small randomly initialised predictor, written by train's checkpoint writer in a subprocess
    (torch stays out of this process, which forks SUMO)."""
    code = ("from attnimp_sumo.common.config import ModelConfig; from attnimp_sumo.model.network import build_model; from attnimp_sumo.model.checkpoints import save_checkpoint; "
            f"save_checkpoint({str(path)!r}, build_model(ModelConfig(hidden=16, actor_channels=(8, 16), num_modes=2), seed=0))")
    subprocess.run([sys.executable, "-c", code], check=True)
    return path


# `run_cosim` drives one local input in its own process only while torch is not loaded there (it forks
# SUMO), else on the runner's executor: which path a call in this process takes depends on whether some
# other test imported torch first. So each run goes to a fresh interpreter that sets the condition itself
# (torch imported or not) and reports the path taken: `_run_on_executor` called, or `run_source` called
# in the driver's own process.
DRIVER = r"""
import json, os, pickle, sys
with open(sys.argv[1], "rb") as fh:
    args = pickle.load(fh)
path = args.pop("path")
if path == "executor":
    import torch  # noqa: F401 - torch loaded: run_cosim must hand the run to the executor
from attnimp_sumo.sim.cosim import run as R
assert ("torch" in sys.modules) == (path == "executor")
taken, pid = [], os.getpid()
real_executor, real_source = R._run_on_executor, R.run_source
def on_executor(*a, **k):
    taken.append("executor")
    return real_executor(*a, **k)
def run_source(*a, **k):
    if os.getpid() == pid:
        taken.append("in-process")
    return real_source(*a, **k)
R._run_on_executor, R.run_source = on_executor, run_source
try:
    res = {"summary": R.run_cosim(**args)}
except R.ScorerDied as e:
    res = {"scorer_died": str(e)}
except ValueError as e:
    res = {"value_error": str(e)}
res["taken"] = taken
with open(sys.argv[2], "w") as fh:
    json.dump(res, fh)
"""


def cosim_on(path: str, out: Path, st: CosimSettings, ckpt: Path, *, end: float,
             fault: dict | None = None) -> dict:
    """`run_cosim([CROSS], out, ...)` on ``path`` ("in-process" or "executor") in a fresh interpreter:
    {"summary": ...} or {"scorer_died": message} or {"value_error": message}; fails if another path ran."""
    assert path in PATHS
    args, result = out.with_name(out.name + ".args.pkl"), out.with_name(out.name + ".result.json")
    with args.open("wb") as fh:
        pickle.dump({"path": path, "inputs": [CROSS], "out": out, "st": st, "checkpoint": ckpt, "end": end,
                     "progress": False, "fault": fault}, fh)
    subprocess.run([sys.executable, "-c", DRIVER, str(args), str(result)], check=True)
    res = json.loads(result.read_text())
    result.unlink()
    assert res.pop("taken") == [path], f"run_cosim did not take the {path} path"
    return res


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A cosim run and the offline pipeline (simulate -> dataset -> score -> counterfactual with the
    cosim's top-k as --removal-sets) on the same scenario and seed."""
    tmp = tmp_path_factory.mktemp("cosim")
    ckpt = _checkpoint(tmp / "tiny.pt")
    st = _settings()
    summary = cosim_on("in-process", tmp / "cosim", st, ckpt, end=END)["summary"]
    executor = cosim_on("executor", tmp / "cosim-executor", st, ckpt, end=END)["summary"]

    from attnimp_sumo.scenes.dataset import build_dataset
    from attnimp_sumo.sim import recorder as record
    from attnimp_sumo.sim.runner import Settings, run_batch, topk_removal_sets

    record.simulate(CROSS, 0, tmp / "run", end=END, sim=st.sim, horizon=st.horizon, sampling=SAMPLING,
                    rec=st.record, progress=False)
    build_dataset([tmp / "run"], tmp / "data", horizon=st.horizon, scene_cfg=st.scene, progress=False)
    # `attnimp score` in its own process (torch); then its top-3 as the offline removal sets
    cfg = tmp / "imp.toml"
    cfg.write_text("[importance]\nsaliency_probes = 2\n")
    subprocess.run([sys.executable, "-m", "attnimp_sumo", "score", "--checkpoint", str(ckpt), "--dataset",
                    str(tmp / "data"), "--out", str(tmp / "scores.parquet"), "--config", str(cfg), "--quiet", "--threads", "1"],
                   check=True)
    offline_scores = pd.read_parquet(tmp / "scores.parquet")
    # the same deletions offline: the top-3 together, and each of them alone as a set of one
    sets = topk_removal_sets(offline_scores, ["attention_last"], [3])
    singles = [{"scene_id": sid, "name": f"one{r}_attention_last", "removed_ids": [a]}
               for sid, grp in offline_scores[offline_scores.row_kind == "agent"].groupby("scene_id")
               for r, a in enumerate(grp.sort_values(["rank_attention_last", "agent_id"]).agent_id[:3], 1)]
    pd.concat([sets, pd.DataFrame(singles)]).to_parquet(tmp / "sets.parquet")
    offline_cfg = dataclasses.replace(st.counterfactual, leave_one_out=False)
    run_batch([tmp / "run"], tmp / "cf", Settings(st.sim, st.horizon, st.scene, SAMPLING, offline_cfg,
                                                  RunnerConfig(workers=1)),
              removal_sets_file=tmp / "sets.parquet", progress=False)
    return {"tmp": tmp, "ckpt": ckpt, "summary": summary, "cosim": tmp / "cosim", "st": st,
            "executor_summary": executor, "cosim_executor": tmp / "cosim-executor",
            "offline_scores": offline_scores, "offline_cf": pd.read_parquet(tmp / "cf" / "counterfactuals.parquet")}


def test_live_scenes_equal_the_recorded_dataset_scenes_array_for_array(runs):
    from attnimp_sumo.scenes.shards import load_dataset, load_shard

    live = {s.scene_id: s for f in sorted((runs["cosim"] / "scene_shards").glob("*.npz")) for s in load_shard(f)}
    recorded = {s.scene_id: s for s in load_dataset(runs["tmp"] / "data")}
    assert len(live) >= 4 and sorted(live) == sorted(recorded)
    for sid, a in live.items():
        b = recorded[sid]
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, dict):
                assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x), (sid, f.name)
            elif isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y), (sid, f.name)
            else:
                assert x == y, (sid, f.name)


def test_cosim_scores_have_the_columns_and_values_of_attnimp_score(runs):
    ours = pd.read_parquet(runs["cosim"] / "scores.parquet")
    theirs = runs["offline_scores"]
    assert list(ours.columns) == list(theirs.columns)
    key = ["scene_id", "row_kind", "agent_id"]
    a = ours.sort_values(key).reset_index(drop=True)
    b = theirs.sort_values(key).reset_index(drop=True)
    assert (a[key] == b[key]).all().all()
    # bit-identical, the saliency included: its probes are drawn per scene (seeded by the scene id), not
    # per batch, so the cosim's batches (one per branch point) give what `attnimp score` gives
    assert {"score_saliency", "rank_saliency"} <= set(a.columns) and a["score_saliency"].notna().any()
    pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_the_vehicles_deleted_are_the_top_k_of_the_scores_written_for_the_scene(runs):
    scores = pd.read_parquet(runs["cosim"] / "scores.parquet")
    cf = pd.read_parquet(runs["cosim"] / "counterfactuals.parquet")
    assert set(cf.scene_id) == set(scores.scene_id)
    for sid, grp in scores[scores.row_kind == "agent"].groupby("scene_id"):
        top = grp.sort_values(["rank_attention_last", "agent_id"]).agent_id.tolist()[:3]
        rows = cf[cf.scene_id == sid]
        assert sorted(r[0] for r in rows[rows.branch == "loo"].removed_ids) == sorted(top)
        if len(grp) >= 3:
            assert list(rows[rows.branch == "set:top3_attention_last"].removed_ids.iloc[0]) == top
            bottom = grp.sort_values(["rank_attention_last", "agent_id"]).agent_id.tolist()[-3:]
            assert list(rows[rows.branch == "set:bottom3_attention_last"].removed_ids.iloc[0]) == bottom
        assert deletions(grp.assign(row_kind="agent"), "attention_last", 3, False)[0] == tuple(top)


def test_cosim_and_the_offline_pipeline_give_identical_deltas_for_the_same_deletions(runs):
    ours = pd.read_parquet(runs["cosim"] / "counterfactuals.parquet")
    theirs = runs["offline_cf"]
    assert list(ours.columns) == list(theirs.columns)
    # a cosim "loo" branch is the offline set of one "set:one<r>_attention_last"
    ours = ours.assign(removed=ours.removed_ids.map(tuple), kind=ours.branch.replace({"loo": "one"}))
    theirs = theirs.assign(removed=theirs.removed_ids.map(tuple),
                           kind=theirs.branch.where(~theirs.branch.str.startswith("set:one"), "one"))
    m = ours.merge(theirs, on=["scene_id", "kind", "removed"], suffixes=("", "_off"))
    wanted = ours[ours.branch != "set:bottom3_attention_last"]
    assert len(m) == len(wanted) and {"loo", "set:top3_attention_last", "remove_all"} <= set(m.branch)
    for c in METRICS:
        assert (m[c].fillna(-1) == m[f"{c}_off"].fillna(-1)).all(), c
    for c in ("ego_x", "ego_y", "ego_yaw", "ego_speed", "ego_lanes"):
        assert all(np.array_equal(a, b) for a, b in zip(m[c], m[f"{c}_off"], strict=True)), c
    assert (ours[ours.branch == "control2"].identical_to_control).all()
    assert (m.sim_traj_delta > 0).any()  # some deletion moved an ego: the comparison is not all zeros


def test_the_executor_path_gives_the_in_process_tables_bit_for_bit(runs):
    a, b = runs["summary"], runs["executor_summary"]
    assert a["scenes"] == b["scenes"] == a["scenes_done"] == b["scenes_done"] >= 4
    assert a["scenes_failed"] == b["scenes_failed"] == 0
    assert a["counterfactual_summary"] == b["counterfactual_summary"]
    for f in ("counterfactuals.parquet", "scores.parquet", "scenes.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(runs["cosim_executor"] / f), pd.read_parquet(runs["cosim"] / f),
                                      check_exact=True)


@pytest.mark.parametrize("path", PATHS)
def test_a_dying_scorer_is_one_line_and_the_rerun_resumes_to_the_same_tables(runs, tmp_path, path):
    out = tmp_path / "cosim"
    end = 85.0  # two branch points (t0 = 60, 70 s): the scorer dies on the second batch
    died = cosim_on(path, out, runs["st"], runs["ckpt"], end=end, fault={"scorer_die_after": 1})
    assert "scorer_died" in died, died
    msg = died["scorer_died"]
    assert "\n" not in msg and "scorer process died" in msg and "resume" in msg
    done_before = len(list((out / "parts").glob("*.parquet")))
    assert done_before == 2  # the first branch point's two scenes (its holder finished after the death)
    s = cosim_on(path, out, runs["st"], runs["ckpt"], end=end)["summary"]
    assert s["scenes_done"] == s["scenes"] == 4 and s["stats"]["scenes_reused"] == 2 and s["stats"]["holders"] == 1
    for f in ("counterfactuals.parquet", "scores.parquet", "scenes.parquet"):
        a = pd.read_parquet(out / f)
        b = pd.read_parquet(runs["cosim"] / f)  # the same scenes of the longer clean run
        b = b[b.scene_id.isin(a.scene_id)].reset_index(drop=True)
        # every column, the ego's id and tracks (ego_x, ego_y, ego_yaw, ego_speed, ego_lanes) included
        pd.testing.assert_frame_equal(a, b, check_exact=True)


def test_an_out_folder_of_another_config_is_refused(runs):
    with pytest.raises(ValueError, match="another config"):
        run_cosim([CROSS], runs["cosim"], _settings(top_k=2), runs["ckpt"], end=END, progress=False)


@pytest.mark.parametrize("path", PATHS)
def test_a_checkpoint_that_is_not_one_is_refused_in_one_line_naming_it(tmp_path, path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = cosim_on(path, tmp_path / "out", _settings(), bad, end=75.0)
    assert "value_error" in res, res
    assert "bad.pt: not a readable torch checkpoint" in res["value_error"] and "\n" not in res["value_error"]
