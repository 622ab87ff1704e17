"""``attnimp dataset build``: run folders (``attnimp simulate``) -> a scene dataset (:mod:`attnimp_sumo.scenes.shards`).

Each run folder's tables are read and indexed once (:func:`load_run`); every recorded scene is built with
:func:`attnimp_sumo.scenes.build.build_scene` and written in shards with ``index.parquet`` and ``config.toml``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import HorizonConfig, SceneConfig
from attnimp_sumo.common.files import publish, refuse_occupied, stage_for
from attnimp_sumo.common.scene import SCENE_FEATURES, Scene
from attnimp_sumo.common.schemas import RUN_FILES
from attnimp_sumo.scenes.build import SceneError, TlsStates, build_scene
from attnimp_sumo.scenes.lanegraph import read_lanes_table
from attnimp_sumo.scenes.segments import LaneSegments
from attnimp_sumo.scenes.shards import shard_bytes
from attnimp_sumo.scenes.tracks import Tracks, read_vehicles


@dataclasses.dataclass(frozen=True)
class RunInputs:
    """A run folder's tables, each indexed once (the run folder of ``schemas.RUN_FILES``)."""

    path: Path
    scenario: str
    split: str
    step_length: float
    tracks: Tracks
    lanes: pd.DataFrame
    scenes: pd.DataFrame
    tls: TlsStates


def check_run_dir(path: str | Path) -> Path:
    """A run folder with every file of the contract, or one ValueError naming the missing one."""
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p}: run folder not found")
    for f in RUN_FILES:
        if f not in TLS_FILES and not (p / f).is_file():
            raise ValueError(f"{p}: not a run folder (missing {f}; expected {', '.join(RUN_FILES)})")
    for f in TLS_FILES:
        if not (p / f).is_file():
            raise ValueError(f"{p}: recorded by an older version (no {f}); re-simulate it with `attnimp simulate`")
    return p


#: The traffic-light files of a run folder (a run folder without them was recorded by an older version).
TLS_FILES = ("tls.parquet", "tls_links.parquet")


def read_tls(path: str | Path, lanes: pd.DataFrame, step_length: float) -> TlsStates:
    """A run folder's ``tls.parquet`` and ``tls_links.parquet`` as per-lane codes (:class:`TlsStates`)."""
    p = Path(path)
    tls = pd.read_parquet(p / "tls.parquet")
    schemas.require(tls.columns, schemas.TLS_COLUMNS, p / "tls.parquet")
    links = pd.read_parquet(p / "tls_links.parquet")
    schemas.require(links.columns, schemas.TLS_LINK_COLUMNS, p / "tls_links.parquet")
    return TlsStates.from_tables(tls, links, step_length, lanes)


def run_split(path: str | Path) -> tuple[str, str]:
    """(scenario name, split) from a run folder's ``scenario.toml`` (split "test" when absent)."""
    from attnimp_sumo.common.config import read_toml

    p = Path(path) / "scenario.toml"
    sc = read_toml(p).get("scenario", {})
    name = sc.get("name")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{p}: [scenario] name missing")
    split = sc.get("split", "test")
    if split not in {"train", "val", "test"}:
        raise ValueError(f"{p}: [scenario] split: expected train, val or test, got {split!r}")
    return name, split


def run_network_sha256(path: str | Path) -> str:
    """The network hash (``sumo_scenarios.networks``) of a run's map, from the sha256 its ``scenario.toml``
    records for the ``.net.xml`` ("" when the net is gzipped or not listed: its hash is of other bytes)."""
    from attnimp_sumo.common.config import read_toml

    files = read_toml(Path(path) / "scenario.toml").get("files", {})
    nets = sorted(k for k in files if k.endswith(".net.xml"))
    return str(files[nets[0]]) if len(nets) == 1 else ""


def load_run(path: str | Path) -> RunInputs:
    """Read and index one run folder (vehicles sorted by time once)."""
    from attnimp_sumo.common.config import SimConfig, read_toml

    p = check_run_dir(path)
    scenario, split = run_split(p)
    step_length = float(read_toml(p / "config.toml").get("sim", {}).get("step_length", SimConfig().step_length))
    scenes = pd.read_parquet(p / "scenes.parquet")
    missing = [c for c in schemas.SCENE_COLUMNS if c not in scenes.columns]
    if missing:
        raise ValueError(f"{p / 'scenes.parquet'}: missing column(s) {missing}; expected {list(schemas.SCENE_COLUMNS)}")
    tracks = Tracks.from_frame(read_vehicles(p / "vehicles.parquet"), step_length)
    lanes = read_lanes_table(p / "lanes.parquet")
    return RunInputs(p, scenario, split, step_length, tracks, lanes, scenes, read_tls(p, lanes, step_length))


def build_dataset(run_dirs: Sequence[str | Path], out: str | Path, *, horizon: HorizonConfig,
                  scene_cfg: SceneConfig, shard_size: int = 256, progress: bool = True) -> dict[str, Any]:
    """Every scene of every run -> shards, ``index.parquet``, ``config.toml``, ``build_report.json``.

    Written into a temporary folder beside ``out`` and renamed when complete. Scenes that cannot be built
    are skipped and counted by reason. Returns the build report.
    """
    import time

    from tqdm import tqdm

    from attnimp_sumo.common.config import write_config

    if shard_size < 1:
        raise ValueError(f"dataset.shard_size: expected >= 1, got {shard_size}")
    if not run_dirs:
        raise ValueError("dataset build: give at least one RUN_DIR")
    out = refuse_occupied(out)
    for r in run_dirs:
        check_run_dir(r)
        run_split(r)
    tmp = stage_for(out)
    try:
        report = _build_into(tmp, run_dirs, horizon, scene_cfg, shard_size, progress, tqdm, time)
        if report["built"] == 0:  # an empty dataset is an error that says why, not a silent success
            points = sum(r["scenes"] for r in report["runs"])
            why = ", ".join(f"{k}: {v}" for k, v in sorted(report["skipped"].items())) or "none"
            raise ValueError(f"no scene built from {len(run_dirs)} run(s) with {points} branch point(s) (skipped: "
                             f"{why}); a run without branch points needs a later `simulate --end` or a lower "
                             f"[sampling] warmup")
        # [sim] step_length is the runs' time grid (a fact of the data, read from their config.toml).
        write_config(tmp / "config.toml", {"horizon": horizon, "scene": scene_cfg,
                                           "dataset": {"shard_size": shard_size,
                                                       "features": list(SCENE_FEATURES)},
                                           "sim": {"step_length": report["step_length"] or 0.0}})
        (tmp / "build_report.json").write_text(json.dumps(report, indent=2))
        refuse_occupied(out, own=(tmp.name,))  # nothing appeared there meanwhile
        publish(tmp, out, last=("index.parquet",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _build_into(tmp: Path, run_dirs: Sequence[str | Path], horizon: HorizonConfig, scene_cfg: SceneConfig,
                shard_size: int, progress: bool, tqdm: Any, time: Any) -> dict[str, Any]:
    from attnimp_sumo.common.files import atomic_write_bytes

    index_rows: list[dict[str, Any]] = []
    skipped: dict[str, int] = {}
    skipped_list: list[dict[str, str]] = []
    runs_report = []
    seen: set[str] = set()
    step_length: float | None = None
    shard_no = 0
    build_s = 0.0
    build_cpu = 0.0
    total_built = 0
    import pyarrow.parquet as pq

    def num_rows(f: Path) -> int:
        try:
            return int(pq.read_metadata(f).num_rows)
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{f}: not a readable Parquet file ({str(e).splitlines()[0]})") from None

    total = sum(num_rows(Path(r) / "scenes.parquet") for r in run_dirs)
    bar = tqdm(total=total, desc="scenes", unit="scene", disable=not progress)
    for r in run_dirs:
        bar.set_postfix_str(Path(r).name)
        run = load_run(r)
        if step_length is None:
            step_length = run.step_length
        elif abs(run.step_length - step_length) > 1e-9:
            raise ValueError(f"{run.path / 'config.toml'}: sim.step_length {run.step_length} differs from "
                             f"{step_length} of the runs before it (one dataset, one time grid)")
        graph = LaneSegments.from_frame(run.lanes, scene_cfg.lane_segment_length)
        built: list[Scene] = []
        run_skipped: dict[str, int] = {}

        def flush(run: RunInputs = run, built: list[Scene] = built) -> None:
            nonlocal shard_no
            if not built:
                return
            name = f"shard-{shard_no:05d}.npz"
            atomic_write_bytes(tmp / name, shard_bytes(built))
            index_rows.extend(dict(scene_id=s.scene_id, scenario=s.scenario, split=run.split, shard=name,
                                   num_agents=s.num_agents, num_nodes=s.num_nodes, seed=s.seed, t0=s.t0,
                                   ego_id=s.ego_id) for s in built)
            shard_no += 1
            built.clear()

        n_built = 0
        for row in run.scenes.itertuples(index=False):
            sid = str(row.scene_id)
            t_start, c_start = time.perf_counter(), time.process_time()
            try:
                if sid in seen:
                    raise SceneError("duplicate_scene_id", f"scene {sid}: already built from an earlier run")
                scene = build_scene(run.tracks, graph, str(row.ego_id), float(row.t0), scenario=run.scenario,
                                    seed=int(row.seed), horizon=horizon, scene_cfg=scene_cfg,
                                    step_length=run.step_length, tls=run.tls)
                seen.add(sid)
                built.append(scene)
                n_built += 1
            except SceneError as e:
                run_skipped[e.reason] = run_skipped.get(e.reason, 0) + 1
                skipped[e.reason] = skipped.get(e.reason, 0) + 1
                if len(skipped_list) < 1000:
                    skipped_list.append({"scene_id": sid, "reason": e.reason, "message": str(e)})
            build_s += time.perf_counter() - t_start
            build_cpu += time.process_time() - c_start
            if len(built) >= shard_size:
                flush()
            bar.update(1)
        flush()
        total_built += n_built
        runs_report.append({"run": str(run.path.resolve()), "scenario": run.scenario, "split": run.split,
                            "net_sha256": run_network_sha256(run.path),
                            "scenes": int(len(run.scenes)), "built": n_built, "skipped": run_skipped})
    bar.close()
    idx = pd.DataFrame(index_rows, columns=list(schemas.INDEX_COLUMNS))
    idx = idx.astype({"num_agents": np.int64, "num_nodes": np.int64, "seed": np.int64, "t0": np.float64})
    atomic_write_bytes(tmp / "index.parquet", idx.to_parquet(index=False))
    stats = {}
    if len(idx):
        for col in ("num_agents", "num_nodes"):
            v = idx[col].to_numpy()
            stats[col] = {"mean": float(v.mean()), "median": float(np.median(v)), "max": int(v.max())}
    return {"built": total_built, "skipped": skipped, "shards": shard_no, "step_length": step_length,
            "build_seconds": round(build_s, 3),
            "scenes_per_second": round(total_built / build_s, 1) if build_s > 0 else None,
            "build_cpu_seconds": round(build_cpu, 3),
            "scenes_per_cpu_second": round(total_built / build_cpu, 1) if build_cpu > 0 else None,
            "stats": stats, "runs": runs_report, "skipped_scenes": skipped_list}
