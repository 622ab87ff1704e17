"""Counterfactual branches as scenes (scenes/branches.py, `attnimp dataset branches`) on a tiny real run: the
control's scene is the factual scene, a deletion's is the factual scene minus the agent with the simulated
futures, the dataset reads like any other, and bad input is refused in one line."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from attnimp_sumo.cli import main as cli_main
from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.geometry import wrap_angle
from attnimp_sumo.common.scene import AGENT_FIELDS, NODE_FIELDS, Scene
from attnimp_sumo.scenes import branch_dataset as bd
from attnimp_sumo.scenes import branches as br
from attnimp_sumo.scenes import build as sc
from attnimp_sumo.scenes import dataset as dsmod
from attnimp_sumo.scenes import shards as sh
from attnimp_sumo.scenes.build import SceneError
from attnimp_sumo.scoring.attention import drop_agents
from tests import scene_fixtures as fx
from tests.sim.test_counterfactual import make_grid

# the default horizon (21 + 80 steps, what the shipped checkpoints read); a small radius keeps scenes small
CONFIG_TOML = """
[scene]
radius = 50.0
max_agents = 8
[sampling]
warmup = 30.0
spacing = 20.0
egos_per_t0 = 2
min_ego_separation = 100.0
[counterfactual]
record_agents = true
"""
KINDS = "loo,remove_all,control,control2,placebo"
FUT = ("fut_xy", "fut_yaw", "fut_valid")


@dataclasses.dataclass(frozen=True)
class Study:
    run: Path
    dataset: Path
    cf: Path
    out: Path
    config: Path
    table: pd.DataFrame
    factual: dict[str, Scene]
    branches: dict[str, Scene]
    index: pd.DataFrame


def cli(*argv: str) -> None:
    assert cli_main([*argv]) == 0, argv


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Study:
    """simulate -> dataset build -> counterfactual (record_agents, 3 scenes) -> dataset branches."""
    base = tmp_path_factory.mktemp("branch-scenes")
    grid = make_grid(tmp_path_factory.mktemp("cf-scenarios"))
    cfg = base / "cfg.toml"
    cfg.write_text(CONFIG_TOML)
    run, ds, cf, out = base / "run", base / "ds", base / "cf", base / "br"
    cli("simulate", str(grid), "--seed", "2", "--out", str(run), "--config", str(cfg), "--quiet")
    cli("dataset", "build", str(run), "--out", str(ds), "--config", str(cfg), "--quiet")
    cli("counterfactual", str(run), "--scenes", "3", "--out", str(cf), "--config", str(cfg), "--no-progress",
        "--workers", "1")
    cli("dataset", "branches", str(cf), "--dataset", str(ds), "--out", str(out), "--branches", KINDS, "--quiet")
    table = pd.read_parquet(cf / "counterfactuals.parquet")
    return Study(run, ds, cf, out, cfg, table, {s.scene_id: s for s in sh.load_dataset(ds)},
                 {s.scene_id: s for s in sh.load_dataset(out)}, sh.read_index(out))


def fields_equal(a: Scene, b: Scene, skip: tuple[str, ...] = ()) -> list[str]:
    """The names of the fields (every Scene field, arrays by dtype, shape and value) in which a and b differ."""
    bad = []
    for f in dataclasses.fields(Scene):
        if f.name in skip:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, dict):
            same = sorted(x) == sorted(y) and all(x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]) for k in x)
        elif isinstance(x, np.ndarray):
            same = x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        else:
            same = type(x) is type(y) and x == y
        if not same:
            bad.append(f.name)
    return bad


def rows(study: Study, branch: str) -> pd.DataFrame:
    return study.table[study.table.branch == branch]


def tracks(row: pd.Series) -> br.BranchTracks:
    return br.BranchTracks.from_row(row)


# --------------------------------------------------------------------------------------- the scenes


def test_control_branch_scene_equals_the_factual_scene_array_for_array(study: Study) -> None:
    ctrl = rows(study, "control")
    assert len(ctrl) == 3
    for r in ctrl.itertuples():
        got = study.branches[f"{r.scene_id}#control"]
        fact = study.factual[r.scene_id]
        assert fields_equal(got, fact, skip=("scene_id",)) == [], r.scene_id
        # ... and that is the simulation's control future, to the float32 round-off of the two ego frames
        t = tracks(study.table.loc[r.Index])
        assert np.array_equal(t.agent_valid, fact.fut_valid[1:])
        assert np.abs(t.agent_xy - fact.fut_xy[1:])[fact.fut_valid[1:]].max(initial=0) < 1e-3
        assert np.abs(t.ego_xy - fact.fut_xy[0]).max() < 1e-3
    # control2 (bit-identical to control) and a placebo that changed nothing give the factual scene too
    for r in rows(study, "control2").itertuples():
        assert fields_equal(study.branches[f"{r.scene_id}#control2"], study.factual[r.scene_id], ("scene_id",)) == []


def _moving_loo(study: Study) -> pd.Series:
    loo = rows(study, "loo")
    r = loo.loc[loo.sim_traj_delta.idxmax()]
    assert r.sim_traj_delta > 0.5, "no deletion moved the ego: the test scenario no longer exercises a branch"
    return r


def test_deletion_branch_scene_is_the_factual_scene_minus_that_agent_except_the_futures(study: Study) -> None:
    for _, r in rows(study, "loo").iterrows():
        (gone,) = r.removed_ids
        got = study.branches[f"{r.scene_id}#loo:{gone}"]
        fact = study.factual[r.scene_id]
        keep = [i for i in range(fact.num_agents) if fact.agent_ids[i] != gone]
        assert len(keep) == fact.num_agents - 1 and gone not in set(got.agent_ids)
        assert fields_equal(got, drop_agents(fact, keep), skip=("scene_id", *FUT)) == []
    r = _moving_loo(study)
    got = study.branches[f"{r.scene_id}#loo:{r.removed_ids[0]}"]
    fact = study.factual[r.scene_id]
    assert not np.array_equal(got.fut_xy[0], fact.fut_xy[0])  # the ego's future is the branch's, not the factual
    for _, r in rows(study, "remove_all").iterrows():
        got = study.branches[f"{r.scene_id}#remove_all"]
        assert list(got.agent_ids) == [r.ego_id]
        assert fields_equal(got, drop_agents(study.factual[r.scene_id], [0]), skip=("scene_id", *FUT)) == []


def test_branch_futures_are_the_recorded_branch_tracks(study: Study) -> None:
    checked_diverged = 0
    for _, r in study.table[study.table.branch.isin(["loo", "remove_all", "placebo"])].iterrows():
        sid = br.branch_scene_id(r.scene_id, r.branch, list(r.removed_ids))
        got, fact = study.branches[sid], study.factual[r.scene_id]
        t = tracks(r)
        c = tracks(study.table[(study.table.scene_id == r.scene_id) & (study.table.branch == "control")].iloc[0])
        for j, a in enumerate(got.agent_ids):
            if j == 0:
                rec_xy, rec_valid, ctl_xy = t.ego_xy, np.ones(80, bool), c.ego_xy
                ctl_valid = np.ones(80, bool)
            else:
                k = t.agent_ids.index(a)
                rec_xy, rec_valid, ctl_xy, ctl_valid = t.agent_xy[k], t.agent_valid[k], c.agent_xy[k], c.agent_valid[k]
            assert np.array_equal(got.fut_valid[j], rec_valid), (sid, a)  # left the simulation -> invalid
            assert not got.fut_xy[j][~rec_valid].any() and not got.fut_yaw[j][~rec_valid].any()
            same = (rec_valid == ctl_valid) & (~rec_valid | (rec_xy == ctl_xy).all(-1))
            d = int(np.argmin(same)) if not same.all() else 80  # the first step that differs from the control
            # after the divergence: exactly the recording; before: the factual scene, = the recording to 1e-3 m
            assert np.array_equal(got.fut_xy[j, d:][rec_valid[d:]], rec_xy[d:][rec_valid[d:]]), (sid, a)
            assert np.array_equal(got.fut_xy[j, :d], fact.fut_xy[list(fact.agent_ids).index(a), :d]), (sid, a)
            assert np.abs(got.fut_xy[j] - rec_xy)[rec_valid].max(initial=0) < 1e-3, (sid, a)
            if j == 0 and d < 80:
                want = wrap_angle(t.ego_yaw[d:].astype(np.float64)).astype(np.float32)
                assert np.array_equal(got.fut_yaw[0, d:], want)
                checked_diverged += 1
    assert checked_diverged >= 1  # some deletion moved the ego, so the branch part was exercised


def test_index_config_and_split_of_the_branch_dataset(study: Study) -> None:
    idx = study.index
    assert tuple(idx.columns) == (*schemas.INDEX_COLUMNS, *br.BRANCH_INDEX_COLUMNS)
    assert idx.scene_id.is_unique and len(idx) == len(study.table)  # every branch of every kind became a scene
    fidx = sh.read_index(study.dataset).set_index("scene_id")
    assert (idx.split.to_numpy() == fidx.loc[idx.factual_scene_id, "split"].to_numpy()).all()
    for r in idx.itertuples():
        assert r.scene_id == br.branch_scene_id(r.factual_scene_id, r.branch, list(r.removed_ids))
        s = study.branches[r.scene_id]
        assert (s.scenario, s.seed, s.t0, s.ego_id) == (r.scenario, r.seed, r.t0, r.ego_id)
    assert sh.dataset_features(study.out) == sh.dataset_features(study.dataset) != ()
    assert bd.is_branch_dataset(study.out) and not bd.is_branch_dataset(study.dataset)
    # the bootstrap block of a branch scene is its factual scene's
    from analysis.stats import block_key

    assert all(block_key(r.scene_id, 30.0) == block_key(r.factual_scene_id, 30.0) != f"scene:{r.scene_id}"
               for r in idx.itertuples())
    # its config.toml records the sources and is a valid --config of `dataset build`
    from attnimp_sumo.common.config import read_toml

    cfg = read_toml(study.out / "config.toml")["dataset"]
    assert cfg["kind"] == "branches" and cfg["factual_dataset"] == str(study.dataset.resolve())
    assert cfg["counterfactuals"] == [str(study.cf.resolve())] and cfg["branches"] == KINDS.split(",")


def test_dataset_consumers_read_the_branch_dataset(study: Study, tmp_path: Path) -> None:
    split = str(study.index.split.iloc[0])
    assert cli_main(["dataset", "info", str(study.out)]) == 0
    ck = Path(__file__).resolve().parents[2] / "attnimp_sumo" / "checkpoints" / "transformer.pt"
    assert cli_main(["evaluate", "--checkpoint", str(ck), "--dataset", str(study.out), "--split", split,
                     "--out", str(tmp_path / "eval"), "--quiet", "--threads", "1"]) == 0
    import json

    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert m["scenes"] == int((study.index.split == split).sum()) > 0 and m["dataset"] == str(study.out.resolve())


def test_motion_yaw_is_the_tangent_and_is_held_at_rest() -> None:
    k = np.arange(1, 41)
    ang = 0.02 * k  # a circle of radius 50 m, 1 m per step, counter-clockwise from (50, 0)
    xy = np.stack([50 * np.cos(ang), 50 * np.sin(ang)], -1)[None].astype(np.float32)
    xy[0, 20:] = xy[0, 19]  # stops after 20 steps
    valid = np.ones((1, 40), bool)
    y = br.motion_yaw(np.array([[50.0, 0.0]]), np.ones(1, bool), xy, valid)
    assert np.allclose(y[0, :19], ang[:19] + math.pi / 2, atol=1e-3)
    assert np.isnan(y[0, 21:]).all()  # at rest: undefined (branch_scene holds the last yaw)


# ------------------------------------------------------------------------------------ synthetic rule


def _synthetic() -> tuple[Scene, dict]:
    lanes = fx.straight_two_lane_road_with_junction()
    fact = sc.build_scene(fx.leader_ahead_of_ego(), lanes, "ego", fx.T0, scenario="synthetic", seed=1,
                          horizon=HorizonConfig(), scene_cfg=SceneConfig(lane_segment_length=10.0), step_length=fx.DT)
    ids = list(fact.agent_ids[1:])
    ctrl = {"scene_id": fact.scene_id, "branch": "control", "removed_ids": [], "ego_x": fact.fut_xy[0, :, 0],
            "ego_y": fact.fut_xy[0, :, 1], "ego_yaw": fact.fut_yaw[0], "agent_ids": ids,
            "agent_x": list(fact.fut_xy[1:, :, 0]), "agent_y": list(fact.fut_xy[1:, :, 1]),
            "agent_valid": list(fact.fut_valid[1:])}
    return fact, ctrl


def test_agent_that_leaves_in_the_branch_is_invalid_from_then_on_and_the_deleted_one_is_gone() -> None:
    fact, ctrl = _synthetic()
    ids = list(fact.agent_ids[1:])
    assert ids == ["leader", "oncoming"]
    b = {**ctrl, "branch": "loo", "removed_ids": ["leader"]}
    ax, ay, av = [np.array(v) for v in ctrl["agent_x"]], [np.array(v) for v in ctrl["agent_y"]], \
        [np.array(v) for v in ctrl["agent_valid"]]
    av[0][:] = False  # the leader is deleted
    ax[0][:] = ay[0][:] = 0.0
    av[1][30:] = False  # the oncoming car leaves the simulation after 30 steps ...
    ax[1][30:] = ay[1][30:] = 0.0
    ax[1][10:30] += 1.0  # ... having driven 1 m further from step 10 on
    # the harness's frame differs from the dataset's by float32 round-off: here 1e-5 m in x, control and branch
    ctrl = {**ctrl, "ego_x": np.array(ctrl["ego_x"]) + np.float32(1e-5)}
    # the ego is moved 0.5 m from step 5 to 19, then drives exactly as in the control again
    ego_x = ctrl["ego_x"] + np.where((np.arange(80) >= 5) & (np.arange(80) < 20), 0.5, 0.0).astype(np.float32)
    b.update(agent_x=ax, agent_y=ay, agent_valid=av, ego_x=ego_x)
    assert fields_equal(br.branch_scene(fact, ctrl), fact, ("scene_id",)) == []
    got = br.branch_scene(fact, b, ctrl)
    assert got.scene_id == f"{fact.scene_id}#loo:leader" and list(got.agent_ids) == ["ego", "oncoming"]
    assert got.fut_valid[1, :30].all() and not got.fut_valid[1, 30:].any()
    assert not got.fut_xy[1, 30:].any() and not got.fut_yaw[1, 30:].any()
    assert np.array_equal(got.fut_xy[1, :10], fact.fut_xy[2, :10])  # before its divergence: the factual
    assert np.array_equal(got.fut_xy[1, 10:30, 0], ax[1][10:30])
    assert np.array_equal(got.fut_xy[0, :5], fact.fut_xy[0, :5])
    assert np.array_equal(got.fut_xy[0, 5:, 0], ego_x[5:])  # from its first divergence on: the branch, also
    assert not np.array_equal(got.fut_xy[0, 20:], fact.fut_xy[0, 20:])  # where it is the control's again
    assert np.allclose(got.fut_yaw[1, 11:29], fact.fut_yaw[2, 11:29], atol=1e-3)  # it still drives along the road
    # the ego leaving before 8 s is no scene: a SceneError with its reason (counted by the dataset builder)
    short = {**b, "ego_x": ego_x[:50], "ego_y": np.array(ctrl["ego_y"])[:50], "ego_yaw": np.array(ctrl["ego_yaw"])[:50],
             "agent_x": [v[:50] for v in ax], "agent_y": [v[:50] for v in ay], "agent_valid": [v[:50] for v in av]}
    with pytest.raises(SceneError, match="the ego left the simulation after 50 of 80 steps") as e:
        br.branch_scene(fact, short, ctrl)
    assert e.value.reason == "ego_left_in_branch"
    with pytest.raises(SceneError) as e:
        br.branch_scene(fact, {**b, "agent_ids": ["oncoming", "leader"]}, ctrl)
    assert e.value.reason == "agents_differ"
    # a control that does not replay the factual future (another run): its branches are not this scene's
    drift = {**ctrl, "agent_x": [ctrl["agent_x"][0], np.array(ctrl["agent_x"][1]) + np.float32(0.01)]}
    with pytest.raises(SceneError, match=r"oncoming off by 0.01 m at future step 1") as e:
        br.branch_scene(fact, b, drift)
    assert e.value.reason == "control_not_factual"


# -------------------------------------------------------------------------------------- bad input


def one_line_error(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    rc = cli_main([*argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    return err


def test_counterfactuals_without_the_agents_tracks_are_refused_saying_how_to_rerun(
        study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plain = tmp_path / "cf-plain"  # what `attnimp counterfactual` writes without record_agents
    plain.mkdir()
    t = pq.read_table(study.cf / "counterfactuals.parquet").select(list(schemas.COUNTERFACTUAL_COLUMNS))
    pq.write_table(t, plain / "counterfactuals.parquet")
    shutil.copy(study.cf / "config.toml", plain / "config.toml")
    err = one_line_error(capsys, "dataset", "branches", str(plain), "--dataset", str(study.dataset), "--out",
                         str(tmp_path / "o"))
    assert "made without the agents' tracks" in err and "[counterfactual] record_agents = true" in err
    assert not (tmp_path / "o").exists()


def _dataset_without(study: Study, tmp_path: Path, drop: set[str], name: str, radius: float = 50.0) -> Path:
    """A dataset built from the study's run with the scenes ``drop`` not recorded."""
    run = tmp_path / f"run-{name}"
    run.mkdir()
    for f in schemas.RUN_FILES:
        (run / f).symlink_to(study.run / f)
    (run / "scenes.parquet").unlink()
    scenes = pd.read_parquet(study.run / "scenes.parquet")
    scenes[~scenes.scene_id.isin(drop)].to_parquet(run / "scenes.parquet", index=False)
    out = tmp_path / f"ds-{name}"
    dsmod.build_dataset([run], out, horizon=HorizonConfig(), scene_cfg=SceneConfig(radius=radius, max_agents=8),
                        progress=False)
    return out


def test_branches_whose_factual_scene_is_missing_are_listed_by_id_not_dropped_silently(
        study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sids = sorted(study.table.scene_id.unique())
    ds = _dataset_without(study, tmp_path, {sids[1]}, "one")
    out = tmp_path / "o"
    assert cli_main(["dataset", "branches", str(study.cf), "--dataset", str(ds), "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr().err
    n = int(((study.table.scene_id == sids[1]) & study.table.branch.isin(["loo", "remove_all", "control"])).sum())
    assert f"skipped {n} branches of 1 scene(s) whose factual scene is not in" in err and sids[1] in err
    listed = [ln.split("\t")[0] for ln in (out / bd.MISSING_FILE).read_text().splitlines() if not ln.startswith("#")]
    assert listed == [sids[1]]
    idx = sh.read_index(out)
    assert sids[1] not in set(idx.factual_scene_id) and set(idx.factual_scene_id) == {sids[0], sids[2]}
    import json

    rep = json.loads((out / "build_report.json").read_text())["missing_factual"]
    assert rep["scenes"] == 1 and rep["branches"] == n and rep["first"] == [sids[1]]
    # a dataset holding none of the scenes is the wrong dataset: refused in one line
    none = _dataset_without(study, tmp_path, set(sids), "none")
    err = one_line_error(capsys, "dataset", "branches", str(study.cf), "--dataset", str(none), "--out",
                         str(tmp_path / "o2"))
    assert "holds none of the 3 scenes of the counterfactuals" in err and sids[0] in err


def test_counterfactuals_of_another_scene_config_and_unknown_kinds_are_refused_in_one_line(
        study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    other = _dataset_without(study, tmp_path, set(), "r40", radius=40.0)
    err = one_line_error(capsys, "dataset", "branches", str(study.cf), "--dataset", str(other), "--out",
                         str(tmp_path / "o"))
    assert "made with [scene] radius = 50.0" in err and "40.0" in err
    err = one_line_error(capsys, "dataset", "branches", str(study.cf), "--dataset", str(study.dataset), "--out",
                         str(tmp_path / "o"), "--branches", "loo,lol")
    assert "unknown branch kind(s) ['lol']" in err
    err = one_line_error(capsys, "dataset", "branches", str(study.cf), "--dataset", str(study.out), "--out",
                         str(tmp_path / "o"))
    assert "a branch dataset; --dataset takes the factual dataset" in err
    err = one_line_error(capsys, "dataset", "branches", str(tmp_path), "--dataset", str(study.dataset), "--out",
                         str(tmp_path / "o"))
    assert "no counterfactuals.parquet" in err


def test_the_branch_datasets_config_is_a_valid_config_of_dataset_build(study: Study, tmp_path: Path) -> None:
    assert cli_main(["dataset", "build", str(study.run), "--out", str(tmp_path / "d"), "--config",
                     str(study.out / "config.toml"), "--quiet"]) == 0
    assert len(sh.read_index(tmp_path / "d")) == len(sh.read_index(study.dataset))


def test_agent_fields_are_what_drop_agents_slices() -> None:
    # branch_scene drops agents through scoring.attention.drop_agents: every per-agent field goes with them
    fact, _ = _synthetic()
    assert {f.name for f in dataclasses.fields(Scene) if isinstance(getattr(fact, f.name), np.ndarray)
            and getattr(fact, f.name).shape[:1] == (fact.num_agents,) and f.name not in ("origin", *NODE_FIELDS)} \
        <= set(AGENT_FIELDS)
