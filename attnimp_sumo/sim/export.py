"""One branch of a scene as a SUMO scenario that SUMO's own tools open (``attnimp export-branch``; no torch).

The harness (:mod:`attnimp_sumo.sim.counterfactual`) branches a live simulation at the scene's t0. This
module starts the same simulation (the study's [sim] config, the run's scenario and seed), steps to t0,
saves SUMO's state there with full precision and the random generators (:data:`session.EXACT_STATE_OPTIONS`,
the state ``load`` branching starts from) and writes a folder that replays the branch with SUMO alone:

- ``branch.sumocfg``: the copied net, route and additional files, ``<load-state value="state.xml"/>``,
  ``<load-state.remove-vehicles value="..."/>`` (SUMO drops those vehicles from the state as it loads it:
  the deletion at t0, before the first future step), begin = t0, end = t0 + horizon (or ``end``), and
  every processing option of the harness's SUMO command line and of the scenario's own config (seed,
  step length, thread-rngs, time-to-teleport, the [sim] extra_args ...); no output options;
- ``state.xml``: the state at t0 (the deleted vehicles still in it: the config removes them, so one
  state serves every branch of the scene and a SUMO user can edit the removal);
- copies of the scenario's input files (byte for byte; see deterministic drivers below);
- ``branch.toml``: what the folder is (scene, removed ids, seed, [sim], ego pose at t0, the check);
  ``README.txt``: the same for a person, and how to open it (``sumo-gui -c branch.sumocfg``).

Deterministic drivers (``[sim] deterministic_drivers``) are set by the session through libsumo (sigma = 0
for every vehicle type at the start and every vehicle as it departs), which no sumocfg option can say.
The state at t0 already holds the running vehicles with their own sigma-0 types; for the vehicles still
to come, the copied route and additional files get ``sigma="0"`` on every vType (Krauss-family or with a
sigma already), the exact equivalent. The check below proves it; a branch it does not reproduce is refused.

The check (``verify``, on by default): the live simulation goes on from t0 as a branch child of the harness
does (remove, step the horizon) and the exported folder is then run by a second session; the ego's track and,
after the last step, every vehicle's state must be bit-identical, and the ego's track must equal the study's
counterfactuals.parquet row of the same removal (float32) when the table has one. Unknown scene or vehicle
ids are refused with the nearest existing ones.

The run to t0 and the state saving happen in a fresh Python process (:func:`_in_fresh_process`): SUMO 1.28
saves a random generator's state as its draw count since the *first* libsumo session of the process, so a
state saved in a process that ran a session before does not reload exactly."""

from __future__ import annotations

import dataclasses
import math
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np
import tomli_w

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import (
    SceneConfig,
    SimConfig,
    to_dict,
)
from attnimp_sumo.common.files import (
    atomic_write_bytes,
    check_writable,
    publish,
    read_input_bytes,
    refuse_occupied,
    stage_for,
)
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.branching import BranchTrack, step_horizon
from attnimp_sumo.sim.counterfactual import SceneSpec, to_ego_frame
from attnimp_sumo.sim.export_options import (
    _DROP,
    _SECTION_ORDER,
    _config_options,
    _is_input_file,
    _option_section,
    command_options,
    zero_sigma,
)
from attnimp_sumo.sim.export_study import StudyInputs, locate, matching_row, read_study, table_rows
from attnimp_sumo.sim.runner.inputs import Source

CONFIG = "branch.sumocfg"
STATE = "state.xml"
META = "branch.toml"
README = "README.txt"


# ---------------------------------------------------------------------------------------------- export


@dataclasses.dataclass(frozen=True)
class Check:
    """The replay check: steps compared, whether the exported folder reproduced the harness's branch
    bit for bit, and the table's verdict ("equal"; "no row": the scene is there, not this deletion; "no
    scene"; "no table"; "not checked")."""

    steps: int = 0
    identical: bool = False
    max_diff_m: float = math.nan
    table: str = "not checked"
    table_branch: str = ""


@dataclasses.dataclass(frozen=True)
class Exported:
    """An exported branch: the folder, the scene, the deletion, the time window, the files, the check."""

    out: Path
    spec: SceneSpec
    removed: tuple[str, ...]
    begin: float
    end: float
    files: tuple[str, ...]
    sigma_zeroed: dict[str, int]
    check: Check
    source: str


def export_branch(study_dir: str | Path, scene_id: str, removed: Sequence[str], out: str | Path, *,
                  end: float | None = None, verify: bool = True, config: str | Path | None = None) -> Exported:
    """Write the branch of ``scene_id`` that deletes ``removed`` (none: the control) as a SUMO scenario in
    ``out`` (module docstring). ``end`` [s]: the config's end (default t0 + the horizon). ``verify``: replay
    the exported folder and compare (on by default). Raises ValueError with one line for bad input."""
    study = read_study(study_dir, config)
    src, spec = locate(study, scene_id)
    removed = tuple(dict.fromkeys(str(v) for v in removed))
    if spec.ego_id in removed:
        raise ValueError(f"--remove {spec.ego_id}: that is the ego of {spec.scene_id}; remove other vehicles")
    o = Path(out)
    if not (o / META).is_file():  # an earlier export is replaced; anything else is refused
        refuse_occupied(o)
    check_writable(o)
    sim = study.sim
    steps = study.horizon.future_steps
    t0 = spec.t0
    t_end = _round(t0 + steps * sim.step_length) if end is None else float(end)
    if not t_end > t0:
        raise ValueError(f"--end: expected a time after t0 = {t0:g} s, got {t_end:g}")
    rows = table_rows(study, spec.scene_id) if verify else []
    row = matching_row(rows, removed)
    tmp = stage_for(o)
    try:
        live = _in_fresh_process(_live, src.sumocfg, src.seed, sim, spec, removed, steps, str(tmp / STATE),
                                 study.scene, verify)
        command, (ex, ey, eyaw, length) = live["command"], live["pose"]
        reference, traffic = live["reference"], live["traffic"]
        files, zeroed = _write_scenario(tmp, Path(src.sumocfg), command, t0, t_end, removed,
                                        sim.deterministic_drivers)
        check = Check()
        if verify and reference is not None:
            listed = "no table" if study.table is None else ("no row" if rows else "no scene")
            check = _check(tmp, src.seed, sim, spec, reference, traffic, row, listed,
                           np.array([ex, ey]), eyaw, t0, files)
        exported = Exported(o.resolve(), spec, removed, t0, t_end, tuple(files), zeroed, check, src.sumocfg)
        meta = _meta(exported, study, src, (ex, ey, eyaw, length))
        atomic_write_bytes(tmp / META, tomli_w.dumps(meta).encode())
        atomic_write_bytes(tmp / README, _readme(exported, study, src, (ex, ey, eyaw)).encode())
        if o.exists() and not (o / META).is_file():
            refuse_occupied(o, own=(tmp.name,))  # nothing appeared there meanwhile
        publish(tmp, o, last=(META,))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return exported


def _live(sumocfg: str, seed: int, sim: SimConfig, spec: SceneSpec, removed: Sequence[str], steps: int,
          state: str, scene: SceneConfig, verify: bool) -> dict[str, Any]:
    """The harness's side, in a fresh process: run to t0, check the ids, save the state; with ``verify``,
    delete ``removed`` and step the horizon as a branch child does (the ego's track and then every
    vehicle's state). Returns the session's command line, the ego pose at t0, the track, the traffic."""
    t0 = spec.t0
    with simmod.SumoSession(sumocfg, seed=seed, sim=sim, extra=simmod.EXACT_STATE_OPTIONS) as s:
        s.step_until(t0)
        if abs(s.time - t0) > 0.5 * sim.step_length:
            raise ValueError(f"scene {spec.scene_id}: t0 = {t0:g} s is beyond the simulation's end ({s.time:g} s)")
        present = s.vehicle_ids()
        if spec.ego_id not in present:
            raise ValueError(f"scene {spec.scene_id}: the ego {spec.ego_id!r} is not in the simulation at "
                             f"t0 = {t0:g} s; vehicles there: {_some(present)}")
        missing = [v for v in removed if v not in present]
        if missing:
            raise ValueError(_unknown_vehicle(s, spec, missing, scene))
        s.save_state(state)
        length = s.static_of(spec.ego_id)[0]
        ex, ey, eyaw, _, _ = s.ego_state(spec.ego_id, length)
        reference, traffic = None, None
        if verify:
            s.remove(removed)
            reference = step_horizon(s, spec.ego_id, steps)
            traffic = _traffic(s)
        return {"command": list(s.command), "pose": (ex, ey, eyaw, length), "reference": reference,
                "traffic": traffic}


def _in_fresh_process(fn: Any, *args: Any) -> Any:
    """``fn(*args)`` in a new Python process that dies with this one; its ValueError is raised here.

    Why: SUMO 1.28 counts each random generator's draws from the first libsumo session of a process, not
    from the current one, and saves those counts as the generators' state; a state saved in a process that
    ran a session before reloads with shifted random streams (measured: the 4th session of one process
    saved states whose ``load`` branches matched the fork ones in 2 of 11). A fresh process saves it right.
    A plain subprocess (not multiprocessing's spawn, which re-imports the caller's main script).
    """
    import pickle
    import subprocess
    import sys
    import tempfile

    from attnimp_sumo.common.processes import die_with_parent

    root = str(Path(__file__).resolve().parents[2])
    code = f"import sys; sys.path.insert(0, {root!r}); from attnimp_sumo.sim.export import _child_main; _child_main()"
    with tempfile.TemporaryDirectory(prefix="attnimp-export-") as d:
        job, result = Path(d) / "job.pkl", Path(d) / "result.pkl"
        job.write_bytes(pickle.dumps((fn.__name__, args)))
        proc = subprocess.run([sys.executable, "-c", code, str(job), str(result)], stdin=subprocess.DEVNULL,
                              check=False, preexec_fn=die_with_parent)
        if not result.is_file():
            raise RuntimeError(f"the SUMO process of export-branch exited with code {proc.returncode} and no result")
        kind, payload = pickle.loads(result.read_bytes())
    if kind == "error":
        raise payload
    return payload


def _child_main() -> None:
    """Body of :func:`_in_fresh_process`'s process: run the job file's function, write the result file."""
    import pickle
    import sys
    import traceback

    job, result = sys.argv[1], sys.argv[2]
    name, args = pickle.loads(Path(job).read_bytes())
    try:
        out: tuple[str, Any] = ("ok", {"_live": _live}[name](*args))
    except ValueError as e:
        out = ("error", ValueError(str(e)))
    except Exception:  # noqa: BLE001 - everything else goes back as one RuntimeError with its traceback
        out = ("error", RuntimeError(traceback.format_exc(limit=4)))
    Path(result).write_bytes(pickle.dumps(out))


def _round(t: float) -> float:
    return round(t, 6)


def _some(ids: Sequence[str], n: int = 8) -> str:
    ids = sorted(ids)
    return ", ".join(ids[:n]) + (f" ... ({len(ids)} in all)" if len(ids) > n else "") if ids else "none"


def _unknown_vehicle(s: simmod.SumoSession, spec: SceneSpec, missing: Sequence[str], scene: SceneConfig) -> str:
    """One line: which ids are not in the simulation at t0, and the vehicles nearest the ego there."""
    ids = tuple(sorted(s.vehicle_ids()))
    st = s.poll(ids)
    k = ids.index(spec.ego_id)
    d = np.hypot(st["x"] - st["x"][k], st["y"] - st["y"][k])
    order = [i for i in np.lexsort((np.arange(len(ids)), d)) if i != k]
    inside = sum(1 for i in order if d[i] <= scene.radius)
    near = ", ".join(f"{ids[i]} ({d[i]:.1f} m)" for i in order[:8]) or "none"
    what = "vehicle " + ", ".join(repr(m) for m in missing)
    return (f"--remove: {what} not in the simulation at t0 = {spec.t0:g} s of {spec.scene_id}; the vehicles "
            f"nearest the ego: {near} ({inside} within the scene radius {scene.radius:g} m)")


def _write_scenario(tmp: Path, sumocfg: Path, command: Sequence[str], t0: float, t_end: float,
                    removed: Sequence[str], deterministic: bool) -> tuple[list[str], dict[str, int]]:
    """Copy the input files into ``tmp`` and write branch.sumocfg; returns the file names written and, under
    deterministic drivers, the vTypes set to sigma 0 per file."""
    opts: dict[str, tuple[str, str, Path]] = {}  # name -> (section, value, folder relative paths start from)
    for sec, name, value in _config_options(sumocfg):
        opts[name] = (sec, value, sumocfg.parent)
    for name, value in command_options(command):
        sec = opts[name][0] if name in opts else _option_section(name)
        opts[name] = (sec, value, Path.cwd())
    files: list[str] = []
    zeroed: dict[str, int] = {}
    lines: dict[str, list[tuple[str, str]]] = {}
    for name, (sec, value, base) in opts.items():
        if _DROP.match(name):
            continue
        if _is_input_file(sec, name):
            value = ",".join(_copy_input(base, f.strip(), tmp, files, zeroed,
                                         deterministic and name in ("route-files", "additional-files"))
                             for f in value.split(",") if f.strip())
        lines.setdefault(sec, []).append((name, value))
    inp = lines.setdefault("input", [])
    inp.append(("load-state", STATE))
    if removed:
        inp.append(("load-state.remove-vehicles", ",".join(removed)))
    lines.setdefault("time", [])[:0] = [("begin", repr(float(t0))), ("end", repr(float(t_end)))]
    order = [s for s in _SECTION_ORDER if s in lines] + sorted(s for s in lines if s not in _SECTION_ORDER)
    body = ['<?xml version="1.0" encoding="UTF-8"?>', "",
            "<!-- attnimp export-branch: open with `sumo-gui -c branch.sumocfg` (README.txt says what it is) -->",
            "<configuration>"]
    for sec in order:
        body.append(f"    <{sec}>")
        body += [f"        <{n} value={quoteattr(v)}/>" for n, v in lines[sec]]
        body.append(f"    </{sec}>")
    body.append("</configuration>")
    atomic_write_bytes(tmp / CONFIG, ("\n".join(body) + "\n").encode())
    return [CONFIG, STATE, *files], zeroed


def _copy_input(base: Path, name: str, tmp: Path, files: list[str], zeroed: dict[str, int], rewrite: bool) -> str:
    """Copy one input file into ``tmp`` (a unique plain name); with ``rewrite``, vTypes get sigma 0."""
    src = (base / name).resolve()
    if not src.is_file():
        raise ValueError(f"{src}: input file not found")
    target = plain = src.name[:-3] if rewrite and src.name.endswith(".gz") else src.name
    k = 1
    while target in files or target in (CONFIG, STATE, META, README):
        target = f"{k}-{plain}"
        k += 1
    if rewrite:
        text, n = zero_sigma(read_input_bytes(src).decode())
        atomic_write_bytes(tmp / target, text.encode())
        zeroed[target] = n
    else:
        shutil.copyfile(src, tmp / target)
    files.append(target)
    return target


def _traffic(s: simmod.SumoSession) -> tuple[tuple[str, ...], np.ndarray]:
    """Every vehicle in the simulation now: sorted ids and their centre x, y [m], yaw [rad], speed [m/s]."""
    ids = tuple(sorted(s.vehicle_ids()))
    st = s.poll(ids)
    return ids, np.stack([st["x"], st["y"], st["yaw"], st["speed"]], axis=1) if ids else np.zeros((0, 4))


def _check(tmp: Path, seed: int, sim: SimConfig, spec: SceneSpec, reference: BranchTrack,
           traffic: tuple[tuple[str, ...], np.ndarray] | None, row: dict[str, Any] | None, listed: str,
           p0: np.ndarray, yaw0: float, t0: float, files: Sequence[str]) -> Check:
    """Run the exported folder (sigma left as its files say) for as many steps as the harness's branch
    ``reference`` took; the ego track and then every vehicle's state must be bit-identical; then the
    ego track must equal the table's ``row`` (float32) when there is one."""
    steps = len(reference.x) + int(reference.arrived)
    plain = dataclasses.replace(sim, deterministic_drivers=False, extra_args=())
    with simmod.SumoSession(tmp / CONFIG, seed=seed, sim=plain) as s:
        if abs(s.time - t0) > 0.5 * sim.step_length:
            raise ValueError(f"{CONFIG}: starts at {s.time:g} s, not at t0 = {t0:g} s")
        got = step_horizon(s, spec.ego_id, steps)
        got_traffic = _traffic(s)
    for q in tmp.iterdir():  # what the scenario's own detectors wrote during the check
        if q.is_file() and q.name not in files and q.name not in (META, README):
            q.unlink()
    how = ("the copied vTypes with sigma=0 stand for the study's deterministic drivers"
           if sim.deterministic_drivers else "the state and the options are the harness's")
    m = min(got.steps, reference.steps)
    diff = float(np.max(np.hypot(got.x[:m] - reference.x[:m], got.y[:m] - reference.y[:m]), initial=0.0))
    if not got.identical(reference):
        first = next((i for i in range(m) if (got.x[i], got.y[i]) != (reference.x[i], reference.y[i])), m)
        raise ValueError(f"the exported scenario does not reproduce the ego of {spec.scene_id} (first difference "
                         f"at step {first + 1} of {steps}, up to {diff:.3g} m; {how}): not exported")
    if traffic is not None and (got_traffic[0] != traffic[0] or not np.array_equal(got_traffic[1], traffic[1])):
        both = set(got_traffic[0]) & set(traffic[0])
        n_diff = len(set(got_traffic[0]) ^ set(traffic[0])) + sum(
            not np.array_equal(got_traffic[1][got_traffic[0].index(v)], traffic[1][traffic[0].index(v)]) for v in both)
        raise ValueError(f"the exported scenario reproduces the ego of {spec.scene_id} but not the traffic: {n_diff} "
                         f"of {len(traffic[0])} vehicles differ after {steps} steps ({how}): not exported")
    verdict, branch = listed, ""
    if row is not None:
        ex, ey, _ = to_ego_frame(reference, p0, yaw0)
        ok = (len(row["ego_x"]) == reference.steps and np.array_equal(ex.astype(np.float32), row["ego_x"])
              and np.array_equal(ey.astype(np.float32), row["ego_y"]))
        if not ok:
            raise ValueError(f"the branch re-simulated for {spec.scene_id} differs from the study's "
                             f"counterfactuals.parquet row ({row['branch']} {list(row['removed_ids'])}): the "
                             f"study's [sim] config or inputs changed since; not exported (--no-verify skips this)")
        verdict, branch = "equal", str(row["branch"])
    return Check(reference.steps, True, diff, verdict, branch)


def _meta(e: Exported, study: StudyInputs, src: Source, pose: tuple[float, float, float, float]) -> dict[str, Any]:
    ex, ey, eyaw, length = pose
    return {
        "export": {
            "scene_id": e.spec.scene_id, "scenario": e.spec.scenario, "seed": e.spec.seed, "t0": e.spec.t0,
            "ego_id": e.spec.ego_id, "removed_ids": list(e.removed),
            "branch": e.check.table_branch or (schemas.CONTROL if not e.removed else "removal"),
            "begin": e.begin, "end": e.end, "sumo_config": CONFIG, "state": STATE, "files": list(e.files),
            "study": str(study.path.resolve()), "study_kind": study.kind,
            "config_file": str(Path(study.config_file).resolve()) if study.config_file else "",
            "scenario_sumocfg": src.sumocfg, "sumo_version": "1.28.0",
        },
        "ego_at_t0": {"x": ex, "y": ey, "yaw": eyaw, "length": length,
                      "about": "vehicle centre [m] (SUMO's front bumper moved back by length / 2), yaw [rad] "
                               "counter-clockwise from +x: the origin and +x of the ego frame"},
        "deterministic_drivers": {"used": study.sim.deterministic_drivers, **(
            {"vtypes_set_to_sigma_0": dict(e.sigma_zeroed)} if study.sim.deterministic_drivers else {})},
        "check": {"steps": e.check.steps, "identical_to_harness": e.check.identical,
                  "counterfactuals_row": e.check.table, "counterfactuals_branch": e.check.table_branch},
        "sim": to_dict(study.sim), "horizon": to_dict(study.horizon),
    }


def _readme(e: Exported, study: StudyInputs, src: Source, pose: tuple[float, float, float]) -> str:
    ex, ey, eyaw = pose
    removed = ", ".join(e.removed) if e.removed else "nothing (the control branch)"
    det = ""
    if study.sim.deterministic_drivers:
        changed = ", ".join(f"{k} ({v})" for k, v in e.sigma_zeroed.items() if v) or "none"
        det = ("\nThe study ran with deterministic drivers (sigma = 0, set through libsumo while it ran). Here that\n"
               "is in the files: every vType of the copied route and additional files has sigma=\"0\" (changed,\n"
               f"vTypes per file: {changed}); the vehicles running at t0 carry their own sigma-0 types in\n"
               "state.xml.\n")
    if e.check.identical:
        chk = (f"Checked when exported: running this folder gives the ego the same positions, headings, speeds\n"
               f"and lanes, bit for bit, as the counterfactual harness's branch over {e.check.steps} steps, and every\n"
               f"vehicle the same state after the last of them"
               + (f"; the ego's track is counterfactuals.parquet's\n{e.check.table_branch!r} row (float32)."
                  if e.check.table == "equal" else ".") + "\n")
    else:
        chk = "Not checked when exported (--no-verify).\n"
    return f"""\
SUMO branch of scene {e.spec.scene_id}
{'=' * (20 + len(e.spec.scene_id))}

A runnable SUMO scenario: scenario {e.spec.scenario!r}, seed {e.spec.seed}, restarted at t0 = {e.spec.t0:g} s from
SUMO's saved state, with {removed} deleted at t0 (before the first step),
run to {e.end:g} s. The ego is vehicle {e.spec.ego_id!r}; at t0 its centre is at x = {ex:.2f} m, y = {ey:.2f} m,
heading {math.degrees(eyaw):.1f} deg counter-clockwise from +x.

Open it with SUMO's own tools (SUMO {'1.28.0'}: a state file loads only in the version that wrote it):

    sumo-gui -c branch.sumocfg          # then Locate > Vehicles > {e.spec.ego_id} and "Start Tracking"
    sumo -c branch.sumocfg --fcd-output fcd.xml     # the branch's trajectories, headless

Files
- branch.sumocfg: the scenario's net, route and additional files (copies here), load-state = state.xml,
  load-state.remove-vehicles = the deleted vehicles (edit it to try another deletion from the same t0),
  begin = t0, end, and the processing options the study's simulation ran with (seed, step length,
  thread-rngs, time-to-teleport, ...). It names no output files.
- state.xml: the simulation at t0, saved with full precision and the random number generators
  (--save-state.precision 17 --save-state.rng true), so the run from it is the study's, not an approximation.
- {', '.join(f for f in e.files if f not in (CONFIG, STATE))}:
  copies of the scenario's input files{' (vTypes with sigma="0", see below)' if study.sim.deterministic_drivers else ''}.
- branch.toml: the same facts for programs (scene, removed ids, the ego's pose at t0, [sim], the check).
  Its [ego_at_t0] is the origin and +x of counterfactuals.parquet's ego frame (ego_x, ego_y); take the
  frame from there, not from the loaded state: SUMO recomputes a heading when it loads a state (measured:
  up to 1 ulp off, i.e. 1e-16 m in the frame).
{det}
{chk}
Made by `attnimp export-branch` from {study.path.resolve()} (scenario config {src.sumocfg}).
"""
