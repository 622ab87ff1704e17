"""Processes die with the process that started them (Linux; no torch, no libsumo).

Nothing a stage starts may outlive it: a branch child, a pool worker or a stage subprocess of the demo
would otherwise go on simulating and writing after the user killed the command. Two mechanisms:
:func:`die_with_parent` asks the kernel to SIGKILL the calling process when its parent dies
(``PR_SET_PDEATHSIG``: direct children, e.g. ``preexec_fn`` of a subprocess, or a forked branch), and
:func:`watch_process` ends the calling process when a given process is gone (pool workers, whose parent
is the pool's fork server rather than the command itself).
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

from sumo_scenarios.files import (
    alive,  # noqa: F401 - re-exported (defined at the bottom layer)
    sweep_process_temp,
)


def die_with_parent() -> None:
    """The calling process gets SIGKILL when its parent dies; if the parent is already gone, exit now."""
    parent = os.getppid()
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl
        os._exit(4)


def watch_process(pid: int, interval: float = 0.5) -> None:
    """End this process (SIGKILL to itself, so its own children with :func:`die_with_parent` go too) once
    process ``pid`` is gone; checked every ``interval`` seconds on a daemon thread."""

    def watch() -> None:
        while alive(pid):
            time.sleep(interval)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name=f"watch-{pid}", daemon=True).start()


#: A Unix socket's path holds at most 107 bytes; the fork server's is ``<folder>/pymp-<8>/listener-<8>``.
_SOCKET_PATH_MAX = 107
_SOCKET_TAIL = len("/pymp-12345678/listener-12345678")


def pool_temp_dir(prefix: str) -> Path:
    """multiprocessing's temporary folder of this process (``pymp-*``: the fork server's socket) made inside
    a folder ``<prefix><pid>-<random>`` of the system's temp folder, which :func:`sweep_process_temp`
    (``process_temp_dir(prefix)``) removes once this process is dead: a kill -9 leaves nothing the next
    run does not remove. Call it before starting a process pool; removed at exit as multiprocessing's own.
    Returns the ``pymp-*`` folder (left where it is when an earlier pool of this process made it)."""
    import multiprocessing.util as mp_util

    sweep_process_temp(prefix)
    outer = Path(tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-"))
    if len(os.fsencode(outer)) + _SOCKET_TAIL > _SOCKET_PATH_MAX:  # the socket's path would be too long:
        outer.rmdir()  # pymp-* stays in the temp folder itself, as without this function
        return Path(mp_util.get_temp_dir())
    saved = tempfile.tempdir
    tempfile.tempdir = str(outer)  # get_temp_dir() makes its pymp-* folder in tempfile's folder, once
    try:
        made = Path(mp_util.get_temp_dir())
    finally:
        tempfile.tempdir = saved
    if made.parent != outer:
        outer.rmdir()
        return made
    # after multiprocessing's own finalizer (exitpriority -100) has removed the pymp-* folder
    mp_util.Finalize(None, shutil.rmtree, args=(str(outer),), kwargs={"ignore_errors": True}, exitpriority=-101)
    return made
