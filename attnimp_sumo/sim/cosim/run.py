"""``attnimp cosim``: the predictor in the loop with libsumo, deleting the vehicles it ranks highest (no torch).

The run driver: :func:`run_cosim` checks the inputs and the ``--out`` folder, co-simulates each scenario
and seed (:class:`~attnimp_sumo.sim.cosim.loop.CosimLoop`, which explains the co-simulation) in this
process or on the batch runner's executor, and merges the parts (:func:`finish`). The pieces:
:mod:`~attnimp_sumo.sim.cosim.settings` (:class:`CosimSettings`), :mod:`~attnimp_sumo.sim.cosim.client`
(the scorer process), :mod:`~attnimp_sumo.sim.cosim.holders` (the forked branch points),
:mod:`~attnimp_sumo.sim.cosim.store` (the part files), :mod:`~attnimp_sumo.sim.cosim.deletions` (the
removal sets of a scene's scores).

**Outputs** (``--out DIR``): ``scores.parquet`` (the columns of ``attnimp score``), ``counterfactuals.parquet``
and ``summary.json`` (the columns of ``attnimp counterfactual``, merged by ``runner.merge``), ``scenes.parquet``
(the branch points), ``cosim.json`` (timings and busy shares of each side) and ``config.toml``. ``attnimp
report --scores DIR/scores.parquet --counterfactuals DIR`` reads it unchanged. Parts: ``parts/`` (the
runner's store: one file per scene and removal sets), ``score_parts/`` (one scores table per scene) and
``points/`` (one file per finished branch point): a rerun with the same ``--out`` replays the simulation
(deterministic) and forks, scores and branches only what is missing; scores already written are reused.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import to_dict
from attnimp_sumo.common.files import atomic_write_bytes, sha256_file
from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import runner as rn
from attnimp_sumo.sim.cosim.client import ScorerDied
from attnimp_sumo.sim.cosim.deletions import deletions
from attnimp_sumo.sim.cosim.loop import CosimLoop
from attnimp_sumo.sim.cosim.settings import CosimSettings
from attnimp_sumo.sim.cosim.store import score_part, table_bytes

__all__ = ["CosimSettings", "ScorerDied", "deletions", "finish", "run_cosim", "run_source"]

#: [cosim] keys that do not change results (left out of config.toml's [inputs.cosim]).
NON_RESULT_COSIM_KEYS = ("threads", "reply_timeout", "save_scenes", "branch_workers")


def run_source(src: rn.Source, out: str | Path, st: CosimSettings, checkpoint: str, *, progress: bool = False,
               fault: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Co-simulate one scenario and seed into ``out`` (parts only; :func:`run_cosim` merges).

    Returns the scenes (``[(scenario, seed, t0, ego), ...]``), their removal sets and the timings.
    ``fault`` (tests): ``{"scorer_die_after": n}`` makes the scorer process die after n batches.
    """
    return CosimLoop(src, out, st, checkpoint, fault).run(progress)


def _task(src: rn.Source, out: str, st: CosimSettings, checkpoint: str,
          fault: Mapping[str, Any] | None) -> dict[str, Any]:
    """Worker body of a runner executor (pebble or Ray): one scenario and seed."""
    return run_source(src, out, st, checkpoint, progress=False, fault=fault)


def _sources(inputs: Sequence[str | Path], seed: int | None, end: float | None) -> list[rn.Source]:
    """The scenario folders to step, each with its seed and end [s] (one line for a wrong input)."""
    if not inputs:
        raise ValueError("cosim: give at least one SCENARIO_DIR")
    sources = [rn.resolve_source(p, seed) for p in inputs]
    for s in sources:
        if s.scenes is not None:
            raise ValueError(f"{s.path}: a run folder; cosim steps a scenario folder (its run.toml names it)")
    if end is not None:
        if end <= 0:
            raise ValueError(f"--end: expected a positive time [s], got {end}")
        sources = [dataclasses.replace(s, end=min(s.end, end)) for s in sources]
    names = [(s.scenario, s.seed) for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"two inputs are the same scenario and seed: {sorted(n for n in names if names.count(n) > 1)}")
    return sources


def _sections(sources: Sequence[rn.Source], st: CosimSettings, ckpt: Path) -> dict[str, Any]:
    """The run's config.toml: every section, and [inputs] (what the results depend on besides them)."""
    inputs_sec = {"paths": [s.path for s in sources], "seeds": [s.seed for s in sources],
                  "ends": [s.end for s in sources], "checkpoint_sha256": sha256_file(ckpt),
                  "record": to_dict(st.record), "importance": to_dict(st.importance),
                  "cosim": {k: v for k, v in to_dict(st.cosim).items() if k not in NON_RESULT_COSIM_KEYS}}
    return {"sim": st.sim, "horizon": st.horizon, "scene": st.scene, "sampling": st.sampling,
            "counterfactual": st.counterfactual, "record": st.record, "importance": st.importance,
            "cosim": st.cosim, "runner": st.runner, "inputs": {**inputs_sec, "checkpoint": str(ckpt)}}


def run_cosim(inputs: Sequence[str | Path], out: str | Path, st: CosimSettings, checkpoint: str | Path, *,
              seed: int | None = None, end: float | None = None, progress: bool = True,
              fault: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``attnimp cosim``: co-simulate scenario folders into ``out`` (resumed when it exists); returns the
    run summary (also ``out/cosim.json``).

    One input on the local backend runs in this process (when torch is not loaded here); several inputs,
    or ``runner.backend = "ray"``, run one task per scenario and seed on the runner's executor.
    Raises :class:`ScorerDied` (one line) when the scorer process dies; rerunning resumes.
    """
    t_wall = time.perf_counter()
    out = Path(out)
    ckpt = Path(checkpoint).resolve()
    if not ckpt.is_file():
        raise ValueError(f"{ckpt}: checkpoint not found")
    sources = _sources(inputs, seed, end)
    rn.check_backend(st.runner)
    # check, lock, config.toml, parts/, earlier failures cleared; a start that wrote nothing is taken back
    with rn.claim_out(out, _sections(sources, st, ckpt)):
        if st.runner.backend == "local" and len(sources) == 1 and "torch" not in sys.modules:
            results = [run_source(sources[0], out, st, str(ckpt), progress=progress, fault=fault)]
        else:
            results = _run_on_executor(sources, out, st, ckpt, fault)
        return finish(out, results, time.perf_counter() - t_wall)


def _run_on_executor(sources: Sequence[rn.Source], out: Path, st: CosimSettings, ckpt: Path,
                     fault: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """One task per scenario and seed on the runner's executor (a dead worker: one line, the parts stay)."""
    workers = min(st.runner.workers or os.cpu_count() or 1, len(sources))
    executor = rn.make_executor(dataclasses.replace(st.runner, workers=workers))
    try:
        futs = [executor.submit(_task, s, str(out), st, str(ckpt), fault) for s in sources]
        results = []
        for f in futs:
            try:
                results.append(f.result())
            except (ScorerDied, ValueError):
                raise
            except Exception as e:  # noqa: BLE001 - a dead worker: one line, the parts stay
                raise ScorerDied(f"cosim worker failed: {rn.describe_failure(e, st.runner.task_timeout)}; "
                                 f"rerun the same command to resume") from None
        return results
    finally:
        executor.close()


def finish(out: Path, results: Sequence[dict[str, Any]], wall: float) -> dict[str, Any]:
    """Merge the parts of ``results`` (the scenes of each task) into the run's tables and ``cosim.json``."""
    specs = [cf.SceneSpec(*x) for r in results for x in r["scenes"]]
    sets = {k: tuple((n, tuple(v)) for n, v in s) for r in results for k, s in r["sets"].items()}
    cf_summary = rn.merge(out, specs, sets, wall_seconds=wall)
    tables = [pq.read_table(score_part(out, s.scene_id)) for s in sorted(specs, key=lambda s: s.scene_id)
              if score_part(out, s.scene_id).exists()]
    info = next((r for r in results if r.get("score_names")), None)
    if tables:
        scores = pa.concat_tables([t.replace_schema_metadata(None) for t in tables])
    elif info:
        scores = schemas.scores(info["score_names"], info["layers"]).empty_table()
    else:
        scores = None
    if scores is not None:
        atomic_write_bytes(out / "scores.parquet", table_bytes(scores))
    scene_rows = sorted(((s.scene_id, s.scenario, s.seed, s.t0, s.ego_id) for s in specs), key=lambda r: (r[3], r[4]))
    atomic_write_bytes(out / "scenes.parquet", table_bytes(pa.Table.from_pylist(
        [dict(zip(("scene_id", "scenario", "seed", "t0", "ego_id"), r, strict=True)) for r in scene_rows],
        schema=schemas.SCENES)))
    summary = _summary(results, specs, cf_summary, wall, info)
    atomic_write_bytes(out / "cosim.json", json.dumps(summary, indent=2).encode())
    return summary


def _summary(results: Sequence[dict[str, Any]], specs: Sequence[cf.SceneSpec], cf_summary: Mapping[str, Any],
             wall: float, info: Mapping[str, Any] | None) -> dict[str, Any]:
    """``cosim.json``: scene counts, scenes/s and each side's busy share of the summed task walls."""
    tm = [r["timings"] for r in results]
    sum_ = {k: float(sum(t.get(k) or 0.0 for t in tm)) for k in
            ("wall_seconds", "sim_step_seconds", "sim_build_seconds", "sim_io_seconds", "sim_wait_seconds",
             "scorer_busy_seconds")}
    st_ = {k: sum(r["stats"][k] for r in results) for k in results[0]["stats"]} if results else {}
    w = max(sum_["wall_seconds"], 1e-9)
    return {
        "scenes": len(specs), "scenes_done": cf_summary["scenes_done"], "scenes_failed": cf_summary["scenes_failed"],
        "wall_seconds": wall, "scenes_per_second": len(specs) / wall if wall > 0 else None,
        "busy_share": {
            "sim_stepping": sum_["sim_step_seconds"] / w,
            "sim_scene_building": sum_["sim_build_seconds"] / w,
            "sim_io": sum_["sim_io_seconds"] / w,
            "sim_waiting_at_end": sum_["sim_wait_seconds"] / w,
            "scorer": sum_["scorer_busy_seconds"] / w,
            "branches": st_.get("branch_seconds", 0.0) / w,
        },
        "stats": st_, "per_source": [{k: r[k] for k in ("scenario", "seed", "timings", "stats")} for r in results],
        "counterfactual_summary": {k: cf_summary[k] for k in ("control_pairs_bit_identical", "placebo_ego_changed",
                                                              "branches")},
        "a2a_kind": info["a2a_kind"] if info else None,
    }
