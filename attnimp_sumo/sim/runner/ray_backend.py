"""The Ray backend: one Ray actor per worker, on a local or a remote Ray cluster (``runner.backend = "ray"``).

Ray enforces no time limit on an actor task, and cannot interrupt a running one but by killing its
actor, so :class:`RayExecutor` does itself what pebble does for the local backend, in a dispatcher
thread of the driver:

- it keeps the submitted tasks in its own queue and hands one to an actor only when that actor is idle
  and has started (a new actor first answers a ``ready`` call), so a task's clock starts when the task
  starts, as with pebble;
- a task still running ``timeout`` [s] after it started has its actor killed (``ray.kill``: the worker
  process, and through PR_SET_PDEATHSIG its branch children) and its future raises ``TimeoutError``;
- a task whose actor died (``os._exit`` or a crash in the worker, the OOM killer, a lost node) has Ray's
  ``RayActorError`` in its future;
- in both cases a new actor takes the old one's place and the queue goes on;
- an exception raised by the task itself is its future's exception, and the actor stays.

Actors are created with ``max_restarts=0, max_task_retries=0``: Ray neither restarts nor retries on its
own. ``runner.task_retries`` is counted per scene by the batch loop, as on the local backend.

A local Ray (no ``runner.address``) is started on loopback only: its GCS, raylet, workers and agents bind
127.0.0.1, nothing listens on another interface (Ray on Linux otherwise binds every interface and an agent
to the machine's external address). It dies with the process that started it: a watchdog process holds
a pipe from this one and, when the pipe closes (this process exited or was killed with -9), kills every
process of that Ray at once (Ray's own agents would otherwise outlive it by about a minute).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from attnimp_sumo.sim.runner.executors import RAY_MISSING, Executor

POLL_SECONDS = 0.2  # how often the dispatcher looks at timeouts and new tasks when nothing finishes


@dataclasses.dataclass
class _Job:
    future: concurrent.futures.Future
    fn: Callable[..., Any]
    args: tuple[Any, ...]


@dataclasses.dataclass
class _Worker:
    """One actor and the call it is waiting on: its ``ready`` call while it starts (``job`` None), the
    task ``job`` it runs since ``started`` (monotonic), or none when it is idle (``ref`` None)."""

    actor: Any
    ref: Any
    job: _Job | None = None
    started: float = 0.0


class RayExecutor(Executor):
    """Ray actors, one task each at a time; ``timeout`` [s] per task, enforced by killing the actor."""

    def __init__(self, workers: int, address: str, timeout: float) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError(RAY_MISSING) from None
        self.ray = ray
        if not ray.is_initialized():
            if address:
                ray.init(address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
            else:
                start_local_ray(workers)
        self.workers = workers or int(ray.cluster_resources().get("CPU", 1))
        self.timeout = timeout

        @ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)  # retries are counted per scene
        class SimActor:
            def ready(self) -> bool:
                return True

            def call(self, fn: Callable[..., Any], *args: Any) -> Any:
                return fn(*args)

        self._actor_class = SimActor
        self._pool = [self._new_worker() for _ in range(self.workers)]
        self._queue: collections.deque[_Job] = collections.deque()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._broken: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ray-executor", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------------------- the caller's side

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        """Queue ``fn(*args)`` for the next idle actor."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            if self._closed.is_set():
                raise RuntimeError("RayExecutor: submit after close")
            if self._broken is not None:
                fut.set_exception(self._broken)
                return fut
            self._queue.append(_Job(fut, fn, args))
        self._wake.set()
        return fut

    def close(self) -> None:
        """Stop the dispatcher, kill the actors; tasks not finished get cancelled or an error."""
        self._closed.set()
        self._wake.set()
        self._thread.join()
        for w in self._pool:
            self.ray.kill(w.actor, no_restart=True)
        with self._lock:
            queued, self._queue = list(self._queue), collections.deque()
        for job in queued:
            job.future.cancel()
        for w in self._pool:
            if w.job is not None and not w.job.future.done():
                w.job.future.set_exception(RuntimeError("the executor was closed before the task finished"))

    # ------------------------------------------------------------------------ the dispatcher thread

    def _run(self) -> None:
        try:
            while not self._closed.is_set():
                self._dispatch()
                waiting = {w.ref: w for w in self._pool if w.ref is not None}
                if waiting:
                    ready, _ = self.ray.wait(list(waiting), num_returns=1, timeout=POLL_SECONDS,
                                             fetch_local=False)
                    for ref in ready:
                        self._finish(waiting[ref])
                else:
                    self._wake.wait(POLL_SECONDS)
                    self._wake.clear()
                self._enforce_timeout()
        except BaseException as e:  # noqa: BLE001 - Ray itself failed: no future may wait forever
            self._fail_everything(e)

    def _dispatch(self) -> None:
        for w in self._pool:
            while w.ref is None:
                with self._lock:
                    job = self._queue.popleft() if self._queue else None
                if job is None:
                    return
                if job.future.set_running_or_notify_cancel():  # False: cancelled while queued
                    w.job, w.started = job, time.monotonic()
                    w.ref = w.actor.call.remote(job.fn, *job.args)

    def _finish(self, w: _Worker) -> None:
        ref, job = w.ref, w.job
        w.ref, w.job = None, None
        try:
            value = self.ray.get(ref)
        except (self.ray.exceptions.RayActorError, self.ray.exceptions.WorkerCrashedError) as e:
            self._replace(w)
            if job is None:  # the actor did not start: the next task waiting gets why (and counts it)
                with self._lock:
                    job = self._queue.popleft() if self._queue else None
                if job is None or not job.future.set_running_or_notify_cancel():
                    return
            job.future.set_exception(e)
        except Exception as e:  # noqa: BLE001 - the task's own exception is its result
            if job is not None:
                job.future.set_exception(e)
        else:
            if job is not None:
                job.future.set_result(value)

    def _enforce_timeout(self) -> None:
        now = time.monotonic()
        for w in self._pool:
            if w.job is not None and now - w.started > self.timeout:
                job = w.job
                self._replace(w)
                job.future.set_exception(TimeoutError(f"task ran longer than {self.timeout:g} s; its Ray actor "
                                                      f"was killed"))

    def _new_worker(self) -> _Worker:
        actor = self._actor_class.remote()
        return _Worker(actor, actor.ready.remote())

    def _replace(self, w: _Worker) -> None:
        """Kill ``w``'s actor (a no-op when it is dead already) and put a new one in its place."""
        self.ray.kill(w.actor, no_restart=True)
        new = self._new_worker()
        w.actor, w.ref, w.job, w.started = new.actor, new.ref, None, 0.0

    def _fail_everything(self, e: BaseException) -> None:
        with self._lock:
            self._broken = e
            jobs = [w.job for w in self._pool if w.job is not None] + list(self._queue)
            self._queue.clear()
        for job in jobs:
            if not job.future.done():
                job.future.set_exception(e)


# ------------------------------------------------------------------------------- a local Ray instance

LOOPBACK = "127.0.0.1"

# The watchdog (``python -c``): argv = the seconds between looks, then the root pids of its Ray (GCS,
# raylet, ...). Every WATCH_SECONDS it records those roots and their descendants (pid and start
# time, so a reused pid is never killed); when its stdin closes (the starter exited or was killed), it
# sends SIGKILL to every recorded process still alive.
WATCH_SECONDS = 0.5
_WATCHDOG = r"""
import os, select, signal, sys
every, roots = float(sys.argv[1]), {int(a) for a in sys.argv[2:]}
def start(p):
    with open(f"/proc/{p}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[19]
def tree():
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    kids.setdefault(int(f.read().rsplit(")", 1)[1].split()[1]), []).append(int(d))
            except OSError:
                pass
    out, todo = set(), [r for r in roots]
    while todo:
        p = todo.pop()
        if p not in out:
            out.add(p)
            todo += kids.get(p, [])
    return out
seen = {}
while True:
    for p in tree():
        try:
            seen.setdefault(p, start(p))
        except OSError:
            pass
    if select.select([sys.stdin], [], [], every)[0] and not os.read(sys.stdin.fileno(), 1 << 16):
        break
for p, st in seen.items():
    try:
        if start(p) == st:
            os.kill(p, signal.SIGKILL)
    except OSError:
        pass
"""


def start_local_ray(workers: int) -> subprocess.Popen | None:
    """``ray.init`` of a new local instance bound to loopback, and its watchdog (see the module doc).
    Returns the watchdog (None where /proc is missing: not Linux)."""
    import ray
    import ray._private.ray_constants as rc

    # Ray resolves "127.0.0.1" to the machine's external address unless it is told this is not a cluster
    # (the constant for this process, the variable for the processes Ray starts)
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    rc.ENABLE_RAY_CLUSTER = False
    ray.init(num_cpus=workers or None, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True,
             _node_ip_address=LOOPBACK)
    if not os.path.isdir("/proc"):
        return None
    node = ray._private.worker._global_node
    roots = [info.process.pid for infos in getattr(node, "all_processes", {}).values() for info in infos
             if getattr(info, "process", None) is not None]
    dog = subprocess.Popen([sys.executable, "-c", _WATCHDOG, str(WATCH_SECONDS), *map(str, roots)],
                           stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           start_new_session=True, close_fds=True)
    _WATCHDOGS.append(dog)  # its pipe stays open as long as this process lives
    return dog


_WATCHDOGS: list[subprocess.Popen] = []
