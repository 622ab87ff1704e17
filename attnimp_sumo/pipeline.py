"""The whole study as a chain of ``attnimp`` stages: scenarios -> simulate -> dataset -> (train) -> score
-> counterfactual -> report. Used by ``attnimp demo`` and ``attnimp experiment``.

Each stage runs as its own ``attnimp`` subprocess. That keeps docs/DESIGN.md's split by construction: the
processes that fork SUMO never hold torch, and the scorer never holds libsumo. Every stage writes its
outputs atomically, so a stage whose output exists is complete and is skipped on a rerun: a killed
study resumes where it stopped (the counterfactual stage also resumes inside itself, per task).
Independent single-core stages (the simulation runs, the scorers of several checkpoints) run side by
side, up to ``study.workers`` at a time, each logging to ``logs/<stage>.log`` of the study folder.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import tomli_w

from attnimp_sumo.common.config import (
    HorizonConfig,
    SamplingConfig,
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
from attnimp_sumo.common.processes import die_with_parent

SHIPPED_CHECKPOINTS = Path(__file__).parent / "checkpoints"




@dataclasses.dataclass(frozen=True)
class Study:
    """A study config plus the stage configs it hands to ``attnimp simulate`` (one TOML file)."""

    study: StudyConfig = StudyConfig()
    sim: SimConfig = SimConfig()
    horizon: HorizonConfig = HorizonConfig()
    sampling: SamplingConfig = SamplingConfig()
    scene: SceneConfig = SceneConfig()

    def sections(self, *names: str) -> dict[str, object]:
        """The named sections (all by default), ready for ``write_config``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if not names or f.name in names}


# The sections each stage's --config takes (a stage refuses sections it does not know).
STAGE_SECTIONS: dict[str, tuple[str, ...]] = {
    "simulate": ("sim", "horizon", "sampling"),
    "dataset": ("horizon", "scene"),
    "counterfactual": ("sim", "horizon", "scene", "sampling"),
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
    """A study TOML: [study] [sim] [horizon] [sampling] [scene]; a preset name is also accepted."""
    if str(path) in PRESETS:
        return PRESETS[str(path)]
    data = read_config(path, tuple(f.name for f in dataclasses.fields(Study)))
    kwargs = {f.name: from_dict(type(f.default), data.get(f.name, {}), f.name) for f in dataclasses.fields(Study)}
    return Study(**kwargs)


# ------------------------------------------------------------------------------------------------ stages


class StageFailed(RuntimeError):
    """A stage's ``attnimp`` process exited with an error (it printed its own one-line message)."""


@dataclasses.dataclass
class Stage:
    """One step of the chain: a name, the folder or file whose existence means it is done, its argv.

    ``resumes_itself``: the stage resumes inside itself (the counterfactual runner), so it always runs
    and a finished one returns at once. ``group``: consecutive stages of one non-empty group are
    independent of each other and may run at the same time.
    """

    name: str
    output: Path
    argv: list[str]
    resumes_itself: bool = False
    group: str = ""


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
    """The stages of a study in order (later stages read the outputs of earlier ones)."""
    s = study.study
    work = work.resolve()
    scen = work / "scenarios"
    stages: list[Stage] = [
        Stage("scenarios", scen / "suite", ["scenarios", "suite", "--preset", s.suite_preset, "--out",
                                             str(scen / "suite")]),
    ]
    if s.pasubio:
        from sumo_scenarios import builtin_scenario_cfg

        stages.append(Stage("import pasubio", scen / "bologna-pasubio", [
            "scenarios", "import", str(builtin_scenario_cfg("bologna-pasubio")), "--out",
            str(scen / "bologna-pasubio"), "--name", "bologna-pasubio",
            "--begin", repr(s.pasubio_begin), "--end", repr(s.pasubio_end)]))
    return stages


def scenario_dirs(work: Path, study: Study) -> list[Path]:
    """The scenario folders a study simulates (after the scenario stages ran)."""
    scen = work.resolve() / "scenarios"
    out = []
    for toml_path in sorted((scen / "suite").glob("*/scenario.toml")):
        split = read_toml(toml_path).get("scenario", {}).get("split", "test")
        if split in study.study.splits:
            out.append(toml_path.parent)
    if study.study.pasubio and (scen / "bologna-pasubio" / "scenario.toml").is_file():
        out.append(scen / "bologna-pasubio")
    return out


def later_stages(study: Study, work: Path, train: bool = False) -> list[Stage]:
    """Stages whose argv depends on the scenario folders the first stages wrote."""
    s = study.study
    work = work.resolve()
    cfgs = {name: work / "stage-configs" / f"{name}.toml" for name in STAGE_SECTIONS}
    runs = work / "runs"
    stages: list[Stage] = []
    run_dirs = []
    for d in scenario_dirs(work, study):
        run = runs / d.name
        run_dirs.append(run)
        end = read_toml(d / "scenario.toml")["scenario"].get("end")
        argv = ["simulate", str(d), "--seed", str(s.seed), "--config", str(cfgs["simulate"]), "--out", str(run)]
        if end is not None:
            argv += ["--end", repr(float(end))]
        stages.append(Stage(f"simulate {d.name}", run, argv, group="simulate"))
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
    for name, ck in ckpts:
        out = work / f"scores-{name}.parquet"
        scores.append(out)
        stages.append(Stage(f"score {name}", out, ["score", "--checkpoint", str(ck), "--dataset", str(dataset),
                                                    "--out", str(out), "--threads", "1"], group="score"))
    cf = work / "counterfactuals"
    cf_argv = ["counterfactual", *map(str, run_dirs), "--out", str(cf), "--config", str(cfgs["counterfactual"])]
    if s.scenes_per_run:
        cf_argv += ["--scenes", str(s.scenes_per_run)]
    if s.workers:
        cf_argv += ["--workers", str(s.workers)]
    stages.append(Stage("counterfactual", cf, cf_argv, resumes_itself=True))
    report = work / "report"
    rep_argv = ["report", "--counterfactuals", str(cf), "--out", str(report), "--bootstrap", str(s.bootstrap),
                "--dataset", str(dataset)]
    for sc in scores:
        rep_argv += ["--scores", str(sc)]
    stages.append(Stage("report", report / "index.html", rep_argv))
    return stages


def _run(stage: Stage, log: Callable[[str], None]) -> None:
    if stage.output.exists() and not stage.resumes_itself:
        log(f"[skip] {stage.name}: {stage.output} exists")
        return
    log(f"[run ] {stage.name}: attnimp {' '.join(stage.argv)}")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "attnimp_sumo", *stage.argv], check=False, preexec_fn=die_with_parent)
    if proc.returncode != 0:
        raise StageFailed(f"stage {stage.name!r} failed (exit {proc.returncode}; its own message is above); "
                          f"rerun the same command to resume after fixing it")
    log(f"[done] {stage.name} in {time.perf_counter() - t:.1f} s")


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")


def _run_side_by_side(stages: list[Stage], at_once: int, logs: Path, log: Callable[[str], None]) -> None:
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
            _run(st, log)
        return
    logs.mkdir(parents=True, exist_ok=True)
    running: dict[subprocess.Popen, tuple[Stage, float, Path]] = {}
    failed: list[tuple[Stage, int, Path]] = []
    queue = list(todo)
    try:
        _drive(queue, running, failed, at_once, logs, log)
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


def _drive(queue: list[Stage], running: dict[subprocess.Popen, tuple[Stage, float, Path]],
           failed: list[tuple[Stage, int, Path]], at_once: int, logs: Path, log: Callable[[str], None]) -> None:
    """Start queued stages while fewer than ``at_once`` run; collect finished ones until none is left."""
    while queue or running:
        while queue and len(running) < at_once:
            st = queue.pop(0)
            path = logs / f"{_slug(st.name)}.log"
            log(f"[run ] {st.name} (side by side; log {path}): attnimp {' '.join(st.argv)}")
            with path.open("wb") as fh:
                proc = subprocess.Popen([sys.executable, "-m", "attnimp_sumo", *st.argv], preexec_fn=die_with_parent, stdout=fh,
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            running[proc] = (st, time.perf_counter(), path)
        time.sleep(0.2)
        for proc in [p for p in running if p.poll() is not None]:
            st, t0, path = running.pop(proc)
            if proc.returncode == 0:
                log(f"[done] {st.name} in {time.perf_counter() - t0:.1f} s")
            else:
                failed.append((st, proc.returncode, path))


def _run_all(stages: list[Stage], at_once: int, logs: Path, log: Callable[[str], None]) -> None:
    """Run stages in order; consecutive stages of one group side by side."""
    i = 0
    while i < len(stages):
        j = i + 1
        if stages[i].group:
            while j < len(stages) and stages[j].group == stages[i].group:
                j += 1
            _run_side_by_side(stages[i:j], at_once, logs, log)
        else:
            _run(stages[i], log)
        i = j


def run_study(study: Study, work: Path, *, train: bool = False, log: Callable[[str], None] = print) -> Path:
    """Run (or resume) every stage; returns the report's index.html."""
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    lock = lock_folder(work)  # a second live study on this folder is refused; a killed one's lock is taken over
    try:
        return _run_study(study, work, train, log)
    finally:
        os.close(lock)


def _run_study(study: Study, work: Path, train: bool, log: Callable[[str], None]) -> Path:
    cfg = work / "study.toml"
    wanted = to_dict(study.sections())
    if cfg.exists():
        if read_toml(cfg) != tomllib.loads(tomli_w.dumps(wanted)):
            raise ValueError(f"{cfg}: this folder holds a study made with another config; use another --out")
    else:
        write_config(cfg, study.sections())
    for name, sections in STAGE_SECTIONS.items():
        write_config(work / "stage-configs" / f"{name}.toml", study.sections(*sections))
    t = time.perf_counter()
    at_once = study.study.workers or os.cpu_count() or 1
    _run_all(plan(study, work), at_once, work / "logs", log)
    _run_all(later_stages(study, work, train), at_once, work / "logs", log)
    atomic_write_bytes(work / "study-time.txt", f"{time.perf_counter() - t:.1f} s\n".encode())
    return work / "report" / "index.html"
