"""The units of work a batch sends to its workers, and the worker bodies that run them.

A :class:`Task` is one scenario and seed's simulation run forward through some of its scenes (in time
order); :func:`run_task` runs it in a worker, writing each scene's part (``store``) and its progress
(``progress``) as it goes. :func:`sample_task` samples a scenario folder's scenes in a worker. Both are
picklable by reference, with their arguments, for pebble and for Ray.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.common.files import atomic_write_bytes, short_hash
from attnimp_sumo.sim.runner.inputs import Source
from attnimp_sumo.sim.runner.progress import ProgressWriter
from attnimp_sumo.sim.runner.store import write_outcome


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything a task needs besides its scenes (picklable, sent to workers)."""

    sim: SimConfig
    horizon: HorizonConfig
    scene: SceneConfig
    sampling: SamplingConfig
    counterfactual: CounterfactualConfig
    runner: RunnerConfig


@dataclasses.dataclass(frozen=True)
class Task:
    """One simulation run forward through ``scenes`` (SceneSpec) of one scenario and seed; ``part``
    numbers the tasks of one scenario and seed."""

    sumocfg: str
    scenario: str
    seed: int
    scenes: tuple[Any, ...]
    removal_sets: Mapping[str, tuple[tuple[str, tuple[str, ...]], ...]]
    out: str
    concurrency: int = 1
    fault: Mapping[str, Any] | None = None
    part: int = 0

    @property
    def name(self) -> str:
        return f"{self.scenario}-s{self.seed}-p{self.part}"


def run_task(task: Task, settings: Settings) -> dict[str, Any]:
    """Worker body: run one task, writing a part (or a failure record) per scene as it completes.

    Progress goes to ``progress/<task>.json`` (scene in progress, branches done / known) so the parent
    can show it and knows which scene a dead worker was on. Returns counts and timings.
    """
    from attnimp_sumo.sim import counterfactual as cf

    progress = ProgressWriter(task.out, task.name)

    def on_start(spec: Any, n: int) -> None:
        progress.scene_started(spec.scene_id, n)
        _worker_fault(task, spec.scene_id)

    def on_scene(o: Any) -> None:
        write_outcome(task.out, o, task.removal_sets.get(o.spec.scene_id, ()))
        progress.scene_done()

    t = time.perf_counter()
    outs = cf.run_scenario(
        task.sumocfg, task.seed, task.scenes, sim=settings.sim, horizon=settings.horizon,
        scene_cfg=settings.scene, cfg=settings.counterfactual, removal_sets=task.removal_sets,
        concurrency=task.concurrency, fault=task.fault, on_scene=on_scene, on_start=on_start,
        on_branch=progress.branch_done)
    return {"scenes": len(outs), "failed": sum(bool(o.error) for o in outs), "seconds": time.perf_counter() - t}


# Test hook (never set by the CLI), besides the branch faults of counterfactual.Fault: a task fault
# {"scene_id": ..., "mode": "worker_exit" | "worker_hang", "times": n} makes the worker process itself
# exit (os._exit) or hang when it starts that scene, the first ``times`` attempts (default: all). The
# attempts are counted in ``progress/fault-<hash>.json`` (cleared with the progress files of a run).
WORKER_FAULTS = ("worker_exit", "worker_hang")


def _worker_fault(task: Task, scene_id: str) -> None:
    fault = task.fault
    if not fault or fault.get("mode") not in WORKER_FAULTS or fault.get("scene_id") != scene_id:
        return
    counter = Path(task.out) / "progress" / f"fault-{short_hash(scene_id, 12)}.json"
    seen = json.loads(counter.read_text()) if counter.is_file() else 0
    if seen >= int(fault.get("times", 1 << 30)):
        return
    atomic_write_bytes(counter, json.dumps(seen + 1).encode())
    if fault["mode"] == "worker_exit":
        os._exit(5)
    while True:  # worker_hang: until the executor kills the worker (runner.task_timeout)
        time.sleep(1.0)


def sample_task(source: Source, settings: Settings, n: int | None) -> list[tuple[str, int, float, str]]:
    """Worker body: the scenes ``attnimp simulate`` would sample from ``source`` (n evenly spread)."""
    from attnimp_sumo.sim.sampler import sample_live

    specs = sample_live(source.sumocfg, source.scenario, source.seed, source.end, sim=settings.sim,
                        horizon=settings.horizon, sampling=settings.sampling, n=n)
    return [(s.scenario, s.seed, s.t0, s.ego_id) for s in specs]
