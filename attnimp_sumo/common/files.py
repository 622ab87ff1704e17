"""Folders and files: the one rule for an output folder, folder locks, OS errors as one line (no torch, no
libsumo).

The atomic writes themselves (:func:`atomic_write_bytes`, :func:`staging_dir`, :func:`stage_for` +
:func:`publish`, :func:`clean_stale`), hashes and gzip-aware input reading are defined in
:mod:`sumo_scenarios.files`, the bottom layer, and re-exported here. An ``--out`` folder that exists and
holds anything but the stage's own files is refused (:func:`refuse_occupied`).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

# The atomic primitives live in the bottom layer (sumo_scenarios writes its scenario folders with them);
# they are re-exported here so that attnimp_sumo's modules have one place to import files from.
from sumo_scenarios.files import (  # noqa: F401 - re-exported
    LOCK,
    WRITE_ERRNOS,
    atomic_write_bytes,
    check_utf8_path,
    clean_stale,
    lock_folder,
    open_input,
    printable_path,
    process_temp_dir,
    publish,
    read_input_bytes,
    refuse_held,
    sha256_file,
    stage_for,
    staging_dir,
    sweep_process_temp,
    tmp_prefix,
    umask_mode,
)


def short_hash(text: str, n: int = 20) -> str:
    """The first ``n`` hex digits of the sha256 of ``text``: a part file's name."""
    return hashlib.sha256(text.encode()).hexdigest()[:n]



def refuse_occupied(out: str | Path, own: Iterable[str] = (), hint: str = "") -> Path:
    """Refuse an output folder that exists and is not a folder, or holds anything but ``own`` names.

    One ValueError line naming the folder and the first foreign entry; ``hint`` is appended to it.
    Returns the path.
    """
    o = Path(out)
    if not o.exists():
        return o
    if not o.is_dir():
        raise ValueError(f"{o}: --out exists and is not a folder")
    refuse_held(o)
    clean_stale(o, o.name)  # what a killed run of this stage left inside
    other = sorted({p.name for p in o.iterdir()} - set(own) - {LOCK})  # a lock alone holds nothing
    if other:
        raise ValueError(f"{o}: --out exists and holds other data ({other[0]!r}){hint}; give a new or empty folder")
    return o



def check_writable(out: str | Path) -> None:
    """Fail now, not after the work, when ``out`` cannot be written: creates and removes a temporary file
    in ``out`` (an existing folder) or in the folder that would hold it. Raises the OS's error."""
    o = Path(out)
    d = o if o.is_dir() else o.parent
    while not d.exists() and d != d.parent:
        d = d.parent
    fd, probe = tempfile.mkstemp(prefix=tmp_prefix(o.name), suffix=".tmp", dir=d)
    os.close(fd)
    os.unlink(probe)



def describe_os_error(e: OSError, out: str | Path | None = None) -> str:
    """One line for an OS error: the path the user gave and the OS's reason. A path inside a stage's
    temporary (``.<name>.<pid>.<random>.tmp``) is reported as the output it was for; a full disk (or
    quota, read-only file system, file size limit) names the file being written (a copy's destination,
    not its source) or, when the OS named none (pyarrow's writers), ``out``: the command's output."""
    reason = (str(e.strerror).splitlines() or [""])[0] if e.strerror else type(e).__name__
    name = e.filename2 if e.errno in WRITE_ERRNOS and e.filename2 is not None else e.filename
    if name is None:
        return f"{out}: cannot write there ({reason})" if out is not None and e.errno in WRITE_ERRNOS else reason
    p = Path(os.fsdecode(name))
    for i, part in enumerate(p.parts):
        target = _temp_target(part)
        if target is None:
            continue
        parent = Path(*p.parts[:i])
        rest = Path(*p.parts[i + 1:]).as_posix() if i + 1 < len(p.parts) else ""
        if not rest:
            return f"{parent}: cannot write {target} there ({reason})"
        output = parent if parent.name == target else parent / target  # staged inside the output or beside
        return f"{output}: cannot write {rest} there ({reason})"
    return f"{p}: {reason}"


def _temp_target(part: str) -> str | None:
    """``<name>`` of a temporary's name ``.<name>.<pid>.<random>.tmp`` (the name itself may hold dots)."""
    if not (part.startswith(".") and part.endswith(".tmp") and part.count(".") >= 3):
        return None
    pieces = part[1:].split(".")
    for i in range(len(pieces) - 1, 0, -1):
        if pieces[i].isdigit():
            return ".".join(pieces[:i])
    return None
