"""Atomic files and folders, the bottom of every package (no torch, no libsumo, nothing of attnimp_sumo).

Every stage writes its outputs under a temporary name in the destination folder and renames them when
complete (:func:`atomic_write_bytes`, :func:`staging_dir`, :func:`stage_for` + :func:`publish`), so a file
that exists is whole. A temporary name is ``.<name>.<pid>.<random>.tmp``; :func:`clean_stale` removes those
of dead processes (what a killed run left). Outputs get the permissions the user's umask gives a new file
or folder (``tempfile`` alone would make them private). Also here: hashes and gzip-aware reading of SUMO
inputs. The rules of an attnimp ``--out`` folder (refusal, locks) are in ``attnimp_sumo.common.files``,
which builds on this module. Folder locks (:func:`lock_folder`, :func:`refuse_held`) are here too: a
scenario folder being written is held like every other output.
"""

from __future__ import annotations

import errno
import fcntl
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


#: The errors of a write that cannot go on: a full disk, a quota, a read-only file system, a file size limit.
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})


def _read_umask() -> int:
    mask = os.umask(0)  # the only way to read it is to set it: done once, at import, before any thread
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def umask_mode(folder: bool = False) -> int:
    """The mode a new file (0o666) or folder (0o777) gets under the process's umask (as it was at import)."""
    return (0o777 if folder else 0o666) & ~_UMASK


def printable_path(path: str | Path) -> str:
    """``path`` as text that prints anywhere: bytes that are not UTF-8 shown as ``\\xff``."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def check_utf8_path(path: str | Path) -> None:
    """Refuse, in one line naming it, a path whose bytes are not UTF-8 (Linux allows any bytes in a name;
    SUMO and the configs and tables that record paths take UTF-8 text only)."""
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{printable_path(path)}: path is not valid UTF-8; rename it (SUMO and the recorded "
                         f"configs need UTF-8 paths)") from None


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


def sweep_process_temp(prefix: str) -> None:
    """Remove the folders ``<prefix><pid>-<random>`` of the system's temp folder whose process is dead
    (a kill -9 leaves them), with everything inside."""
    base = Path(tempfile.gettempdir())
    for q in base.glob(f"{glob.escape(prefix)}*"):
        pid = q.name[len(prefix):].split("-", 1)[0]
        if q.is_dir() and not q.is_symlink() and pid.isdigit() and not alive(int(pid)):
            shutil.rmtree(q, ignore_errors=True)


def process_temp_dir(prefix: str) -> tempfile.TemporaryDirectory:
    """A temporary folder ``<prefix><pid>-<random>`` in the system's temp folder, removed when closed; the
    folders of this prefix whose process is dead are removed first (:func:`sweep_process_temp`)."""
    sweep_process_temp(prefix)
    return tempfile.TemporaryDirectory(prefix=f"{prefix}{os.getpid()}-")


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
    if o.is_dir() and not any(q for q in o.iterdir() if not _is_stale_of(q, o.name) and q.name != LOCK):
        return staging_dir(o, o.name)
    return staging_dir(o.parent, o.name)


def _is_stale_of(q: Path, name: str) -> bool:
    parts = q.name.split(".")
    pid = parts[-3] if q.name.startswith(f".{name}.") and len(parts) >= 4 else ""
    return q.name.endswith(".tmp") and pid.isdigit() and not alive(int(pid))


def publish(tmp: Path, out: str | Path, last: tuple[str, ...] = ()) -> None:
    """Put the finished folder ``tmp`` (from :func:`stage_for`) in place as ``out``: one rename beside it,
    or, when ``out`` exists (staged inside it, or a folder that appeared during the run), each entry
    renamed into ``out`` with the names in ``last`` (the files that say a folder is complete) moved last.

    Nothing already in ``out`` is deleted or overwritten: files a user put there while the stage ran stay,
    and an entry of ``tmp`` whose name is taken there is refused in one line before anything moves (the
    finished output is then kept, visible, as ``<out>.unpublished-<pid>``)."""
    o = Path(out)
    if not o.is_dir():
        os.replace(tmp, o)
        return
    entries = sorted(tmp.iterdir(), key=lambda q: (q.name in last, last.index(q.name) if q.name in last else 0))
    taken = [q.name for q in entries if os.path.lexists(o / q.name)]
    if taken:
        kept = o.with_name(f"{o.name}.unpublished-{os.getpid()}")
        os.replace(tmp, kept)
        raise ValueError(f"{o}: {taken[0]!r} appeared there while this stage ran; nothing there was replaced, "
                         f"the finished output is in {kept}")
    for q in entries:
        os.replace(q, o / q.name)
    tmp.rmdir()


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
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        if e.filename is None:  # a write's error names no file: name the one being written
            raise OSError(e.errno, e.strerror or str(e), str(p)) from e
        raise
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


#: The lock file of a folder held by a live run (:func:`lock_folder`).
LOCK = ".lock"


def lock_folder(folder: str | Path) -> int:
    """Hold ``folder`` (which must exist) for this process: an exclusive ``flock`` on ``folder/.lock``,
    released by the OS when the process ends however it ends, so a killed run's lock is simply taken over.
    Returns the file descriptor (close it to release). A folder held by a live process is refused in one
    line naming that process's id."""
    d = Path(folder)
    fd = os.open(d / LOCK, os.O_RDWR | os.O_CREAT, umask_mode())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise ValueError(f"{d}: in use by a live run (process {holder}); wait for it to finish or use "
                         f"another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def refuse_held(folder: str | Path) -> None:
    """Refuse, in the one line of :func:`lock_folder`, a folder held by a live run; a no-op otherwise
    (no lock file, or one whose process is gone)."""
    d = Path(folder)
    if not (d / LOCK).is_file():
        return
    try:
        fd = os.open(d / LOCK, os.O_RDONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        raise ValueError(f"{d}: in use by a live run (process {holder}); wait for it to finish or use "
                         f"another --out") from None
    finally:
        os.close(fd)
