"""``generate(family, seed, out_dir, density, **params)``: one generated scenario folder.

Byte-identical output for the same family, parameters, density and seed, whatever ``out_dir``: the
tools run in a scratch folder with relative names, explicit seeds, and their header comments stripped.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import Any

from . import _sumo, demand
from .families import FAMILIES, resolve_params
from .folder import SPLITS, StagingDir, write_manifest, write_sumocfg

DEFAULT_END = 900.0  # [s]


def check_family_seed(family: Any, seed: Any) -> None:
    if not isinstance(family, str) or family not in FAMILIES:
        raise ValueError(f"family: expected one of {sorted(FAMILIES)}, got {family!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")


def scenario_name(family: str, seed: int, density: str, params: dict[str, Any]) -> str:
    """``grid-s3``; ``-heavy`` for a non-medium density; ``-p<hash>`` when params differ from the defaults
    at that density (``Family.defaults(density)``: the family's, updated by the level's tuning)."""
    name = f"{family}-s{seed}"
    if density != "medium":
        name += f"-{density}"
    defaults = FAMILIES[family].defaults(density)
    changed = {k: v for k, v in params.items() if defaults[k] != v}
    if changed:
        digest = hashlib.sha256(repr(sorted(changed.items())).encode()).hexdigest()[:8]
        name += f"-p{digest}"
    return name


def generate(family: str, seed: int, out_dir: str | Path, density: str = "medium", *,
             end: float = DEFAULT_END, split: str = "train", name: str | None = None,
             **params: Any) -> Path:
    """Generate scenario ``family`` with ``seed`` into the folder ``out_dir`` (created; must be empty).

    density: "light" | "medium" | "heavy" | "dense" (insertion density, demand.DENSITIES, times the family's
        scale; "dense", the real-city level, also has per-family parameter defaults: families.FAMILIES[f].levels).
    end [s]: demand is inserted over [0, end) and ``scenario.sumocfg`` ends there.
    split: recorded in scenario.toml (the suite sets it).
    params: the family's parameters (``sumo_scenarios.list_families()``); others are refused.
    Returns the scenario folder. Raises ValueError (one line) on bad input.
    """
    check_family_seed(family, seed)
    if density not in demand.DENSITIES:
        raise ValueError(f"density: expected one of {list(demand.DENSITIES)}, got {density!r}")
    if not isinstance(end, int | float) or isinstance(end, bool) or not end > 0:
        raise ValueError(f"end: expected a positive time [s], got {end!r}")
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    fam = FAMILIES[family]
    p = resolve_params(fam, params, density)
    name = name or scenario_name(family, seed, density, p)
    dens = demand.DENSITIES[density] * fam.scale(density)
    with StagingDir(out_dir) as tmp:
        work = tmp / "_work"
        work.mkdir()
        try:
            net = fam.build(p, seed, work)
            routes = demand.build_routes(work, net, seed, dens, float(end), fam.fringe_factor, fam.min_distance)
        except (RuntimeError, ValueError) as e:  # a SUMO tool refused these parameters: one line
            raise ValueError(f"{name}: {e}") from None
        for f in (net, routes, demand.VTYPES_FILE):
            _sumo.strip_header_comments(work / f)
            shutil.move(str(work / f), str(tmp / f))
        shutil.rmtree(work)
        write_sumocfg(tmp, net, [routes], [demand.VTYPES_FILE], 0.0, float(end))
        all_params: dict[str, Any] = dict(p)
        all_params.update(density=density, insertion_density=dens, fringe_factor=fam.fringe_factor,
                          min_distance=fam.min_distance,
                          vehicle_mix=",".join(f"{vt.id}:{vt.share}" for vt in demand.VEHICLE_MIX))
        write_manifest(tmp, name=name, family=family, seed=seed, split=split, begin=0.0, end=float(end),
                       params=all_params)
    return Path(out_dir)
