"""Studies of any scenarios: ``[[study.scenario]]`` entries of a study TOML (a user's .sumocfg, a scenario
folder) beside or instead of the generated suite, run end to end into a report, resumable; every bad entry
refused in one line before anything is written; the presets plan exactly the stages they planned before."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import tomllib
from pathlib import Path

import pandas as pd
import pytest

from analysis.load import load_inputs
from analysis.study import open_study
from attnimp_sumo.cli import main
from attnimp_sumo.common.config import ScenarioEntry, StudyConfig
from attnimp_sumo.pipeline import (
    PRESETS,
    SHIPPED_CHECKPOINTS,
    Study,
    check_study,
    later_stages,
    load_study,
    plan,
    run_study,
    stage_plan_text,
    study_record,
)

pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[2]
CROSS = ROOT / "sumo_scenarios" / "tiny" / "cross"

SUMOCFG = """<?xml version="1.0" encoding="UTF-8"?>
<configuration>
    <input>
        <net-file value="{net}"/>
        <route-files value="{routes}"/>{additional}
    </input>
    <time>
        <begin value="0"/>
        <end value="200"/>
    </time>
    <output>
        <tripinfo-output value="tripinfos.xml"/>
    </output>
</configuration>
"""

# Few scenes: a branch point every 20 s from 20 s on, one ego each, 95 s simulated; 2 counterfactual scenes
# per run; a test entry from a user's .sumocfg (one seed) and a train entry from a scenario folder (2 seeds).
STUDY = """
[study]
suite_preset = ""
pasubio = false
scenes_per_run = 2
checkpoints = ["lanegcn"]
bootstrap = 10
workers = 2
shared_maps = true            # both entries run on the tiny cross net: held-out seeds of a map trained on

[[study.scenario]]
name = "cross-cfg"
path = "city/cross.sumocfg"
end = 95
seed = 1
split = "test"

[[study.scenario]]
name = "cross-folder"
path = "scenario-folder"
end = 95.0
seeds = [2, 3]
split = "train"

[sampling]
warmup = 20.0
spacing = 20.0
egos_per_t0 = 1
min_ego_separation = 120.0
"""


def _user_city(tmp: Path, net: str = "cross.net.xml", routes: str = "cross.rou.xml", additional: str = "") -> Path:
    """A user's own scenario: a .sumocfg (with an output option) beside its net and routes."""
    d = tmp / "city"
    d.mkdir(exist_ok=True)
    for f in ("cross.net.xml", "cross.rou.xml"):
        shutil.copyfile(CROSS / f, d / f)
    add = f'\n        <additional-files value="{additional}"/>' if additional else ""
    cfg = d / "cross.sumocfg"
    cfg.write_text(SUMOCFG.format(net=net, routes=routes, additional=add))
    return cfg


def _study_dir(tmp: Path, text: str = STUDY) -> Path:
    _user_city(tmp)
    shutil.copytree(CROSS, tmp / "scenario-folder")
    toml = tmp / "study.toml"
    toml.write_text(text)
    return toml


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(study TOML, study folder) after `attnimp experiment` ran it end to end."""
    if not (SHIPPED_CHECKPOINTS / "lanegcn.pt").is_file():
        pytest.fail("the shipped checkpoint attnimp_sumo/checkpoints/lanegcn.pt is missing")
    tmp = tmp_path_factory.mktemp("study")
    toml = _study_dir(tmp)
    out = tmp / "out"
    assert main(["experiment", str(toml), "--out", str(out)]) == 0
    return toml, out


# ------------------------------------------------------------------------------------------ end to end


def test_two_entries_and_no_suite_run_into_a_report(finished: tuple[Path, Path]) -> None:
    toml, out = finished
    assert (out / "report" / "index.html").is_file() and (out / "report" / "report.md").is_file()
    assert not (out / "scenarios" / "suite").exists()
    assert sorted(p.name for p in (out / "scenarios").iterdir()) == ["cross-cfg", "cross-folder"]
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["cross-cfg", "cross-folder-s2", "cross-folder-s3"]
    for run, seed in (("cross-cfg", 1), ("cross-folder-s2", 2), ("cross-folder-s3", 3)):
        meta = tomllib.loads((out / "runs" / run / "run.toml").read_text())
        assert meta["seed"] == seed and meta["end"] == 95.0
    # The .sumocfg was imported (family imported, its output dropped); the folder copied as it is, with the
    # entry's name, split and end.
    imp = tomllib.loads((out / "scenarios" / "cross-cfg" / "scenario.toml").read_text())["scenario"]
    assert (imp["name"], imp["family"], imp["split"], imp["end"]) == ("cross-cfg", "imported", "test", 95.0)
    assert "tripinfo" not in (out / "scenarios" / "cross-cfg" / "scenario.sumocfg").read_text()
    folder = out / "scenarios" / "cross-folder"
    man = tomllib.loads((folder / "scenario.toml").read_text())
    assert (man["scenario"]["name"], man["scenario"]["family"], man["scenario"]["split"]) == ("cross-folder", "tiny",
                                                                                               "train")
    assert man["scenario"]["end"] == 95.0 and 'value="95.0"' in (folder / "scenario.sumocfg").read_text()
    for f in ("cross.net.xml", "cross.rou.xml"):
        assert _sha(folder / f) == _sha(CROSS / f) == man["files"][f]
    assert man["files"]["scenario.sumocfg"] == _sha(folder / "scenario.sumocfg")
    # Every entry's split is its scenes' split; every run's scenes were scored and re-simulated.
    idx = pd.read_parquet(out / "dataset" / "index.parquet")
    assert idx.groupby("scenario")["split"].unique().map(list).to_dict() == {"cross-cfg": ["test"],
                                                                              "cross-folder": ["train"]}
    assert set(idx["seed"]) == {1, 2, 3}
    cf = pd.read_parquet(out / "counterfactuals" / "counterfactuals.parquet")
    scores = pd.read_parquet(out / "scores-lanegcn.parquet")
    assert set(cf["scene_id"]) <= set(scores["scene_id"]) == set(idx["scene_id"])
    assert cf.drop_duplicates("scene_id").groupby("scenario").size().to_dict() == {"cross-cfg": 2, "cross-folder": 4}
    # The entry paths were relative to the TOML's folder; the resolved study.toml holds them absolute.
    rec = tomllib.loads((out / "study.toml").read_text())["study"]["scenario"]
    assert [e["path"] for e in rec] == [str(toml.parent / "city" / "cross.sumocfg"), str(toml.parent / "scenario-folder")]
    assert [e["seeds"] for e in rec] == [[1], [2, 3]]


def test_a_second_run_of_the_finished_study_runs_no_stage_again(finished: tuple[Path, Path]) -> None:
    toml, out = finished
    # Every stage's output is left alone (same mtime). The counterfactual stage always runs and returns at
    # once (it rewrites its table from its parts, with the same bytes, and tidies its progress/ files);
    # the stage configs are rewritten on every start, with the same bytes.
    rewritten = ("counterfactuals", "stage-configs")
    watched = [p for p in out.rglob("*") if p.is_file() and p.parts[len(out.parts)] not in ("logs", *rewritten)
               and p.name not in (".lock", "study-time.txt", "stage-times.json")]  # times add the resume's
    same_bytes = [out / "counterfactuals" / "counterfactuals.parquet", *(out / "stage-configs").iterdir()]
    before = {p: p.stat().st_mtime_ns for p in watched}
    sha_before = {p: _sha(p) for p in same_bytes}
    lines: list[str] = []
    index = run_study(load_study(toml), out, log=lines.append)
    assert index == out.resolve() / "report" / "index.html"
    ran = [ln for ln in lines if ln.startswith("[run ]")]
    # only the counterfactual stage is entered (it resumes inside itself and finds every scene done)
    assert [ln.split(":")[0].split(" (")[0] for ln in ran] == ["[run ] counterfactual"], ran
    skipped = {ln.split(":")[0][len("[skip] "):] for ln in lines if ln.startswith("[skip]")}
    assert {"import cross-cfg", "copy cross-folder", "simulate cross-cfg", "simulate cross-folder-s2",
            "simulate cross-folder-s3", "dataset", "score lanegcn", "report"} <= skipped
    assert {p: p.stat().st_mtime_ns for p in watched} == before
    assert {p: _sha(p) for p in same_bytes} == sha_before


def test_open_study_returns_the_reports_join_with_populations(finished: tuple[Path, Path]) -> None:
    _, out = finished
    t = open_study(out)
    reported = tomllib.loads((out / "report" / "config.toml").read_text())["inputs"]
    assert [str(Path(p).resolve()) for p in t.scores_paths] == reported["scores"]
    inp = load_inputs(reported["scores"], reported["counterfactuals"])
    extra = ["population", "split"]
    pd.testing.assert_frame_equal(t.agents.drop(columns=extra), inp.agents)
    pd.testing.assert_frame_equal(t.remove_all.drop(columns=extra), inp.remove_all)
    pd.testing.assert_frame_equal(t.counterfactuals.drop(columns=extra), inp.cf)
    assert sorted(t.placebo["sim_traj_delta"]) == sorted(inp.placebo)
    assert t.notes == inp.notes
    for df in (t.agents, t.remove_all, t.counterfactuals):
        assert set(df["population"]) == {"cross-cfg", "cross-folder"}
        assert (df["population"] == df["scenario"]).all()
        assert df.groupby("population")["split"].unique().map(list).to_dict() == {"cross-cfg": ["test"],
                                                                                   "cross-folder": ["train"]}
    assert len(t.agents) > 0 and t.agents["sim_traj_delta"].notna().any()
    md = (out / "report" / "report.md").read_text()
    assert "cross-cfg" in md and "cross-folder" in md  # the report groups by the same populations


def test_train_fits_the_train_split_of_the_entries(finished: tuple[Path, Path]) -> None:
    """--train on the finished folder (the same config): the simulations and the dataset are skipped, the
    model (config demo) is fitted on the train entry's scenes only and scored. Last of the end-to-end
    tests: it adds train/ and scores-trained.parquet to the folder."""
    import json

    toml, out = finished
    lines: list[str] = []
    run_study(load_study(toml), out, train=True, log=lines.append)
    ran = [ln.split(":")[0].split(" (")[0] for ln in lines if ln.startswith("[run ]")]
    # the counterfactual stage starts (in the background) as soon as the runs exist, before training
    assert ran == ["[run ] counterfactual", "[run ] train", "[run ] score trained"], ran
    metrics = json.loads((out / "train" / "metrics.json").read_text())
    idx = pd.read_parquet(out / "dataset" / "index.parquet")
    assert metrics["train_scenes"] == int((idx["split"] == "train").sum()) == 8 and metrics["val_scenes"] == 0
    assert set(idx.loc[idx["split"] == "train", "scenario"]) == {"cross-folder"}
    assert (out / "scores-trained.parquet").is_file()
    # open_study still joins what the report was built from (not both lanegcn-kind scores files)
    assert [Path(p).name for p in open_study(out).scores_paths] == ["scores-lanegcn.parquet"]


# ------------------------------------------------------------------------------------ refused up front


def _cfg_text(net: str = "cross.net.xml", routes: str = "cross.rou.xml", additional: str = "") -> str:
    add = f'\n        <additional-files value="{additional}"/>' if additional else ""
    return SUMOCFG.format(net=net, routes=routes, additional=add)


def _one_entry(path: str, name: str = "bad", extra: str = "") -> str:
    return (f'[study]\nsuite_preset = ""\npasubio = false\ncheckpoints = ["lanegcn"]\n\n'
            f'[[study.scenario]]\nname = "{name}"\npath = "{path}"\n{extra}')


def _no_vehicles(tmp: Path) -> str:
    (tmp / "city" / "empty.rou.xml").write_text('<routes>\n    <vType id="car"/>\n    <route id="r" edges="w2c c2e"/>\n'
                                                 '</routes>\n')
    (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(routes="empty.rou.xml"))
    return "empty.rou.xml"


def _case_setup(case: str, tmp: Path) -> tuple[str, str]:
    """(study TOML text, a file name the one-line error must name) of each bad-input case."""
    cfg = "city/cross.sumocfg"
    if case == "missing .sumocfg":
        return _one_entry("city/nope.sumocfg"), "nope.sumocfg"
    if case == "missing scenario folder":
        return _one_entry("no-such-folder"), "no-such-folder"
    if case == "a folder without scenario.toml":
        return _one_entry("city"), "city"
    if case == "missing net-file":
        (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(net="gone.net.xml"))
        return _one_entry(cfg), "gone.net.xml"
    if case == "missing route file":
        (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(routes="cross.rou.xml,gone.rou.xml"))
        return _one_entry(cfg), "gone.rou.xml"
    if case == "missing additional file":
        (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(additional="gone.add.xml"))
        return _one_entry(cfg), "gone.add.xml"
    if case == "no vehicles":
        return _one_entry(cfg), _no_vehicles(tmp)
    if case == "a net that is no net":
        (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(net="cross.rou.xml"))
        return _one_entry(cfg), "cross.rou.xml"
    if case == "a route file that is no XML":
        (tmp / "city" / "broken.rou.xml").write_text("<routes><vehicle id='a'")
        (tmp / "city" / "cross.sumocfg").write_text(_cfg_text(routes="broken.rou.xml"))
        return _one_entry(cfg), "broken.rou.xml"
    if case == "a scenario folder whose routes are missing":
        (tmp / "scenario-folder" / "cross.rou.xml").unlink()
        return _one_entry("scenario-folder"), "cross.rou.xml"
    if case == "no vehicles in a scenario folder":
        (tmp / "scenario-folder" / "cross.rou.xml").write_text("<routes/>\n")
        return _one_entry("scenario-folder"), "scenario.sumocfg"
    if case == "two entries of one name":
        return _one_entry(cfg) + '\n[[study.scenario]]\nname = "bad"\npath = "scenario-folder"\n', "study.toml"
    if case == "an entry named like the pasubio shorthand's":
        return _one_entry(cfg, name="bologna-pasubio").replace("pasubio = false", "pasubio = true"), "study.toml"
    if case == "an unknown key":
        return _one_entry(cfg, extra="sed = 3\n"), "study.toml"
    if case == "a bad split":
        return _one_entry(cfg, extra='split = "dev"\n'), "study.toml"
    if case == "a name of a generated family":
        return _one_entry(cfg, name="grid-city"), "study.toml"
    if case == "an unknown builtin":
        return _one_entry("builtin:atlantis"), "atlantis"
    if case == "a top-level [[scenario]] table":
        return _one_entry(cfg).replace("[[study.scenario]]", "[[scenario]]"), "[[study.scenario]]"
    raise AssertionError(case)


BAD_CASES = ["missing .sumocfg", "missing scenario folder", "a folder without scenario.toml", "missing net-file",
             "missing route file", "missing additional file", "no vehicles", "a net that is no net",
             "a route file that is no XML", "a scenario folder whose routes are missing",
             "no vehicles in a scenario folder", "two entries of one name",
             "an entry named like the pasubio shorthand's", "an unknown key", "a bad split",
             "a name of a generated family", "an unknown builtin", "a top-level [[scenario]] table"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_a_bad_entry_is_refused_in_one_line_before_anything_is_written(case: str, tmp_path: Path, capsys) -> None:
    toml = _study_dir(tmp_path)
    text, named = _case_setup(case, tmp_path)
    toml.write_text(text)
    out = tmp_path / "out"
    assert main(["experiment", str(toml), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    name = "bologna-pasubio" if "pasubio" in case else "grid-city" if "family" in case else "bad"
    # the entry, quoted as the message names it (the top-level case names the file and the form to use)
    entry = f"{toml}:" if "top-level" in case else f"study.scenario '{name}'"
    assert err[0].startswith("attnimp experiment: error: ") and entry in err[0] and named in err[0], err[0]
    assert not out.exists()


def test_a_study_built_in_python_is_checked_by_run_study_before_it_writes(tmp_path: Path) -> None:
    _user_city(tmp_path)
    (tmp_path / "city" / "cross.sumocfg").write_text(_cfg_text(routes="gone.rou.xml"))
    study = Study(study=StudyConfig(suite_preset="", pasubio=False, checkpoints=("lanegcn",), scenario=(
        ScenarioEntry(name="mine", path=str(tmp_path / "city" / "cross.sumocfg")),)))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"study.scenario 'mine': .*cross.sumocfg: route-files 'gone.rou.xml' does not "
                                         r"exist"):
        run_study(study, out)
    assert not out.exists()
    with pytest.raises(ValueError, match="nothing to simulate"):
        StudyConfig(suite_preset="", pasubio=False)


# ------------------------------------------------------------------------------- presets stay the same


def _stub_scenarios(work: Path, study: Study) -> None:
    """scenario.toml stubs where the first stages would have written the scenario folders."""
    from sumo_scenarios.suites import PRESETS as SUITES

    s = study.study
    pre = SUITES[s.suite_preset]
    for e in pre.entries:
        d = work / "scenarios" / "suite" / f"{e.family}-s{e.seed}"
        d.mkdir(parents=True)
        (d / "scenario.toml").write_text(f'[scenario]\nname = "{d.name}"\nsplit = "{e.split}"\nend = {pre.end}\n')
    d = work / "scenarios" / "bologna-pasubio"
    d.mkdir(parents=True)
    (d / "scenario.toml").write_text(f'[scenario]\nname = "bologna-pasubio"\nsplit = "test"\nend = {s.pasubio_end}\n')


def test_the_smallest_preset_plans_the_stages_it_always_planned(tmp_path: Path) -> None:
    from sumo_scenarios import builtin_scenario_cfg

    w = tmp_path.resolve()
    study = PRESETS["smallest"]
    _stub_scenarios(w, study)
    cfgs = w / "stage-configs"
    got = [(st.name, st.output, st.argv, st.resumes_itself, st.group)
           for st in plan(study, w) + later_stages(study, w, train=False)]
    pas, art = w / "runs" / "bologna-pasubio", w / "runs" / "arterial-s7"
    sim = ["--config", str(cfgs / "simulate.toml")]
    assert got == [
        ("scenarios", w / "scenarios" / "suite", ["scenarios", "suite", "--preset", "demo", "--out",
                                                  str(w / "scenarios" / "suite"), "--splits", "test", "--workers",
                                                  str(os.cpu_count() or 1)], False, ""),
        ("import pasubio", w / "scenarios" / "bologna-pasubio", [
            "scenarios", "import", str(builtin_scenario_cfg("bologna-pasubio")), "--out",
            str(w / "scenarios" / "bologna-pasubio"), "--name", "bologna-pasubio", "--begin", "0.0", "--end", "200.0"],
         False, ""),
        ("simulate arterial-s7", art, ["simulate", str(w / "scenarios" / "suite" / "arterial-s7"), "--seed", "1", *sim,
                                       "--out", str(art), "--end", "300.0"], False, "simulate"),
        ("simulate bologna-pasubio", pas, ["simulate", str(w / "scenarios" / "bologna-pasubio"), "--seed", "1", *sim,
                                           "--out", str(pas), "--end", "200.0"], False, "simulate"),
        ("judged scenes", w / "judged-scenes.parquet", ["(in process) write", str(w / "judged-scenes.parquet")],
         False, ""),
        # the counterfactual stage needs the runs only: it starts in the background before the dataset
        ("counterfactual", w / "counterfactuals", [
            "counterfactual", str(art), str(pas), "--out", str(w / "counterfactuals"), "--config",
            str(cfgs / "counterfactual.toml"), "--scenes", "2"], True, ""),
        ("dataset", w / "dataset", ["dataset", "build", str(art), str(pas), "--out", str(w / "dataset"), "--config",
                                    str(cfgs / "dataset.toml")], False, ""),
        ("score lanegcn", w / "scores-lanegcn.parquet", [
            "score", "--checkpoint", str(SHIPPED_CHECKPOINTS / "lanegcn.pt"), "--dataset", str(w / "dataset"), "--out",
            str(w / "scores-lanegcn.parquet"), "--threads", "1", "--readouts", "report", "--judged",
            str(w / "judged-scenes.parquet")], False, "score"),
        ("report", w / "report" / "index.html", [
            "report", "--counterfactuals", str(w / "counterfactuals"), "--out", str(w / "report"), "--bootstrap", "50",
            "--dataset", str(w / "dataset"), "--config", str(cfgs / "report.toml"), "--scores",
            str(w / "scores-lanegcn.parquet")], False, ""),
    ]
    stages = later_stages(study, w, train=False)
    assert [st.name for st in stages if st.background] == ["counterfactual"]
    assert [st.name for st in stages if st.after_background] == ["report"]
    trained = [st.name for st in later_stages(study, w, train=True)]
    assert trained[:5] == ["simulate arterial-s7", "simulate bologna-pasubio", "judged scenes", "counterfactual",
                           "dataset"]
    assert trained[5:7] == ["train", "score trained"]
    every = dataclasses.replace(study, study=dataclasses.replace(study.study, readouts="all"))
    argv = {st.name: st.argv for st in later_stages(every, w, train=False)}  # as before the option existed
    assert "judged scenes" not in argv and "--readouts" not in argv["score lanegcn"]
    assert "readouts" not in study_record(study)["study"] and study_record(every)["study"]["readouts"] == "all"
    judged_only = dataclasses.replace(study, study=dataclasses.replace(study.study, score_scenes="judged"))
    argv = {st.name: st.argv for st in later_stages(judged_only, w, train=False)}
    assert argv["score lanegcn"][-2:] == ["--scenes-file", str(w / "judged-scenes.parquet")]
    assert "--readouts" not in argv["score lanegcn"] and "judged scenes" in argv
    assert "only the judged scenes (2 per run)" in stage_plan_text(judged_only)
    assert "score_scenes" not in study_record(study)["study"]
    assert study_record(judged_only)["study"]["score_scenes"] == "judged"
    with pytest.raises(ValueError, match="study.score_scenes"):
        dataclasses.replace(study.study, score_scenes="some")
    # robustness = true: the export and the shipped checkpoints on its robustness scenarios, with no external model
    robust = dataclasses.replace(study, study=dataclasses.replace(study.study, robustness=True),
                                 counterfactual=dataclasses.replace(study.counterfactual, record_agents=True))
    argv = {st.name: st.argv for st in later_stages(robust, w, train=False)}
    assert argv["export-av2"][:2] == ["export-av2", str(w)]
    assert argv["predict-av2 lanegcn"][-3:] == ["--kinds", "robustness", "--no-progress"]
    assert argv["report"][-4:] == ["--export", str(w / "export"), "--external", str(w / "external" / "predict-lanegcn.parquet")]
    assert "export-av2" not in {st.name for st in stages} and "robustness" not in study_record(study)["study"]
    assert "predict-av2 (lanegcn) on the factual and perturbed scenarios" in stage_plan_text(robust)
    with pytest.raises(ValueError, match=r"study.robustness: .*record_agents = true"):
        check_study(dataclasses.replace(robust, counterfactual=study.counterfactual))


def test_a_supervised_scorer_is_scored_with_the_first_checkpoint_only(tmp_path: Path) -> None:
    w = tmp_path.resolve()
    base = PRESETS["smallest"]
    study = dataclasses.replace(base, study=dataclasses.replace(base.study, checkpoints=("lanegcn", "transformer"),
                                                                supervised="supervised"))
    _stub_scenarios(w, study)
    argv = {st.name: st.argv for st in later_stages(study, w, train=False)}
    sup = str(SHIPPED_CHECKPOINTS / "supervised.pt")
    assert argv["score lanegcn"][-6:-4] == ["--supervised", sup]
    assert "--supervised" not in argv["score transformer"]
    # the record of a study without one is the record written before the option existed
    assert "supervised" not in study_record(base)["study"] and study_record(study)["study"]["supervised"] == "supervised"
    # a list: the MLP and the scene scorer, both in the first checkpoint's score stage, in order
    both = dataclasses.replace(study, study=dataclasses.replace(study.study, supervised=["supervised", "scene_scorer"]))
    argv = {st.name: st.argv for st in later_stages(both, w, train=False)}
    i = argv["score lanegcn"].index("--supervised")
    assert argv["score lanegcn"][i:i + 4] == ["--supervised", sup, "--supervised",
                                              str(SHIPPED_CHECKPOINTS / "scene_scorer.pt")]
    assert "--supervised" not in argv["score transformer"]
    assert study_record(both)["study"]["supervised"] == ["supervised", "scene_scorer"]
    for bad in (["supervised", "supervised"], ["supervised", ""]):
        with pytest.raises(ValueError, match="study.supervised: expected distinct non-empty names"):
            dataclasses.replace(study.study, supervised=bad)
    with pytest.raises(ValueError, match=r"study.supervised\[1\]: expected a string"):
        dataclasses.replace(study.study, supervised=["supervised", 3])
    nosuch = dataclasses.replace(study, study=dataclasses.replace(study.study, supervised=["supervised", "nosuch"]))
    with pytest.raises(ValueError, match="study.supervised: no shipped checkpoint 'nosuch'"):
        check_study(nosuch)


@pytest.mark.parametrize("name", ["demo", "smallest", "experiment", "experiment-pilot", "experiment-deterministic"])
def test_presets_and_shipped_studies_hold_pasubio_as_their_one_entry_and_write_the_same_study_toml(name: str) -> None:
    study = load_study(name if name in PRESETS else ROOT / "attnimp_sumo" / "configs" / f"{name}.toml")
    s = study.study
    assert s.scenario == () and s.entries() == (ScenarioEntry(
        name="bologna-pasubio", path="builtin:bologna-pasubio", begin=s.pasubio_begin, end=s.pasubio_end,
        seeds=(s.seed,), split="test"),)
    # A folder made before scenario entries existed holds no `scenario` key: it still resumes.
    assert "scenario" not in study_record(study)["study"]


def test_the_shipped_my_city_study_is_runnable_as_it_is() -> None:
    study = load_study(ROOT / "attnimp_sumo" / "configs" / "my-city.toml")
    s = study.study
    assert not s.suite_preset and not s.pasubio
    assert [(e.name, e.path, e.seeds, e.split) for e in s.entries()] == [
        ("my-city", "builtin:bologna-pasubio", (1, 2), "test")]
    assert [st.name for st in plan(study, Path("/nonexistent"))] == ["import my-city"]


# --------------------------------------------------- a config checked up front, and a change that resumes


def _faked_study(tmp_path: Path, study: Study) -> Path:
    """A study folder whose stages all ran (their outputs exist), its study.toml written by ``study``."""
    from attnimp_sumo.common.config import write_config

    w = tmp_path.resolve() / "w"
    _stub_scenarios(w, study)
    write_config(w / "study.toml", study_record(study))
    for st in plan(study, w) + later_stages(study, w):
        if st.output.suffix:
            st.output.parent.mkdir(parents=True, exist_ok=True)
            st.output.write_text("done")
        else:  # a finished stage's folder holds something (an empty one is a stage killed before it wrote)
            st.output.mkdir(parents=True, exist_ok=True)
            (st.output / "done").write_text("done")
    return w


def _with(base: Study, **kw) -> Study:
    return dataclasses.replace(base, study=dataclasses.replace(base.study, **kw))


def test_a_change_that_reaches_only_the_report_resumes_and_one_that_reaches_a_finished_stage_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from attnimp_sumo import pipeline

    base = PRESETS["smallest"]
    w = _faked_study(tmp_path, base)
    ran: list[list[tuple[str, bool]]] = []
    monkeypatch.setattr(pipeline, "_run_all", lambda stages, *a: ran.append([(s.name, s.resumes_itself) for s in stages]))
    run_study(_with(base, bootstrap=77), w)  # the report only: it is made again
    assert ("report", True) in ran[-1] and ("dataset", False) in ran[-1]
    assert "bootstrap = 77" in (w / "study.toml").read_text()
    with pytest.raises(ValueError, match="'counterfactual', which already ran"):
        run_study(_with(base, bootstrap=77, scenes_per_run=3), w)
    shutil.rmtree(w / "counterfactuals")  # not run yet: a change that reaches it resumes
    run_study(_with(base, bootstrap=77, scenes_per_run=3), w)
    assert ("counterfactual", True) in ran[-1]
    with pytest.raises(ValueError, match="'dataset', which already ran"):
        run_study(dataclasses.replace(base, scene=dataclasses.replace(base.scene, radius=50.0)), w)


@pytest.mark.parametrize("line", ["bootstrap = nan", "scenes_per_run = 3.5", "pasubio_end = inf",
                                  "bootstrap = \"many\"", "workers = true"])
def test_a_study_value_of_the_wrong_type_or_not_finite_is_refused_when_loaded(line: str, tmp_path: Path) -> None:
    toml = tmp_path / "s.toml"
    toml.write_text(f"[study]\nsuite_preset = \"demo\"\npasubio = false\n{line}\n")
    key = line.split(" =")[0]
    with pytest.raises(ValueError, match=f"study.{key}: expected") as e:
        load_study(toml)
    assert "\n" not in str(e.value)
    toml.write_text("[study]\nsuite_preset = \"demo\"\npasubio = false\n[sampling]\nwarmup = nan\n")
    with pytest.raises(ValueError, match="sampling.warmup: expected a finite number"):
        load_study(toml)


def test_two_checkpoints_of_one_name_are_refused_before_the_first_stage(tmp_path: Path) -> None:
    a, b = tmp_path / "a" / "best.pt", tmp_path / "b" / "best.pt"
    for p in (a, b):
        p.parent.mkdir()
        shutil.copyfile(SHIPPED_CHECKPOINTS / "lanegcn.pt", p)
    study = _with(PRESETS["smallest"], checkpoints=(str(a), str(b)))
    with pytest.raises(ValueError, match="both named 'best'"):
        run_study(study, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # a -cf checkpoint beside its base kind: two names, two scores files
    study = _with(PRESETS["smallest"], checkpoints=("lanegcn", "lanegcn-cf"))
    _stub_scenarios(tmp_path / "w", study)
    names = [st.name for st in later_stages(study, tmp_path / "w")]
    assert "score lanegcn" in names and "score lanegcn-cf" in names
