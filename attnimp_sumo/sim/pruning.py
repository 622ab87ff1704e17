"""Pruned branches: a branch steps only the ego's neighbourhood, checked against a full branch per scene
(``counterfactual.prune``; opt-in; no torch).

Why: a branch costs what stepping the whole network for the horizon costs, yet only vehicles that can
reach the ego's neighbourhood within it can change the ego. At t0, before the first future step, every
vehicle farther than the reach bound R = scene.radius + prune_reach * T * v_max [m] from the ego (T the
horizon, v_max the network's top speed limit) is removed, once per scene, in a forked *holder*; the
branches fork from that holder and remove their own vehicles (measured on Bologna Pasubio at t0 = 900 s:
removing ~380 vehicles costs ~57 ms, as much as a pruned branch's 80 steps, so it is not done per branch).

The bound is a heuristic, not a guarantee (SUMO's junction logic can look further: a yielding ego's
decision was once changed by a vehicle 212 m away; and with driver noise a removal re-deals the random
draws of every vehicle on its lane, so removing the far part of a long lane can move a near vehicle).
So every scene is checked: its *full* control branch is run (it is the table's ``control``, the factual
future), then the pruned control; if the two ego tracks (and, with ``record_agents``, every agent's) are
not bit-identical, R is doubled, up to ``prune_widen`` times; if none agrees the scene runs full. The
scene's ``mode`` (pruned / widened / full), its R and what was removed are recorded with its part and
counted in summary.json. The placebo branch always runs full (its vehicle lies beyond R by definition,
so pruned it would measure nothing). Departures during the horizon are not pruned (SUMO inserts them).

Validation (``prune_validate``, a share of scenes chosen by the scene id's hash): every branch of such a
scene also runs full, and each pruned ``sim_traj_delta`` is compared with the full one; summary.json
reports the share within 1 mm and lists every disagreement.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import select
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import CounterfactualConfig
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.branching import Branch, BranchFailed, BranchTrack, Fault, deltas, run_forked

AGREE_M = 1e-3  # [m] a pruned delta within this of the full one agrees


#: Salts the validation sample's hash, so it is independent of every other sample drawn by a hash of the
#: scene id (``counterfactual --wave`` orders a run's scenes by the unsalted sha256 of their ids: unsalted,
#: wave 0 — the smallest hashes — was 45 % validated at a share of 2 %).
VALIDATE_SALT = "prune-validate\x1f"


def validated(scene_id: str, share: float) -> bool:
    """Whether a scene is in the validation sample: the first 8 hex digits of the sha256 of the salted id,
    as a fraction of 16**8, below ``share`` (the same scenes whatever the chunking, and on a resume)."""
    h = hashlib.sha256((VALIDATE_SALT + scene_id).encode()).hexdigest()
    return share > 0 and int(h[:8], 16) / 16**8 < share


def _same(a: BranchTrack, b: BranchTrack) -> bool:
    """Bit-identical ego tracks and, when recorded, the leader's and every agent's (the leader's divergence
    step must not come from the pruning)."""
    if not a.identical(b):
        return False
    if (a.leader is None) != (b.leader is None) or (
            a.leader is not None and not np.array_equal(a.leader, b.leader, equal_nan=True)):
        return False
    if a.agents is None or b.agents is None:
        return a.agents is None and b.agents is None
    return a.agents.keys() == b.agents.keys() and all(
        np.array_equal(a.agents[k], b.agents[k], equal_nan=True) for k in a.agents)


def _in_pruned_holder(session: simmod.SumoSession, far: Sequence[str], body: Callable[[], Any],
                      timeout: float) -> Any:
    """Run ``body`` in a forked *holder*: a copy of the simulation at t0 with the ``far`` vehicles removed
    once, from which ``body`` forks the branches (so the removal is paid once per scene, not per branch,
    and each branch forks a small process). Returns what ``body`` returned; raises BranchFailed when the
    holder died or gave no answer within ``timeout`` [s]."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the holder
        code = 0
        try:
            os.close(r)
            die_with_parent()
            session.forget_after_fork()
            session.remove(far)
            payload = pickle.dumps(("ok", body()), protocol=5)
        except BranchFailed as e:  # a branch failed after its retries: the same record as without pruning
            payload = pickle.dumps(("failed", str(e)))
            code = 1
        except BaseException:  # noqa: BLE001 - everything goes back to the parent
            payload = pickle.dumps(("error", traceback.format_exc(limit=4)))
            code = 1
        try:
            view = memoryview(payload)
            while view:
                view = view[os.write(w, view):]
        finally:
            os._exit(code)
    os.close(w)
    buf = bytearray()
    deadline = time.monotonic() + timeout
    try:
        while True:
            ready, _, _ = select.select([r], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                os.kill(pid, signal.SIGKILL)
                raise BranchFailed(f"pruned holder: no answer within {timeout:g} s")
            chunk = os.read(r, 1 << 20)
            if not chunk:
                break
            buf += chunk
    finally:
        os.close(r)
        os.waitpid(pid, 0)
    if not buf:
        raise BranchFailed("pruned holder died without an answer")
    kind, value = pickle.loads(bytes(buf))
    if kind == "failed":
        raise BranchFailed(value)
    if kind != "ok":
        raise BranchFailed("pruned holder: " + value.strip().splitlines()[-1])
    return value


def run_pruned(session: simmod.SumoSession, spec: Any, live: Any, branches: Sequence[Branch], steps: int, *,
               cfg: CounterfactualConfig, reach: float, agent_ids: Sequence[str] = (), concurrency: int = 1,
               fault: Fault | None = None, on_branch: Callable[[], None] | None = None,
               retries: list[dict[str, Any]] | None = None, leader: str = "",
               ) -> tuple[list[BranchTrack], list[float], dict[str, Any]]:
    """The scene's branches (``branches[0]`` the control) with pruning; returns the tracks and seconds in
    the order of ``branches`` and the scene's pruning record (mode, reach_m, pruned, vehicles, tries,
    and for a validated scene its comparison)."""
    kw = {"cfg": cfg, "agent_ids": agent_ids, "concurrency": concurrency, "fault": fault, "leader": leader}
    dist = np.asarray(live.distances if live.distances is not None else np.zeros(0), dtype=np.float64)
    retries = retries if retries is not None else []
    (control,), (control_s,) = run_forked(session, spec, [branches[0]], steps, retries=retries, **kw)
    placebo = [i for i, b in enumerate(branches[1:]) if b.name == schemas.PLACEBO]
    rest = [b for b in branches[1:] if b.name != schemas.PLACEBO]
    budget = cfg.branch_timeout * (cfg.branch_retries + 1) * (len(branches) + 1)

    def attempt() -> tuple[bool, list[BranchTrack], list[float], list[dict[str, Any]], float]:
        got: list[dict[str, Any]] = []
        (pc,), (sec,) = run_forked(session, spec, [Branch(schemas.CONTROL)], steps, retries=got, **kw)
        if not _same(control, pc):
            return False, [], [], got, sec
        tr, ss = run_forked(session, spec, rest, steps, retries=got, **kw)
        return True, tr, ss, got, sec

    r, mode, far, tries, spent = reach, "pruned", (), 0, 0.0
    tracks: list[BranchTrack] = []
    secs: list[float] = []
    for tries in range(1, cfg.prune_widen + 2):  # noqa: B007 - the count is recorded
        far = tuple(v for v, d in zip(live.others, dist, strict=True) if d > r)
        ok, tracks, secs, got, sec = _in_pruned_holder(session, far, attempt, budget)
        retries += got
        spent += sec
        if ok:
            break
        r *= 2.0
        mode = "widened"
    else:
        mode, far = "full", ()
        tracks, secs = run_forked(session, spec, rest, steps, retries=retries, **kw)
    if placebo:  # always full: its vehicle lies beyond the bound by definition
        (pt,), (ps,) = run_forked(session, spec, [branches[1 + placebo[0]]], steps, retries=retries, **kw)
        tracks.insert(placebo[0], pt)
        secs.insert(placebo[0], ps)
    if on_branch:
        for _ in branches[1:]:
            on_branch()
    info: dict[str, Any] = {"mode": mode, "reach_m": float(r) if mode != "full" else None,
                            "pruned": len(far), "vehicles": len(live.others) + 1, "tries": tries,
                            "check_seconds": spent}
    if validated(spec.scene_id, cfg.prune_validate) and mode != "full":
        full, _ = run_forked(session, spec, list(branches[1:]), steps, retries=retries, **kw)
        rows = []
        for b, tp, tf in zip(branches[1:], tracks, full, strict=True):
            dp = deltas(control, tp, live.p0)["sim_traj_delta"]
            dfull = deltas(control, tf, live.p0)["sim_traj_delta"]
            rows.append({"branch": b.name, "removed_ids": list(b.removed_ids), "full": dfull, "pruned": dp,
                         "diff": abs(dp - dfull)})
        info["validation"] = rows
    return [control, *tracks], [control_s, *secs], info
