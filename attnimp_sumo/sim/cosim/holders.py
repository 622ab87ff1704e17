"""Holders of ``attnimp cosim``: forked copies of the live simulation at a branch point t0.

A holder waits on a pipe for its branch orders (known only once the scorer ranked t0's scenes), then
branches each scene from its t0 state with the counterfactual harness and sends the rows back
(:mod:`attnimp_sumo.sim.cosim.loop` explains the co-simulation; no torch here). Both pipes carry
:mod:`attnimp_sumo.common.pipe` frames: at most one frame of orders (none = nothing to branch), then
one reply frame ``("ok", outcomes, cpu_seconds)`` or ``("error", text, 0.0)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import time
from collections.abc import Sequence
from typing import Any

import pandas as pd

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import CounterfactualConfig
from attnimp_sumo.common.pipe import FrameReader, encode, read_message
from attnimp_sumo.common.processes import die_with_parent
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.cosim.settings import CosimSettings


@dataclasses.dataclass
class Holder:
    """A forked copy of the simulation at a branch point (step ``k0``) waiting for its branch orders."""

    k0: int
    pid: int
    cmd_w: int
    res_r: int
    frames: FrameReader = dataclasses.field(default_factory=FrameReader)
    reply: Any = None  # the reply frame, once complete
    specs: list[cf.SceneSpec] = dataclasses.field(default_factory=list)
    scenes: dict[str, Scene] = dataclasses.field(default_factory=dict)
    scores: dict[str, pd.DataFrame] = dataclasses.field(default_factory=dict)
    built: bool = False
    ordered: bool = False

    def take(self, chunk: bytes) -> None:
        """Bytes read from the reply pipe."""
        if self.reply is not None:
            return
        try:
            got = self.frames.feed(chunk)
        except Exception as e:  # noqa: BLE001 - a garbled reply fails the point's scenes
            self.reply = ("error", f"unreadable holder reply ({type(e).__name__})", 0.0)
            return
        if got:
            self.reply = got[0]


def write_all(fd: int, payload: bytes) -> None:
    view = memoryview(payload)
    while view:
        view = view[os.write(fd, view):]


def fork_holder(session: simmod.SumoSession, k0: int, st: CosimSettings, v_max: float,
                others: Sequence[Holder]) -> Holder:
    """Fork a holder of the simulation now (step ``k0``)."""
    cmd_r, cmd_w = os.pipe()
    res_r, res_w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(cmd_w)
        os.close(res_r)
        for h in others:  # the other holders' pipes belong to the main process
            for fd in (h.cmd_w, h.res_r):
                with contextlib.suppress(OSError):
                    os.close(fd)
        _holder_body(session, cmd_r, res_w, st, v_max)
    os.close(cmd_r)
    os.close(res_w)
    return Holder(k0, pid, cmd_w, res_r)


def cosim_branches(live: cf.LiveScene, cfg: CounterfactualConfig, loo_ids: Sequence[str],
                   sets: Sequence[tuple[str, Sequence[str]]]) -> list[cf.Branch]:
    """control (+ control2), placebo, ``loo`` of ``loo_ids`` only (the top-k), remove_all, the sets."""
    base = cf.scene_branches(live, dataclasses.replace(cfg, leave_one_out=False, remove_all=False))
    out = base + [cf.Branch(schemas.LOO, (a,)) for a in loo_ids]
    if cfg.remove_all and live.agent_ids:
        out.append(cf.Branch(schemas.REMOVE_ALL, live.agent_ids))
    return out + [cf.Branch(f"set:{n}", tuple(ids)) for n, ids in sets]


def _holder_body(session: simmod.SumoSession, cmd_r: int, res_w: int, st: CosimSettings, v_max: float) -> None:
    """A holder: wait for orders [(spec, expected agent ids, loo ids, sets)], branch each, reply, exit."""
    code = 0
    try:
        die_with_parent()
        session.forget_after_fork()
        with os.fdopen(cmd_r, "rb") as fh:
            try:
                orders = read_message(fh)
            except EOFError:  # closed without orders: nothing to branch
                orders = []
        steps = st.horizon.future_steps
        horizon_s = steps * st.sim.step_length
        outcomes = []
        cpu: list[float] = []
        for spec, expected, loo_ids, sets in orders:
            t = time.perf_counter()
            try:
                live = cf.live_scene(session, spec.ego_id, st.scene, horizon_s, v_max,
                                     st.counterfactual.placebo_off_route)
            except ValueError as e:
                outcomes.append(cf.SceneOutcome(spec, [], error=str(e)))
                continue
            if tuple(live.agent_ids) != tuple(expected):
                outcomes.append(cf.SceneOutcome(spec, [], error="the live agents at t0 differ from the scene's "
                                                f"({len(live.agent_ids)} vs {len(expected)})"))
                continue
            branches = cosim_branches(live, st.counterfactual, loo_ids, sets)
            record_ids = live.agent_ids if st.counterfactual.record_agents else ()
            try:
                tracks, secs = cf.run_forked(session, spec, branches, steps, cfg=st.counterfactual,
                                             agent_ids=record_ids, cpu=cpu, leader=live.leader_id)
            except cf.BranchFailed as e:
                outcomes.append(cf.SceneOutcome(spec, [], error=str(e), placebo_id=live.placebo_id,
                                                num_agents=len(live.agent_ids)))
                continue
            rows = cf.make_rows(spec, branches, tracks, live.p0, live.yaw0, dt=st.sim.step_length,
                                horizon_steps=steps, leader_id=live.leader_id)
            if st.counterfactual.record_agents:
                for row, tr in zip(rows, tracks, strict=True):
                    row.update(cf.agent_columns(tr, live.agent_ids, live.p0, live.yaw0))
            outcomes.append(cf.SceneOutcome(spec, rows, placebo_id=live.placebo_id, num_agents=len(live.agent_ids),
                                            seconds=time.perf_counter() - t, branch_seconds=secs))
        payload = encode(("ok", outcomes, float(sum(cpu))))
    except BaseException as e:  # noqa: BLE001 - everything goes back to the main process as text
        payload = encode(("error", f"{type(e).__name__}: {e}", 0.0))
        code = 1
    try:
        write_all(res_w, payload)
    finally:
        os._exit(code)


def order_holder(h: Holder, orders: list[tuple]) -> None:
    """Send a holder its orders ``[(spec, expected agent ids, loo ids, sets)]`` (none: it just exits)."""
    if orders:
        with contextlib.suppress(OSError):
            write_all(h.cmd_w, encode(orders))
    with contextlib.suppress(OSError):
        os.close(h.cmd_w)
    h.ordered = True


def reply_of(h: Holder) -> tuple[str, Any, float]:
    """The holder's reply once its pipe is closed: ``("ok", outcomes, cpu)`` or ``("error", text, 0.0)``."""
    try:
        kind, outcomes, cpu = h.reply if h.reply is not None else ("error", "the holder died", 0.0)
    except Exception as e:  # noqa: BLE001 - a garbled reply fails the point's scenes
        return "error", f"unreadable holder reply ({type(e).__name__})", 0.0
    return kind, outcomes, cpu


def kill_holder(h: Holder) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(h.pid, signal.SIGKILL)
    with contextlib.suppress(ChildProcessError):
        os.waitpid(h.pid, 0)
    for fd in (h.cmd_w, h.res_r):
        with contextlib.suppress(OSError):
            os.close(fd)
