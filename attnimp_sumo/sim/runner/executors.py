"""Where a batch's tasks run: the :class:`Executor` interface (the factory is ``backends.make_executor``).

Two backends, each a module: ``local`` (a pebble process pool on this machine, :class:`LocalExecutor`)
and ``ray_backend`` (Ray actors on a local or remote Ray cluster, :class:`RayExecutor`). Both give the
same guarantees, which the batch's retry loop relies on:

- a task runs in a worker process of its own, one task per worker at a time;
- a task running longer than ``runner.task_timeout`` [s] (counted from when a worker starts it) is
  stopped by killing its worker, which is replaced; its future raises a ``TimeoutError``;
- a task whose worker dies (a crash, ``os._exit``, the OOM killer) gets a future that raises (pebble's
  ``ProcessExpired``, Ray's ``RayActorError``); the worker is replaced;
- an executor never retries a task itself: ``runner.task_retries`` is counted per scene by the batch
  loop, which resubmits a failed task for its scenes still missing (``batch``).

:func:`describe_failure` turns any of these failures into the one line of a failure record.
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable, Sequence
from typing import Any

RAY_MISSING = "--backend ray: Ray is not installed (pip install 'attnimp-sumo[distributed]')"


class Executor:
    """A pool of workers that run tasks; ``workers`` is their count."""

    workers: int = 1

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        raise NotImplementedError

    def map_simple(self, fn: Callable[..., Any], argsets: Sequence[tuple[Any, ...]]) -> list[Any]:
        futs = [self.submit(fn, *a) for a in argsets]
        return [f.result() for f in futs]

    def close(self) -> None:
        pass


def describe_failure(e: BaseException, timeout: float) -> str:
    """One line for a task's failure: a timeout, a dead worker (either backend) or an exception."""
    name = type(e).__name__
    if name == "TimeoutError" or isinstance(e, concurrent.futures.TimeoutError):
        return f"worker timed out after {timeout:g} s"
    if name == "ProcessExpired":
        return f"worker died ({e})"
    if "Actor" in name:  # RayActorError, ActorDiedError, ActorUnavailableError
        return f"worker died ({name})"
    return f"{name}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
