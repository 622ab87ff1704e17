"""The scorer process seen from the simulation side (no torch here: the model runs in that process).

:class:`ScorerClient` starts ``python -m attnimp_sumo.model.scorer_process`` and talks to it through
:mod:`attnimp_sumo.common.pipe` frames: requests with :func:`~attnimp_sumo.common.pipe.write_message` on
its stdin, replies read without blocking from its stdout into a :class:`~attnimp_sumo.common.pipe.FrameReader`.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa

from attnimp_sumo.common.config import ImportanceConfig, to_dict
from attnimp_sumo.common.pipe import FrameReader, write_message
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.common.scene import Scene


class ScorerDied(RuntimeError):
    """The scorer process ended while scenes were waiting for it (the run can be resumed)."""


class ScorerClient:
    """The scorer process (``python -m attnimp_sumo.model.scorer_process``) seen from the simulation side.

    ``send`` never blocks for long (the scorer drains its input on a thread); ``poll`` reads whatever
    replies are complete. ``busy_seconds`` sums the scorer's own compute time per batch [s].
    """

    def __init__(self, checkpoint: str | Path, importance: ImportanceConfig, threads: int,
                 die_after: int = 0) -> None:
        cmd = [sys.executable, "-m", "attnimp_sumo.model.scorer_process", "--checkpoint", str(checkpoint),
               "--importance", json.dumps(to_dict(importance)), "--threads", str(int(threads))]
        if die_after:
            cmd += ["--die-after", str(int(die_after))]
        env = dict(os.environ)
        if threads:
            env.setdefault("OMP_NUM_THREADS", str(threads))
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, bufsize=0,
                                     close_fds=True, preexec_fn=die_with_parent)
        self.fd = self.proc.stdout.fileno()
        self._frames = FrameReader()
        self.info: dict[str, Any] | None = None
        self.busy_seconds = 0.0
        self.batches = 0
        self.started = time.perf_counter()

    def send(self, rid: int, scenes: Sequence[Scene]) -> None:
        """Request the scores of ``scenes`` (reply ``rid``)."""
        try:
            write_message(self.proc.stdin, ("score", rid, list(scenes)))
        except (BrokenPipeError, OSError):
            self.check_alive(force=True)

    def poll(self, timeout: float = 0.0) -> list[tuple]:
        """Complete replies (``("scores", rid, table, busy)`` or ``("error", rid, text)``); raises
        :class:`ScorerDied` when the process is gone and ValueError when it refused the checkpoint."""
        out = []
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return out
        chunk = os.read(self.fd, 1 << 20)
        if not chunk:
            self.check_alive(force=True)
        for msg in self._frames.feed(chunk):
            if msg[0] == "ready":
                self.info = msg[1]
            elif msg[0] == "fatal":
                raise ValueError(msg[2])
            elif msg[0] == "scores":
                table = pa.ipc.open_stream(msg[2]).read_all()
                self.busy_seconds += float(msg[3])
                self.batches += 1
                out.append(("scores", msg[1], table, float(msg[3])))
            else:
                out.append(msg)
        return out

    def check_alive(self, force: bool = False) -> None:
        """Raise :class:`ScorerDied` when the process has ended (``force``: wait for it to end)."""
        rc = self.proc.poll()
        if rc is None and force:
            rc = self.proc.wait(timeout=10)
        if rc is not None:
            how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
            raise ScorerDied(f"the scorer process died ({how})")

    def close(self, kill: bool = False) -> None:
        """Ask the scorer to finish and wait for it (``kill``: end it now)."""
        if kill and self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(Exception):
            write_message(self.proc.stdin, None)
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        with contextlib.suppress(Exception):
            self.proc.stdout.close()
