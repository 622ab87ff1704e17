"""Batches of counterfactual tasks on a local process pool or a Ray cluster, with a resumable store.

A *scene key* is (scenario, seed, t0, ego, removal sets of the scene); its result is one part file
``parts/<key-hash>.parquet`` (the scene's rows, written atomically) or, when it failed in this run,
``parts/<key-hash>.failed.json`` (its error). A *task* is one scenario and seed's simulation run forward
through up to ``runner.chunk_scenes`` of its scenes that have no part yet (in time order), so a rerun with
the same ``--out`` does only what is missing and work spreads across scenarios and across a long scenario.
When all tasks are done the parts are merged into ``counterfactuals.parquet`` and ``summary.json``.

Failure handling: a branch child that dies or hangs is retried inside its task (counterfactual.py); a
worker process that dies or outlives ``runner.task_timeout`` is replaced and its task resubmitted for
the scenes still missing; the scene it was on counts an attempt, and after ``runner.task_retries``
retries that scene is recorded as failed and the rest continue.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
    to_dict,
    write_config,
)
from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.scene import make_scene_id

# Sections of config.toml whose values change results (a results folder is refused when they differ).
RESULT_SECTIONS = ("sim", "horizon", "scene", "sampling", "counterfactual", "inputs")
NON_RESULT_KEYS = {"counterfactual": ("branch_timeout", "branch_retries")}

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
class Source:
    """One input: a scenario's SUMO config, its name, the seed to simulate and the end [s]."""

    sumocfg: str
    scenario: str
    seed: int
    end: float
    path: str
    scenes: tuple[Any, ...] | None  # SceneSpec tuple, or None = sample ``--scenes N``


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


# ------------------------------------------------------------------------------------------- keys


def scene_key(spec: Any, sets: Sequence[tuple[str, Sequence[str]]]) -> str:
    """Hash of (scenario, seed, t0, ego, removal sets): the part file name of a scene."""
    payload = json.dumps([spec.scenario, spec.seed, round(spec.t0 * 10), spec.ego_id,
                          [[n, list(ids)] for n, ids in sets]])
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def part_path(out: str | Path, key: str) -> Path:
    return Path(out) / "parts" / f"{key}.parquet"


def failed_path(out: str | Path, key: str) -> Path:
    return Path(out) / "parts" / f"{key}.failed.json"


# ---------------------------------------------------------------------------------------- inputs


def resolve_source(path: str | Path, seed: int | None = None) -> Source:
    """A run folder (``run.toml``) or a scenario folder (``scenario.toml``) as a :class:`Source`.

    A run folder brings its recorded scenes (``scenes.parquet``); a scenario folder needs
    ``--scenes N`` or ``--scenes-file``. Raises ValueError naming the path and what was expected.
    """
    from attnimp_sumo.sim.counterfactual import SceneSpec

    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p}: not a folder (expected a scenario folder or a run folder)")
    if (p / "run.toml").is_file():
        run = _toml(p / "run.toml")
        for k in ("scenario_dir", "scenario", "seed", "end"):
            if k not in run:
                raise ValueError(f"{p / 'run.toml'}: missing field {k!r}")
        scen = resolve_source(run["scenario_dir"], int(run["seed"]))
        scenes_file = p / "scenes.parquet"
        if not scenes_file.is_file():
            raise ValueError(f"{p}: run folder without scenes.parquet")
        df = pd.read_parquet(scenes_file)
        specs = tuple(SceneSpec(str(r.scenario), int(r.seed), float(r.t0), str(r.ego_id))
                      for r in df.itertuples())
        return dataclasses.replace(scen, end=float(run["end"]), path=str(p.resolve()), scenes=specs)
    if not (p / "scenario.toml").is_file():
        raise ValueError(f"{p}: neither a scenario folder (scenario.toml) nor a run folder (run.toml)")
    meta = _toml(p / "scenario.toml").get("scenario", {})
    for k in ("name", "end"):
        if k not in meta:
            raise ValueError(f"{p / 'scenario.toml'}: [scenario] has no {k!r}")
    cfg = p / "scenario.sumocfg"
    if not cfg.is_file():
        raise ValueError(f"{p}: no scenario.sumocfg")
    _check_no_outputs(cfg)
    return Source(str(cfg.resolve()), str(meta["name"]), int(seed if seed is not None else meta.get("seed", 0)),
                  float(meta["end"]), str(p.resolve()), None)


def _check_run_sim(src: Source, sim: SimConfig) -> None:
    """A run folder's scenes are re-simulated faithfully only with the [sim] config that recorded them."""
    cfg = Path(src.path) / "config.toml"
    if not (Path(src.path) / "run.toml").is_file() or not cfg.is_file():
        return
    theirs = {**to_dict(SimConfig()), **_toml(cfg).get("sim", {})}
    ours = to_dict(sim)
    diff = sorted(k for k in ours if json.dumps(ours[k]) != json.dumps(theirs.get(k)))
    if diff:
        raise ValueError(f"{cfg}: the run was recorded with another [sim] ({', '.join(f'{k} = {theirs.get(k)!r}' for k in diff)}); "
                         f"use the same [sim] (e.g. --config {cfg})")


def _check_no_outputs(cfg: Path) -> None:
    """Branch children share the parent's open files: a scenario must name no SUMO output files."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(cfg).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{cfg}: not valid XML ({e})") from None
    for sec in ("output", "report"):
        for el in root.findall(f"./{sec}/*"):
            if (el.tag.endswith("-output") or el.tag in ("log", "message-log", "error-log")) and el.get("value"):
                raise ValueError(f"{cfg}: <{sec}><{el.tag}> names an output file; counterfactual branches must "
                                 f"write none (remove it, as `attnimp scenarios import` does)")


def _toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML ({e})") from None


def read_scenes_file(path: str | Path) -> list[Any]:
    """``scenes.parquet`` (or .csv) with scene_id, scenario, seed, t0, ego_id -> SceneSpec list.

    Each scene_id must equal ``types.make_scene_id(scenario, seed, t0, ego_id)``.
    """
    from attnimp_sumo.sim.counterfactual import SceneSpec

    df = _read_table(path, ("scene_id", "scenario", "seed", "t0", "ego_id"))
    out = []
    for r in df.itertuples():
        spec = SceneSpec(str(r.scenario), int(r.seed), float(r.t0), str(r.ego_id))
        if spec.scene_id != str(r.scene_id):
            raise ValueError(f"{path}: scene_id {r.scene_id!r} does not match its scenario/seed/t0/ego "
                             f"(expected {spec.scene_id!r})")
        out.append(spec)
    return out


def read_removal_sets(path: str | Path) -> dict[str, tuple[tuple[str, tuple[str, ...]], ...]]:
    """``--removal-sets FILE`` (parquet or csv: scene_id, name, removed_ids) -> {scene_id: ((name, ids),)}.

    In a csv, removed_ids is a space-, comma- or semicolon-separated list of vehicle ids.
    """
    df = _read_table(path, ("scene_id", "name", "removed_ids"))
    sets: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
    for r in df.itertuples():
        ids = r.removed_ids
        if isinstance(ids, str):
            ids = [x for x in ids.replace(",", " ").replace(";", " ").split() if x]
        name = str(r.name)
        if not name or ":" in name:
            raise ValueError(f"{path}: removal set name {name!r} must be non-empty without ':'")
        sets.setdefault(str(r.scene_id), []).append((name, tuple(str(x) for x in ids)))
    return {k: tuple(sorted(v)) for k, v in sets.items()}


def topk_removal_sets(scores: pd.DataFrame, scorers: Sequence[str], ks: Sequence[int]) -> pd.DataFrame:
    """Removal sets from a ``scores.parquet`` table: per scene, scorer and k, the k agents ranked most
    important (``rank_<scorer>`` 1..k) removed together, named ``top<k>_<scorer>``.

    Returns a ``--removal-sets`` table (scene_id, name, removed_ids); a scene with fewer than k agents
    gets no set for that k. Raises ValueError naming a missing rank column.
    """
    agents = scores[scores["row_kind"] == "agent"] if "row_kind" in scores.columns else scores
    rows = []
    for name in scorers:
        col = f"rank_{name}"
        if col not in agents.columns:
            raise ValueError(f"scores: no column {col!r} (scorers present: "
                             f"{sorted(c[5:] for c in agents.columns if c.startswith('rank_'))})")
        ranked = agents.dropna(subset=[col]).sort_values(["scene_id", col, "agent_id"])
        for scene_id, grp in ranked.groupby("scene_id", sort=True):
            ids = [str(a) for a in grp["agent_id"]]
            for k in ks:
                if 0 < k <= len(ids):
                    rows.append({"scene_id": scene_id, "name": f"top{k}_{name}", "removed_ids": ids[:k]})
    return pd.DataFrame(rows, columns=["scene_id", "name", "removed_ids"])


def _read_table(path: str | Path, columns: Sequence[str]) -> pd.DataFrame:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: file not found")
    try:
        df = pd.read_csv(p) if p.suffix == ".csv" else pd.read_parquet(p)
    except Exception as e:  # noqa: BLE001 - any reader error is the user's file
        raise ValueError(f"{p}: cannot read ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; expected {list(columns)}")
    return df


# ---------------------------------------------------------------------------------------- a task


def run_task(task: Task, settings: Settings) -> dict[str, Any]:
    """Worker body: run one task, writing a part (or a failure record) per scene as it completes.

    Progress goes to ``progress/<task>.json`` (scene in progress, branches done / known) so the parent
    can show it and knows which scene a dead worker was on. Returns counts and timings.
    """
    from attnimp_sumo.sim import counterfactual as cf

    prog_path = Path(task.out) / "progress" / f"{task.name}.json"
    state = {"current": "", "branches_done": 0, "branches_known": 0, "scenes_done": 0}
    if prog_path.is_file():  # a resubmitted task continues the counters of the one whose worker died
        with contextlib.suppress(ValueError):
            state.update({k: v for k, v in json.loads(prog_path.read_text()).items() if k != "current"})
    last = [0.0]

    def flush(force: bool = False) -> None:
        now = time.monotonic()
        if force or now - last[0] > 0.25:
            last[0] = now
            atomic_write_bytes(prog_path, json.dumps(state).encode())

    def on_start(spec: Any, n: int) -> None:
        state["current"] = spec.scene_id
        state["branches_known"] += n
        if task.fault and task.fault.get("mode") == "worker_exit" and task.fault.get("scene_id") == spec.scene_id:
            os._exit(5)
        flush(True)

    def on_branch() -> None:
        state["branches_done"] += 1
        flush()

    def on_scene(o: Any) -> None:
        write_outcome(task.out, o, task.removal_sets.get(o.spec.scene_id, ()))
        state["scenes_done"] += 1
        state["current"] = ""
        flush(True)

    t = time.perf_counter()
    outs = cf.run_scenario(
        task.sumocfg, task.seed, task.scenes, sim=settings.sim, horizon=settings.horizon,
        scene_cfg=settings.scene, cfg=settings.counterfactual, removal_sets=task.removal_sets,
        concurrency=task.concurrency, fault=task.fault, on_scene=on_scene, on_start=on_start, on_branch=on_branch)
    return {"scenes": len(outs), "failed": sum(bool(o.error) for o in outs), "seconds": time.perf_counter() - t}


def sample_task(source: Source, settings: Settings, n: int | None) -> list[tuple[str, int, float, str]]:
    """Worker body: the scenes ``attnimp simulate`` would sample from ``source`` (n evenly spread)."""
    from attnimp_sumo.sim.sampler import sample_live

    specs = sample_live(source.sumocfg, source.scenario, source.seed, source.end, sim=settings.sim,
                        horizon=settings.horizon, sampling=settings.sampling, n=n)
    return [(s.scenario, s.seed, s.t0, s.ego_id) for s in specs]


def write_outcome(out: str | Path, o: Any, sets: Sequence[tuple[str, Sequence[str]]]) -> None:
    """Write one scene's rows as its part (atomically), or its failure record."""
    key = scene_key(o.spec, sets)
    info = {"scene_id": o.spec.scene_id, "placebo_id": o.placebo_id, "num_agents": o.num_agents,
            "seconds": o.seconds, "branch_seconds": o.branch_seconds}
    if o.error:
        atomic_write_bytes(failed_path(out, key), json.dumps({**info, "error": o.error}).encode())
        return
    schema = schemas.counterfactuals(record_agents=bool(o.rows) and "agent_ids" in o.rows[0])
    rows = [{k: r[k] for k in schema.names} for r in o.rows]
    table = pa.Table.from_pylist(rows, schema=schema).replace_schema_metadata({"attnimp": json.dumps(info)})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(part_path(out, key), sink.getvalue().to_pybytes())
    failed_path(out, key).unlink(missing_ok=True)


# ------------------------------------------------------------------------------------- the batch


def check_out(out: Path, sections: Mapping[str, Any]) -> None:
    """Refuse an ``--out`` that holds other data or results of another config (one line)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    cfg = out / "config.toml"
    if not cfg.is_file():
        if any(out.iterdir()):
            raise ValueError(f"{out}: exists and holds other data (no counterfactual config.toml); use another --out")
        return
    old = _toml(cfg)
    new = _comparable({k: to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in sections.items()})
    old_c = _comparable(old)
    for sec in RESULT_SECTIONS:
        if old_c.get(sec) != new.get(sec):
            keys = sorted(k for k in set(old_c.get(sec, {})) | set(new.get(sec, {}))
                          if old_c.get(sec, {}).get(k) != new.get(sec, {}).get(k))
            raise ValueError(f"{out}: holds results of another config ([{sec}] differs: {', '.join(keys)}); "
                             f"use another --out")


def _comparable(d: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for sec in RESULT_SECTIONS:
        v = dict(d.get(sec, {}))
        for k in NON_RESULT_KEYS.get(sec, ()):
            v.pop(k, None)
        out[sec] = json.loads(json.dumps(v))
    return out


def run_batch(inputs: Sequence[str | Path], out: str | Path, settings: Settings, *,
              scenes_n: int | None = None, scenes_file: str | Path | None = None,
              removal_sets_file: str | Path | None = None, seed: int | None = None, end: float | None = None,
              progress: bool = True, fault: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run (or resume) the counterfactuals of ``inputs`` into ``out``; returns the summary.

    ``inputs``: scenario folders and/or run folders. Scenes: a run folder's own, or ``scenes_file``
    (rows of each input's scenario and seed), or ``scenes_n`` sampled per scenario folder (before
    ``end`` [s] when given, else the scenario's end; a run folder's ``scenes_n`` are spread over its own).
    ``fault`` is a test hook (see counterfactual.Fault; mode ``worker_exit`` kills the task's worker).
    """
    t_wall = time.perf_counter()
    out = Path(out)
    if settings.runner.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError("--backend ray: Ray is not installed (pip install 'attnimp-sumo[distributed]')") from None
    if not inputs:
        raise ValueError("no scenario or run folder given")
    if scenes_n is not None and scenes_n < 1:
        raise ValueError(f"--scenes: expected a positive count, got {scenes_n}")
    sources = [resolve_source(p, seed) for p in inputs]
    if end is not None:
        if end <= 0:
            raise ValueError(f"--end: expected a positive time [s], got {end}")
        sources = [dataclasses.replace(s, end=min(s.end, end)) for s in sources]
    for src in sources:
        _check_run_sim(src, settings.sim)
    names = [(s.scenario, s.seed) for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"two inputs are the same scenario and seed: {sorted(n for n in names if names.count(n) > 1)}")
    file_specs = read_scenes_file(scenes_file) if scenes_file else None
    sets = read_removal_sets(removal_sets_file) if removal_sets_file else {}
    inputs_sec = {
        "paths": [s.path for s in sources], "seeds": [s.seed for s in sources], "ends": [s.end for s in sources],
        "scenes_n": scenes_n if scenes_n is not None else -1,
        "scenes_file_sha256": _sha(scenes_file), "removal_sets_sha256": _sha(removal_sets_file),
    }
    sections = {"sim": settings.sim, "horizon": settings.horizon, "scene": settings.scene,
                "sampling": settings.sampling, "counterfactual": settings.counterfactual,
                "runner": settings.runner, "inputs": inputs_sec}
    check_out(out, sections)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "config.toml", sections)
    (out / "parts").mkdir(exist_ok=True)
    for f in (out / "parts").glob("*.failed.json"):  # failures of earlier runs are retried
        f.unlink()
    for f in (out / "progress").glob("*.json"):
        f.unlink()

    executor = make_executor(settings.runner)
    try:
        specs_by_source = _scenes_of(sources, file_specs, scenes_n, settings, executor, out)
        all_specs = [s for v in specs_by_source for s in v]
        known_ids = {s.scene_id for s in all_specs}
        unknown = sorted(set(sets) - known_ids)
        if unknown:
            raise ValueError(f"{removal_sets_file}: scene_id {unknown[0]!r} is not among the scenes to run")
        per_source = []
        for src, specs in zip(sources, specs_by_source, strict=True):
            missing = [s for s in specs if not part_path(out, scene_key(s, sets.get(s.scene_id, ()))).exists()]
            per_source.append([Task(src.sumocfg, src.scenario, src.seed, chunk,
                                    {s.scene_id: sets[s.scene_id] for s in chunk if s.scene_id in sets},
                                    str(out), fault=fault, part=i)
                               for i, chunk in enumerate(chunk_scenes(missing, settings.runner.chunk_scenes))])
        # round-robin over scenarios: every scenario starts early, and the queue's tail is one chunk
        tasks = [ts[i] for i in range(max(map(len, per_source), default=0)) for ts in per_source if i < len(ts)]
        workers = executor.workers
        tasks = [dataclasses.replace(t, concurrency=max(1, workers // max(1, len(tasks)))) for t in tasks]
        _execute(executor, tasks, settings, out, progress, sets)
    finally:
        executor.close()
    summary = merge(out, all_specs, sets, wall_seconds=time.perf_counter() - t_wall)
    return summary


def chunk_scenes(specs: Sequence[Any], size: int) -> list[tuple[Any, ...]]:
    """Split scenes in time order into ceil(n / size) chunks of near-equal length (size 0 = one chunk)."""
    ordered = sorted(specs, key=lambda s: (s.t0, s.ego_id))
    if not ordered:
        return []
    n = 1 if size <= 0 else math.ceil(len(ordered) / size)
    bounds = [round(i * len(ordered) / n) for i in range(n + 1)]
    return [tuple(ordered[a:b]) for a, b in zip(bounds, bounds[1:], strict=False) if b > a]


def _sha(path: str | Path | None) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path else ""


def _scenes_of(sources: Sequence[Source], file_specs: list[Any] | None, scenes_n: int | None,
               settings: Settings, executor: Executor, out: Path) -> list[list[Any]]:
    """The scenes of each source: from the scenes file, the run folder, or sampled (cached in plans/)."""
    from attnimp_sumo.sim.counterfactual import SceneSpec

    result: list[list[Any] | None] = [None] * len(sources)
    to_sample = []
    for i, s in enumerate(sources):
        if file_specs is not None:
            result[i] = [x for x in file_specs if (x.scenario, x.seed) == (s.scenario, s.seed)]
        elif s.scenes is not None:
            from attnimp_sumo.sim.sampler import spread

            result[i] = spread(sorted(s.scenes, key=lambda x: (x.t0, x.ego_id)), scenes_n)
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


# ------------------------------------------------------------------------------------- executors


class Executor:
    """A pool of workers that run tasks; ``workers`` is their count."""

    workers: int = 1

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        raise NotImplementedError

    def map_simple(self, fn: Callable[..., Any], argsets: Sequence[tuple[Any, ...]]) -> list[Any]:
        futs = [self.submit(fn, *a) for a in argsets]
        return [f.result() for f in futs]

    def close(self) -> None:
        pass


class LocalExecutor(Executor):
    """pebble ProcessPool: a crashed worker is replaced; ``timeout`` [s] per task."""

    def __init__(self, workers: int, timeout: float) -> None:
        import multiprocessing

        from pebble import ProcessPool

        self.workers = workers
        self.timeout = timeout
        # forkserver: workers start from a clean process (no pyarrow / tqdm threads of this one), and each
        # worker holds one libsumo simulation at a time.
        self.pool = ProcessPool(max_workers=workers, context=multiprocessing.get_context("forkserver"))

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        return self.pool.schedule(fn, args=args, timeout=self.timeout)

    def close(self) -> None:
        self.pool.stop()
        self.pool.join()


class RayExecutor(Executor):
    """Ray actors, one simulation each, restarted by Ray when they die (``max_restarts``)."""

    def __init__(self, workers: int, address: str, retries: int, timeout: float) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError("--backend ray: Ray is not installed (pip install 'attnimp-sumo[distributed]')") from None
        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=address or None, num_cpus=None if address else workers,
                     include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        self.workers = workers or int(ray.cluster_resources().get("CPU", 1))
        self.timeout = timeout

        @ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)  # retries are counted per scene
        class SimActor:
            def call(self, fn: Callable[..., Any], *args: Any) -> Any:
                return fn(*args)

        self.actors = [SimActor.remote() for _ in range(self.workers)]
        self.load = [0] * self.workers

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        """Run on the actor with the fewest tasks in flight (a restarted actor takes new tasks)."""
        k = min(range(len(self.actors)), key=lambda i: self.load[i])
        self.load[k] += 1
        fut = self.actors[k].call.remote(fn, *args).future()

        def done(_: concurrent.futures.Future) -> None:
            self.load[k] -= 1

        fut.add_done_callback(done)
        return fut

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)


def make_executor(cfg: RunnerConfig) -> Executor:
    workers = cfg.workers or os.cpu_count() or 1
    if cfg.backend == "ray":
        return RayExecutor(cfg.workers, cfg.address, cfg.task_retries, cfg.task_timeout)
    return LocalExecutor(workers, cfg.task_timeout)


def _execute(executor: Executor, tasks: list[Task], settings: Settings, out: Path, progress: bool,
             sets: Mapping[str, Sequence[tuple[str, Sequence[str]]]]) -> None:
    """Run tasks to completion: resubmit a task whose worker died, failing the scene it was on after
    ``task_retries`` retries."""
    from tqdm import tqdm

    attempts: dict[str, int] = {}
    est = {id(t): len(t.scenes) * 20 for t in tasks}
    bar = tqdm(total=sum(est.values()), unit="branch", desc="counterfactual", disable=not progress,
               dynamic_ncols=True, smoothing=0.05)
    running: dict[concurrent.futures.Future, Task] = {executor.submit(run_task, t, settings): t for t in tasks}
    done_prev: dict[str, int] = {}
    try:
        while running:
            finished, _ = concurrent.futures.wait(list(running), timeout=0.5,
                                                  return_when=concurrent.futures.FIRST_COMPLETED)
            _update_bar(bar, out, tasks, done_prev)
            for fut in finished:
                task = running.pop(fut)
                try:
                    fut.result()
                    continue
                except Exception as e:  # noqa: BLE001 - a dead or timed-out worker becomes a record
                    err = _describe(e, settings.runner.task_timeout)
                retry = _after_failure(task, err, attempts, settings.runner.task_retries, out, sets)
                if retry is not None:
                    running[executor.submit(run_task, retry, settings)] = retry
                    tasks.append(retry)
    finally:
        _update_bar(bar, out, tasks, done_prev)
        bar.close()


def _describe(e: BaseException, timeout: float) -> str:
    name = type(e).__name__
    if name == "TimeoutError" or isinstance(e, concurrent.futures.TimeoutError):
        return f"worker timed out after {timeout:g} s"
    if name == "ProcessExpired":
        return f"worker died ({e})"
    if "Actor" in name:  # RayActorError, ActorDiedError, ActorUnavailableError
        return f"worker died ({name})"
    return f"{name}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"


def _after_failure(task: Task, err: str, attempts: dict[str, int], retries: int, out: Path,
                   sets: Mapping[str, Sequence[tuple[str, Sequence[str]]]]) -> Task | None:
    """The task to resubmit for the scenes still missing, or None; fails the current scene when its
    retries are used up."""
    from attnimp_sumo.sim.counterfactual import SceneOutcome

    prog = Path(out) / "progress" / f"{task.name}.json"
    current = ""
    if prog.is_file():
        try:
            current = json.loads(prog.read_text()).get("current", "")
        except ValueError:
            current = ""
    remaining = [s for s in task.scenes
                 if not part_path(out, scene_key(s, sets.get(s.scene_id, ()))).exists()
                 and not failed_path(out, scene_key(s, sets.get(s.scene_id, ()))).exists()]
    if not remaining:
        return None
    cur = next((s for s in remaining if s.scene_id == current), remaining[0])
    attempts[cur.scene_id] = attempts.get(cur.scene_id, 0) + 1
    if attempts[cur.scene_id] > retries:
        write_outcome(out, SceneOutcome(cur, [], error=f"{err} (after {attempts[cur.scene_id]} attempt(s))"),
                      sets.get(cur.scene_id, ()))
        remaining = [s for s in remaining if s is not cur]
    if not remaining:
        return None
    return dataclasses.replace(task, scenes=tuple(remaining))


def _update_bar(bar: Any, out: Path, tasks: Sequence[Task], done_prev: dict[str, int]) -> None:
    done = known = 0
    total_est = 0
    first: dict[str, Task] = {}
    for t in tasks:
        first.setdefault(t.name, t)
    for t in first.values():
        p = out / "progress" / f"{t.name}.json"
        st = {}
        if p.is_file():
            try:
                st = json.loads(p.read_text())
            except ValueError:
                st = {}
        d, k, sd = st.get("branches_done", 0), st.get("branches_known", 0), st.get("scenes_done", 0)
        done += d
        known += k
        started = sd + (1 if st.get("current") else 0)
        per = k / started if started else 20
        total_est += k + per * max(0, len(t.scenes) - started)
    bar.total = max(int(total_est), done, 1)
    bar.n = done
    bar.refresh()


# ------------------------------------------------------------------------------------------ merge


def merge(out: str | Path, specs: Sequence[Any], sets: Mapping[str, Sequence[tuple[str, Sequence[str]]]],
          wall_seconds: float = math.nan) -> dict[str, Any]:
    """Merge the parts of ``specs`` into ``counterfactuals.parquet`` and write ``summary.json``."""
    out = Path(out)
    tables, infos, failed = [], [], []
    for s in sorted(specs, key=lambda s: s.scene_id):
        key = scene_key(s, sets.get(s.scene_id, ()))
        p = part_path(out, key)
        if p.exists():
            t = pq.read_table(p)
            tables.append(t.replace_schema_metadata(None))
            infos.append(json.loads((t.schema.metadata or {}).get(b"attnimp", b"{}")))
        elif failed_path(out, key).exists():
            failed.append(json.loads(failed_path(out, key).read_text()))
        else:
            failed.append({"scene_id": s.scene_id, "error": "not run"})
    table = pa.concat_tables(tables) if tables else schemas.COUNTERFACTUALS.empty_table()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(out / "counterfactuals.parquet", sink.getvalue().to_pybytes())
    df = table.select(["scene_id", "branch", "identical_to_control", "ego_arrived", "common_steps"]).to_pandas()
    c2 = df[df.branch == "control2"]
    pl = df[df.branch == "placebo"]
    ctrl = df[df.branch == "control"]
    bsec = [x for i in infos for x in i.get("branch_seconds", [])]
    summary = {
        "scenes_total": len(specs), "scenes_done": len(tables), "scenes_failed": len(failed),
        "failed": [{"scene_id": f["scene_id"], "error": f["error"]} for f in failed],
        "branches": len(df),
        "control_pairs": len(c2),
        "control_pairs_bit_identical": float(c2.identical_to_control.mean()) if len(c2) else None,
        "placebo_branches": len(pl),
        "placebo_ego_changed": float((~pl.identical_to_control).mean()) if len(pl) else None,
        "placebo_unavailable": sorted(i["scene_id"] for i in infos if not i.get("placebo_id")),
        "ego_arrived_in_control": sorted(ctrl.scene_id[ctrl.ego_arrived].tolist()),
        "timings": {
            "wall_seconds_this_run": wall_seconds,
            "scene_seconds_total": float(sum(i.get("seconds", 0.0) for i in infos)),
            "branch_seconds_mean": float(np.mean(bsec)) if bsec else None,
            "branch_seconds_median": float(np.median(bsec)) if bsec else None,
        },
    }
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    return summary


def scene_ids(specs: Sequence[Any]) -> list[str]:
    return [make_scene_id(s.scenario, s.seed, s.t0, s.ego_id) for s in specs]
