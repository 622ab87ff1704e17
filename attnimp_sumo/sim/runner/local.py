"""The local backend: a pebble process pool on this machine (``runner.backend = "local"``).

pebble enforces ``runner.task_timeout`` itself: a task running longer (counted from when a worker took
it) has its worker killed and replaced, and its future raises ``TimeoutError``; a worker that dies
makes its task's future raise ``ProcessExpired`` and is replaced too.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
from collections.abc import Callable
from typing import Any

from attnimp_sumo.common.processes import pool_temp_dir, watch_process
from attnimp_sumo.sim.runner.executors import Executor


class LocalExecutor(Executor):
    """pebble ProcessPool: a crashed worker is replaced; ``timeout`` [s] per task."""

    def __init__(self, workers: int, timeout: float, max_tasks: int = 0) -> None:
        import multiprocessing

        from pebble import ProcessPool

        self.workers = workers
        self.timeout = timeout
        # forkserver: workers start from a clean process (no pyarrow / tqdm threads of this one), and each
        # worker holds one libsumo simulation at a time.
        # Each worker ends itself when this process is gone (a kill -9 of the command leaves no worker
        # simulating on); its branch children die with it.
        # The fork server's socket folder (pymp-*) goes inside an attnimp-cf-<pid>-* folder, which the
        # counterfactual's stale-folder sweep removes after a kill -9 of this process.
        pool_temp_dir("attnimp-cf-")
        self.pool = ProcessPool(max_workers=workers, max_tasks=max_tasks, context=multiprocessing.get_context("forkserver"),
                                initializer=watch_process, initargs=(os.getpid(),))

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        return self.pool.schedule(fn, args=args, timeout=self.timeout)

    def close(self) -> None:
        self.pool.stop()
        self.pool.join()
        stop_forkserver()


def stop_forkserver() -> None:
    """End the forkserver that started the workers and wait for it. The workers are its children, and it
    reaps them; only once this process has waited for the forkserver itself does their CPU time appear in
    this process's children's usage (``getrusage(RUSAGE_CHILDREN)``, ``os.wait4`` of a study stage), so a
    study's stage-times.json counts the workers' CPU, not just the parent's. A pool started later starts a
    new forkserver."""
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    stop = getattr(server, "_stop", None)  # CPython 3.8+: close the alive pipe, then waitpid
    if callable(stop):
        with contextlib.suppress(OSError):  # ChildProcessError is an OSError
            stop()
