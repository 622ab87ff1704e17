"""``attnimp export-av2 STUDY_DIR --out DIR``: a study's scenes and their exact perturbation sets as
Argoverse 2 motion-forecasting scenarios (docs/av2.md). Neither torch nor libsumo: the re-simulation of the
removal sets runs as an ``attnimp counterfactual`` subprocess, as the study's own stages do.

Per factual scene of the study's counterfactual stage (a control and leave-one-out branches, the agents'
tracks recorded: ``[counterfactual] record_agents = true``):

- ``factual``: the scene as the dataset holds it;
- ``remove_noncausal``: every vehicle whose own deletion moved the ego by at most the floor deleted from the
  whole scenario, the future the simulator's re-simulation of that joint deletion (a ``set:noncausal``
  branch; ``sim_effect_m`` in the index says how far the joint deletion moved the ego: at most a few floors);
- ``remove_causal``: the vehicles above the floor deleted, the future their re-simulated joint deletion
  (``set:causal``);
- ``loo``: one scenario per deleted vehicle, its leave-one-out branch's re-simulated future.

The floor is the report's (``ReportConfig.noise_floor`` over the study's placebo branches); the effect is the
leave-one-out branch's ``sim_traj_delta`` [m]. The sets are re-simulated into ``STUDY_DIR/counterfactuals-sets``
(control and the two sets per scene, resumable: a rerun picks up where a killed one stopped). Branch scenes are
built by :func:`attnimp_sumo.scenes.branches.build_branch_dataset` (the anchoring rule and the skips of
``attnimp dataset branches``) into ``DIR/attnimp/branches`` (a dataset the shipped predictors read: ``attnimp
predict-av2``).

Output: ``scenarios/<id>/scenario_<id>.parquet`` and ``log_map_archive_<id>.json`` per scenario (the layout of
Argoverse 2's motion-forecasting split), ``index.parquet`` (:data:`schemas.AV2_INDEX`), ``labels.parquet``
(:data:`schemas.AV2_LABELS`), ``README.md`` (the datasheet), ``export.json`` (counts, the map report, what was
skipped) and ``export.toml`` (where it came from).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.av2.maps import MapReport, build_map, junction_shapes
from attnimp_sumo.av2.scenario import scenario_frame
from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import ReportConfig, read_toml, write_config
from attnimp_sumo.common.files import atomic_write_bytes, publish, refuse_occupied, stage_for
from attnimp_sumo.common.processes import die_with_parent

KINDS = ("factual", "remove_noncausal", "remove_causal", "loo")
SETS = {"noncausal": "remove_noncausal", "causal": "remove_causal"}
SETS_DIR = "counterfactuals-sets"
RECORD_HINT = ("add `[counterfactual] record_agents = true` to the study TOML and rerun `attnimp experiment "
               "STUDY.toml --out NEW_DIR` (the agents' futures of every branch are needed)")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def safe_id(text: str) -> str:
    """A scene id as a file-name-safe scenario id: ``grid-s6/s1/t0000600/car3`` -> ``grid-s6_s1_t0000600_car3``."""
    return _UNSAFE.sub("_", text).strip("_")


def scenario_id(factual_scene_id: str, kind: str, track: str = "") -> str:
    base = safe_id(factual_scene_id)
    if kind == "factual":
        return base
    if kind == "loo":
        return f"{base}__loo_{safe_id(track)}"
    return f"{base}__{kind}"


@dataclasses.dataclass(frozen=True)
class StudyFiles:
    root: Path
    dataset: Path
    cf: Path
    runs: dict[tuple[str, int], Path]


def check_study(study: str | Path) -> StudyFiles:
    """The study folder's dataset, counterfactuals (with the agents' tracks) and run folders, or one ValueError."""
    root = Path(study)
    if not (root / "study.toml").is_file():
        raise ValueError(f"{root}: not a study folder (no study.toml; made by `attnimp demo` / `attnimp experiment`)")
    ds, cf = root / "dataset", root / "counterfactuals"
    if not (ds / "index.parquet").is_file():
        raise ValueError(f"{ds}: the study's dataset is missing or unfinished; rerun the study's command to resume it")
    f = cf / "counterfactuals.parquet"
    if not f.is_file():
        raise ValueError(f"{cf}: the study's counterfactuals are missing or unfinished; rerun the study's command")
    names = pq.read_schema(f).names
    missing = [c for c in schemas.COUNTERFACTUAL_AGENT_FIELDS.names if c not in names]
    if missing:
        raise ValueError(f"{f}: the study's counterfactual stage did not record the agents' tracks (no "
                         f"{', '.join(missing)}); {RECORD_HINT}")
    runs: dict[tuple[str, int], Path] = {}
    for rt in sorted((root / "runs").glob("*/run.toml")):
        r = read_toml(rt)
        runs[(str(r.get("scenario")), int(r.get("seed", 0)))] = rt.parent
    if not runs:
        raise ValueError(f"{root / 'runs'}: no run folder (run.toml) in the study")
    return StudyFiles(root, ds, cf, runs)


def effect_table(cf: pd.DataFrame, floor: float) -> pd.DataFrame:
    """Per (scene, deleted vehicle) of the leave-one-out branches: sim_effect_m and causal (> floor)."""
    loo = cf[(cf["branch"] == "loo") & (cf["removed_ids"].map(len) == 1)]
    out = pd.DataFrame({"scene_id": loo["scene_id"].astype(str).to_numpy(),
                        "track_id": loo["removed_ids"].map(lambda v: str(v[0])).to_numpy(),
                        "sim_effect_m": loo["sim_traj_delta"].to_numpy(np.float64)})
    out = out.drop_duplicates(["scene_id", "track_id"])
    out["causal"] = out["sim_effect_m"] > floor
    return out.reset_index(drop=True)


def removal_sets(effects: pd.DataFrame) -> pd.DataFrame:
    """The ``--removal-sets`` table of ``attnimp counterfactual``: per scene the non-empty ``causal`` and
    ``noncausal`` sets (vehicles with a finite effect; sorted ids)."""
    rows = []
    ok = effects[np.isfinite(effects["sim_effect_m"].to_numpy(float))]
    for sid, g in ok.groupby("scene_id", sort=True):
        for name, mask in (("causal", g["causal"]), ("noncausal", ~g["causal"])):
            ids = sorted(g.loc[mask, "track_id"].astype(str))
            if ids:
                rows.append({"scene_id": sid, "name": name, "removed_ids": ids})
    return pd.DataFrame(rows, columns=["scene_id", "name", "removed_ids"])


def resimulate_sets(files: StudyFiles, sets: pd.DataFrame, log: Callable[[str], None], workers: int | None) -> Path:
    """Run (or resume) ``attnimp counterfactual`` for the removal sets into STUDY/counterfactuals-sets with the
    study's counterfactual config (only control and the sets; the agents' tracks recorded)."""
    cfg = read_toml(files.cf / "config.toml")
    inputs = cfg.get("inputs", {})
    paths = [str(p) for p in inputs.get("paths", [])]
    if not paths:
        raise ValueError(f"{files.cf / 'config.toml'}: no [inputs] paths (which runs the counterfactuals are of)")
    sec = {k: cfg[k] for k in ("sim", "horizon", "scene", "sampling", "counterfactual", "runner") if k in cfg}
    sec["counterfactual"] = {**sec.get("counterfactual", {}), "leave_one_out": False, "remove_all": False,
                             "placebo": False, "control2": False, "record_agents": True}
    out = files.root / SETS_DIR
    conf = files.root / "stage-configs" / "counterfactual-sets.toml"
    write_config(conf, sec)
    sets_file = files.root / "stage-configs" / "removal-sets.parquet"
    tbl = pa.Table.from_pandas(sets, schema=pa.schema([("scene_id", pa.string()), ("name", pa.string()),
                                                       ("removed_ids", pa.list_(pa.string()))]), preserve_index=False)
    sink = pa.BufferOutputStream()
    pq.write_table(tbl, sink)
    payload = sink.getvalue().to_pybytes()
    if not sets_file.is_file() or sets_file.read_bytes() != payload:
        atomic_write_bytes(sets_file, payload)
    argv = ["counterfactual", *paths, "--out", str(out), "--config", str(conf), "--removal-sets", str(sets_file),
            "--no-progress"]
    n = int(inputs.get("scenes_n", -1))
    if n > 0:
        argv += ["--scenes", str(n)]
    if workers:
        argv += ["--workers", str(workers)]
    log(f"[run ] re-simulating {len(sets)} removal set(s): attnimp {' '.join(argv)}")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "attnimp_sumo", *argv], check=False, preexec_fn=die_with_parent)
    if proc.returncode != 0:
        raise ValueError(f"{out}: re-simulating the removal sets failed (exit {proc.returncode}; its message is "
                         f"above); rerun the same export-av2 command to resume it")
    log(f"[done] removal sets in {time.perf_counter() - t:.1f} s")
    return out


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _licence(scene_dir: Path | None) -> str:
    if scene_dir is None:
        return "unknown"
    meta = read_toml(scene_dir / "scenario.toml").get("scenario", {}) if (scene_dir / "scenario.toml").is_file() else {}
    fam = str(meta.get("family", ""))
    name = str(meta.get("name", scene_dir.name))
    if "pasubio" in name.lower() or "pasubio" in str(meta.get("source", "")).lower():
        return "Bologna Pasubio (SUMO scenario, EPL-2.0, see sumo_scenarios/data/bologna-pasubio)"
    if fam and fam != "imported":
        return f"generated by sumo_scenarios ({fam}; the project's MIT licence)"
    return "the user's own scenario: the licence of its source"


def _write_parquet(path: Path, df: pd.DataFrame, schema: pa.Schema) -> None:
    sink = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pandas(df[list(schema.names)], schema=schema, preserve_index=False), sink)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())


def export_study(study: str | Path, out: str | Path, *, map_radius: float = 150.0, resimulate: bool = True,
                 workers: int | None = None, progress: bool = True,
                 log: Callable[[str], None] = print) -> dict[str, Any]:
    """Export a study folder into ``out`` (see the module docstring); returns the export report."""
    from tqdm import tqdm

    from attnimp_sumo.scenes.branches import build_branch_dataset
    from attnimp_sumo.scenes.lanegraph import read_lanes_table
    from attnimp_sumo.scenes.shards import load_dataset, read_index
    from attnimp_sumo.scoring.mechanisms import scene_labels

    if not map_radius > 0:
        raise ValueError(f"--map-radius: expected > 0 m, got {map_radius}")
    files = check_study(study)
    out = refuse_occupied(Path(out))
    t_start = time.perf_counter()
    cf = pd.read_parquet(files.cf / "counterfactuals.parquet",
                         columns=["scene_id", "branch", "removed_ids", "sim_traj_delta"])
    cf["removed_ids"] = cf["removed_ids"].map(lambda v: [] if v is None else [str(x) for x in v])
    placebo = cf.loc[cf["branch"] == "placebo", "sim_traj_delta"].to_numpy(np.float64)
    floor = ReportConfig().noise_floor(placebo)
    effects = effect_table(cf, floor)
    if effects.empty:
        raise ValueError(f"{files.cf}: no leave-one-out branch in the study's counterfactuals "
                         f"([counterfactual] leave_one_out is needed)")
    sets = removal_sets(effects)
    sets_dir = files.root / SETS_DIR
    cf_dirs = [files.cf]
    if resimulate and len(sets):
        cf_dirs.append(resimulate_sets(files, sets, log, workers))
    elif (sets_dir / "counterfactuals.parquet").is_file():
        cf_dirs.append(sets_dir)
    have_sets = len(cf_dirs) > 1
    set_rows = pd.DataFrame(columns=["scene_id", "branch", "removed_ids", "sim_traj_delta"])
    if have_sets:
        set_rows = pd.read_parquet(sets_dir / "counterfactuals.parquet",
                                   columns=["scene_id", "branch", "removed_ids", "sim_traj_delta"])
    set_effect = {(str(r.scene_id), str(r.branch)): float(r.sim_traj_delta) for r in set_rows.itertuples()}

    tmp = stage_for(out)
    try:
        br_dir = tmp / "attnimp" / "branches"
        br_report = build_branch_dataset(cf_dirs, files.dataset, br_dir, branches=("loo", "set"), progress=False)
        bidx = read_index(br_dir)
        fidx = read_index(files.dataset)
        wanted = set(effects["scene_id"])
        factual = {s.scene_id: s for s in load_dataset(files.dataset) if s.scene_id in wanted}
        branch_scenes = {s.scene_id: s for s in load_dataset(br_dir)}
        split_of = dict(zip(fidx["scene_id"].astype(str), fidx["split"].astype(str), strict=True))
        eff_of = {(r.scene_id, r.track_id): r.sim_effect_m for r in effects.itertuples()}
        lanes_cache: dict[Path, tuple[pd.DataFrame, list[np.ndarray], str]] = {}
        rep = MapReport()
        index_rows: list[dict[str, Any]] = []
        label_rows: list[dict[str, Any]] = []
        missing_runs: list[str] = []
        by_factual: dict[str, list[Any]] = {}
        for r in bidx.itertuples():
            by_factual.setdefault(str(r.factual_scene_id), []).append(r)
        scen_root = tmp / "scenarios"
        bar = tqdm(total=len(factual), desc="export-av2", unit="scene", disable=not progress, file=sys.stderr)
        for fid, scene in sorted(factual.items()):
            run = files.runs.get((scene.scenario, int(scene.seed)))
            if run is None:
                missing_runs.append(fid)
                bar.update(1)
                continue
            if run not in lanes_cache:
                scen_dir = Path(read_toml(run / "run.toml").get("scenario_dir", ""))
                nets = sorted(scen_dir.glob("*.net.xml*")) if scen_dir.is_dir() else []
                lanes_cache[run] = (read_lanes_table(run / "lanes.parquet"),
                                    junction_shapes(nets[0]) if nets else [], _licence(scen_dir if scen_dir.is_dir() else None))
            lanes, junctions, _lic = lanes_cache[run]
            city = scene.scenario
            fsid = scenario_id(fid, "factual")
            mp, mrep = build_map(lanes, np.asarray(scene.origin, np.float64), map_radius, junctions)
            rep.add(mrep)
            fdir = scen_root / fsid
            fdir.mkdir(parents=True)
            map_path = fdir / f"log_map_archive_{fsid}.json"
            map_path.write_text(json.dumps(mp))
            scenario_frame(scene, fsid, city).to_parquet(fdir / f"scenario_{fsid}.parquet")
            split = split_of.get(fid, "test")
            index_rows.append(dict(scenario_id=fsid, kind="factual", factual_scenario_id=fsid, scene_id=fid,
                                   removed_track_ids=[], split=split, scenario=scene.scenario,
                                   num_tracks=int(scene.num_agents), future="factual", sim_effect_m=0.0,
                                   floor_m=floor))
            relations, _state = scene_labels(scene)
            rel_of = dict(zip([str(a) for a in scene.agent_ids[1:]], relations, strict=True))
            for a in scene.agent_ids[1:]:
                a = str(a)
                e = eff_of.get((fid, a), float("nan"))
                label_rows.append(dict(scenario_id=fsid, track_id=a, sim_effect_m=e, relation=rel_of.get(a, ""),
                                       floor_m=floor, causal=bool(np.isfinite(e) and e > floor),
                                       labelled=bool(np.isfinite(e))))
            for r in by_factual.get(fid, []):
                bs = branch_scenes[str(r.scene_id)]
                removed = [str(x) for x in r.removed_ids]
                if r.branch == "loo":
                    kind, sid, eff = "loo", scenario_id(fid, "loo", removed[0]), eff_of.get((fid, removed[0]), np.nan)
                elif r.branch.startswith("set:") and r.branch[4:] in SETS:
                    kind = SETS[r.branch[4:]]
                    sid, eff = scenario_id(fid, kind), set_effect.get((fid, r.branch), np.nan)
                else:
                    continue
                d = scen_root / sid
                if d.exists():
                    raise ValueError(f"two exported scenarios have the id {sid!r} (scene ids {fid!r}); rename the "
                                     f"vehicles or scenarios so their ids differ after {_UNSAFE.pattern} -> '_'")
                d.mkdir()
                _link(map_path, d / f"log_map_archive_{sid}.json")
                scenario_frame(bs, sid, city).to_parquet(d / f"scenario_{sid}.parquet")
                index_rows.append(dict(scenario_id=sid, kind=kind, factual_scenario_id=fsid, scene_id=str(r.scene_id),
                                       removed_track_ids=removed, split=split, scenario=scene.scenario,
                                       num_tracks=int(bs.num_agents), future="resimulated", sim_effect_m=float(eff),
                                       floor_m=floor))
            bar.update(1)
        bar.close()
        if not index_rows:
            raise ValueError(f"{files.root}: no scene exported (none of the counterfactual scenes is in the dataset)")
        index = pd.DataFrame(index_rows)
        _write_parquet(tmp / "index.parquet", index, schemas.AV2_INDEX)
        _write_parquet(tmp / "labels.parquet", pd.DataFrame(label_rows), schemas.AV2_LABELS)
        counts = index["kind"].value_counts().reindex(list(KINDS), fill_value=0).astype(int).to_dict()
        n_sets = {k: int((sets["name"] == k).sum()) for k in SETS} if len(sets) else dict.fromkeys(SETS, 0)
        licences = sorted({v[2] for v in lanes_cache.values()})
        report = {
            "study": str(files.root.resolve()), "scenarios": counts, "factual_scenes": int(counts["factual"]),
            "floor_m": floor, "labels": len(label_rows),
            "unlabelled_tracks": int(sum(not r["labelled"] for r in label_rows)),
            "removal_sets": n_sets, "sets_resimulated": have_sets,
            "sets_not_exported": {k: n_sets[k] - int(counts[v]) for k, v in SETS.items()},
            "branch_build": {k: br_report[k] for k in ("built", "branches", "skipped")},
            "branch_skips": br_report.get("skipped_scenes", [])[:50],
            "scenes_without_run_folder": missing_runs, "map": dataclasses.asdict(rep), "map_radius_m": map_radius,
            "licences": licences, "seconds": round(time.perf_counter() - t_start, 1),
        }
        (tmp / "export.json").write_text(json.dumps(report, indent=2))
        write_config(tmp / "export.toml", {"inputs": {
            "study": str(files.root.resolve()), "dataset": str(files.dataset.resolve()),
            "counterfactuals": [str(d.resolve()) for d in cf_dirs], "map_radius": map_radius}})
        (tmp / "README.md").write_text(datasheet(report))
        refuse_occupied(out, own=(tmp.name,))
        publish(tmp, out, last=("index.parquet",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def datasheet(rep: dict[str, Any]) -> str:
    """The export's README.md: what it is, how it was made, what the format cannot hold, the maps' licences."""
    c, m = rep["scenarios"], rep["map"]
    skipped = rep["branch_build"]["skipped"]
    lines = [
        "# Counterfactual perturbation sets in Argoverse 2 format (attnimp-sumo)", "",
        "## What", "",
        f"{c['factual']} factual scenes of the study `{rep['study']}` as Argoverse 2 motion-forecasting scenarios "
        f"(av2 0.3.6: `scenario_<id>.parquet` + `log_map_archive_<id>.json` per folder of `scenarios/`), each with its "
        f"perturbation sets: {c['remove_noncausal']} remove-non-causal, {c['remove_causal']} remove-causal and "
        f"{c['loo']} leave-one-out scenarios. `index.parquet` lists every scenario (kind, the factual scenario it "
        "perturbs, the deleted track ids, whether its future is the recorded or the re-simulated one, and how far "
        "the deletion moved the ego in the simulation: `sim_effect_m`). `labels.parquet` holds per factual scenario "
        "and track the simulated effect of deleting that track alone [m], its relation to the ego (leader, "
        "junction foe, ...), the floor and whether it is causal (effect > floor).", "",
        "## How it was made", "",
        "SUMO traffic, 10 Hz, 2 s of history (21 steps, t0 the last; the `observed` rows) and 8 s of future (80 "
        "steps): 101 timesteps, not Argoverse 2's 50 + 60. The ego is the focal track (category 3); vehicles valid "
        "over the whole window are scored tracks (2), the others unscored (1). Positions and headings are in the "
        "SUMO net's coordinates (the map's frame); the vehicle centre, not SUMO's front bumper. Every deletion is "
        "re-simulated from the same SUMO state at t0 (os.fork, bit-exact); the effect is the mean displacement of "
        "the ego's simulated future from the control branch (`sim_traj_delta`). "
        f"The floor is {rep['floor_m']:.3g} m (the 99th percentile of the placebo deletions, at least 1 mm). "
        "Remove-non-causal deletes every vehicle at or below the floor at once, remove-causal every vehicle above "
        "it; both futures are the simulator's re-simulation of that joint deletion "
        + ("(done)." if rep["sets_resimulated"] else "(NOT done in this export: rerun export-av2 without "
                                                      "--no-resimulate; those scenarios are missing)."), "",
        f"Removal sets: causal {rep['removal_sets']['causal']}, non-causal {rep['removal_sets']['noncausal']}; "
        f"not exported (a branch skipped or not re-simulated): causal {rep['sets_not_exported']['causal']}, "
        f"non-causal {rep['sets_not_exported']['noncausal']}. Branch scenes skipped by the anchoring checks of "
        f"`attnimp dataset branches`: {', '.join(f'{k}: {v}' for k, v in sorted(skipped.items())) or 'none'} "
        "(first ones in export.json). Tracks without a leave-one-out branch (unlabelled, `labelled = false`): "
        f"{rep['unlabelled_tracks']}.", "",
        "## The map and what Argoverse 2 cannot express", "",
        f"Lanes with a point within {rep['map_radius_m']:g} m of the ego at t0: {m['lane_segments']} lane segments "
        f"in all (boundaries = SUMO's centreline +- width / 2; junction lanes are intersection segments), "
        f"{m['crossings']} pedestrian crossings (SUMO crossing lanes), drivable areas = every lane polygon plus "
        f"{m['junction_areas']} junction shapes. Exported as closely as the format allows, never dropped silently:",
        f"- successors cut by the crop's edge: {m['successors_cut_by_crop']}; neighbours cut: "
        f"{m['neighbours_cut_by_crop']};",
        f"- lanes without a successor in SUMO (dead ends, the net's border): {m['lanes_without_successor']}; without "
        f"a predecessor: {m['lanes_without_predecessor']} (empty lists);",
        f"- lanes no road vehicle may use (sidewalks, bicycle lanes, rail), not lane segments: "
        f"{m['non_vehicle_lanes_not_exported']}; walking areas: {m['walking_areas_not_exported']};",
        "- lane markings are not in SUMO: DASHED_WHITE between lanes of one edge, SOLID_WHITE at its sides, NONE "
        "in junctions; every lane type is VEHICLE; z = 0; traffic-light states are not in the format.", "",
        "## Licence of the maps", "",
        *[f"- {x}" for x in rep["licences"]], "",
        "Results of your own predictor or scorer go back into the report as the external-results table of "
        "docs/av2.md (`attnimp report --external FILE`).", "",
    ]
    return "\n".join(lines)
