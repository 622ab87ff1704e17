"""Argoverse 2 export (attnimp export-av2), external results (report --external) and the robustness table on a
tiny real study: av2's own loaders read every scenario and map, the perturbation sets are what the simulator
re-simulated, the example predictor / scorer round trip lands in the report, and bad external input is one
line naming the file and the row."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from attnimp_sumo.cli import main
from attnimp_sumo.scenes.shards import load_dataset

pytestmark = pytest.mark.timeout(900)

ROOT = Path(__file__).resolve().parents[2]
CROSS = ROOT / "sumo_scenarios" / "tiny" / "cross"
EXAMPLE = ROOT / "examples" / "constant_velocity.py"

# one run, two scenes, at most 6 agents within 50 m: a handful of branches
STUDY = """
[study]
suite_preset = ""
pasubio = false
scenes_per_run = 2
checkpoints = ["lanegcn"]
bootstrap = 10
workers = 2
external = ["examples/constant_velocity.py:ConstantVelocity", "examples/constant_velocity.py:Distance"]

[[study.scenario]]
name = "cross"
path = "scenario-folder"
end = 60.0
seed = 2
split = "test"

[sampling]
warmup = 20.0
spacing = 20.0
egos_per_t0 = 1
min_ego_separation = 120.0

[scene]
radius = 50.0
max_agents = 6

[counterfactual]
record_agents = true
"""


def cli(*argv: str) -> None:
    assert main([*map(str, argv)]) == 0, argv


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(study folder, export folder) after `attnimp experiment` of a study TOML naming the example's predictor and
    scorer: its chain ran export-av2, predict-av2 (the shipped checkpoint), run-external (the example) and the
    report with --external."""
    tmp = tmp_path_factory.mktemp("av2")
    shutil.copytree(CROSS, tmp / "scenario-folder")
    (tmp / "examples").mkdir()
    shutil.copy(EXAMPLE, tmp / "examples")  # the TOML names it relative to its own folder
    (tmp / "study.toml").write_text(STUDY)
    cli("experiment", tmp / "study.toml", "--out", tmp / "study")
    return tmp / "study", tmp / "study" / "export"


def test_av2_loaders_read_every_exported_scenario_and_map(exported: tuple[Path, Path]) -> None:
    from av2.datasets.motion_forecasting.data_schema import TrackCategory
    from av2.datasets.motion_forecasting.scenario_serialization import load_argoverse_scenario_parquet
    from av2.map.map_api import ArgoverseStaticMap

    _, ex = exported
    index = pd.read_parquet(ex / "index.parquet")
    assert set(index["kind"]) == {"factual", "remove_noncausal", "remove_causal", "loo"}
    folders = sorted((ex / "scenarios").iterdir())
    assert [d.name for d in folders] == sorted(index["scenario_id"])
    for d in folders:
        sc = load_argoverse_scenario_parquet(d / f"scenario_{d.name}.parquet")
        m = ArgoverseStaticMap.from_map_dir(d, build_raster=False)
        assert sc.scenario_id == d.name and len(sc.timestamps_ns) == 101
        focal = [t for t in sc.tracks if t.track_id == sc.focal_track_id]
        assert len(focal) == 1 and focal[0].category == TrackCategory.FOCAL_TRACK
        assert len(focal[0].object_states) == 101  # the ego is valid over the whole window
        assert m.get_scenario_lane_segment_ids()
        p = np.array(focal[0].object_states[20].position)
        assert m.get_nearby_lane_segments(p, 5.0), f"{d.name}: no lane segment under the ego at t0"
        for ls in m.vector_lane_segments.values():
            assert all(s in m.vector_lane_segments for s in ls.successors)


def test_perturbation_sets_are_the_simulated_deletions(exported: tuple[Path, Path]) -> None:
    study, ex = exported
    index = pd.read_parquet(ex / "index.parquet")
    labels = pd.read_parquet(ex / "labels.parquet")
    cf = pd.read_parquet(study / "counterfactuals" / "counterfactuals.parquet",
                         columns=["scene_id", "branch", "removed_ids", "sim_traj_delta"])
    scenes = {s.scene_id: s for s in load_dataset(study / "dataset")}
    floor = float(labels["floor_m"].iloc[0])
    for r in index[index["kind"] == "factual"].itertuples():
        s = scenes[r.scene_id]
        tr = pd.read_parquet(ex / "scenarios" / r.scenario_id / f"scenario_{r.scenario_id}.parquet")
        ego = tr[tr["track_id"] == s.ego_id].sort_values("timestep")
        c, sn = np.cos(s.heading), np.sin(s.heading)
        world = s.fut_xy[0].astype(np.float64) @ np.array([[c, -sn], [sn, c]]).T + s.origin
        assert np.allclose(ego[["position_x", "position_y"]].to_numpy()[21:], world, atol=1e-6)
        lab = labels[labels["scenario_id"] == r.scenario_id].set_index("track_id")
        loo = cf[(cf["scene_id"] == r.scene_id) & (cf["branch"] == "loo")]
        for row in loo.itertuples():
            assert lab.loc[row.removed_ids[0], "sim_effect_m"] == pytest.approx(row.sim_traj_delta)
        for kind, causal in (("remove_causal", True), ("remove_noncausal", False)):
            k = index[(index["factual_scenario_id"] == r.scenario_id) & (index["kind"] == kind)]
            want = sorted(lab.index[(lab["causal"] == causal) & lab["labelled"]])
            if want:
                assert len(k) == 1 and sorted(k["removed_track_ids"].iloc[0]) == want, (kind, want, k)
            else:
                assert k.empty
            for kr in k.itertuples():
                tracks = set(pd.read_parquet(ex / "scenarios" / kr.scenario_id / f"scenario_{kr.scenario_id}.parquet",
                                             columns=["track_id"])["track_id"])
                assert not tracks & set(kr.removed_track_ids)
                assert kr.future == "resimulated"
        assert (lab["causal"] == (lab["sim_effect_m"] > floor)).all()
    assert "Licence of the maps" in (ex / "README.md").read_text()


def _check_report(rep: Path, predictors: set[str]) -> None:
    sv = pd.read_csv(rep / "tables" / "scorers_vs_sim.csv")
    assert "ext_distance" in set(sv["scorer"])
    rob = pd.read_csv(rep / "tables" / "robustness.csv")
    assert predictors <= set(rob["predictor"])
    cvr = rob[(rob["predictor"] == "constant_velocity") & rob["perturbation"].str.contains("factual future")]
    # constant velocity reads the ego's history only, which no deletion changes: exactly no change
    assert len(cvr) and (cvr.loc[cvr["metric"] != "prediction moved (top mode, mean L2)", "relative change [%]"] == 0).all()
    assert "25-38 %" in (rep / "report.md").read_text()


def test_study_toml_runs_the_example_end_to_end_export_example_report(exported: tuple[Path, Path]) -> None:
    study, _ = exported
    _check_report(study / "report", {"constant_velocity", "lanegcn"})
    # the study's own checkpoint is predicted on the robustness scenarios only: no model-vs-sim row of its own
    mvs = pd.read_csv(study / "report" / "tables" / "model_vs_sim_external.csv")
    assert set(mvs["predictor"]) == {"constant_velocity"}


def test_example_round_trip_by_hand_with_a_csv(exported: tuple[Path, Path], tmp_path: Path) -> None:
    study, ex = exported
    cv, dist = tmp_path / "cv.csv", tmp_path / "dist.csv"
    cli("run-external", ex, "--model", f"{EXAMPLE}:ConstantVelocity", "--out", cv)
    cli("run-external", ex, "--model", f"{EXAMPLE}:Distance", "--out", dist)
    rep = tmp_path / "report"
    cli("report", "--scores", study / "scores-lanegcn.parquet", "--counterfactuals", study / "counterfactuals",
        "--out", rep, "--bootstrap", "10", "--export", ex, "--external", cv, "--external", dist)
    _check_report(rep, {"constant_velocity"})


def _one_line(capsys: pytest.CaptureFixture[str], *argv: object) -> str:
    capsys.readouterr()
    assert main([*map(str, argv)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_external_input_is_one_line_naming_file_and_row(exported: tuple[Path, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    study, ex = exported
    good = tmp_path / "cv.parquet"
    cli("run-external", ex, "--model", f"{EXAMPLE}:ConstantVelocity", "--out", good)
    base = ["report", "--scores", study / "scores-lanegcn.parquet", "--counterfactuals", study / "counterfactuals",
            "--out", tmp_path / "rep", "--bootstrap", "0", "--export", ex]
    df = pq.read_table(good).to_pandas()
    cases = {
        "unknown": (df.assign(scenario_id=lambda d: d["scenario_id"].where(d.index != 2, "nope")), "row 3: unknown scenario_id 'nope'"),
        "nan": (df.assign(probability=lambda d: d["probability"].where(d.index != 1, np.nan)), "row 2: probability"),
        "dup": (pd.concat([df, df.iloc[[0]]], ignore_index=True), f"row {len(df) + 1}: duplicate row"),
        "missing": (df.drop(columns=["probability"]), "missing column(s) ['probability']"),
    }
    for name, (bad, want) in cases.items():
        p = tmp_path / f"{name}.parquet"
        bad.to_parquet(p)
        err = _one_line(capsys, *base, "--external", p)
        assert str(p) in err and want in err, err
    scores = tmp_path / "scores.csv"
    lab = pd.read_parquet(ex / "labels.parquet")
    lab.assign(score_x=1.0).loc[:, ["scenario_id", "track_id", "score_x"]].assign(
        track_id=lambda d: d["track_id"].where(d.index != 0, "ghost")).to_csv(scores, index=False)
    err = _one_line(capsys, *base, "--external", scores)
    assert str(scores) in err and "row 1: unknown track_id 'ghost'" in err


def test_a_study_without_agent_tracks_says_which_option_to_rerun_with(exported: tuple[Path, Path], tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    study, _ = exported
    copy = tmp_path / "study"
    (copy / "counterfactuals").mkdir(parents=True)
    shutil.copy(study / "study.toml", copy)
    shutil.copytree(study / "dataset", copy / "dataset")
    t = pq.read_table(study / "counterfactuals" / "counterfactuals.parquet")
    pq.write_table(t.drop_columns(["agent_ids", "agent_x", "agent_y", "agent_valid"]),
                   copy / "counterfactuals" / "counterfactuals.parquet")
    err = _one_line(capsys, "export-av2", copy, "--out", tmp_path / "ex")
    assert "record_agents = true" in err and "attnimp experiment" in err


def test_a_study_naming_an_external_model_without_agent_tracks_is_refused_before_it_runs(tmp_path: Path) -> None:
    from attnimp_sumo.pipeline import check_study, load_study

    shutil.copytree(CROSS, tmp_path / "scenario-folder")
    toml = tmp_path / "study.toml"
    toml.write_text(STUDY.replace("record_agents = true", "record_agents = false"))
    with pytest.raises(ValueError, match=r"record_agents = true"):
        check_study(load_study(toml))
    toml.write_text(STUDY.replace('"examples/constant_velocity.py:Distance"', '"no-colon"'))
    with pytest.raises(ValueError, match=r"study.external: expected module:attribute"):
        load_study(toml)


def test_predict_av2_kinds_limits_the_scenarios_and_a_bad_kind_is_one_line(
        exported: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study, ex = exported
    index = pd.read_parquet(ex / "index.parquet").set_index("scenario_id")
    # the study predicted the shipped checkpoint on the robustness scenarios only
    shipped = pd.read_parquet(study / "external" / "predict-lanegcn.parquet")
    assert set(index.loc[shipped["scenario_id"].unique(), "kind"]) == {"factual", "remove_noncausal", "remove_causal"}
    out = tmp_path / "p.parquet"
    ck = ROOT / "attnimp_sumo" / "checkpoints" / "lanegcn.pt"
    cli("predict-av2", ex, "--checkpoint", ck, "--out", out, "--kinds", "loo,factual", "--no-progress")
    got = pd.read_parquet(out)
    assert sorted(got["scenario_id"].unique()) == sorted(index.index[index["kind"].isin(["loo", "factual"])])
    err = _one_line(capsys, "predict-av2", ex, "--checkpoint", ck, "--out", out, "--kinds", "factual,loos")
    assert "unknown kind 'loos'" in err
