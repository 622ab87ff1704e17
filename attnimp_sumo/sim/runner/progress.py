"""Progress files of a batch's tasks: ``progress/<task>.json``, written by the worker, read by the driver.

A task's worker keeps ``{"current": scene_id in progress ("" between scenes), "branches_done",
"branches_known", "scenes_done"}`` there (atomically, at most every 0.25 s for branches, at once when a
scene starts or ends). The driver draws the progress bar from them and, when a worker died or timed out,
reads which scene it was on. A task resubmitted after a failure continues the counters of its file.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from attnimp_sumo.common.files import atomic_write_bytes


def progress_path(out: str | Path, task_name: str) -> Path:
    return Path(out) / "progress" / f"{task_name}.json"


def read_progress(out: str | Path, task_name: str) -> dict[str, Any]:
    """The progress of a task ({} when it has none yet or the file is not valid JSON)."""
    p = progress_path(out, task_name)
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except ValueError:
        return {}


class ProgressWriter:
    """The worker side: counters of one task, flushed to its progress file."""

    def __init__(self, out: str | Path, task_name: str) -> None:
        self.path = progress_path(out, task_name)
        self.state: dict[str, Any] = {"current": "", "branches_done": 0, "branches_known": 0, "scenes_done": 0}
        if self.path.is_file():  # a resubmitted task continues the counters of the one whose worker died
            with contextlib.suppress(ValueError):
                self.state.update({k: v for k, v in json.loads(self.path.read_text()).items() if k != "current"})
        self._last = 0.0

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last > 0.25:
            self._last = now
            atomic_write_bytes(self.path, json.dumps(self.state).encode())

    def scene_started(self, scene_id: str, branches: int) -> None:
        self.state["current"] = scene_id
        self.state["branches_known"] += branches
        self.flush(True)

    def branch_done(self) -> None:
        self.state["branches_done"] += 1
        self.flush()

    def scene_done(self) -> None:
        self.state["scenes_done"] += 1
        self.state["current"] = ""
        self.flush(True)


class ProgressBar:
    """The driver side: a tqdm bar of the scenes done over the scenes of all tasks (a count known from the
    start, so the bar never runs backwards), the branches done and the estimated total in its postfix.

    ``tasks`` is the list of tasks submitted so far (a resubmitted task shares its first one's name and
    file); a task's branch count is estimated from its scenes started so far (20 a scene before any)."""

    def __init__(self, out: Path, tasks: Sequence[Any], enabled: bool) -> None:
        from tqdm import tqdm

        self.out = out
        self.tasks = tasks
        self.bar = tqdm(total=max(1, self._scenes()), unit="scene", desc="counterfactual", disable=not enabled,
                        dynamic_ncols=True, smoothing=0.05)

    def _first(self) -> dict[str, Any]:
        first: dict[str, Any] = {}
        for t in self.tasks:
            first.setdefault(t.name, t)
        return first

    def _scenes(self) -> int:
        return sum(len(t.scenes) for t in self._first().values())

    def update(self) -> None:
        done = scenes = 0
        total_est = 0.0
        for t in self._first().values():
            st = read_progress(self.out, t.name)
            d, k, sd = st.get("branches_done", 0), st.get("branches_known", 0), st.get("scenes_done", 0)
            done += d
            scenes += sd
            started = sd + (1 if st.get("current") else 0)
            per = k / started if started else 20
            total_est += k + per * max(0, len(t.scenes) - started)
        self.bar.total = max(1, self._scenes())
        self.bar.n = max(self.bar.n, min(scenes, self.bar.total))  # never backwards
        self.bar.set_postfix_str(f"{done}/~{max(int(total_est), done)} branches", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        self.update()
        self.bar.close()
