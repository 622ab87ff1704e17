"""``attnimp dataset branches``: the counterfactual branches of counterfactuals folders as a dataset folder
(shards + ``index.parquet`` with the branch columns, ``config.toml``, ``build_report.json``, the factual
scenes that were missing), checked against the factual dataset's scene config (:func:`build_branch_dataset`,
:func:`is_branch_dataset`). The branch scene itself is :mod:`attnimp_sumo.scenes.branches`."""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.scenes.branches import (
    BRANCH_INDEX,
    DEFAULT_BRANCHES,
    BranchTable,
    branch_scene,
    branch_scene_id,
    check_cf_dir,
    parse_kinds,
    wanted,
)
from attnimp_sumo.scenes.build import SceneError

MISSING_FILE = "missing_factual.txt"


# ===================================================================================== the dataset


def _dataset_config(dataset: Path) -> dict[str, Any]:
    from attnimp_sumo.common.config import read_toml

    p = dataset / "config.toml"
    return read_toml(p) if p.is_file() else {}


def check_same_config(dataset: Path, ds_cfg: Mapping[str, Any], cf_dir: Path) -> None:
    """Refuse counterfactuals made with another time grid, horizon or agent rule than the dataset (their
    branches would not be its scenes' branches), in one line naming the key."""
    from attnimp_sumo.common.config import HorizonConfig, SceneConfig, SimConfig, read_toml, to_dict

    p = cf_dir / "config.toml"
    cf = read_toml(p) if p.is_file() else {}
    defaults = {"horizon": to_dict(HorizonConfig()), "scene": to_dict(SceneConfig()), "sim": to_dict(SimConfig())}
    for sec, key in (("horizon", "history_steps"), ("horizon", "future_steps"), ("scene", "radius"),
                     ("scene", "max_agents"), ("sim", "step_length")):
        a = ds_cfg.get(sec, {}).get(key, defaults[sec][key])
        b = cf.get(sec, {}).get(key, defaults[sec][key])
        if a != b:
            raise ValueError(f"{p}: made with [{sec}] {key} = {b!r}, the dataset {dataset} with {a!r}; its branches "
                             f"are not the dataset's scenes (build the dataset with the counterfactuals' config)")


def _index_table(rows: list[dict[str, Any]]) -> pa.Table:
    schema = pa.schema(list(schemas.DATASET_INDEX) + list(BRANCH_INDEX))
    return pa.Table.from_pylist(rows, schema=schema)


def build_branch_dataset(cf_dirs: Sequence[str | Path], dataset: str | Path, out: str | Path, *,
                         branches: Sequence[str] = DEFAULT_BRANCHES, shard_size: int | None = None,
                         progress: bool = True) -> dict[str, Any]:
    """The branches of ``cf_dirs`` (``attnimp counterfactual`` with ``record_agents``) whose factual scene is
    in ``dataset`` -> a dataset folder at ``out`` (shards, ``index.parquet`` with :data:`BRANCH_INDEX_COLUMNS`,
    ``config.toml``, ``build_report.json``) that every dataset consumer reads like any other. A branch scene
    inherits its factual scene's split.

    Refused in one line: a folder without the agents' tracks (with how to re-run), counterfactuals of another
    horizon / agent rule / time grid, and counterfactuals none of whose scenes is in the dataset. Branches whose
    factual scene is missing from the dataset (e.g. skipped by ``dataset build``) are skipped, counted and
    listed by id in ``OUT/missing_factual.txt`` and ``build_report.json``. Returns the build report.
    """
    from tqdm import tqdm

    from attnimp_sumo.common.config import write_config
    from attnimp_sumo.common.files import atomic_write_bytes, publish, refuse_occupied, stage_for
    from attnimp_sumo.scenes.shards import load_shard, read_index, shard_bytes

    kinds = parse_kinds(branches)
    if not cf_dirs:
        raise ValueError("dataset branches: give at least one CF_DIR")
    dataset = Path(dataset)
    index = read_index(dataset)
    ds_cfg = _dataset_config(dataset)
    ds_sec = ds_cfg.get("dataset", {})
    if ds_sec.get("kind") == "branches":
        raise ValueError(f"{dataset}: a branch dataset; --dataset takes the factual dataset it was built from "
                         f"({ds_sec.get('factual_dataset', '?')})")
    if shard_size is None:
        shard_size = int(ds_sec.get("shard_size", 256))
    if shard_size < 1:
        raise ValueError(f"--shard-size: expected >= 1, got {shard_size}")
    dirs = [check_cf_dir(d) for d in cf_dirs]
    for d in dirs:
        check_same_config(dataset, ds_cfg, d)
    out = refuse_occupied(out)

    t_start, c_start = time.perf_counter(), time.process_time()
    tables = [BranchTable(d / "counterfactuals.parquet", kinds) for d in dirs]
    read_s = time.perf_counter() - t_start
    # per factual scene: (table, control row or -1, wanted rows), in table order
    plan: dict[str, list[tuple[int, int, list[int]]]] = {}
    for ti, t in enumerate(tables):
        per: dict[str, tuple[int, list[int]]] = {}
        for i in range(t.num_rows):
            ctrl, rows = per.setdefault(t.scene_id[i], (-1, []))
            if t.branch[i] == schemas.CONTROL and ctrl < 0:
                per[t.scene_id[i]] = (i, rows)
            if wanted(t.branch[i], kinds):
                rows.append(i)
        for sid, (ctrl, rows) in per.items():
            if rows:
                plan.setdefault(sid, []).append((ti, ctrl, rows))
    known = set(index["scene_id"].astype(str))
    missing = sorted(s for s in plan if s not in known)
    n_missing_rows = sum(len(r) for s in missing for _, _, r in plan[s])
    if plan and len(missing) == len(plan):
        raise ValueError(f"{dataset}: holds none of the {len(plan)} scenes of the counterfactuals (e.g. "
                         f"{', '.join(missing[:3])}); give the dataset built from the same run folders")
    if not plan:
        raise ValueError(f"{', '.join(map(str, dirs))}: no branch of kind {', '.join(kinds)} (change --branches)")
    skipped_by_build = {}
    rep_p = dataset / "build_report.json"
    if missing and rep_p.is_file():
        try:
            listed = json.loads(rep_p.read_text()).get("skipped_scenes", [])
            skipped_by_build = {s["scene_id"]: s["reason"] for s in listed}
        except (ValueError, KeyError, TypeError):
            skipped_by_build = {}

    split_of = dict(zip(index["scene_id"].astype(str), index["split"].astype(str), strict=True))
    shards = list(dict.fromkeys(index.loc[index["scene_id"].isin(set(plan)), "shard"]))
    tmp = stage_for(out)
    try:
        index_rows: list[dict[str, Any]] = []
        built: list[Scene] = []
        meta: list[tuple[str, str, tuple[str, ...], str]] = []
        skipped: dict[str, int] = {}
        skipped_list: list[dict[str, str]] = []
        kinds_built: dict[str, int] = {}
        seen: set[str] = set()
        shard_no = 0
        apply_s = apply_cpu = 0.0
        n_built = 0

        def skip(reason: str, sid: str, msg: str) -> None:
            skipped[reason] = skipped.get(reason, 0) + 1
            if len(skipped_list) < 1000:
                skipped_list.append({"scene_id": sid, "reason": reason, "message": msg})

        def flush() -> None:
            nonlocal shard_no
            if not built:
                return
            name = f"shard-{shard_no:05d}.npz"
            atomic_write_bytes(tmp / name, shard_bytes(built))
            for s, (fid, br, rem, split) in zip(built, meta, strict=True):
                index_rows.append(dict(scene_id=s.scene_id, scenario=s.scenario, split=split, shard=name,
                                       num_agents=s.num_agents, num_nodes=s.num_nodes, seed=s.seed, t0=s.t0,
                                       ego_id=s.ego_id, factual_scene_id=fid, branch=br, removed_ids=list(rem)))
            shard_no += 1
            built.clear()
            meta.clear()

        total = sum(len(r) for s, v in plan.items() if s in known for _, _, r in v)
        bar = tqdm(total=total, desc="branches", unit="branch", disable=not progress, file=sys.stderr)
        for shard in shards:
            for fact in load_shard(dataset / shard):
                if fact.scene_id not in plan:
                    continue
                for ti, ctrl, rows in plan[fact.scene_id]:
                    t = tables[ti]
                    control = t.tracks(ctrl) if ctrl >= 0 else None
                    for i in rows:
                        w0, c0 = time.perf_counter(), time.process_time()
                        sid = branch_scene_id(fact.scene_id, t.branch[i], t.removed[i])
                        try:
                            if control is None:
                                raise SceneError("no_control", f"scene {sid}: {t.path} has no control branch of "
                                                               f"{fact.scene_id}")
                            if sid in seen:
                                raise SceneError("duplicate_branch",
                                                 f"scene {sid}: already built from an earlier CF_DIR")
                            scene = branch_scene(fact, t.tracks(i), control)
                            seen.add(sid)
                            built.append(scene)
                            meta.append((fact.scene_id, t.branch[i], t.removed[i], split_of[fact.scene_id]))
                            kind = schemas.SET if t.branch[i].startswith(f"{schemas.SET}:") else t.branch[i]
                            kinds_built[kind] = kinds_built.get(kind, 0) + 1
                            n_built += 1
                        except SceneError as e:
                            skip(e.reason, sid, str(e))
                        apply_s += time.perf_counter() - w0
                        apply_cpu += time.process_time() - c0
                        if len(built) >= shard_size:
                            flush()
                        bar.update(1)
        flush()
        bar.close()
        if n_built == 0:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(skipped.items())) or "none"
            raise ValueError(f"no branch scene built from {total} branch(es) (skipped: {why}); see the first: "
                             f"{skipped_list[0]['message'] if skipped_list else '-'}")
        atomic_write_bytes(tmp / "index.parquet", _pq_bytes(_index_table(index_rows)))
        total_s, total_cpu = time.perf_counter() - t_start, time.process_time() - c_start
        if missing:
            lines = [f"{s}\t{sum(len(r) for _, _, r in plan[s])}\t{skipped_by_build.get(s, '')}" for s in missing]
            (tmp / MISSING_FILE).write_text("# factual scene id\tbranches\treason dataset build skipped it\n"
                                            + "\n".join(lines) + "\n")
        sections = {k: ds_cfg[k] for k in ("horizon", "scene") if k in ds_cfg}
        sections["dataset"] = {"shard_size": shard_size, "features": list(ds_sec.get("features", ())),
                               "kind": "branches", "factual_dataset": str(dataset.resolve()),
                               "counterfactuals": [str(d.resolve()) for d in dirs], "branches": list(kinds)}
        sections["sim"] = {"step_length": float(ds_cfg.get("sim", {}).get("step_length", 0.1))}
        write_config(tmp / "config.toml", sections)
        reasons: dict[str, int] = {}
        for s in missing:
            r = skipped_by_build.get(s, "not in the dataset")
            reasons[r] = reasons.get(r, 0) + 1
        report = {
            "built": n_built, "branches": kinds_built,
            "factual_scenes": len({m["factual_scene_id"] for m in index_rows}),
            "skipped": skipped, "shards": shard_no,
            "missing_factual": {"scenes": len(missing), "branches": n_missing_rows, "why": reasons,
                                "first": missing[:20], "file": MISSING_FILE if missing else ""},
            "counterfactuals": [{"path": str(d.resolve()), "rows_read": t.num_rows}
                                for d, t in zip(dirs, tables, strict=True)],
            # timings [s]: the whole build (reading the tables and the factual shards, applying, writing the
            # shards) and the application of the branches alone (branch_scene and its row's arrays)
            "seconds": round(total_s, 3), "cpu_seconds": round(total_cpu, 3), "read_seconds": round(read_s, 3),
            "apply_seconds": round(apply_s, 3), "apply_cpu_seconds": round(apply_cpu, 3),
            "seconds_per_1000_branches": round(1000 * total_s / n_built, 3),
            "cpu_seconds_per_1000_branches": round(1000 * total_cpu / n_built, 3),
            "apply_seconds_per_1000_branches": round(1000 * apply_s / n_built, 3),
            "skipped_scenes": skipped_list,
        }
        (tmp / "build_report.json").write_text(json.dumps(report, indent=2))
        refuse_occupied(out, own=(tmp.name,))
        publish(tmp, out, last=("index.parquet",))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _pq_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def is_branch_dataset(path: str | Path) -> bool:
    """Whether the dataset at ``path`` was written by :func:`build_branch_dataset` (its config's [dataset] kind)."""
    return _dataset_config(Path(path)).get("dataset", {}).get("kind") == "branches"
