"""The ``--out`` folder policy of a counterfactual batch: resume only results of the same config.

An ``--out`` that exists must be a folder holding a counterfactual ``config.toml`` (or be empty). Its
recorded config must equal this run's in every section that changes results (:data:`RESULT_SECTIONS`;
the keys of :data:`NON_RESULT_KEYS` and the whole ``[runner]`` section do not count), else the run is
refused in one line. Used by ``attnimp counterfactual`` and ``attnimp cosim``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import read_toml, to_dict, write_config

# Sections of config.toml whose values change results (a results folder is refused when they differ).
RESULT_SECTIONS = ("sim", "horizon", "scene", "sampling", "counterfactual", "inputs")
NON_RESULT_KEYS = {"counterfactual": ("branch_timeout", "branch_retries")}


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
    old = read_toml(cfg)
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


def prepare_out(out: Path, sections: Mapping[str, Any]) -> None:
    """Check ``out`` (:func:`check_out`), record this run's config in it and clear what an earlier run
    left that this one redoes: its failure records (failed scenes are retried) and progress files."""
    check_out(out, sections)
    out.mkdir(parents=True, exist_ok=True)
    write_config(out / "config.toml", sections)
    (out / "parts").mkdir(exist_ok=True)
    for f in (out / "parts").glob("*.failed.json"):
        f.unlink()
    for f in (out / "progress").glob("*.json"):
        f.unlink()
