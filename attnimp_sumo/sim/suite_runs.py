"""A whole suite at once: simulate every scenario of a suite folder, and measure what the suite holds.

:func:`simulate_suite` (``attnimp simulate SUITE_DIR --seed N --out RUNS_DIR [--workers N]``) runs
``attnimp simulate`` on every scenario of the suite's ``suite.toml`` into ``RUNS_DIR/<dir>`` (``dir`` the
scenario's folder name in the suite), ``workers`` at a time. Each run is its own ``attnimp simulate``
process (a fresh process per libsumo session, so a run is exactly the single-scenario command's: SUMO
counts random draws across the sessions of one process), dying with this one. Resumable: a scenario whose
run folder holds ``run.toml`` (``simulate`` publishes the folder only when complete, run.toml last) is
skipped, so a killed batch continues where it stopped. A failing scenario is recorded with the last line of
its message and the others go on. ``RUNS_DIR`` is held by an OS lock (``RUNS_DIR/.lock``) while it runs.

:func:`measure_suite` (``attnimp scenarios measure SUITE_DIR --runs RUNS_DIR --dataset DATASET_DIR``)
writes, per family x density, what the suite's scenes hold into ``suite.toml`` as ``[[measured]]`` rows
(after a ``[measure]`` table naming its inputs), replacing any earlier ones: scenarios, runs found, scenes,
mean and median agents per scene (``index.parquet`` ``num_agents``: the ego and every vehicle within the
dataset's ``[scene] radius``), mean lane nodes per scene, and the runs' ``[traffic]`` statistics
(:mod:`attnimp_sumo.sim.traffic_stats`) averaged over the runs of the group.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from attnimp_sumo.common.config import read_toml
from attnimp_sumo.common.files import atomic_write_bytes, lock_folder, umask_mode
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.common.resume import check_same_config

SUITE_FILE = "suite.toml"

#: The [traffic] keys averaged over the runs of a family x density group by :func:`measure_suite`.
TRAFFIC_KEYS = ("vehicles", "teleport_share", "mean_speed", "stop_share", "mean_present", "lane_changes_per_vehicle")


def is_suite(path: str | Path) -> bool:
    """Whether ``path`` is a suite folder (it holds ``suite.toml``)."""
    return (Path(path) / SUITE_FILE).is_file()


@dataclasses.dataclass
class SuiteRunResult:
    """What :func:`simulate_suite` did: scenario names simulated now, skipped (already complete), and
    failed (name -> the last line of its error); ``seconds`` [s] the wall time."""

    done: list[str] = dataclasses.field(default_factory=list)
    skipped: list[str] = dataclasses.field(default_factory=list)
    failed: dict[str, str] = dataclasses.field(default_factory=dict)
    seconds: float = 0.0


def _rows(suite_dir: Path) -> list[dict]:
    from sumo_scenarios.suites import read_suite

    rows = read_suite(suite_dir)
    for r in rows:
        for k in ("name", "dir"):
            if k not in r:
                raise ValueError(f"{suite_dir / SUITE_FILE}: a [[scenario]] row has no {k!r}")
    return rows


def _complete(run_dir: Path, seed: int) -> str | None:
    """None when ``run_dir`` is a complete run of ``seed``; else why it cannot be skipped ('' = not there)."""
    p = run_dir / "run.toml"
    if not p.is_file():
        return ""
    try:
        got = read_toml(p).get("seed")
    except ValueError as e:
        return str(e)
    try:
        check_same_config(p, {"run": {"seed": got}}, {"run": {"seed": seed}}, f"a run (seed {got}, not {seed})",
                          hint="remove it or use another --out")
    except ValueError as e:
        return str(e)
    return None


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()]
    return lines[-1] if lines else "(no message)"


def simulate_suite(suite_dir: str | Path, seed: int, runs_dir: str | Path, *, workers: int = 1,
                   end: float | None = None, config: str | Path | None = None, progress: bool = True,
                   command: Callable[[Path, Path], list[str]] | None = None) -> SuiteRunResult:
    """Simulate every scenario of the suite folder ``suite_dir`` with ``seed`` into ``runs_dir/<dir>``.

    ``workers`` simulations at a time, each its own process; ``end`` [s] and ``config`` (a TOML of
    ``attnimp simulate --config``) are passed to every run. Skips complete runs (``run.toml`` of the same
    seed); a run folder of another seed is a failure of that scenario. Never raises for one scenario:
    failures are in the result (exit code is the caller's). ``command(scenario_dir, run_dir)`` replaces
    the argv of one run (tests). Raises ValueError (one line) for a folder that is no suite or a bad
    ``workers``.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    suite_dir, runs_dir = Path(suite_dir), Path(runs_dir)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"--workers: expected a positive integer, got {workers!r}")
    rows = _rows(suite_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    fd = lock_folder(runs_dir)
    res = SuiteRunResult()
    todo: list[tuple[str, Path, Path]] = []
    for r in rows:
        why = _complete(runs_dir / r["dir"], seed)
        if why is None:
            res.skipped.append(r["name"])
        elif why:
            res.failed[r["name"]] = why
        else:
            todo.append((r["name"], Path(r["path"]), runs_dir / r["dir"]))

    def argv(scn: Path, out: Path) -> list[str]:
        if command is not None:
            return command(scn, out)
        a = [sys.executable, "-m", "attnimp_sumo", "simulate", str(scn), "--seed", str(seed), "--out", str(out),
             "--quiet"]
        if end is not None:
            a += ["--end", repr(float(end))]
        if config is not None:
            a += ["--config", str(Path(config).absolute())]
        return a

    bar = tqdm(total=len(rows), initial=len(res.skipped) + len(res.failed), desc="simulate suite", unit="scn",
               file=sys.stderr, disable=not progress)
    running: dict[subprocess.Popen, tuple[str, Any]] = {}
    try:
        while todo or running:
            while todo and len(running) < workers:
                name, scn, out = todo.pop(0)
                log = tempfile.TemporaryFile()  # noqa: SIM115 - closed when its process is collected (or in finally)
                proc = subprocess.Popen(argv(scn, out), stdout=log, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, preexec_fn=die_with_parent)
                running[proc] = (name, log)
            time.sleep(0.1)
            for proc in [p for p in running if p.poll() is not None]:
                name, log = running.pop(proc)
                log.seek(0)
                text = log.read().decode(errors="replace")
                log.close()
                if proc.returncode == 0:
                    res.done.append(name)
                else:
                    res.failed[name] = f"exit {proc.returncode}: {_last_line(text)}"
                bar.set_postfix_str(f"{name}{' FAILED' if proc.returncode else ''}; {len(res.failed)} failed")
                bar.update(1)
    finally:  # interrupted: no simulation keeps running
        for proc in running:
            proc.kill()
        for proc, (_, log) in running.items():
            proc.wait()
            log.close()
        bar.close()
        os.close(fd)
    res.seconds = time.perf_counter() - t_start
    return res


# ------------------------------------------------------------------------------------ measure


def _density_of(row: dict, suite_density: str) -> str:
    """A suite row's density: its own, else its scenario's manifest, else the suite's."""
    if "density" in row:
        return str(row["density"])
    try:
        return str(read_toml(Path(row["path"]) / "scenario.toml").get("params", {}).get("density", suite_density))
    except ValueError:
        return suite_density


def measure_table(suite_dir: str | Path, runs_dir: str | Path, dataset_dir: str | Path) -> list[dict[str, Any]]:
    """The ``[[measured]]`` rows (see the module docstring), in the suite's order of families and densities.

    A group without runs or scenes keeps its counts (0) and leaves out the means it cannot have.
    """
    import numpy as np
    import pandas as pd

    from sumo_scenarios.demand import DENSITIES

    suite_dir, runs_dir, dataset_dir = Path(suite_dir), Path(runs_dir), Path(dataset_dir)
    rows = _rows(suite_dir)
    head = read_toml(suite_dir / SUITE_FILE).get("suite", {})
    idx_path = dataset_dir / "index.parquet"
    if not idx_path.is_file():
        raise ValueError(f"{dataset_dir}: not a dataset folder (no index.parquet)")
    idx = pd.read_parquet(idx_path)
    missing = [c for c in ("scenario", "num_agents", "num_nodes") if c not in idx.columns]
    if missing:
        raise ValueError(f"{idx_path}: no column(s) {missing}")
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((str(r.get("family", "")), _density_of(r, str(head.get("density", "medium")))), []).append(r)
    dens_order = {d: i for i, d in enumerate(DENSITIES)}
    fam_order = {f: i for i, f in enumerate(dict.fromkeys(str(r.get("family", "")) for r in rows))}
    out = []
    for (fam, dens) in sorted(groups, key=lambda k: (fam_order[k[0]], dens_order.get(k[1], len(dens_order)), k[1])):
        members = groups[(fam, dens)]
        names = {str(r["name"]) for r in members}
        scenes = idx[idx["scenario"].isin(names)]
        traffic = []
        for r in members:
            p = runs_dir / r["dir"] / "run.toml"
            if p.is_file():
                traffic.append(read_toml(p).get("traffic", {}))
        row: dict[str, Any] = {"family": fam, "density": dens, "scenarios": len(members), "runs": len(traffic),
                               "scenes": len(scenes)}
        if len(scenes):
            row["agents_mean"] = round(float(scenes["num_agents"].mean()), 3)
            row["agents_median"] = float(scenes["num_agents"].median())
            row["lane_nodes_mean"] = round(float(scenes["num_nodes"].mean()), 2)
        for k in TRAFFIC_KEYS:
            vals = [float(t[k]) for t in traffic if k in t]
            if vals:
                row[k] = round(float(np.mean(vals)), 5)
        out.append(row)
    return out


def _without_measured(text: str) -> str:
    """suite.toml without its ``[measure]`` table and ``[[measured]]`` rows (always written at the end)."""
    lines = text.splitlines(keepends=True)
    for i, ln in enumerate(lines):
        if ln.strip() in ("[measure]", "[[measured]]"):
            return "".join(lines[:i]).rstrip("\n") + "\n"
    return text


def measure_suite(suite_dir: str | Path, runs_dir: str | Path, dataset_dir: str | Path) -> list[dict[str, Any]]:
    """Write :func:`measure_table` into ``suite_dir/suite.toml`` (replacing earlier rows; the rest of the
    file is kept byte for byte) and return the rows."""
    import tomllib

    import tomli_w

    suite_dir = Path(suite_dir)
    table = measure_table(suite_dir, runs_dir, dataset_dir)
    p = suite_dir / SUITE_FILE
    base = _without_measured(p.read_text(encoding="utf-8"))
    scene_cfg = read_toml(Path(dataset_dir) / "config.toml").get("scene", {}) if (Path(dataset_dir) / "config.toml").is_file() else {}
    meta: dict[str, Any] = {"runs": str(Path(runs_dir).absolute()), "dataset": str(Path(dataset_dir).absolute())}
    if "radius" in scene_cfg:
        meta["radius"] = float(scene_cfg["radius"])
    text = base + "\n[measure]\n" + tomli_w.dumps(meta) + "".join(f"\n[[measured]]\n{tomli_w.dumps(r)}" for r in table)
    tomllib.loads(text)  # what we write must read back
    atomic_write_bytes(p, text.encode("utf-8"))
    p.chmod(umask_mode())  # atomic_write_bytes' temporary files are private (0600)
    return table
