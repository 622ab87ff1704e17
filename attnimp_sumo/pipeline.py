"""The whole study as a chain of ``attnimp`` stages: scenarios -> simulate -> dataset -> (train) -> score
-> counterfactual -> report. Used by ``attnimp demo`` and ``attnimp experiment``.

Each stage runs as its own ``attnimp`` subprocess. That keeps docs/DESIGN.md's split by construction: the
processes that fork SUMO never hold torch, and the scorer never holds libsumo. Every stage writes its
outputs atomically, so a stage whose output exists is complete and is skipped on a rerun: a killed
study resumes where it stopped (the counterfactual stage also resumes inside itself, per task).
Independent single-core stages (the simulation runs, the scorers of several checkpoints) run side by
side, up to ``study.workers`` at a time, each logging to ``logs/<stage>.log`` of the study folder.

Scenarios: the generated suite (``[study] suite_preset``; "" = none) and the scenario entries
(``[[study.scenario]]``, :class:`attnimp_sumo.common.config.ScenarioEntry`; ``pasubio = true`` is a
shorthand for the embedded Bologna Pasubio's entry). An entry's ``.sumocfg`` is imported (``attnimp
scenarios import``) and a scenario folder copied as it is into ``scenarios/<name>``, with the entry's name
and split in its ``scenario.toml``; each of its seeds is one run (``runs/<name>``, ``runs/<name>-s<seed>``
with several), and the runs flow through the same later stages as the suite's. Every entry is checked
before anything is written (:func:`check_scenarios`): the files its config names exist, the net is a
``<net>``, its route and additional files hold vehicles; each problem is one line naming the entry and
the file."""

from __future__ import annotations

import dataclasses
import functools
import os
import subprocess
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tomli_w

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    ReportConfig,
    SamplingConfig,
    ScenarioEntry,
    SceneConfig,
    SimConfig,
    StudyConfig,
    from_dict,
    read_config,
    read_toml,
    to_dict,
    write_config,
)
from attnimp_sumo.common.files import atomic_write_bytes, lock_folder
from attnimp_sumo.entries import (
    BUILTIN,
    _sumocfg_inputs,
    check_entry,
    copy_scenario_folder,
    entry_source,
    set_split,
)
from attnimp_sumo.stages import Stage, StageFailed, _run_all, _slug, output_complete  # noqa: F401 - StageFailed: the study's error
from attnimp_sumo.study_stages import JUDGED_FILE, StageTimes, readouts_plan, write_judged

SHIPPED_CHECKPOINTS = Path(__file__).parent / "checkpoints"


@dataclasses.dataclass(frozen=True)
class Study:
    """A study config plus the stage configs it hands to ``attnimp simulate`` (one TOML file)."""

    study: StudyConfig = StudyConfig()
    sim: SimConfig = SimConfig()
    horizon: HorizonConfig = HorizonConfig()
    sampling: SamplingConfig = SamplingConfig()
    scene: SceneConfig = SceneConfig()
    counterfactual: CounterfactualConfig = CounterfactualConfig()
    report: ReportConfig = ReportConfig()  # the report stage's [report] (headline attention chosen on val, ...)

    def sections(self, *names: str) -> dict[str, object]:
        """The named sections (all by default), ready for ``write_config``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not names or f.name in names}


# The sections each stage's --config takes (a stage refuses sections it does not know).
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "simulate": ("sim", "horizon", "sampling"),
    "dataset": ("horizon", "scene"),
    "counterfactual": ("sim", "horizon", "scene", "sampling", "counterfactual"),
    "report": ("report",),
}


PRESETS: dict[str, Study] = {
    # `attnimp demo`: about a hundred scenes in about ten minutes on 2 cores.
    "demo": Study(
        study=StudyConfig(),
        sampling=SamplingConfig(warmup=60.0, spacing=30.0, egos_per_t0=3, min_ego_separation=120.0),
    ),
    # `attnimp demo --smallest`: the whole chain on a handful of scenes (CI runs this).
    "smallest": Study(
        study=StudyConfig(suite_preset="demo", splits=("test",), pasubio_begin=0.0, pasubio_end=200.0, scenes_per_run=2,
                          checkpoints=("lanegcn",), bootstrap=50),
        sampling=SamplingConfig(warmup=60.0, spacing=30.0, egos_per_t0=2, min_ego_separation=120.0),
    ),
}


def load_study(path: str | Path) -> Study:
    """A study TOML: [study] (with its [[study.scenario]] entries) [sim] [horizon] [sampling] [scene] [counterfactual]
    [report]; a
    preset name is also accepted. Entry paths are relative to the TOML's folder (resolved here), and every
    entry is checked (:func:`check_scenarios`): a bad one is one ValueError line."""
    if str(path) in PRESETS:
        return PRESETS[str(path)]
    if "scenario" in read_toml(path):
        raise ValueError(f"{path}: scenario entries belong to [study]: write each as [[study.scenario]], "
                         f"not [[scenario]]")
    data = read_config(path, tuple(f.name for f in dataclasses.fields(Study)))
    try:
        kwargs = {f.name: from_dict(type(f.default), data.get(f.name, {}), f.name) for f in dataclasses.fields(Study)}
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    study = Study(**kwargs)
    base = Path(path).absolute().parent
    entries = tuple(dataclasses.replace(e, path=str(_entry_path(base, e.path))) for e in study.study.scenario)
    external = tuple(_external_spec(base, x) for x in study.study.external)
    study = dataclasses.replace(study, study=dataclasses.replace(study.study, scenario=entries, external=external))
    check_scenarios(study)
    return study


def _external_spec(base: Path, spec: str) -> str:
    """``file.py:attr`` relative to the study TOML's folder made absolute; ``module:attr`` as it is."""
    mod, _, attr = spec.rpartition(":")
    return f"{(base / mod).resolve()}:{attr}" if mod.endswith(".py") else spec


def _entry_path(base: Path, path: str) -> str | Path:
    if path.startswith(BUILTIN):
        return path
    p = Path(path).expanduser()
    return Path(os.path.normpath(p if p.is_absolute() else base / p))


def check_scenarios(study: Study) -> None:
    """Check every scenario entry of the study (:func:`check_entry`), the Pasubio shorthand's included."""
    for e in study.study.entries():
        check_entry(e)


def entry_stage(entry: ScenarioEntry, out: Path, label: str = "") -> Stage:
    """The stage that puts an entry's scenario folder at ``out``: ``attnimp scenarios import`` of its
    .sumocfg (then its split is recorded), or the copy of its scenario folder."""
    kind, src = entry_source(entry)
    label = label or entry.name
    if kind == "folder":
        return Stage(f"copy {label}", out, ["copy", str(src), "to", str(out)],
                     action=functools.partial(copy_scenario_folder, src, out, entry))
    argv = ["scenarios", "import", str(src), "--out", str(out), "--name", entry.name]
    if entry.begin is not None:
        argv += ["--begin", repr(entry.begin)]
    if entry.end is not None:
        argv += ["--end", repr(entry.end)]
    return Stage(f"import {label}", out, argv, finish=functools.partial(set_split, out, entry.split))


def checkpoint_path(name: str, entry: str = "study.checkpoints") -> Path:
    """A shipped checkpoint's name or a .pt path -> its file; ``entry`` names the config entry in the error."""
    p = Path(name)
    if p.suffix == ".pt":
        if not p.is_file():
            raise ValueError(f"{entry}: {p}: checkpoint not found")
        return p
    shipped = SHIPPED_CHECKPOINTS / f"{name}.pt"
    if not shipped.is_file():
        raise ValueError(f"{entry}: no shipped checkpoint {name!r} (expected {shipped})")
    return shipped


def plan(study: Study, work: Path) -> list[Stage]:
    """The first stages of a study: the suite, then every entry's scenario folder (later stages read them)."""
    s = study.study
    work = work.resolve()
    scen = work / "scenarios"
    stages: list[Stage] = []
    if s.suite_preset:
        # only the splits the study runs (a test-tier study generates no training map), two at a time
        stages.append(Stage("scenarios", scen / "suite", ["scenarios", "suite", "--preset", s.suite_preset, "--out",
                                                           str(scen / "suite"), "--splits", ",".join(s.splits),
                                                           "--workers", str(s.workers or os.cpu_count() or 1)]))
    for i, e in enumerate(s.entries()):
        stages.append(entry_stage(e, scen / e.name, "pasubio" if s.pasubio and i == 0 else e.name))
    return stages


def study_runs(study: Study, work: Path) -> list[tuple[Path, int, str]]:
    """(scenario folder, seed, run folder name) of every run, after the first stages ran: the suite's
    scenarios of ``[study] splits`` (sorted, ``[study] seed``), then every entry's seeds in order."""
    s = study.study
    scen = work.resolve() / "scenarios"
    out: list[tuple[Path, int, str]] = []
    if s.suite_preset:
        for toml_path in sorted((scen / "suite").glob("*/scenario.toml")):
            split = read_toml(toml_path).get("scenario", {}).get("split", "test")
            if split in s.splits:
                out.append((toml_path.parent, s.seed, toml_path.parent.name))
    for e in s.entries():
        d = scen / e.name
        if not (d / "scenario.toml").is_file():
            raise ValueError(f"{d}: the scenario folder of study.scenario {e.name!r} is missing after its stage ran")
        out += [(d, seed, run) for seed, run in e.runs()]
    return out


def later_stages(study: Study, work: Path, train: bool = False) -> list[Stage]:
    """Stages whose argv depends on the scenario folders the first stages wrote."""
    s = study.study
    work = work.resolve()
    cfgs = {name: work / "stage-configs" / f"{name}.toml" for name in STAGE_SECTIONS}
    runs = work / "runs"
    stages: list[Stage] = []
    run_dirs = []
    for d, seed, name in study_runs(study, work):
        run = runs / name
        run_dirs.append(run)
        end = read_toml(d / "scenario.toml")["scenario"].get("end")
        argv = ["simulate", str(d), "--seed", str(seed), "--config", str(cfgs["simulate"]), "--out", str(run)]
        if end is not None:
            argv += ["--end", repr(float(end))]
        stages.append(Stage(f"simulate {name}", run, argv, group="simulate"))
    judged = work / JUDGED_FILE
    if s.readouts != "all" or s.score_scenes == "judged":
        # the scenes the counterfactual stage judges get every read-out, the rest s.readouts (or no score)
        stages.append(Stage("judged scenes", judged, ["(in process) write", str(judged)],
                            action=lambda: write_judged(judged, run_dirs, s.scenes_per_run)))
    cf = work / "counterfactuals"
    cf_argv = ["counterfactual", *map(str, run_dirs), "--out", str(cf), "--config", str(cfgs["counterfactual"])]
    if s.scenes_per_run:
        cf_argv += ["--scenes", str(s.scenes_per_run)]
    if s.workers:
        cf_argv += ["--workers", str(s.workers)]
    # It needs the runs only: it re-simulates while the dataset is built and the scenes are scored.
    stages.append(Stage("counterfactual", cf, cf_argv, resumes_itself=True, background=True))
    dataset = work / "dataset"
    stages.append(Stage("dataset", dataset, ["dataset", "build", *map(str, run_dirs), "--out", str(dataset),
                                             "--config", str(cfgs["dataset"])]))
    # Torch stages run on one thread: with a second thread on 2 shared cores they were up to 5x slower.
    ckpts: list[tuple[str, Path]] = []
    if train:
        tr = work / "train"
        stages.append(Stage("train", tr / "best.pt", ["train", "--config", s.train_config, "--dataset",
                                                       str(dataset), "--out", str(tr), "--threads", "1"]))
        ckpts.append(("trained", tr / "best.pt"))
    else:
        ckpts = [(Path(c).stem, checkpoint_path(c)) for c in s.checkpoints]
    scores = []
    for i, (name, ck) in enumerate(ckpts):
        out = work / f"scores-{name}.parquet"
        scores.append(out)
        extra = ([x for sup in s.supervised_scorers for x in ("--supervised", str(checkpoint_path(sup)))]
                 if i == 0 and not train else [])
        if s.score_scenes == "judged":
            extra += ["--scenes-file", str(judged)]
        elif s.readouts != "all":
            extra += ["--readouts", s.readouts, "--judged", str(judged)]
        stages.append(Stage(f"score {name}", out, ["score", "--checkpoint", str(ck), "--dataset", str(dataset),
                                                    "--out", str(out), "--threads", "1", *extra], group="score"))
    report = work / "report"
    rep_argv = ["report", "--counterfactuals", str(cf), "--out", str(report), "--bootstrap", str(s.bootstrap),
                "--dataset", str(dataset), "--config", str(cfgs["report"])]
    for sc in scores:
        rep_argv += ["--scores", str(sc)]
    if s.exports:  # docs/av2.md: the export, every predictor on it (shipped and external), into the report
        export, ext = work / "export", work / "external"
        ex_argv = ["export-av2", str(work), "--out", str(export), "--no-progress"]
        # it reads the study's counterfactuals too: it waits for the background counterfactual stage
        stages.append(Stage("export-av2", export, ex_argv + (["--workers", str(s.workers)] if s.workers else []),
                            after_background=True))
        files = []
        for name, ck in ckpts:
            files.append(ext / f"predict-{name}.parquet")
            stages.append(Stage(f"predict-av2 {name}", files[-1], ["predict-av2", str(export), "--checkpoint", str(ck),
                                                                   "--name", name, "--out", str(files[-1]),
                                                                   "--kinds", "robustness", "--no-progress"],
                                group="predict"))
        for i, spec in enumerate(s.external):
            files.append(ext / f"external-{i}-{_slug(spec.rpartition(':')[2])}.parquet")
            stages.append(Stage(f"run-external {spec}", files[-1], ["run-external", str(export), "--model", spec,
                                                                   "--out", str(files[-1])]))
        rep_argv += ["--export", str(export)] + [a for f in files for a in ("--external", str(f))]
    stages.append(Stage("report", report / "index.html", rep_argv, after_background=True))
    return stages


def check_study(study: Study, train: bool = False) -> None:
    """Everything about a study that can be checked before a stage runs: every scenario entry
    (:func:`check_scenarios`), without ``train`` every checkpoint, and the benchmark protocol's map rule
    (:func:`check_networks`). One ValueError line each."""
    check_scenarios(study)
    if study.study.exports and not study.counterfactual.record_agents:
        key = "study.external" if study.study.external else "study.robustness"
        raise ValueError(f"{key}: the Argoverse 2 export needs every agent's future in every branch; add "
                         "[counterfactual] record_agents = true")
    if not train:
        check_scorer_names(study.study.checkpoints)
        for c in study.study.checkpoints:
            checkpoint_path(c)
    for sup in study.study.supervised_scorers:
        checkpoint_path(sup, "study.supervised")
    check_networks(study, train)


def check_scorer_names(checkpoints: tuple[str, ...] | list[str]) -> None:
    """A study's scorers are named after their checkpoints (the stem: ``lanegcn-cf`` for
    ``lanegcn-cf.pt``), which name their scores files and the report's rows; two of one name are refused
    in one line, before the first stage runs."""
    seen: dict[str, str] = {}
    for c in checkpoints:
        name = Path(c).stem
        if name in seen:
            raise ValueError(f"study.checkpoints: {seen[name]!r} and {c!r} are both named {name!r} (a scorer, its "
                             f"scores file and its rows in the report are named after the checkpoint); rename one")
        seen[name] = c


def entry_net_file(entry: ScenarioEntry) -> Path:
    """The net file a scenario entry's config names (after :func:`check_entry`)."""
    kind, src = entry_source(entry)
    if kind == "folder":
        from sumo_scenarios.folder import SUMOCFG

        src = src / SUMOCFG
    nets = _sumocfg_inputs(src)[0]["net-file"]
    if not nets:
        raise ValueError(f"study.scenario {entry.name!r}: {src}: names no net-file")
    return nets[0][1]


def study_networks(study: Study) -> list[dict[str, Any]]:
    """(name, split, net_sha256) of every run a study simulates, known before anything runs: the suite's
    from the network registry (``sumo_scenarios/networks.json``), the entries' from their net files."""
    from sumo_scenarios import networks

    s = study.study
    rows: list[dict[str, Any]] = []
    if s.suite_preset:
        reg = networks.read_registry()
        if s.suite_preset not in reg:
            raise ValueError(f"study.suite_preset {s.suite_preset!r}: not in {networks.REGISTRY} (rebuild it with "
                             f"`attnimp scenarios networks --write`)")
        rows += [r for r in reg[s.suite_preset] if r["split"] in s.splits]
    for e in s.entries():
        sha = networks.file_network_sha256(entry_net_file(e))
        rows += [{"name": run, "split": e.split, "net_sha256": sha} for _, run in e.runs()]
    return rows


def check_networks(study: Study, train: bool = False) -> None:
    """Refuse a study that evaluates a run on a map it trains on, or on a map one of its shipped
    checkpoints was trained on (``checkpoints/PROVENANCE.json``), naming both runs (the benchmark protocol:
    a held-out run is on an unseen map)."""
    from attnimp_sumo.common.provenance import network_clashes

    if study.study.shared_maps:
        return
    ckpts = [] if train else [checkpoint_path(c) for c in study.study.checkpoints]
    if not train:
        ckpts += [checkpoint_path(sup) for sup in study.study.supervised_scorers]
    clashes = network_clashes(study_networks(study), ckpts)
    if clashes:
        more = f" (and {len(clashes) - 1} more)" if len(clashes) > 1 else ""
        raise ValueError(f"study: {clashes[0]}{more}; a held-out run must be on an unseen map (set [study] "
                         f"shared_maps = true to study held-out seeds or hours of a map you also train on)")


def run_study(study: Study, work: Path, *, train: bool = False, log: Callable[[str], None] = print) -> Path:
    """Run (or resume) every stage; returns the report's index.html. The study is checked first
    (:func:`check_study`): a bad one is refused before anything is written under ``work``."""
    check_study(study, train)
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    lock = lock_folder(work)  # a second live study on this folder is refused; a killed one's lock is taken over
    try:
        return _run_study(study, work, train, log)
    finally:
        os.close(lock)


def _run_study(study: Study, work: Path, train: bool, log: Callable[[str], None]) -> Path:
    cfg = work / "study.toml"
    wanted = study_record(study)
    rerun: set[str] = set()
    if cfg.exists():
        have = _without_empty_entries(read_toml(cfg))
        if have != tomllib.loads(tomli_w.dumps(wanted)):
            rerun = _resumable_change(have, study, work, train, cfg)
            write_config(cfg, wanted)  # the study this folder now holds
    else:
        write_config(cfg, wanted)
    _check_checkpoint_record(study, work, train)
    for name, sections in STAGE_SECTIONS.items():
        write_config(work / "stage-configs" / f"{name}.toml", study.sections(*sections))
    t = time.perf_counter()
    at_once = study.study.workers or os.cpu_count() or 1
    times = StageTimes(work)
    log(stage_plan_text(study, train))
    _run_all(plan(study, work), at_once, work / "logs", log, times)
    later = [dataclasses.replace(st, resumes_itself=True) if st.name in rerun else st
             for st in later_stages(study, work, train)]  # a report made with another config is made again
    _run_all(later, at_once, work / "logs", log, times)
    atomic_write_bytes(work / "study-time.txt", f"{time.perf_counter() - t:.1f} s\n".encode())
    log(f"[times] CPU time of each stage (also in {times.path}):\n{times.table()}")
    return work / "report" / "index.html"


def stage_plan_text(study: Study, train: bool = False) -> str:
    """The stage plan printed at the start of a study: what each stage processes, with which read-outs."""
    s = study.study
    entries = s.entries()
    runs = sum(len(e.runs()) for e in entries)
    where = (f"the {s.suite_preset!r} suite's scenarios of splits {list(s.splits)}" if s.suite_preset else "")
    if entries:
        where += (" and " if where else "") + f"{runs} run(s) of {len(entries)} scenario entr{'y' if len(entries) == 1 else 'ies'}"
    per_run = f"{s.scenes_per_run} per run" if s.scenes_per_run else "every branch point"
    ckpts = ["a model trained first"] if train else list(s.checkpoints)
    return "\n".join([
        "[plan] stages (scene counts are printed as each stage starts):",
        f"[plan]   simulate: one run per scenario and seed ({where}), recording the branch points",
        f"[plan]   counterfactual: re-simulates {per_run} ({'all' if not s.scenes_per_run else 'the judged'} "
        f"scenes) as soon as the runs exist, beside the dataset and score stages",
        "[plan]   dataset: one scene per branch point of every run",
        f"[plan]   score ({', '.join(ckpts)}): " + (f"only the judged scenes ({per_run}), every read-out"
                                                     if s.score_scenes == "judged" else readouts_plan(s.readouts, per_run)),
        *(["[plan]   export-av2: every judged scene and its perturbation sets (the removal sets re-simulated), "
           f"then predict-av2 ({', '.join(ckpts)}) on the factual and perturbed scenarios"
           + (f" and {len(s.external)} external model(s) on all of them" if s.external else "")]
          if s.exports else []),
        "[plan]   report: when the scores and the counterfactuals are both done",
    ])


#: Stages that are made again, rather than refused, when a changed config reaches them after they ran.
REMADE_ON_CHANGE = ("report",)


def stage_signatures(study: Study, work: Path, train: bool = False) -> dict[str, tuple[Path, str]]:
    """Every stage of the study that can be planned now: name -> (its output, what it is made from: its
    argv, its stage config's sections, its scenario entry). The later stages are left out while the
    scenario folders they need are missing."""
    work = work.resolve()
    s = study.study
    sigs: dict[str, tuple[Path, str]] = {}
    entries = list(s.entries())
    for st in plan(study, work):
        made_of: Any = st.argv
        if st.name != "scenarios" and entries:
            made_of = [st.argv, to_dict(entries.pop(0))]
        sigs[st.name] = (st.output, repr(made_of))
    try:
        later = later_stages(study, work, train)
    except ValueError:
        return sigs
    cfgs = {str(work / "stage-configs" / f"{n}.toml"): n for n in STAGE_SECTIONS}
    for st in later:
        used = [to_dict(study.sections(*STAGE_SECTIONS[cfgs[a]])) for a in st.argv if a in cfgs]
        sigs[st.name] = (st.output, repr([st.argv, used]))
    return sigs


def _resumable_change(have: dict[str, Any], study: Study, work: Path, train: bool, cfg: Path) -> set[str]:
    """The stages to make again when ``study`` differs from the one recorded in ``cfg`` (``have``): a change
    that reaches only stages not run yet, or the report, resumes; one that reaches a stage already run
    (its output exists) is refused in one line naming that stage."""
    try:
        old = Study(**{f.name: from_dict(type(f.default), have.get(f.name, {}), f.name)
                       for f in dataclasses.fields(Study)})
    except (ValueError, TypeError) as e:
        raise ValueError(f"{cfg}: this folder holds a study made with another config that this version cannot "
                         f"read ({e}); use another --out") from None
    before, now = stage_signatures(old, work, train), stage_signatures(study, work, train)
    rerun = set()
    for name, (output, made_of) in before.items():
        if not output_complete(output) or now.get(name, (None, made_of))[1] == made_of:
            continue
        if name in REMADE_ON_CHANGE:
            rerun.add(name)
            continue
        raise ValueError(f"{cfg}: this folder holds a study made with another config, and the change reaches "
                         f"the stage {name!r}, which already ran ({output}); use another --out (a change that "
                         f"reaches only stages not run yet, or the report, resumes)")
    return rerun


CHECKPOINTS_RECORD = "checkpoints.json"


def _check_checkpoint_record(study: Study, work: Path, train: bool) -> None:
    """Record the sha256 of every checkpoint file the study scores (``checkpoints.json``, with the code's
    version); a rerun whose files differ from the recorded ones is refused, naming both."""
    import json

    from attnimp_sumo import __version__
    from attnimp_sumo.common.provenance import check_recorded_checkpoints, checkpoint_shas

    if train:
        return
    s = study.study
    files = {Path(c).stem: checkpoint_path(c) for c in s.checkpoints}
    for sup in s.supervised_scorers:
        files[Path(sup).stem] = checkpoint_path(sup)
    now = checkpoint_shas(files)
    rec = work / CHECKPOINTS_RECORD
    payload = {"attnimp_sumo": __version__, "commit": _git_commit(), "sha256": now,
               "files": {k: str(v) for k, v in files.items()}}
    if rec.is_file():
        old = json.loads(rec.read_text(encoding="utf-8"))
        check_recorded_checkpoints(old.get("sha256", {}), now, str(work))
        if set(now) <= set(old.get("sha256", {})):
            return
        payload = {**old, "sha256": {**old.get("sha256", {}), **now},  # a checkpoint added to a resumed study
                   "files": {**old.get("files", {}), **payload["files"]}}
    atomic_write_bytes(rec, (json.dumps(payload, indent=1, sort_keys=True) + "\n").encode())


def _git_commit() -> str:
    """The commit of the code that runs, when it runs from a git checkout ("" otherwise)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return ""
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, timeout=10).stdout.strip()
    return out.stdout.strip() + ("+changes" if dirty and out.stdout.strip() else "")


def study_record(study: Study) -> dict[str, Any]:
    """The resolved study as written to ``study.toml`` of its folder. A study without scenario entries
    writes no ``scenario`` key, so its record is the one written before entries existed."""
    return _without_empty_entries(to_dict(study.sections()))


#: [study] options added after the first studies ran, at their defaults: not written to a study's
#: record, so folders made before each option existed still resume.
_LATER_STUDY_DEFAULTS: dict[str, Any] = {"scenario": [], "supervised": "", "readouts": "report", "external": [],
                                         "robustness": False, "shared_maps": False, "score_scenes": "all"}


def _without_empty_entries(data: dict[str, Any]) -> dict[str, Any]:
    # A default [counterfactual] or [report] is not written either, for the same reason.
    for name, default in (("counterfactual", CounterfactualConfig()), ("report", ReportConfig())):
        if data.get(name) in (None, to_dict(default)):
            data = {k: v for k, v in data.items() if k != name}
    sec = data.get("study")
    if isinstance(sec, dict):
        sec = {k: v for k, v in sec.items() if k not in _LATER_STUDY_DEFAULTS or v != _LATER_STUDY_DEFAULTS[k]}
        data = {**data, "study": sec}
    return data
