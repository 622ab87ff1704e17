"""`attnimp demo --smallest`: the whole chain on a handful of scenes, resumable, with the shipped checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from attnimp_sumo.cli import main
from attnimp_sumo.pipeline import PRESETS, SHIPPED_CHECKPOINTS, load_study, run_study

pytestmark = pytest.mark.timeout(900)


def test_smallest_demo_runs_end_to_end_and_a_rerun_only_resumes(tmp_path: Path, capsys) -> None:
    if not (SHIPPED_CHECKPOINTS / "lanegcn.pt").is_file():
        pytest.fail("the shipped checkpoint attnimp_sumo/checkpoints/lanegcn.pt is missing")
    out = tmp_path / "demo"
    assert main(["demo", "--smallest", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    index = out / "report" / "index.html"
    assert f"report: {index}" in printed
    assert index.is_file() and (out / "report" / "report.md").is_file()

    scores = pd.read_parquet(out / "scores-lanegcn.parquet")
    cf = pd.read_parquet(out / "counterfactuals" / "counterfactuals.parquet")
    summary = json.loads((out / "counterfactuals" / "summary.json").read_text())
    # Every counterfactual scene was scored, and its leave-one-out branches are the scored agents.
    assert set(cf["scene_id"]) <= set(scores["scene_id"])
    loo = cf[cf["branch"] == "loo"]
    assert len(loo) > 0
    agents = scores[scores["row_kind"] == "agent"]
    for sid, grp in loo.groupby("scene_id"):
        removed = {ids[0] for ids in grp["removed_ids"]}
        assert removed == set(agents.loc[agents["scene_id"] == sid, "agent_id"]), sid
    # The two control branches of every scene are identical (fork is bit-exact).
    c1 = cf[cf["branch"] == "control"].set_index("scene_id")["ego_x"]
    c2 = cf[cf["branch"] == "control2"].set_index("scene_id")["ego_x"]
    assert all(list(c1[s]) == list(c2[s]) for s in c1.index)
    assert "scenes_failed" in summary, f"summary.json has no scenes_failed: {sorted(summary)}"
    assert summary["scenes_failed"] == 0 and summary["failed"] == []
    assert summary["scenes_done"] == summary["scenes_total"] == cf["scene_id"].nunique() > 0

    # A rerun resumes: every finished stage is skipped, the report is not rewritten.
    mtime = index.stat().st_mtime_ns
    assert main(["demo", "--smallest", "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert "[skip] dataset" in log and "[skip] report" in log and "[run ] simulate" not in log
    assert index.stat().st_mtime_ns == mtime


def test_a_study_folder_of_another_config_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "study"
    out.mkdir()
    from attnimp_sumo.common.config import write_config

    write_config(out / "study.toml", PRESETS["demo"].sections())
    (out / "scenarios" / "bologna-pasubio").mkdir(parents=True)  # demo's Pasubio import ran (0-420 s, not 0-200 s)
    (out / "scenarios" / "bologna-pasubio" / "scenario.toml").write_text("[scenario]\n")
    with pytest.raises(ValueError, match="another config, and the change reaches the stage 'import pasubio'"):
        run_study(PRESETS["smallest"], out)


def test_a_study_toml_with_an_unknown_section_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nseed = 1\n[nonsense]\nx = 1\n")
    with pytest.raises(ValueError, match=r"unknown section\(s\) \['nonsense'\]"):
        load_study(bad)


def test_a_failing_stage_stops_the_study_with_one_line_and_nothing_after_it_runs(tmp_path: Path, monkeypatch,
                                                                               capsys) -> None:
    import attnimp_sumo.pipeline as pipeline

    out = tmp_path / "study"
    missing = tmp_path / "no-such-scenario"
    monkeypatch.setattr(pipeline, "plan", lambda study, work: [
        pipeline.Stage("simulate missing", out / "runs" / "x", ["simulate", str(missing), "--seed", "1",
                                                                 "--out", str(out / "runs" / "x")])])
    monkeypatch.setattr(pipeline, "later_stages", lambda *a, **k: pytest.fail("ran a stage after a failed one"))
    assert main(["experiment", "smallest", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("attnimp experiment: stage 'simulate missing' failed")
    assert not (out / "runs" / "x").exists()


def test_side_by_side_stages_finish_the_good_one_and_name_the_failed_one(tmp_path: Path, capsys) -> None:
    import attnimp_sumo.pipeline as pipeline

    tiny = Path(pipeline.__file__).parents[1] / "sumo_scenarios" / "tiny" / "straight"
    good, bad = tmp_path / "runs" / "good", tmp_path / "runs" / "bad"
    stages = [
        pipeline.Stage("simulate missing", bad, ["simulate", str(tmp_path / "no-such-scenario"), "--seed", "1",
                                                 "--out", str(bad)], group="simulate"),
        pipeline.Stage("simulate tiny", good, ["simulate", str(tiny), "--seed", "1", "--end", "20", "--out",
                                               str(good)], group="simulate"),
        pipeline.Stage("after", tmp_path / "after", ["scenarios", "--help"]),
    ]
    lines: list[str] = []
    with pytest.raises(pipeline.StageFailed, match="stage 'simulate missing' failed"):
        pipeline._run_all(stages, 2, tmp_path / "logs", lines.append)
    assert (good / "run.toml").is_file() and not bad.exists()  # the other stage still finished
    assert any(x.startswith("[done] simulate tiny") for x in lines)
    assert not any("after" in x for x in lines)  # nothing after the failed group ran
    log = (tmp_path / "logs" / "simulate-missing.log").read_text()
    assert "no-such-scenario" in log and log.strip().splitlines()[-1] in capsys.readouterr().err


@pytest.mark.parametrize("name", ["experiment", "experiment-noisy", "experiment-pilot", "experiment-deterministic"])
def test_shipped_study_configs_load_and_hold_only_held_out_scenes(name: str) -> None:
    study = load_study(Path(__file__).parents[2] / "attnimp_sumo" / "configs" / f"{name}.toml")
    assert study.study.splits == ("test",) and study.study.checkpoints == ("lanegcn", "transformer")
    # The paper-scale study's headline truth has no driver noise; its second truth keeps SUMO's default.
    assert study.sim.deterministic_drivers == (name in ("experiment", "experiment-deterministic"))
    if name.startswith("experiment-noisy") or name == "experiment":
        assert study.counterfactual.prune and study.counterfactual.prune_validate > 0
