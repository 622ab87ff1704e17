"""Choosing a backend: :func:`check_backend` (the one Ray check) and :func:`make_executor` (the factory).

Kept apart from the interface (``executors``), which the backends (``local``, ``ray_backend``) import: the
factory imports the backends, so the interface module importing them would make a cycle.
"""

from __future__ import annotations

import os

from attnimp_sumo.common.config import RunnerConfig
from attnimp_sumo.sim.runner.executors import RAY_MISSING, Executor


def check_backend(cfg: RunnerConfig) -> None:
    """Refuse (one ValueError line) a backend that cannot run here, before any work starts."""
    if cfg.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError(RAY_MISSING) from None


def make_executor(cfg: RunnerConfig, fresh_workers: bool = False) -> Executor:
    """The executor of ``cfg.backend`` with ``cfg.workers`` workers (0 = the cores here, or on Ray the
    cluster's CPUs) and ``cfg.task_timeout``.

    ``fresh_workers``: every task runs in a new worker process. Needed by ``--branching load``: SUMO 1.28
    keeps counting random draws across the libsumo sessions of one process and saves that count in a
    state, so a state saved by a process's second session does not reload to the same simulation
    (measured on the tiny cross: 372 draws in a fresh process, 646 after one earlier session; a fourth
    load-mode run in one process matched the fork table in 2 of 11 branches). The Ray backend reuses its
    actors, so load mode is refused there."""
    if cfg.backend == "ray":
        if fresh_workers:
            raise ValueError("--branching load needs a fresh process per task, which the Ray backend does not "
                             "give; use --backend local (or fork branching)")
        from attnimp_sumo.sim.runner.ray_backend import RayExecutor

        return RayExecutor(cfg.workers, cfg.address, cfg.task_timeout)
    from attnimp_sumo.sim.runner.local import LocalExecutor

    return LocalExecutor(cfg.workers or os.cpu_count() or 1, cfg.task_timeout, max_tasks=1 if fresh_workers else 0)
