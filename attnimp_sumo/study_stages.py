"""What a study's stages cost and which scenes get which read-outs (used by :mod:`attnimp_sumo.pipeline`).

* :func:`write_judged`: the scenes the counterfactual stage will re-simulate, known once the runs exist
  (``[study] scenes_per_run`` of each run's scenes.parquet, spread over time exactly as ``attnimp
  counterfactual --scenes N`` picks them, :func:`attnimp_sumo.common.sampling.spread`). The score stages get
  every read-out on these and ``[study] readouts`` on the others (``attnimp score --judged``).
* :func:`wait_rusage`: a child's exit code and CPU time (user + system of it and its waited-for
  descendants, ``os.wait4``): the cost of a stage whatever runs beside it.
* :class:`StageTimes`: ``stage-times.json`` of the study folder (a resumed study keeps the stages it
  skipped), and the table printed at the end of every study: each stage's CPU time and share, and the
  shares of simulation, re-simulation and scoring.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.sampling import spread
from attnimp_sumo.common.scene import make_scene_id

JUDGED_FILE = "judged-scenes.parquet"
TIMES_FILE = "stage-times.json"
#: Stage name prefixes -> the kind of work a study's CPU goes to.
KINDS = (("simulate", "simulation"), ("counterfactual", "re-simulation"), ("score", "scoring"),
         ("dataset", "dataset"), ("train", "training"), ("report", "report"),
         ("export-av2", "export (re-simulates the removal sets)"), ("predict-av2", "scoring"),
         ("run-external", "scoring (external)"))


def judged_scene_ids(run_dirs: Sequence[Path], scenes_per_run: int) -> list[str]:
    """The scene ids ``attnimp counterfactual RUN... --scenes N`` re-simulates (N = 0: every scene)."""
    import pandas as pd

    out: list[str] = []
    for run in run_dirs:
        path = Path(run) / "scenes.parquet"
        if not path.is_file():
            raise ValueError(f"{run}: run folder without scenes.parquet")
        df = pd.read_parquet(path)
        rows = sorted(((str(r.scenario), int(r.seed), float(r.t0), str(r.ego_id)) for r in df.itertuples()),
                      key=lambda x: (x[2], x[3]))
        out += [make_scene_id(*r) for r in spread(rows, scenes_per_run or None)]
    return out


def write_judged(path: Path, run_dirs: Sequence[Path], scenes_per_run: int, log: Any = print) -> list[str]:
    """Write the judged scene ids (one ``scene_id`` column) atomically; returns them."""
    import io

    import pandas as pd

    ids = judged_scene_ids(run_dirs, scenes_per_run)
    buf = io.BytesIO()
    pd.DataFrame({"scene_id": pd.Series(ids, dtype=str)}).to_parquet(buf, index=False)
    atomic_write_bytes(path, buf.getvalue())
    total = sum(len(pd.read_parquet(Path(r) / "scenes.parquet", columns=["scene_id"])) for r in run_dirs)
    log(f"[plan] {len(ids)} of the {total} branch points of {len(run_dirs)} run(s) are judged (re-simulated): "
        f"the score stages give them every read-out")
    return ids


def wait_rusage(proc: subprocess.Popen, block: bool = True) -> float | None:
    """Reap ``proc`` (``os.wait4``): None while it runs (``block`` False), else its CPU time [s] (user +
    system of it and the descendants it waited for); ``proc.returncode`` is set."""
    if proc.returncode is not None:
        return 0.0
    pid, status, ru = os.wait4(proc.pid, 0 if block else os.WNOHANG)
    if pid == 0:
        return None
    proc.returncode = os.waitstatus_to_exitcode(status)
    return ru.ru_utime + ru.ru_stime


def kind_of(stage: str) -> str:
    for prefix, kind in KINDS:
        if stage.startswith(prefix):
            return kind
    return "other"


class StageTimes:
    """Per stage: CPU [s] and wall [s] of its last complete run (``stage-times.json``, kept across resumes)."""

    def __init__(self, work: Path) -> None:
        self.path = Path(work) / TIMES_FILE
        self.rows: dict[str, dict[str, float]] = {}
        if self.path.is_file():
            try:
                self.rows = json.loads(self.path.read_text())
            except (OSError, ValueError):
                self.rows = {}

    def record(self, stage: str, cpu: float, wall: float, add: bool = False) -> None:
        """``add``: a stage that resumes itself (the counterfactual runner) adds each run to the former ones."""
        old = self.rows.get(stage, {}) if add else {}
        self.rows[stage] = {"cpu_s": round(float(cpu) + old.get("cpu_s", 0.0), 2),
                            "wall_s": round(float(wall) + old.get("wall_s", 0.0), 2)}
        atomic_write_bytes(self.path, json.dumps(self.rows, indent=1).encode())

    def table(self) -> str:
        """The stage table: CPU time and share of each stage, then per kind of work."""
        total = sum(r["cpu_s"] for r in self.rows.values()) or 1.0
        width = max([len(s) for s in self.rows] + [24])
        lines = [f"{'stage':<{width}}  {'CPU [s]':>9}  {'share':>6}  {'wall [s]':>9}"]
        for name, r in self.rows.items():
            lines.append(f"{name:<{width}}  {r['cpu_s']:>9.1f}  {100 * r['cpu_s'] / total:>5.1f}%  {r['wall_s']:>9.1f}")
        by_kind: dict[str, float] = {}
        for name, r in self.rows.items():
            by_kind[kind_of(name)] = by_kind.get(kind_of(name), 0.0) + r["cpu_s"]
        lines.append(f"{'all stages':<{width}}  {total:>9.1f}  100.0%")
        lines.append("by kind: " + ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in
                                             sorted(by_kind.items(), key=lambda kv: -kv[1])))
        sim = by_kind.get("simulation", 0.0) + by_kind.get("re-simulation", 0.0)
        lines.append(f"simulation + re-simulation: {100 * sim / total:.1f}% of the study's CPU time (CPU of each "
                     f"stage's processes, so stages side by side are not double-counted)")
        return "\n".join(lines)


def readouts_plan(readouts: str, n_judged: str) -> str:
    """One line: what the score stages compute on which scenes."""
    if readouts == "all":
        return "every read-out on every scene ([study] readouts = \"all\")"
    what = {"paper": "attention, baselines and the paper's top-k removals",
            "report": "attention, baselines and every single model-side removal"}[readouts]
    extra = "saliency, supervised scorer" if readouts == "report" else "every single removal, saliency, supervised scorer"
    return f"{what} on every scene; every read-out (+ {extra}) on the {n_judged} judged scenes"
