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
import signal
import threading
import time

from sumo_scenarios.files import alive  # noqa: F401 - re-exported (defined at the bottom layer)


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
