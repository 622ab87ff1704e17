"""The study's judged scenes, stage CPU times and the background counterfactual stage."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd
import pytest

import attnimp_sumo.pipeline as pipeline
from attnimp_sumo.common.scene import make_scene_id
from attnimp_sumo.study_stages import StageTimes, judged_scene_ids, kind_of, write_judged


def _run_folder(path: Path, scenario: str, t0s: list[float], egos: list[str]) -> Path:
    path.mkdir(parents=True)
    pd.DataFrame({"scene_id": [make_scene_id(scenario, 1, t, e) for t, e in zip(t0s, egos, strict=True)],
                  "scenario": scenario, "seed": 1, "t0": t0s, "ego_id": egos}).to_parquet(path / "scenes.parquet")
    return path


def test_judged_scenes_are_the_ones_the_counterfactual_stage_spreads_over_each_run(tmp_path: Path) -> None:
    from attnimp_sumo.sim.counterfactual import SceneSpec
    from attnimp_sumo.sim.sampler import spread

    t0s = [90.0, 60.0, 60.0, 120.0, 150.0, 180.0, 210.0, 240.0]  # not in time order in the file
    egos = ["b", "z", "a", "c", "d", "e", "f", "g"]
    a = _run_folder(tmp_path / "a", "grid", t0s, egos)
    b = _run_folder(tmp_path / "b", "city", [100.0, 130.0], ["x", "y"])
    specs = sorted((SceneSpec("grid", 1, t, e) for t, e in zip(t0s, egos, strict=True)), key=lambda x: (x.t0, x.ego_id))
    expected = [s.scene_id for s in spread(specs, 3)] + [make_scene_id("city", 1, 100.0, "x"),
                                                          make_scene_id("city", 1, 130.0, "y")]
    assert judged_scene_ids([a, b], 3) == expected
    assert expected[0] == make_scene_id("grid", 1, 60.0, "a")  # time order, ties by ego id
    assert len(judged_scene_ids([a], 0)) == len(t0s)  # 0: every scene
    lines: list[str] = []
    write_judged(tmp_path / "judged.parquet", [a, b], 3, lines.append)
    assert pd.read_parquet(tmp_path / "judged.parquet").scene_id.tolist() == expected
    assert "5 of the 10 branch points of 2 run(s)" in lines[0]
    with pytest.raises(ValueError, match="without scenes.parquet"):
        judged_scene_ids([tmp_path], 3)


def test_stage_times_keep_every_stage_and_state_the_simulation_share(tmp_path: Path) -> None:
    t = StageTimes(tmp_path)
    t.record("simulate a", 30.0, 31.0)
    t.record("score lanegcn", 50.0, 52.0)
    t.record("counterfactual", 20.0, 60.0)
    t.record("counterfactual", 1.0, 2.0, add=True)  # the runner resumed: both runs count
    t.record("counterfactual", 19.0, 58.0, add=True)
    again = StageTimes(tmp_path)  # a resumed study reads what the stages before it cost
    assert again.rows["counterfactual"] == {"cpu_s": 40.0, "wall_s": 120.0}
    assert json.loads((tmp_path / "stage-times.json").read_text())["score lanegcn"]["cpu_s"] == 50.0
    table = again.table()
    assert "score lanegcn" in table and "41.7%" in table  # 50 of 120 s
    assert "simulation + re-simulation: 58.3%" in table
    assert kind_of("counterfactual") == "re-simulation" and kind_of("judged scenes") == "other"
    assert kind_of("export-av2").startswith("export") and kind_of("predict-av2 lanegcn") == "scoring"


def _stand_in_python(tmp_path: Path, monkeypatch) -> None:
    """The stages run `sys.executable -m attnimp_sumo ARGV`; here a stand-in runs the script ARGV names."""
    fake = tmp_path / "python"
    fake.write_text(f"#!/bin/sh\nshift 2\nexec {sys.executable} \"$@\"\n")
    fake.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(fake))  # the one sys module the stages read it from


def _py(tmp_path: Path, name: str, code: str) -> list[str]:
    """argv of a stage that runs ``code`` in its own Python (``attnimp`` replaced by the interpreter)."""
    script = tmp_path / f"{name}.py"
    script.write_text(code)
    return [str(script)]


def test_a_background_stage_runs_beside_the_next_ones_and_the_report_waits_for_it(tmp_path: Path, monkeypatch) -> None:
    flag = tmp_path / "background-started"
    done = tmp_path / "background-done"
    seen = tmp_path / "seen-by-foreground"
    _stand_in_python(tmp_path, monkeypatch)
    bg = _py(tmp_path, "bg", f"import pathlib, time\npathlib.Path({str(flag)!r}).touch()\n"
                             f"for _ in range(200):\n    x = sum(i * i for i in range(20000))\n"
                             f"time.sleep(1.0)\npathlib.Path({str(done)!r}).touch()\n")
    fg = _py(tmp_path, "fg", f"import pathlib, time\nfor _ in range(100):\n"
                             f"    if pathlib.Path({str(flag)!r}).exists(): break\n    time.sleep(0.05)\n"
                             f"pathlib.Path({str(seen)!r}).write_text(str(pathlib.Path({str(done)!r}).exists()))\n")
    rep = _py(tmp_path, "rep", f"import pathlib\nassert pathlib.Path({str(done)!r}).exists()\n"
                               f"pathlib.Path({str(tmp_path / 'report')!r}).touch()\n")
    stages = [pipeline.Stage("counterfactual", tmp_path / "cf", bg, resumes_itself=True, background=True),
              pipeline.Stage("score x", tmp_path / "never", fg),
              pipeline.Stage("report", tmp_path / "report", rep, after_background=True)]
    lines: list[str] = []
    times = StageTimes(tmp_path)
    pipeline._run_all(stages, 2, tmp_path / "logs", lines.append, times)
    assert seen.read_text() == "False"  # the foreground stage ran while the background one was still going
    assert (tmp_path / "report").exists()  # and the report only after it
    assert [x.split()[1] for x in lines if x.startswith("[done]")] == ["score", "counterfactual", "report"]
    assert set(times.rows) == {"counterfactual", "score x", "report"}
    assert times.rows["counterfactual"]["cpu_s"] > 0.0  # the child's own CPU time (os.wait4)


def test_a_failed_background_stage_stops_the_study_before_the_report(tmp_path: Path, monkeypatch) -> None:
    _stand_in_python(tmp_path, monkeypatch)
    stages = [pipeline.Stage("counterfactual", tmp_path / "cf", _py(tmp_path, "bad", "raise SystemExit('cf: broken')"),
                             resumes_itself=True, background=True),
              pipeline.Stage("report", tmp_path / "report", _py(tmp_path, "rep", "open('x', 'w')"),
                             after_background=True)]
    with pytest.raises(pipeline.StageFailed, match="stage 'counterfactual' failed"):
        pipeline._run_all(stages, 2, tmp_path / "logs", lambda _x: None)
    assert not (tmp_path / "report").exists()


def test_the_stage_plan_states_the_read_outs_of_each_stage() -> None:
    text = pipeline.stage_plan_text(pipeline.PRESETS["demo"])
    assert "counterfactual: re-simulates 20 per run" in text
    assert "every read-out" in text and "judged" in text and "report: when the scores and the counterfactuals" in text


def test_a_stage_killed_inside_its_staging_folder_runs_again_on_the_rerun(tmp_path: Path, monkeypatch) -> None:
    # kill -9 of `scenarios suite` leaves OUT/ holding only its hidden staging folder (and maybe a lock);
    # the rerun used to skip the stage ("exists") and the study went on with no scenarios at all
    _stand_in_python(tmp_path, monkeypatch)
    out = tmp_path / "suite"
    (out / ".suite.stage-123").mkdir(parents=True)
    (out / ".lock").touch()
    made = f"import pathlib\npathlib.Path({str(out / 'suite.toml')!r}).write_text('x')\n"
    stages = [pipeline.Stage("scenarios", out, _py(tmp_path, "gen", made))]
    lines: list[str] = []
    pipeline._run_all(stages, 1, tmp_path / "logs", lines.append)
    assert (out / "suite.toml").is_file() and not any(line.startswith("[skip]") for line in lines)
    lines.clear()
    pipeline._run_all(stages, 1, tmp_path / "logs", lines.append)  # now complete: skipped
    assert lines[0].startswith("[skip] scenarios")
