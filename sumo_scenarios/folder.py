"""The scenario folder: ``scenario.sumocfg``, ``scenario.toml`` and the atomic hand-over to ``out_dir``.

``scenario.toml`` (contract in HELPERS.md)::

    [scenario]  name, family, seed, split, begin [s], end [s], sumo_version
    [params]    the family's parameters (and the demand's)
    [files]     file name -> sha256 of every file in the folder except scenario.toml
"""

from __future__ import annotations

import shutil
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import tomli_w

from . import _sumo
from .files import clean_stale, publish, sha256_file, stage_for

SPLITS = ("train", "val", "test")
SUMOCFG = "scenario.sumocfg"
MANIFEST = "scenario.toml"


def write_sumocfg(folder: Path, net: str, routes: Sequence[str], additional: Sequence[str], begin: float,
                  end: float, extra: Sequence[tuple[str, str, str]] = ()) -> None:
    """``scenario.sumocfg``: the inputs (relative names, ``/``-separated: files may sit in subfolders) and
    ``<time>``; ``extra`` = (section, option, value) kept from an imported config (e.g. ("processing",
    "ignore-route-errors", "true")); those of sections "input" and "time" join the inputs and the time."""
    sections: dict[str, list[str]] = {"input": [], "time": []}
    for section, opt, value in extra:
        sections.setdefault(section, []).append(f"        <{opt} value={quoteattr(value)}/>")
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "", "<configuration>", "    <input>",
             f"        <net-file value={quoteattr(net)}/>"]
    if routes:
        lines.append(f"        <route-files value={quoteattr(','.join(routes))}/>")
    if additional:
        lines.append(f"        <additional-files value={quoteattr(','.join(additional))}/>")
    lines += [*sections.pop("input"), "    </input>", "    <time>", f'        <begin value="{_num(begin)}"/>',
              f'        <end value="{_num(end)}"/>', *sections.pop("time"), "    </time>"]
    for section, opts in sections.items():
        lines += [f"    <{section}>", *opts, f"    </{section}>"]
    lines += ["</configuration>", ""]
    (folder / SUMOCFG).write_text("\n".join(lines), encoding="utf-8")


def _num(v: float) -> str:
    return repr(float(v))


def write_manifest(folder: Path, *, name: str, family: str, seed: int, split: str, begin: float, end: float,
                   params: dict[str, Any]) -> None:
    """``scenario.toml`` with the sha256 of every other file in ``folder``, subfolders included (keyed by
    the ``/``-separated path relative to ``folder``, sorted)."""
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {list(SPLITS)}, got {split!r}")
    files = {p.relative_to(folder).as_posix(): sha256_file(p) for p in sorted(folder.rglob("*"))
             if p.is_file() and p.relative_to(folder).as_posix() != MANIFEST}
    data = {
        "scenario": {"name": name, "family": family, "seed": int(seed), "split": split,
                     "begin": float(begin), "end": float(end), "sumo_version": _sumo.sumo_version()},
        "params": {k: params[k] for k in sorted(params)},
        "files": files,
    }
    (folder / MANIFEST).write_bytes(tomli_w.dumps(data).encode())


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """Parse a scenario folder's ``scenario.toml``; missing or malformed is one line naming the file."""
    p = Path(folder) / MANIFEST
    if not p.is_file():
        raise ValueError(f"{p}: not a scenario folder (no scenario.toml)")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    for key in ("name", "family", "seed", "split", "begin", "end", "sumo_version"):
        if key not in data.get("scenario", {}):
            raise ValueError(f"{p}: [scenario] has no {key!r}")
    return data




def check_out_dir(out_dir: Path) -> None:
    """Refuse an output folder that exists and holds other data (one line); leftovers of a killed run of
    the same output are removed first."""
    if out_dir.is_dir():
        clean_stale(out_dir, out_dir.name)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ValueError(f"{out_dir}: output folder exists and is not empty; choose a new --out")


class StagingDir:
    """A temporary folder beside ``out_dir`` renamed onto it on success, removed on failure::

        with StagingDir(out) as tmp:
            ... write into tmp ...
        # out now holds the files
    """

    def __init__(self, out_dir: str | Path) -> None:
        self.out = Path(out_dir).absolute()
        check_out_dir(self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        self.tmp = stage_for(self.out)
        return self.tmp

    def __exit__(self, exc_type: object, *rest: object) -> None:
        assert self.tmp is not None
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        publish(self.tmp, self.out, last=(MANIFEST, "run.toml"))
