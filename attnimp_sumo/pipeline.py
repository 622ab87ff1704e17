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
the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gzip
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
import xml.parsers.expat
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tomli_w

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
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
from attnimp_sumo.common.files import atomic_write_bytes, lock_folder, sha256_file
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.study_stages import JUDGED_FILE, StageTimes, readouts_plan, wait_rusage, write_judged

SHIPPED_CHECKPOINTS = Path(__file__).parent / "checkpoints"

#: An entry path ``builtin:<name>`` is a scenario shipped in ``sumo_scenarios/data/`` (``builtin:bologna-pasubio``).
BUILTIN = "builtin:"


@dataclasses.dataclass(frozen=True)
class Study:
    """A study config plus the stage configs it hands to ``attnimp simulate`` (one TOML file)."""

    study: StudyConfig = StudyConfig()
    sim: SimConfig = SimConfig()
    horizon: HorizonConfig = HorizonConfig()
    sampling: SamplingConfig = SamplingConfig()
    scene: SceneConfig = SceneConfig()
    counterfactual: CounterfactualConfig = CounterfactualConfig()

    def sections(self, *names: str) -> dict[str, object]:
        """The named sections (all by default), ready for ``write_config``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not names or f.name in names}


# The sections each stage's --config takes (a stage refuses sections it does not know).
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "simulate": ("sim", "horizon", "sampling"),
    "dataset": ("horizon", "scene"),
    "counterfactual": ("sim", "horizon", "scene", "sampling", "counterfactual"),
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
    """A study TOML: [study] (with its [[study.scenario]] entries) [sim] [horizon] [sampling] [scene] [counterfactual]; a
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


# ------------------------------------------------------------------------------------- scenario entries


def entry_source(entry: ScenarioEntry) -> tuple[str, Path]:
    """("sumocfg", the config) or ("folder", the scenario folder) an entry's path names; one ValueError
    line naming the entry and the path when it names neither."""
    where = f"study.scenario {entry.name!r}"
    if entry.path.startswith(BUILTIN):
        from sumo_scenarios import builtin_scenario_cfg

        try:
            return "sumocfg", builtin_scenario_cfg(entry.path[len(BUILTIN):])
        except ValueError as e:
            raise ValueError(f"{where}: path {entry.path!r}: {e}") from None
    p = Path(entry.path)
    if p.is_dir():
        if not (p / "scenario.toml").is_file():
            cfgs = sorted(p.glob("*.sumocfg"))
            hint = f"; to import its SUMO config give path = {str(cfgs[0])!r}" if cfgs else ""
            raise ValueError(f"{where}: {p}: not a scenario folder (no scenario.toml){hint}")
        return "folder", p
    if not p.is_file():
        raise ValueError(f"{where}: {p}: not found (expected a .sumocfg, a scenario folder or builtin:<name>)")
    return "sumocfg", p


class _Found(Exception):
    pass


def _scan_xml(path: Path, wanted: frozenset[str]) -> tuple[str | None, bool]:
    """(root element, whether an element named in ``wanted`` occurs) of an XML file (gzip allowed),
    reading only as far as needed (up to the root when ``wanted`` is empty)."""
    parser = xml.parsers.expat.ParserCreate()
    root: list[str] = []

    def start(tag: str, _attrs: dict[str, str]) -> None:
        if not root:
            root.append(tag)
        if not wanted or tag in wanted:
            raise _Found

    parser.StartElementHandler = start
    opener: Any = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 16), b""):
                parser.Parse(chunk, False)
            parser.Parse(b"", True)
    except _Found:
        return root[0], True
    return (root[0] if root else None), False


#: The elements that put a vehicle into a simulation (a route file with none drives nothing); an
#: ``<include>`` may bring some, so a file with one is never called empty.
VEHICLE_ELEMENTS = frozenset({"vehicle", "trip", "flow", "include"})


def check_entry(entry: ScenarioEntry) -> None:
    """Check one entry before anything runs: its .sumocfg or scenario folder exists, every file the config
    names (net-file, route-files, additional-files) exists, the net is a ``<net>``, the route and
    additional files are XML and hold at least one ``<vehicle>``, ``<trip>`` or ``<flow>``, and the time
    window is not empty. Raises one ValueError line naming the entry and the file."""
    where = f"study.scenario {entry.name!r}"
    kind, src = entry_source(entry)
    window: dict[str, Any] = {}
    if kind == "folder":
        from sumo_scenarios.folder import SUMOCFG, read_manifest

        try:
            window = dict(read_manifest(src)["scenario"])
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        cfg = src / SUMOCFG
        if not cfg.is_file():
            raise ValueError(f"{where}: {cfg}: not found (a scenario folder holds {SUMOCFG} and scenario.toml)")
    else:
        cfg = src
    try:
        inputs, cfg_time = _sumocfg_inputs(cfg)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    files: list[tuple[str, Path]] = []
    for field in ("net-file", "route-files", "additional-files"):
        for rel, f in inputs[field]:
            if not f.is_file():
                raise ValueError(f"{where}: {cfg}: {field} {rel!r} does not exist ({f})")
            if kind == "folder" and not f.resolve().is_relative_to(src.resolve()):
                raise ValueError(f"{where}: {cfg}: {field} {rel!r} lies outside the scenario folder ({f}); give "
                                 f"path = {str(cfg)!r} to import the config with its files")
            files.append((field, f))
    found = False
    for field, f in files:  # the net's root element; the route and additional files up to a first vehicle
        try:
            root, found = _scan_xml(f, frozenset() if field == "net-file" else VEHICLE_ELEMENTS)
        except (xml.parsers.expat.ExpatError, OSError, EOFError) as e:
            raise ValueError(f"{where}: {f}: {field} of {cfg.name} is not valid XML ({e})") from None
        if field == "net-file":
            if root != "net":
                raise ValueError(f"{where}: {f}: net-file of {cfg.name}: root element <{root}> is not a SUMO net "
                                 f"(expected <net>)")
            found = False
        elif found:
            break
    if not found:
        names = ", ".join(f.name for field, f in files if field != "net-file") or "none"
        raise ValueError(f"{where}: {cfg}: no <vehicle>, <trip> or <flow> in its route-files or additional-files "
                         f"({names}): nothing would drive")
    if kind == "sumocfg":  # plain seconds only; other forms (h:m:s, end -1) are the importer's to read
        for key in ("begin", "end"):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                t = float(cfg_time[key])
                if t >= 0:
                    window[key] = t
    begin = entry.begin if entry.begin is not None else window.get("begin", 0.0)
    end = entry.end if entry.end is not None else window.get("end")
    if end is not None and not float(end) > float(begin):
        raise ValueError(f"{where}: {cfg}: end {end} s is not after begin {begin} s")


def _sumocfg_inputs(cfg: Path) -> tuple[dict[str, list[tuple[str, Path]]], dict[str, str]]:
    """{net-file, route-files, additional-files: [(entry as written, resolved path)]} and the <time> options
    of a .sumocfg, read by the importer's own parser (so what is checked here is what it will copy)."""
    from sumo_scenarios.importer import parse_sumocfg

    parsed = parse_sumocfg(cfg)
    return ({k: list(parsed.files.get(k, [])) for k in ("net-file", "route-files", "additional-files")},
            dict(parsed.time))


def check_scenarios(study: Study) -> None:
    """Check every scenario entry of the study (:func:`check_entry`), the Pasubio shorthand's included."""
    for e in study.study.entries():
        check_entry(e)


def set_split(folder: Path, split: str) -> None:
    """Record ``split`` in a scenario folder's ``scenario.toml`` (idempotent; ``attnimp scenarios import``
    writes "test"). The file holds no hash of itself, so the folder's [files] stay valid."""
    p = folder / "scenario.toml"
    data = tomllib.loads(p.read_text(encoding="utf-8"))
    if data.get("scenario", {}).get("split") != split:
        data["scenario"]["split"] = split
        atomic_write_bytes(p, tomli_w.dumps(data).encode())


def _set_time(cfg: Path, begin: float | None, end: float | None) -> None:
    """Set ``<time><begin>``/``<end>`` of a .sumocfg (only the given ones)."""
    root = ET.parse(cfg).getroot()
    t = root.find("time")
    if t is None:
        t = ET.SubElement(root, "time")
    for key, short, value in (("begin", "b", begin), ("end", "e", end)):
        if value is None:
            continue
        for old in t.findall(short):
            t.remove(old)
        el = t.find(key)
        if el is None:
            el = ET.SubElement(t, key)
        el.text = None
        el.set("value", repr(float(value)))
    ET.ElementTree(root).write(cfg, encoding="UTF-8", xml_declaration=True)


def copy_scenario_folder(src: Path, out: Path, entry: ScenarioEntry) -> None:
    """A scenario folder entry into ``out`` as it is: its scenario.toml, its scenario.sumocfg, the files that
    names and the files its [files] lists, byte for byte; then the entry's name and split (and begin / end
    when the entry gives them, in scenario.toml and scenario.sumocfg) are set. ``out`` appears complete."""
    from sumo_scenarios.folder import MANIFEST, SUMOCFG, StagingDir

    data = tomllib.loads((src / MANIFEST).read_text(encoding="utf-8"))
    inputs, _ = _sumocfg_inputs(src / SUMOCFG)
    names = {MANIFEST, SUMOCFG, *data.get("files", {})}
    names |= {str(p.resolve().relative_to(src.resolve())) for field in inputs.values() for _, p in field}
    with StagingDir(out) as tmp:
        for name in sorted(names):
            if (src / name).is_file():
                (tmp / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src / name, tmp / name)
        sc = data["scenario"]
        sc["name"], sc["split"] = entry.name, entry.split
        if entry.begin is not None or entry.end is not None:
            _set_time(tmp / SUMOCFG, entry.begin, entry.end)
            sc.update({k: float(v) for k, v in (("begin", entry.begin), ("end", entry.end)) if v is not None})
            data.setdefault("files", {})[SUMOCFG] = sha256_file(tmp / SUMOCFG)
        (tmp / MANIFEST).write_bytes(tomli_w.dumps(data).encode())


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


# ------------------------------------------------------------------------------------------------ stages


class StageFailed(RuntimeError):
    """A stage's ``attnimp`` process exited with an error (it printed its own one-line message)."""


@dataclasses.dataclass
class Stage:
    """One step of the chain: a name, the folder or file whose existence means it is done, its argv.

    ``resumes_itself``: the stage resumes inside itself (the counterfactual runner), so it always runs
    and a finished one returns at once. ``group``: consecutive stages of one non-empty group are
    independent of each other and may run at the same time. ``action``: done in this process instead of
    an ``attnimp`` subprocess (``argv`` then only describes it, for the log). ``finish``: an idempotent step
    run after the stage, whether it ran or was skipped. Stages with either are never grouped. ``background``:
    the stage starts when reached and the following stages run beside it (the counterfactual stage needs
    the runs, not the scores); a stage with ``after_background`` (the report) waits for it.
    """

    name: str
    output: Path
    argv: list[str]
    resumes_itself: bool = False
    group: str = ""
    action: Callable[[], None] | None = None
    finish: Callable[[], None] | None = None
    background: bool = False  # started when reached, runs while the next stages run (never grouped)
    after_background: bool = False  # waits for every background stage before it starts

    def __post_init__(self) -> None:
        if self.group and (self.action or self.finish):
            raise ValueError(f"stage {self.name!r}: a stage with an action or a finish step cannot be grouped")


def checkpoint_path(name: str) -> Path:
    p = Path(name)
    if p.suffix == ".pt":
        if not p.is_file():
            raise ValueError(f"{p}: checkpoint not found")
        return p
    shipped = SHIPPED_CHECKPOINTS / f"{name}.pt"
    if not shipped.is_file():
        raise ValueError(f"study.checkpoints: no shipped checkpoint {name!r} (expected {shipped})")
    return shipped


def plan(study: Study, work: Path) -> list[Stage]:
    """The first stages of a study: the suite, then every entry's scenario folder (later stages read them)."""
    s = study.study
    work = work.resolve()
    scen = work / "scenarios"
    stages: list[Stage] = []
    if s.suite_preset:
        stages.append(Stage("scenarios", scen / "suite", ["scenarios", "suite", "--preset", s.suite_preset, "--out",
                                                           str(scen / "suite")]))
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


def scenario_dirs(work: Path, study: Study) -> list[Path]:
    """The scenario folders a study simulates (after the scenario stages ran)."""
    return list(dict.fromkeys(d for d, _, _ in study_runs(study, work)))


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
    if s.readouts != "all":  # the scenes the counterfactual stage judges get every read-out, the rest s.readouts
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
        extra = ["--supervised", str(checkpoint_path(s.supervised))] if s.supervised and i == 0 and not train else []
        if s.readouts != "all":
            extra += ["--readouts", s.readouts, "--judged", str(judged)]
        stages.append(Stage(f"score {name}", out, ["score", "--checkpoint", str(ck), "--dataset", str(dataset),
                                                    "--out", str(out), "--threads", "1", *extra], group="score"))
    report = work / "report"
    rep_argv = ["report", "--counterfactuals", str(cf), "--out", str(report), "--bootstrap", str(s.bootstrap),
                "--dataset", str(dataset)]
    for sc in scores:
        rep_argv += ["--scores", str(sc)]
    if s.external:  # docs/av2.md: the export, every predictor on it (shipped and external), into the report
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
                                                                   "--no-progress"], group="predict"))
        for i, spec in enumerate(s.external):
            files.append(ext / f"external-{i}-{_slug(spec.rpartition(':')[2])}.parquet")
            stages.append(Stage(f"run-external {spec}", files[-1], ["run-external", str(export), "--model", spec,
                                                                   "--out", str(files[-1])]))
        rep_argv += ["--export", str(export)] + [a for f in files for a in ("--external", str(f))]
    stages.append(Stage("report", report / "index.html", rep_argv, after_background=True))
    return stages


def _run(stage: Stage, log: Callable[[str], None], times: StageTimes | None = None) -> None:
    if stage.output.exists() and not stage.resumes_itself:
        log(f"[skip] {stage.name}: {stage.output} exists")
    elif stage.action is not None:
        log(f"[run ] {stage.name}: {' '.join(stage.argv)}")
        t, c = time.perf_counter(), time.process_time()
        stage.action()
        _done(stage, time.process_time() - c, time.perf_counter() - t, log, times)
    else:
        log(f"[run ] {stage.name}: attnimp {' '.join(stage.argv)}")
        t = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "attnimp_sumo", *stage.argv], preexec_fn=die_with_parent)
        try:
            cpu = wait_rusage(proc)
        except BaseException:
            proc.terminate()
            proc.wait()
            raise
        if proc.returncode != 0:
            raise StageFailed(f"stage {stage.name!r} failed (exit {proc.returncode}; its own message is above); "
                              f"rerun the same command to resume after fixing it")
        _done(stage, cpu or 0.0, time.perf_counter() - t, log, times)
    if stage.finish is not None:
        stage.finish()


def _done(stage: Stage, cpu: float, wall: float, log: Callable[[str], None], times: StageTimes | None) -> None:
    log(f"[done] {stage.name} in {wall:.1f} s (CPU {cpu:.1f} s)")
    if times is not None:
        times.record(stage.name, cpu, wall, add=stage.resumes_itself)


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")


def _run_side_by_side(stages: list[Stage], at_once: int, logs: Path, log: Callable[[str], None],
                      times: StageTimes | None = None) -> None:
    """Run independent stages ``at_once`` at a time, each child's output to ``logs/<stage>.log``; when one
    fails the others still finish (their outputs stay valid), then StageFailed names it with its last words."""
    todo = []
    for st in stages:
        if st.output.exists() and not st.resumes_itself:
            log(f"[skip] {st.name}: {st.output} exists")
        else:
            todo.append(st)
    if len(todo) <= 1 or at_once <= 1:
        for st in todo:
            _run(st, log, times)
        return
    logs.mkdir(parents=True, exist_ok=True)
    running: dict[subprocess.Popen, tuple[Stage, float, Path]] = {}
    failed: list[tuple[Stage, int, Path]] = []
    queue = list(todo)
    try:
        _drive(queue, running, failed, at_once, logs, log, times)
    finally:  # interrupted: no orphaned stage keeps running
        for proc in running:
            proc.terminate()
        for proc in running:
            proc.wait()
    if failed:
        st, rc, path = failed[0]
        tail = path.read_text(errors="replace").replace("\r", "\n").strip().splitlines()[-1:] or [""]
        print(tail[0], file=sys.stderr)
        raise StageFailed(f"stage {st.name!r} failed (exit {rc}; its own message is above and in {path}); "
                          f"rerun the same command to resume after fixing it")


def _start_logged(st: Stage, logs: Path, log: Callable[[str], None], how: str) -> tuple[subprocess.Popen, Path]:
    path = logs / f"{_slug(st.name)}.log"
    log(f"[run ] {st.name} ({how}; log {path}): attnimp {' '.join(st.argv)}")
    with path.open("wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "attnimp_sumo", *st.argv], preexec_fn=die_with_parent, stdout=fh,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return proc, path


def _drive(queue: list[Stage], running: dict[subprocess.Popen, tuple[Stage, float, Path]],
           failed: list[tuple[Stage, int, Path]], at_once: int, logs: Path, log: Callable[[str], None],
           times: StageTimes | None = None) -> None:
    """Start queued stages while fewer than ``at_once`` run; collect finished ones until none is left."""
    while queue or running:
        while queue and len(running) < at_once:
            st = queue.pop(0)
            proc, path = _start_logged(st, logs, log, "side by side")
            running[proc] = (st, time.perf_counter(), path)
        time.sleep(0.2)
        for proc in list(running):
            cpu = wait_rusage(proc, block=False)
            if cpu is None:
                continue
            st, t0, path = running.pop(proc)
            if proc.returncode == 0:
                _done(st, cpu, time.perf_counter() - t0, log, times)
            else:
                failed.append((st, proc.returncode, path))


def _run_all(stages: list[Stage], at_once: int, logs: Path, log: Callable[[str], None],
             times: StageTimes | None = None) -> None:
    """Run stages in order; consecutive stages of one group side by side; a background stage beside the
    stages after it, until one that waits for it (or the end)."""
    background: list[tuple[subprocess.Popen, Stage, float, Path]] = []
    try:
        i = 0
        while i < len(stages):
            j = i + 1
            if stages[i].after_background:
                _wait_background(background, log, times)
            if stages[i].background:
                st = stages[i]
                if st.output.exists() and not st.resumes_itself:
                    log(f"[skip] {st.name}: {st.output} exists")
                else:
                    logs.mkdir(parents=True, exist_ok=True)
                    proc, path = _start_logged(st, logs, log, "in the background")
                    background.append((proc, st, time.perf_counter(), path))
            elif stages[i].group:
                while j < len(stages) and stages[j].group == stages[i].group:
                    j += 1
                _run_side_by_side(stages[i:j], at_once, logs, log, times)
            else:
                _run(stages[i], log, times)
            i = j
        _wait_background(background, log, times)
    finally:  # interrupted or a stage failed: no orphaned background stage keeps running
        for proc, *_ in background:
            proc.terminate()
        for proc, *_ in background:
            wait_rusage(proc)


def _wait_background(background: list[tuple[subprocess.Popen, Stage, float, Path]], log: Callable[[str], None],
                     times: StageTimes | None) -> None:
    while background:
        proc, st, t0, path = background[0]
        cpu = wait_rusage(proc)
        background.pop(0)
        if proc.returncode != 0:
            tail = path.read_text(errors="replace").replace("\r", "\n").strip().splitlines()[-1:] or [""]
            print(tail[0], file=sys.stderr)
            raise StageFailed(f"stage {st.name!r} failed (exit {proc.returncode}; its own message is above and in "
                              f"{path}); rerun the same command to resume after fixing it")
        _done(st, cpu or 0.0, time.perf_counter() - t0, log, times)


def check_study(study: Study, train: bool = False) -> None:
    """Everything about a study that can be checked before a stage runs: every scenario entry
    (:func:`check_scenarios`), without ``train`` every checkpoint, and the benchmark protocol's map rule
    (:func:`check_networks`). One ValueError line each."""
    check_scenarios(study)
    if study.study.external and not study.counterfactual.record_agents:
        raise ValueError("study.external: the Argoverse 2 export needs every agent's future in every branch; add "
                         "[counterfactual] record_agents = true")
    if not train:
        check_scorer_names(study.study.checkpoints)
        for c in study.study.checkpoints:
            checkpoint_path(c)
    if study.study.supervised:
        checkpoint_path(study.study.supervised)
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
    if study.study.supervised and not train:
        ckpts.append(checkpoint_path(study.study.supervised))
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
        f"[plan]   score ({', '.join(ckpts)}): {readouts_plan(s.readouts, per_run)}",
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
        if not output.exists() or now.get(name, (None, made_of))[1] == made_of:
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
    if s.supervised:
        files[Path(s.supervised).stem] = checkpoint_path(s.supervised)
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


def _without_empty_entries(data: dict[str, Any]) -> dict[str, Any]:
    # A default [counterfactual] is not written either: folders made before the section existed still resume.
    if data.get("counterfactual") in (None, to_dict(CounterfactualConfig())):
        data = {k: v for k, v in data.items() if k != "counterfactual"}
    sec = data.get("study")
    if isinstance(sec, dict) and sec.get("scenario") == []:
        sec = {k: v for k, v in sec.items() if k != "scenario"}
        data = {**data, "study": sec}
    if isinstance(sec, dict) and sec.get("supervised") == "":  # folders made before the option existed resume
        sec = {k: v for k, v in sec.items() if k != "supervised"}
        data = {**data, "study": sec}
    if isinstance(sec, dict) and sec.get("readouts") == "report":  # the default: folders made before it resume
        sec = {k: v for k, v in sec.items() if k != "readouts"}
        data = {**data, "study": sec}
    if isinstance(sec, dict) and sec.get("external") == []:  # likewise for [study] external
        sec = {k: v for k, v in sec.items() if k != "external"}
        data = {**data, "study": sec}
    if isinstance(sec, dict) and sec.get("shared_maps") is False:  # likewise for [study] shared_maps
        data = {**data, "study": {k: v for k, v in sec.items() if k != "shared_maps"}}
    return data
