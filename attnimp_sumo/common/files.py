"""Folders and files: atomic writes, hashes, and the one rule for an output folder (no torch, no libsumo).

Every stage writes its outputs under a temporary name in the destination folder and renames them when
complete (:func:`atomic_write_bytes`), so a file that exists is whole. An ``--out`` folder that exists
and holds anything but the stage's own files is refused (:func:`refuse_occupied`).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path


def atomic_write_bytes(path: str | Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a temporary file in the same folder and a rename."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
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
    other = sorted({p.name for p in o.iterdir()} - set(own))
    if other:
        raise ValueError(f"{o}: --out exists and holds other data ({other[0]!r}){hint}; give a new or empty folder")
    return o
