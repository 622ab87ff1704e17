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
    atomic_write_bytes,
    clean_stale,
    lock_folder,
    open_input,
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



def describe_os_error(e: OSError) -> str:
    """One line for an OS error: the path the user gave (a stage's temporary name is reported as the
    output it was for) and the OS's reason."""
    reason = e.strerror or type(e).__name__
    if e.filename is None:
        return reason
    p = Path(str(e.filename))
    name = p.name
    if name.startswith(".") and name.endswith(".tmp") and name.count(".") >= 3:
        target = name[1:].split(".")
        # .<name>.<pid>.<random>.tmp -> <name> (the name itself may hold dots)
        for i in range(len(target) - 1, 0, -1):
            if target[i].isdigit():
                return f"{p.parent}: cannot write {'.'.join(target[:i])} there ({reason})"
    return f"{p}: {reason}"
