"""The counterfactual progress bar counts scenes (a total known from the start) and never runs backwards,
whatever the branch estimate does (issue 24, item 9)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from attnimp_sumo.sim.runner.progress import ProgressBar, progress_path


@dataclasses.dataclass
class _Task:
    name: str
    scenes: tuple


def _write(out: Path, name: str, **st) -> None:
    p = progress_path(out, name)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"current": "", "branches_done": 0, "branches_known": 0, "scenes_done": 0, **st}))


def test_the_bar_counts_scenes_of_a_fixed_total_and_never_goes_backwards(tmp_path):
    tasks = [_Task("a", (1, 2, 3)), _Task("b", (4, 5))]
    bar = ProgressBar(tmp_path, tasks, enabled=False)
    seen = []
    # a first scene with few branches, then scenes with many: the branch estimate grows a lot
    for st in ({"current": "s1", "branches_known": 3, "branches_done": 3},
               {"scenes_done": 1, "current": "s2", "branches_known": 60, "branches_done": 10},
               {"scenes_done": 2, "current": "s3", "branches_known": 200, "branches_done": 150},
               {"scenes_done": 1, "current": "s2", "branches_known": 60, "branches_done": 10}):  # a stale read
        _write(tmp_path, "a", **st)
        bar.update()
        seen.append((bar.bar.n, bar.bar.total, bar.bar.n / bar.bar.total))
    assert {t for _, t, _ in seen} == {5}
    shares = [s for _, _, s in seen]
    assert shares == sorted(shares), seen
    bar.close()
