"""Atomic files and folders, the bottom of every package (no torch, no libsumo, nothing of attnimp_sumo).

Every stage writes its outputs under a temporary name in the destination folder and renames them when
complete (:func:`atomic_write_bytes`, :func:`staging_dir`, :func:`stage_for` + :func:`publish`), so a file
that exists is whole. A temporary name is ``.<name>.<pid>.<random>.tmp``; :func:`clean_stale` removes those
of dead processes (what a killed run left). Outputs get the permissions the user's umask gives a new file
or folder (``tempfile`` alone would make them private). Also here: hashes and gzip-aware reading of SUMO
inputs. The rules of an attnimp ``--out`` folder (refusal, locks) are in ``attnimp_sumo.common.files``,
which builds on this module.
"""

from __future__ import annotations

import glob
import gzip
import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import BinaryIO


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists (a zombie counts as gone for our purposes only once reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_umask() -> int:
    mask = os.umask(0)  # the only way to read it is to set it: done once, at import, before any thread
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def umask_mode(folder: bool = False) -> int:
    """The mode a new file (0o666) or folder (0o777) gets under the process's umask (as it was at import)."""
    return (0o777 if folder else 0o666) & ~_UMASK


def tmp_prefix(name: str) -> str:
    """The prefix of this process's temporary files for ``name``: ``.<name>.<pid>.`` (see :func:`clean_stale`)."""
    return f".{name}.{os.getpid()}."


def clean_stale(parent: str | Path, name: str | None = None) -> list[Path]:
    """Remove the temporary files and folders ``.<name>.<pid>.<random>.tmp`` in ``parent`` (any name when
    ``name`` is None) whose process is dead: what a killed stage left behind. Those of live processes stay.
    Returns what was removed."""
    d = Path(parent)
    if not d.is_dir():
        return []
    removed = []
    pattern = f".{glob.escape(name)}.*.tmp" if name is not None else ".*.tmp"
    for q in d.glob(pattern):
        parts = q.name.split(".")
        pid = parts[-3] if len(parts) >= 4 else ""
        if not pid.isdigit() or alive(int(pid)):
            continue
        if q.is_dir() and not q.is_symlink():
            shutil.rmtree(q, ignore_errors=True)
        else:
            q.unlink(missing_ok=True)
        removed.append(q)
    return removed


def staging_dir(parent: str | Path, name: str) -> Path:
    """A new temporary folder ``.<name>.<pid>.*.tmp`` in ``parent`` (the umask's folder mode), to be renamed
    to ``name`` when complete; the leftovers of dead runs for ``name`` are removed first."""
    Path(parent).mkdir(parents=True, exist_ok=True)
    clean_stale(parent, name)
    tmp = Path(tempfile.mkdtemp(prefix=tmp_prefix(name), suffix=".tmp", dir=parent))
    tmp.chmod(umask_mode(folder=True))
    return tmp


def stage_for(out: str | Path) -> Path:
    """The temporary folder in which to build output folder ``out``: beside it, or inside it when ``out``
    is an existing empty folder (so an empty writable ``--out`` under a read-only parent works)."""
    o = Path(out)
    if o.is_dir() and not any(q for q in o.iterdir() if not _is_stale_of(q, o.name)):
        return staging_dir(o, o.name)
    return staging_dir(o.parent, o.name)


def _is_stale_of(q: Path, name: str) -> bool:
    parts = q.name.split(".")
    pid = parts[-3] if q.name.startswith(f".{name}.") and len(parts) >= 4 else ""
    return q.name.endswith(".tmp") and pid.isdigit() and not alive(int(pid))


def publish(tmp: Path, out: str | Path, last: tuple[str, ...] = ()) -> None:
    """Put the finished folder ``tmp`` (from :func:`stage_for`) in place as ``out``: one rename beside it,
    or, staged inside ``out``, each entry renamed into ``out`` with the names in ``last`` (the files that
    say a folder is complete) moved last."""
    o = Path(out)
    if tmp.parent == o:
        entries = sorted(tmp.iterdir(), key=lambda q: (q.name in last, last.index(q.name) if q.name in last else 0))
        for q in entries:
            os.replace(q, o / q.name)
        tmp.rmdir()
        return
    if o.is_dir():
        for q in o.iterdir():  # only leftovers of dead runs can be here (the caller refused anything else)
            shutil.rmtree(q, ignore_errors=True) if q.is_dir() else q.unlink(missing_ok=True)
        o.rmdir()
    os.replace(tmp, o)


def atomic_write_bytes(path: str | Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a temporary file in the same folder and a rename."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=tmp_prefix(p.name), suffix=".tmp", dir=p.parent)
    try:
        os.fchmod(fd, umask_mode())
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def sha256_file(path: str | Path | None) -> str:
    """Hex sha256 of a file's bytes ("" for no path)."""
    if not path:
        return ""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def open_input(path: str | Path) -> BinaryIO:
    """Open a SUMO input file for reading as SUMO does: gzip-compressed when it starts with gzip's magic
    bytes (``.net.xml.gz``, ``.rou.xml.gz``), plain otherwise."""
    p = Path(path)
    fh = p.open("rb")
    if fh.read(2) == b"\x1f\x8b":
        fh.close()
        return gzip.open(p, "rb")  # type: ignore[return-value]
    fh.seek(0)
    return fh


def read_input_bytes(path: str | Path) -> bytes:
    """The (decompressed) bytes of a SUMO input file (:func:`open_input`)."""
    with open_input(path) as fh:
        return fh.read()
