"""The scenario folder: ``scenario.sumocfg``, ``scenario.toml`` and the atomic hand-over to ``out_dir``.

``scenario.toml`` (contract in HELPERS.md)::

    [scenario]  name, family, seed, split, begin [s], end [s], sumo_version
    [params]    the family's parameters (and the demand's)
    [files]     file name -> sha256 of every file in the folder except scenario.toml
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import tomli_w

from . import _sumo
from .files import (
    LOCK,
    check_utf8_path,
    clean_stale,
    lock_folder,
    publish,
    refuse_held,
    sha256_file,
    stage_for,
)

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




def check_out_dir(out_dir: Path, locked: bool = False) -> None:
    """Refuse an output folder that exists and holds other data, or a dangling symbolic link (one line);
    leftovers of a killed run of the same output are removed first (a lone ``.lock`` holds nothing). A path
    that is not UTF-8 is refused (:func:`check_utf8_path`)."""
    check_utf8_path(out_dir)
    if out_dir.is_symlink() and not out_dir.exists():
        raise ValueError(f"{out_dir}: --out is a symbolic link to {os.readlink(out_dir)}, which does not exist")
    if out_dir.is_dir() and not locked:  # ``locked``: this process holds it
        refuse_held(out_dir)
        clean_stale(out_dir, out_dir.name)
    if out_dir.exists() and (not out_dir.is_dir() or any(q.name != LOCK for q in out_dir.iterdir())):
        raise ValueError(f"{out_dir}: output folder exists and is not empty; choose a new --out")


class StagingDir:
    """A temporary folder inside ``out_dir`` (created, empty, and held with an OS lock on ``out_dir/.lock``
    while the stage runs: a second run on it is refused naming the first one's process) whose entries are
    moved into it on success; removed on failure, with ``out_dir`` when this run created it::

        with StagingDir(out) as tmp:
            ... write into tmp ...
        # out now holds the files; files a user put into out meanwhile are kept (never deleted)
    """

    def __init__(self, out_dir: str | Path) -> None:
        self.out = Path(out_dir).absolute()
        check_out_dir(self.out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp: Path | None = None
        self.fd: int | None = None
        self.created = False

    def __enter__(self) -> Path:
        try:
            self.out.mkdir()
            self.created = True
        except FileExistsError:
            pass
        try:
            self.fd = lock_folder(self.out)
            check_out_dir(self.out, locked=True)  # again, under the lock
            self.tmp = stage_for(self.out)
        except BaseException:
            self._release(failed=True)
            raise
        return self.tmp

    def _release(self, failed: bool) -> None:
        if self.fd is not None:
            (self.out / LOCK).unlink(missing_ok=True)
            os.close(self.fd)
            self.fd = None
        if failed and self.created:
            with contextlib.suppress(OSError):
                self.out.rmdir()  # only when empty: nothing of anyone else is removed

    def __exit__(self, exc_type: object, *rest: object) -> None:
        assert self.tmp is not None
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self._release(failed=True)
            return
        try:
            publish(self.tmp, self.out, last=(MANIFEST, "run.toml"))
        finally:
            self._release(failed=False)
