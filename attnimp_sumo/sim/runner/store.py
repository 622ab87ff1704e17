"""The counterfactual table's resumable store: one part file per scene, merged when all are done.

A *scene key* is (scenario, seed, t0, ego, removal sets of the scene); its result is one part file
``parts/<key-hash>.parquet`` (the scene's rows, written atomically, timings in its ``attnimp`` schema
metadata) or, when it failed in this run, ``parts/<key-hash>.failed.json`` (its error). A scene with a
part is never run again into the same ``--out``. :func:`merge` joins the parts of a list of scenes into
``counterfactuals.parquet`` (:data:`attnimp_sumo.common.schemas.COUNTERFACTUALS`) and ``summary.json``.
Used by ``attnimp counterfactual`` (the batch runner) and ``attnimp cosim``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.files import atomic_write_bytes, short_hash
from attnimp_sumo.common.scene import make_scene_id

#: The removal sets of one scene: ((name, removed vehicle ids), ...).
RemovalSets = Sequence[tuple[str, Sequence[str]]]
#: The removal sets of every scene that has any, by scene_id.
SetsByScene = Mapping[str, RemovalSets]


def scene_key(spec: Any, sets: RemovalSets) -> str:
    """Hash of (scenario, seed, t0, ego, removal sets): the part file name of a scene."""
    payload = json.dumps([spec.scenario, spec.seed, round(spec.t0 * 10), spec.ego_id,
                          [[n, list(ids)] for n, ids in sets]])
    return short_hash(payload)


def part_path(out: str | Path, key: str) -> Path:
    return Path(out) / "parts" / f"{key}.parquet"


def failed_path(out: str | Path, key: str) -> Path:
    return Path(out) / "parts" / f"{key}.failed.json"


def has_part(out: str | Path, spec: Any, sets: SetsByScene) -> bool:
    """Whether the scene ``spec`` (with its sets in ``sets``) has its rows written."""
    return part_path(out, scene_key(spec, sets.get(spec.scene_id, ()))).exists()


def is_settled(out: str | Path, spec: Any, sets: SetsByScene) -> bool:
    """Whether the scene has its rows or a failure record written (nothing left to run in this run)."""
    key = scene_key(spec, sets.get(spec.scene_id, ()))
    return part_path(out, key).exists() or failed_path(out, key).exists()


def write_outcome(out: str | Path, o: Any, sets: RemovalSets) -> None:
    """Write one scene's rows (a ``counterfactual.SceneOutcome``) as its part, atomically, or its
    failure record."""
    key = scene_key(o.spec, sets)
    info = {"scene_id": o.spec.scene_id, "placebo_id": o.placebo_id, "num_agents": o.num_agents,
            "seconds": o.seconds, "branch_seconds": o.branch_seconds, "retries": o.retries,
            **({"prune": o.prune} if o.prune else {})}
    if o.error:
        atomic_write_bytes(failed_path(out, key), json.dumps({**info, "error": o.error}).encode())
        return
    schema = schemas.counterfactuals(record_agents=bool(o.rows) and "agent_ids" in o.rows[0])
    rows = [{k: r[k] for k in schema.names} for r in o.rows]
    table = pa.Table.from_pylist(rows, schema=schema).replace_schema_metadata({"attnimp": json.dumps(info)})
    atomic_write_bytes(part_path(out, key), _parquet_bytes(table))
    failed_path(out, key).unlink(missing_ok=True)


def merge(out: str | Path, specs: Sequence[Any], sets: SetsByScene,
          wall_seconds: float = math.nan, randomness: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Merge the parts of ``specs`` into ``counterfactuals.parquet`` and write ``summary.json``
    (returned). A scene without a part counts as failed, with its failure record's error or "not run".
    ``randomness``: which sources of randomness the sessions pinned (``session.randomness_record``)."""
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
    # promote: parts written before a column was added (a folder resumed across versions) get nulls there
    table = pa.concat_tables(tables, promote_options="default") if tables else schemas.COUNTERFACTUALS.empty_table()
    atomic_write_bytes(out / "counterfactuals.parquet", _parquet_bytes(table))
    summary = _summary(table, len(specs), infos, failed, wall_seconds)
    summary["retries"] = _retries(out, infos, failed)
    if randomness is not None:
        summary["randomness"] = dict(randomness)
    if any("prune" in i for i in infos):
        summary.update(_pruning(infos))
    atomic_write_bytes(out / "summary.json", json.dumps(summary, indent=2).encode())
    return summary


def _summary(table: pa.Table, scenes_total: int, infos: Sequence[Mapping[str, Any]],
             failed: Sequence[Mapping[str, Any]], wall_seconds: float) -> dict[str, Any]:
    df = table.select(["scene_id", "branch", "identical_to_control", "ego_arrived", "common_steps"]).to_pandas()
    c2 = df[df.branch == schemas.CONTROL2]
    pl = df[df.branch == schemas.PLACEBO]
    ctrl = df[df.branch == schemas.CONTROL]
    bsec = [x for i in infos for x in i.get("branch_seconds", [])]
    return {
        "scenes_total": scenes_total, "scenes_done": len(infos), "scenes_failed": len(failed),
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


def _pruning(infos: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """How the scenes ran with ``counterfactual.prune`` and, for the validation sample, how the pruned
    deltas agree with the full ones (``sim.pruning``; within ``AGREE_M``)."""
    from attnimp_sumo.sim.pruning import AGREE_M

    pr = [i["prune"] for i in infos if "prune" in i]
    modes = {m: sum(p["mode"] == m for p in pr) for m in ("pruned", "widened", "full")}
    reach = [p["reach_m"] for p in pr if p.get("reach_m") is not None]
    rows = [{"scene_id": i["scene_id"], **r} for i in infos for r in i.get("prune", {}).get("validation", [])]
    diffs = np.array([r["diff"] for r in rows], dtype=np.float64)
    return {
        "pruning": {"scenes_pruned": modes["pruned"], "scenes_widened": modes["widened"],
                    "scenes_full": modes["full"], "reach_m_median": float(np.median(reach)) if reach else None,
                    "vehicles_pruned_mean": float(np.mean([p["pruned"] for p in pr])) if pr else None},
        "pruning_validation": {
            "scenes": len({r["scene_id"] for r in rows}), "deltas": int(diffs.size),
            "agree_within_1mm": float(np.mean(diffs <= AGREE_M)) if diffs.size else None,
            "max_disagreement_m": float(diffs.max()) if diffs.size else None,
            "disagreements": sorted((r for r in rows if r["diff"] > AGREE_M), key=lambda r: -r["diff"]),
        },
    }


RETRIES = "retries.jsonl"


def record_retry(out: str | Path, record: Mapping[str, Any]) -> None:
    """Append a worker-level retry (what died, when, which scene, which attempt) to ``OUT/retries.jsonl``
    (the batch's own process is its only writer)."""
    with (Path(out) / RETRIES).open("a", encoding="utf-8") as fh:
        fh.write(json.dumps(dict(record)) + "\n")


def _retries(out: Path, infos: Sequence[Mapping[str, Any]], failed: Sequence[Mapping[str, Any]]) -> list[dict]:
    """Every retry of this folder's runs: workers that died or timed out (``retries.jsonl``) and branch
    children that died or hung (recorded with their scene's part or failure record), oldest first."""
    out_l: list[dict] = []
    p = Path(out) / RETRIES
    if p.is_file():
        out_l += [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()]
    for i in [*infos, *failed]:
        out_l += [{**r, "scene_id": i.get("scene_id", "")} for r in i.get("retries", [])]
    return sorted(out_l, key=lambda r: (r.get("time", 0.0), r.get("scene_id", "")))


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def scene_ids(specs: Sequence[Any]) -> list[str]:
    return [make_scene_id(s.scenario, s.seed, s.t0, s.ego_id) for s in specs]
