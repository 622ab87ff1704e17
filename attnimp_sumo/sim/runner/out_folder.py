"""The ``--out`` folder policy of a counterfactual batch: resume only results of the same config.

An ``--out`` that exists must be a folder holding a counterfactual ``config.toml`` (or be empty). Its
recorded config must equal this run's in every section that changes results (:data:`RESULT_SECTIONS`;
the keys of :data:`NON_RESULT_KEYS` and the whole ``[runner]`` section do not count), else the run is
refused in one line (the project's one resume rule, ``common.resume``). Used by ``attnimp counterfactual`` and ``attnimp cosim``.

A run holds its ``--out`` (:func:`claim_out`): an exclusive ``flock`` on ``OUT/.lock``, which the OS
releases when the process dies, so a second live run on the same folder is refused in one line naming the
first one's process id, and the lock of a killed run is simply taken over. A start that fails before any
scene is written (an unknown edge, an empty route file, an ``--end`` before the first scene) takes back
what it created, so the corrected rerun is not refused as "another config".
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import SECTIONS, read_toml, to_dict, write_config
from attnimp_sumo.common.files import LOCK, check_utf8_path, clean_stale, lock_folder
from attnimp_sumo.common.resume import check_same_config

#: What a run creates in its --out before its first scene (taken back when the start fails).
_SETUP = ("config.toml", "parts", "plans", "progress", "lanes", "score_parts", "points", "retries.jsonl")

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
        if any(q.name != LOCK for q in out.iterdir()):
            raise ValueError(f"{out}: exists and holds other data (no counterfactual config.toml); use another --out")
        return
    old = read_toml(cfg)
    new = _comparable({k: to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in sections.items()})
    check_same_config(out, _comparable(old), new, "results", RESULT_SECTIONS)


def _comparable(d: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for sec in RESULT_SECTIONS:
        cls = SECTIONS.get(sec)
        # a key a later version added counts as its default, so a folder of an earlier version resumes
        v = {**(to_dict(cls()) if cls is not None else {}), **dict(d.get(sec, {}))}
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
    for d in ("parts", "plans", "progress", "score_parts", "points", "lanes", "."):
        clean_stale(out / d)  # temporary files of a killed run
    for f in (out / "parts").glob("*.failed.json"):
        f.unlink()
    for f in (out / "progress").glob("*.json"):
        f.unlink()


def _has_work(out: Path) -> bool:
    """Whether a run wrote any result (a scene's part or failure record; cosim's scores and points)."""
    return any(any((out / d).glob(pat)) for d, pat in (("parts", "*.parquet"), ("parts", "*.failed.json"),
                                                       ("score_parts", "*.parquet"), ("points", "*.json")))


@contextlib.contextmanager
def claim_out(out: Path, sections: Mapping[str, Any]) -> Iterator[Path]:
    """Hold ``out`` for this run: :func:`check_out`, the lock, then :func:`prepare_out`. If the run fails
    before any scene is written, what it created is removed (the folder too, when it made it)."""
    check_utf8_path(out.absolute())
    existed = out.exists()
    check_out(out, sections)
    out.mkdir(parents=True, exist_ok=True)
    fd = lock_folder(out)
    had_config = (out / "config.toml").is_file()
    try:
        prepare_out(out, sections)
        yield out
    except BaseException:
        if not _has_work(out):
            for name in _SETUP:
                q = out / name
                if name == "config.toml" and had_config:
                    continue
                if q.is_dir():
                    shutil.rmtree(q, ignore_errors=True)
                else:
                    q.unlink(missing_ok=True)
            if not existed:
                (out / LOCK).unlink(missing_ok=True)
                with contextlib.suppress(OSError):
                    out.rmdir()
        raise
    finally:
        os.close(fd)
