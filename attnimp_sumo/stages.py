"""Running a study's stages (:class:`Stage`): each its own ``attnimp`` subprocess that dies with this one,
independent single-core stages side by side (each logging to ``logs/<stage>.log``), the counterfactual
stage in the background, a stage whose output exists skipped, a failed stage one line
(:class:`StageFailed`). What the stages are is :mod:`attnimp_sumo.pipeline`."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.study_stages import StageTimes, wait_rusage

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


def output_complete(path: Path) -> bool:
    """Whether a stage's output is there: a file, or a folder holding something besides hidden entries. A
    stage killed with -9 can leave its output folder holding only its hidden staging folder and lock
    (``sumo_scenarios.folder.StagingDir``): that stage has not finished, and runs again."""
    if path.is_dir():
        return any(not p.name.startswith(".") for p in path.iterdir())
    return path.exists()


def _run(stage: Stage, log: Callable[[str], None], times: StageTimes | None = None) -> None:
    if output_complete(stage.output) and not stage.resumes_itself:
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
        if output_complete(st.output) and not st.resumes_itself:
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
                if output_complete(st.output) and not st.resumes_itself:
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
