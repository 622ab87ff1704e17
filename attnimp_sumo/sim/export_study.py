"""Which branch of which study ``attnimp export-branch`` exports: the study folder's inputs
(:class:`StudyInputs`, :func:`read_study`), scene ids (:func:`parse_scene_id`, :func:`locate`, the
nearest known ones for a typo) and the counterfactuals rows of a scene."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import (
    HorizonConfig,
    SceneConfig,
    SimConfig,
    load_section,
    read_config,
    read_toml,
)
from attnimp_sumo.sim.counterfactual import SceneSpec
from attnimp_sumo.sim.runner.inputs import Source, resolve_source

# ------------------------------------------------------------------------------------------- the study


@dataclasses.dataclass(frozen=True)
class StudyInputs:
    """What ``STUDY_DIR`` says about its scenes: sources, the [sim] [horizon] [scene] the harness used.

    kind: ``study`` (a folder of ``attnimp demo``/``experiment``), ``counterfactuals`` (an ``attnimp
    counterfactual --out`` folder), ``run`` (``attnimp simulate --out``) or ``scenario``. sources: the
    runs or scenario folders (a ``scenario`` kind resolves its source per seed). config_file: where [sim]
    came from ("" = the defaults). table: counterfactuals.parquet when there is one.
    """

    path: Path
    kind: str
    sources: tuple[Source, ...]
    sim: SimConfig
    horizon: HorizonConfig
    scene: SceneConfig
    config_file: str
    table: Path | None
    plans: tuple[Path, ...] = ()


def read_study(path: str | Path, config: str | Path | None = None) -> StudyInputs:
    """``STUDY_DIR`` as :class:`StudyInputs`: a study, counterfactuals, run or scenario folder.

    ``config`` (a TOML with [sim] [horizon] [scene]) is accepted only for a scenario folder: the others
    bring the config their scenes were made with. Raises ValueError naming the folder and what was expected.
    """
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p}: not a folder (expected a study, counterfactuals, run or scenario folder)")
    cf = None
    if (p / "counterfactuals" / "config.toml").is_file():
        cf, kind = p / "counterfactuals", "study"
    elif (p / "config.toml").is_file() and "inputs" in read_toml(p / "config.toml"):
        cf, kind = p, "counterfactuals"
    if config and (cf is not None or (p / "run.toml").is_file() or (p / "runs").is_dir()):
        raise ValueError(f"--config: {p} brings the config its scenes were made with; --config is only "
                         f"for a scenario folder")
    if cf is not None:
        data = read_toml(cf / "config.toml")
        inputs = data["inputs"]
        paths, seeds = list(inputs.get("paths", [])), list(inputs.get("seeds", []))
        if len(paths) != len(seeds) or not paths:
            raise ValueError(f"{cf / 'config.toml'}: [inputs] needs paths and seeds of one length")
        sources = tuple(resolve_source(q, int(s)) for q, s in zip(paths, seeds, strict=True))
        table = cf / "counterfactuals.parquet"
        return _inputs(p, kind, sources, data, str(cf / "config.toml"), table if table.is_file() else None,
                       tuple(sorted((cf / "plans").glob("*.json"))))
    if (p / "run.toml").is_file():
        cfg = p / "config.toml"
        data = read_toml(cfg) if cfg.is_file() else {}
        return _inputs(p, "run", (resolve_source(p),), data, str(cfg) if cfg.is_file() else "", None)
    if (p / "runs").is_dir():
        runs = sorted(q for q in (p / "runs").iterdir() if (q / "run.toml").is_file())
        if not runs:
            raise ValueError(f"{p}: runs/ holds no run folder (run.toml)")
        cfg = next((c for c in (p / "stage-configs" / "counterfactual.toml", p / "study.toml") if c.is_file()), None)
        data = read_toml(cfg) if cfg else {}
        return _inputs(p, "study", tuple(resolve_source(q) for q in runs), data, str(cfg or ""), None)
    if (p / "scenario.toml").is_file():
        resolve_source(p)  # checks the folder (scenario.sumocfg, no outputs)
        data = read_config(config, ("sim", "horizon", "scene")) if config else {}
        return _inputs(p, "scenario", (), data, str(config or ""), None)
    raise ValueError(f"{p}: not a study folder (runs/, counterfactuals/), a counterfactuals folder (config.toml "
                     f"with [inputs]), a run folder (run.toml) or a scenario folder (scenario.toml)")


def _inputs(p: Path, kind: str, sources: tuple[Source, ...], data: dict[str, Any], cfg: str,
            table: Path | None, plans: tuple[Path, ...] = ()) -> StudyInputs:
    return StudyInputs(p, kind, sources, load_section(SimConfig, data, "sim"),
                       load_section(HorizonConfig, data, "horizon"), load_section(SceneConfig, data, "scene"),
                       cfg, table, plans)


_SCENE_ID = re.compile(r"^(?P<scenario>[^/]+)/s(?P<seed>\d+)/t(?P<t>\d{7,})/(?P<ego>.+)$")


def parse_scene_id(text: str) -> SceneSpec | None:
    """``scenario/s<seed>/t<t0 in 0.1 s, 7 digits>/<ego>`` as a SceneSpec (None when malformed)."""
    m = _SCENE_ID.match(text)
    if not m:
        return None
    spec = SceneSpec(m["scenario"], int(m["seed"]), int(m["t"]) / 10.0, m["ego"])
    return spec if spec.scene_id == text else None


def known_scenes(study: StudyInputs) -> list[SceneSpec] | None:
    """Every scene the study names: the runs' scenes.parquet, the sampled plans and the table's scene ids
    (None for a scenario folder: any scene of its scenario is a branch point)."""
    if study.kind == "scenario":
        return None
    import json

    out: dict[str, SceneSpec] = {}
    for src in study.sources:
        for s in src.scenes or ():
            out[s.scene_id] = s
    for plan in study.plans:
        for x in json.loads(plan.read_text()):
            s = SceneSpec(*x)
            out[s.scene_id] = s
    if study.table is not None:
        import pandas as pd

        df = pd.read_parquet(study.table, columns=["scenario", "seed", "t0", "ego_id"]).drop_duplicates()
        for r in df.itertuples():
            s = SceneSpec(str(r.scenario), int(r.seed), float(r.t0), str(r.ego_id))
            out[s.scene_id] = s
    return sorted(out.values(), key=lambda s: (s.scenario, s.seed, s.t0, s.ego_id))


def nearest_scenes(known: Sequence[SceneSpec], spec: SceneSpec, n: int = 5) -> list[str]:
    """Up to ``n`` scene ids nearest ``spec``: of its scenario and seed (else scenario, else any), nearest t0."""
    pool = ([k for k in known if (k.scenario, k.seed) == (spec.scenario, spec.seed)]
            or [k for k in known if k.scenario == spec.scenario] or list(known))
    pool.sort(key=lambda k: (abs(k.t0 - spec.t0), k.ego_id != spec.ego_id, k.t0, k.ego_id))
    return [k.scene_id for k in pool[:n]]


def locate(study: StudyInputs, scene_id: str) -> tuple[Source, SceneSpec]:
    """The source and spec of ``scene_id``; an unknown id is one ValueError listing the nearest ones."""
    known = known_scenes(study)
    spec = parse_scene_id(scene_id)
    if spec is None:
        eg = f", e.g. {known[0].scene_id}" if known else ""
        raise ValueError(f"{scene_id!r} is not a scene id (scenario/s<seed>/t<t0 in 0.1 s, 7 digits>/<ego>{eg})")
    if study.kind == "scenario":
        src = resolve_source(study.path, spec.seed)
        if src.scenario != spec.scenario:
            raise ValueError(f"scene {scene_id!r}: {study.path} is scenario {src.scenario!r}, not {spec.scenario!r}")
        return src, spec
    assert known is not None
    if spec.scene_id not in {k.scene_id for k in known}:
        pairs = sorted({f"{k.scenario}/s{k.seed}" for k in known})
        where = "" if f"{spec.scenario}/s{spec.seed}" in pairs else (
            f" (no scene of {spec.scenario}/s{spec.seed}; it has {', '.join(pairs[:8])}{' ...' if len(pairs) > 8 else ''})")
        near = nearest_scenes(known, spec)
        raise ValueError(f"scene {scene_id!r} is not in {study.path}{where}; nearest existing: "
                         f"{', '.join(near) if near else 'none (no scenes)'}")
    for src in study.sources:
        if (src.scenario, src.seed) == (spec.scenario, spec.seed):
            return src, spec
    raise ValueError(f"scene {scene_id!r}: no input of {study.path} is scenario {spec.scenario!r} seed {spec.seed}")


def table_rows(study: StudyInputs, scene_id: str) -> list[dict[str, Any]]:
    """The counterfactuals.parquet rows of one scene (empty without a table)."""
    if study.table is None:
        return []
    import pandas as pd

    cols = ["scene_id", "branch", "removed_ids", "ego_x", "ego_y", "ego_yaw", "ego_speed", "ego_arrived"]
    df = pd.read_parquet(study.table, columns=cols, filters=[("scene_id", "==", scene_id)])
    return df.to_dict("records")


def matching_row(rows: Sequence[dict[str, Any]], removed: Sequence[str]) -> dict[str, Any] | None:
    """The first table row whose removal is the set ``removed`` (control for none)."""
    want = set(removed)
    for r in rows:
        if set(map(str, r["removed_ids"])) == want:
            return r
    return None
