"""Batches of counterfactual tasks (``attnimp counterfactual``): plan, run with retries, merge.

:func:`run_batch` resolves the inputs (``inputs``), checks and prepares ``--out`` (``out_folder``),
finds each scenario and seed's scenes, and splits the scenes that have no part yet (``store``) into
tasks (``tasks``): one scenario and seed's simulation run forward through up to ``runner.chunk_scenes``
of its scenes, in time order, so a rerun with the same ``--out`` does only what is missing and work
spreads across scenarios and across a long scenario. The tasks run on an executor (``executors``: a
local pebble pool or Ray actors); when all are done the parts are merged into
``counterfactuals.parquet`` and ``summary.json``.

Failure handling, the same on both backends: a branch child that dies or hangs is retried inside its
task (``sim/counterfactual.py``, ``counterfactual.branch_timeout`` / ``branch_retries``). A worker
process that dies, or whose task outlives ``runner.task_timeout`` (the executor kills it), is replaced
by the executor, and this loop resubmits the task for its scenes still missing; the scene the worker
was on (from its progress file) counts an attempt, and after ``runner.task_retries`` retries that scene
is recorded as failed and the task goes on with the rest.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from attnimp_sumo.common.files import WRITE_ERRNOS, atomic_write_bytes, sha256_file
from attnimp_sumo.sim.randomness import randomness_record
from attnimp_sumo.sim.runner.backends import check_backend, make_executor
from attnimp_sumo.sim.runner.executors import Executor, describe_failure
from attnimp_sumo.sim.runner.inputs import (
    Source,
    check_run_sim,
    read_removal_sets,
    read_scenes_file,
    resolve_source,
)
from attnimp_sumo.sim.runner.out_folder import claim_out
from attnimp_sumo.sim.runner.progress import ProgressBar, read_progress
from attnimp_sumo.sim.runner.store import (
    SetsByScene,
    has_part,
    is_settled,
    merge,
    record_retry,
    write_outcome,
)
from attnimp_sumo.sim.runner.tasks import Settings, Task, run_task, sample_task


def run_batch(inputs: Sequence[str | Path], out: str | Path, settings: Settings, *,
              scenes_n: int | None = None, scenes_file: str | Path | None = None,
              removal_sets_file: str | Path | None = None, seed: int | None = None, end: float | None = None,
              progress: bool = True, fault: Mapping[str, Any] | None = None, wave: int | None = None) -> dict[str, Any]:
    """Run (or resume) the counterfactuals of ``inputs`` into ``out``; returns the summary.

    ``inputs``: scenario folders and/or run folders. Scenes: a run folder's own, or ``scenes_file``
    (rows of each input's scenario and seed), or ``scenes_n`` sampled per scenario folder (before
    ``end`` [s] when given, else the scenario's end; a run folder's ``scenes_n`` are spread over its own, or
    with ``wave`` K its wave K of ``scenes_n`` in hash order, :func:`common.sampling.hashed_wave`).
    ``fault`` is a test hook (see counterfactual.Fault, and tasks.WORKER_FAULTS: ``worker_exit`` kills
    the task's worker, ``worker_hang`` makes it hang until ``runner.task_timeout``).
    """
    t_wall = time.perf_counter()
    out = Path(out)
    check_backend(settings.runner)
    if not inputs:
        raise ValueError("no scenario or run folder given")
    if scenes_n is not None and scenes_n < 1:
        raise ValueError(f"--scenes: expected a positive count, got {scenes_n}")
    if wave is not None and (scenes_n is None or wave < 0):
        raise ValueError("--wave: expected a wave >= 0 together with --scenes N" if scenes_n is not None
                         else "--wave K needs --scenes N (wave K = the run's scenes K*N to (K+1)*N-1 in hash order)")
    sources = _sources(inputs, seed, end, settings)
    file_specs = read_scenes_file(scenes_file) if scenes_file else None
    sets = read_removal_sets(removal_sets_file) if removal_sets_file else {}
    sections = {"sim": settings.sim, "horizon": settings.horizon, "scene": settings.scene,
                "sampling": settings.sampling, "counterfactual": settings.counterfactual,
                "runner": settings.runner,
                "inputs": _inputs_section(sources, scenes_n, scenes_file, removal_sets_file, wave)}
    with claim_out(out, sections):
        executor = make_executor(settings.runner, fresh_workers=settings.counterfactual.branching == "load")
        try:
            specs_by_source = _scenes_of(sources, file_specs, scenes_n, settings, executor, out, wave)
            all_specs = [s for v in specs_by_source for s in v]
            unknown = sorted(set(sets) - {s.scene_id for s in all_specs})
            if unknown:
                raise ValueError(f"{removal_sets_file}: scene_id {unknown[0]!r} is not among the scenes to run")
            tasks = _plan_tasks(sources, specs_by_source, sets, out, settings.runner.chunk_scenes, fault,
                                executor.workers)
            _execute(executor, tasks, settings, out, progress, sets)
        finally:
            executor.close()
        return merge(out, all_specs, sets, wall_seconds=time.perf_counter() - t_wall,
                     randomness=randomness_record(settings.sim, settings.counterfactual.placebo_off_route))


def _sources(inputs: Sequence[str | Path], seed: int | None, end: float | None, settings: Settings) -> list[Source]:
    """The inputs as sources, cut at ``end``; refuses a run folder of another [sim] and duplicates."""
    sources = [resolve_source(p, seed) for p in inputs]
    if end is not None:
        if not math.isfinite(end) or end <= 0:
            raise ValueError(f"--end: expected a positive time [s], got {end}")
        sources = [dataclasses.replace(s, end=min(s.end, end)) for s in sources]
    for src in sources:
        check_run_sim(src, settings.sim)
    names = [(s.scenario, s.seed) for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"two inputs are the same scenario and seed: {sorted(n for n in names if names.count(n) > 1)}")
    return sources


def _inputs_section(sources: Sequence[Source], scenes_n: int | None, scenes_file: str | Path | None,
                    removal_sets_file: str | Path | None, wave: int | None = None) -> dict[str, Any]:
    """The ``[inputs]`` of config.toml: what the results are of (a different one refuses ``--out``); ``wave``
    only when given, so folders made before the option resume."""
    return ({"wave": wave} if wave is not None else {}) | {
        "paths": [s.path for s in sources], "seeds": [s.seed for s in sources], "ends": [s.end for s in sources],
        "scenes_n": scenes_n if scenes_n is not None else -1,
        "scenes_file_sha256": sha256_file(scenes_file), "removal_sets_sha256": sha256_file(removal_sets_file),
    }


def _scenes_of(sources: Sequence[Source], file_specs: list[Any] | None, scenes_n: int | None,
               settings: Settings, executor: Executor, out: Path, wave: int | None = None) -> list[list[Any]]:
    """The scenes of each source: from the scenes file, the run folder, or sampled (cached in plans/)."""
    from attnimp_sumo.sim.counterfactual import SceneSpec

    result: list[list[Any] | None] = [None] * len(sources)
    to_sample = []
    for i, s in enumerate(sources):
        if file_specs is not None:
            result[i] = [x for x in file_specs if (x.scenario, x.seed) == (s.scenario, s.seed)]
        elif s.scenes is not None:
            from attnimp_sumo.common.sampling import hashed_wave
            from attnimp_sumo.sim.sampler import spread

            ordered = sorted(s.scenes, key=lambda x: (x.t0, x.ego_id))
            result[i] = (spread(ordered, scenes_n) if wave is None
                         else hashed_wave(ordered, scenes_n, wave, lambda x: x.scene_id))
        elif wave is not None:
            raise ValueError(f"{s.path}: --wave takes the scenes of run folders (`attnimp simulate`); this is a "
                             "scenario folder")
        elif scenes_n is None:
            raise ValueError(f"{s.path}: a scenario folder needs --scenes N or --scenes-file")
        else:
            plan = out / "plans" / f"{s.scenario}-s{s.seed}.json"
            if plan.is_file():
                result[i] = [SceneSpec(*x) for x in json.loads(plan.read_text())]
            else:
                to_sample.append(i)
    if file_specs is not None:
        known = {(s.scenario, s.seed) for s in sources}
        stray = [x.scene_id for x in file_specs if (x.scenario, x.seed) not in known]
        if stray:
            raise ValueError(f"scenes file: scene {stray[0]!r} belongs to no given scenario/seed "
                             f"(given: {sorted(known)})")
    if to_sample:
        got = executor.map_simple(sample_task, [(sources[i], settings, scenes_n) for i in to_sample])
        for i, rows in zip(to_sample, got, strict=True):
            atomic_write_bytes(out / "plans" / f"{sources[i].scenario}-s{sources[i].seed}.json",
                               json.dumps(rows).encode())
            result[i] = [SceneSpec(*x) for x in rows]
    for s, r in zip(sources, result, strict=True):
        if not r:
            raise ValueError(f"{s.path}: no scenes to run (none sampled before end = {s.end} s, or none in the "
                             f"scenes file for {s.scenario}/s{s.seed})")
    return [list(r or []) for r in result]


def chunk_scenes(specs: Sequence[Any], size: int) -> list[tuple[Any, ...]]:
    """Split scenes in time order into ceil(n / size) chunks of near-equal length (size 0 = one chunk)."""
    ordered = sorted(specs, key=lambda s: (s.t0, s.ego_id))
    if not ordered:
        return []
    n = 1 if size <= 0 else math.ceil(len(ordered) / size)
    bounds = [round(i * len(ordered) / n) for i in range(n + 1)]
    return [tuple(ordered[a:b]) for a, b in zip(bounds, bounds[1:], strict=False) if b > a]


def _plan_tasks(sources: Sequence[Source], specs_by_source: Sequence[Sequence[Any]], sets: SetsByScene,
                out: Path, chunk_size: int, fault: Mapping[str, Any] | None, workers: int) -> list[Task]:
    """The tasks for the scenes without a part, round-robin over scenarios (every scenario starts early
    and the queue's tail is one chunk); with fewer tasks than workers each forks branches in parallel."""
    per_source = []
    for src, specs in zip(sources, specs_by_source, strict=True):
        missing = [s for s in specs if not has_part(out, s, sets)]
        per_source.append([Task(src.sumocfg, src.scenario, src.seed, chunk,
                                {s.scene_id: sets[s.scene_id] for s in chunk if s.scene_id in sets},
                                str(out), fault=fault, part=i)
                           for i, chunk in enumerate(chunk_scenes(missing, chunk_size))])
    tasks = [ts[i] for i in range(max(map(len, per_source), default=0)) for ts in per_source if i < len(ts)]
    return [dataclasses.replace(t, concurrency=max(1, workers // max(1, len(tasks)))) for t in tasks]


def _execute(executor: Executor, tasks: list[Task], settings: Settings, out: Path, progress: bool,
             sets: SetsByScene) -> None:
    """Run tasks to completion: resubmit a task whose worker died or timed out, failing the scene it was
    on after ``task_retries`` retries."""
    attempts: dict[str, int] = {}
    bar = ProgressBar(out, tasks, progress)
    running: dict[concurrent.futures.Future, Task] = {executor.submit(run_task, t, settings): t for t in tasks}
    try:
        while running:
            finished, _ = concurrent.futures.wait(list(running), timeout=0.5,
                                                  return_when=concurrent.futures.FIRST_COMPLETED)
            bar.update()
            for fut in finished:
                task = running.pop(fut)
                try:
                    fut.result()
                    continue
                except OSError as e:
                    if e.errno in WRITE_ERRNOS:  # a full disk: every other scene would fail the same way
                        raise OSError(e.errno, e.strerror, e.filename, None, e.filename2) from None
                    err = describe_failure(e, settings.runner.task_timeout)
                except Exception as e:  # noqa: BLE001 - a dead or timed-out worker becomes a record
                    err = describe_failure(e, settings.runner.task_timeout)
                retry = _after_failure(task, err, attempts, settings.runner.task_retries, out, sets)
                if retry is not None:
                    running[executor.submit(run_task, retry, settings)] = retry
                    tasks.append(retry)
    finally:
        bar.close()


def _after_failure(task: Task, err: str, attempts: dict[str, int], retries: int, out: Path,
                   sets: SetsByScene) -> Task | None:
    """The task to resubmit for the scenes still missing, or None; fails the current scene when its
    retries are used up."""
    from attnimp_sumo.sim.counterfactual import SceneOutcome

    current = read_progress(out, task.name).get("current", "")
    remaining = [s for s in task.scenes if not is_settled(out, s, sets)]
    if not remaining:
        return None
    cur = next((s for s in remaining if s.scene_id == current), remaining[0])
    attempts[cur.scene_id] = attempts.get(cur.scene_id, 0) + 1
    record_retry(out, {"what": "worker", "task": task.name, "scene_id": cur.scene_id,
                       "attempt": attempts[cur.scene_id], "error": err, "time": time.time(),
                       "retried": attempts[cur.scene_id] <= retries})
    if attempts[cur.scene_id] > retries:
        write_outcome(out, SceneOutcome(cur, [], error=f"{err} (after {attempts[cur.scene_id]} attempt(s))"),
                      sets.get(cur.scene_id, ()))
        remaining = [s for s in remaining if s is not cur]
    if not remaining:
        return None
    return dataclasses.replace(task, scenes=tuple(remaining))
