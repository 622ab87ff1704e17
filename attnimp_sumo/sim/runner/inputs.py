"""What a counterfactual batch runs on: input folders as sources, scenes files, removal sets.

An input is a scenario folder (``scenario.toml`` + ``scenario.sumocfg``; its scenes are sampled, or
taken from a scenes file) or a run folder of ``attnimp simulate`` (``run.toml`` + its recorded
``scenes.parquet``, re-simulated with the [sim] config that recorded it). Every reader here raises one
ValueError line naming the file and what was wrong.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from attnimp_sumo.common.config import SimConfig, read_toml, to_dict
from attnimp_sumo.common.files import check_utf8_path


@dataclasses.dataclass(frozen=True)
class Source:
    """One input: a scenario's SUMO config, its name, the seed to simulate and the end [s]."""

    sumocfg: str
    scenario: str
    seed: int
    end: float
    path: str
    scenes: tuple[Any, ...] | None  # SceneSpec tuple, or None = sample ``--scenes N``


def resolve_source(path: str | Path, seed: int | None = None) -> Source:
    """A run folder (``run.toml``) or a scenario folder (``scenario.toml``) as a :class:`Source`.

    A run folder brings its recorded scenes (``scenes.parquet``); a scenario folder needs
    ``--scenes N`` or ``--scenes-file``. Raises ValueError naming the path and what was expected.
    """
    p = Path(path)
    check_utf8_path(p.absolute())  # SUMO takes UTF-8 paths only
    if not p.is_dir():
        raise ValueError(f"{p}: not a folder (expected a scenario folder or a run folder)")
    if (p / "run.toml").is_file():
        return _run_folder_source(p)
    if not (p / "scenario.toml").is_file():
        raise ValueError(f"{p}: neither a scenario folder (scenario.toml) nor a run folder (run.toml)")
    meta = read_toml(p / "scenario.toml").get("scenario", {})
    for k in ("name", "end"):
        if k not in meta:
            raise ValueError(f"{p / 'scenario.toml'}: [scenario] has no {k!r}")
    cfg = p / "scenario.sumocfg"
    if not cfg.is_file():
        raise ValueError(f"{p}: no scenario.sumocfg")
    _check_no_outputs(cfg)
    return Source(str(cfg.resolve()), str(meta["name"]), int(seed if seed is not None else meta.get("seed", 0)),
                  float(meta["end"]), str(p.resolve()), None)


def _run_folder_source(p: Path) -> Source:
    from attnimp_sumo.sim.counterfactual import SceneSpec

    run = read_toml(p / "run.toml")
    for k in ("scenario_dir", "scenario", "seed", "end"):
        if k not in run:
            raise ValueError(f"{p / 'run.toml'}: missing field {k!r}")
    scen = resolve_source(run["scenario_dir"], int(run["seed"]))
    scenes_file = p / "scenes.parquet"
    if not scenes_file.is_file():
        raise ValueError(f"{p}: run folder without scenes.parquet")
    df = pd.read_parquet(scenes_file)
    specs = tuple(SceneSpec(str(r.scenario), int(r.seed), float(r.t0), str(r.ego_id)) for r in df.itertuples())
    return dataclasses.replace(scen, end=float(run["end"]), path=str(p.resolve()), scenes=specs)


def check_run_sim(src: Source, sim: SimConfig) -> None:
    """A run folder's scenes are re-simulated faithfully only with the [sim] config that recorded them."""
    cfg = Path(src.path) / "config.toml"
    if not (Path(src.path) / "run.toml").is_file() or not cfg.is_file():
        return
    theirs = {**to_dict(SimConfig()), **read_toml(cfg).get("sim", {})}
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
