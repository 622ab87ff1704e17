"""Branch points of a scenario folder, sampled live: the scenes ``attnimp simulate`` would record, found by
one forward run without recording (``attnimp counterfactual SCENARIO --scenes N``). No torch.

The rule is :mod:`attnimp_sumo.common.sampling`'s. Live, an eligible ego at t0 is a vehicle of an allowed
vClass that departed before the history, does not arrive before the end of the future and does not
teleport in between (the recorder additionally masks the steps around a teleport, so it can be stricter
there: see ``sim.recorder.sample_scenes``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from attnimp_sumo.common.config import HorizonConfig, SamplingConfig, SimConfig
from attnimp_sumo.common.sampling import candidate_steps, pick_egos, spread, step_time, time_ms  # noqa: F401 (spread: runner)
from attnimp_sumo.sim import session as simmod
from attnimp_sumo.sim.counterfactual import SceneSpec


def sample_live(sumocfg: str | Path, scenario: str, seed: int, end: float, *, sim: SimConfig,
                  horizon: HorizonConfig, sampling: SamplingConfig, n: int | None = None) -> list[SceneSpec]:
    """The branch points ``attnimp simulate`` would record from ``sumocfg`` run to ``end`` [s] (the rule of
    :mod:`attnimp_sumo.common.sampling`), found by one forward run; with ``n``, ``n`` of them evenly spread
    over time (:func:`spread`).
    """
    dt = sim.step_length
    hist_s, fut_s = horizon.history_steps * dt, horizon.future_steps * dt
    k_last = time_ms(end) // time_ms(dt) - horizon.future_steps  # the last t0 whose future fits before end
    grid = [step_time(k, dt) for k in candidate_steps(sampling, dt, k_last) if k >= horizon.history_steps]
    depart: dict[str, float] = {}
    arrive: dict[str, float] = {}
    teleports: dict[str, list[float]] = {}
    snaps: dict[float, tuple[tuple[str, ...], np.ndarray]] = {}
    allowed = set(sampling.ego_vclasses)
    with simmod.SumoSession(sumocfg, seed=seed, sim=sim) as s:
        gi = 0
        while gi < len(grid) or (grid and s.time + 0.5 * dt < grid[-1] + fut_s):
            s.step()
            now = s.time
            ev = s.events()
            for v in ev.departed:
                depart[v] = now
            for v in ev.arrived:
                arrive[v] = now
            for v in ev.teleport_start:
                teleports.setdefault(v, []).append(now)
            if gi < len(grid) and abs(now - grid[gi]) < 0.5 * dt:
                ids = tuple(sorted(v for v in s.vehicle_ids() if s.static_of(v)[2] in allowed))
                st = s.poll(ids)
                snaps[grid[gi]] = (ids, np.stack([st["x"], st["y"]], axis=1))
                gi += 1
            if s.min_expected() == 0 and gi >= len(grid):
                break
    out: list[SceneSpec] = []
    for t0 in grid:
        ids, xy = snaps.get(t0, ((), np.zeros((0, 2))))
        ok = [i for i, v in enumerate(ids)
              if depart.get(v, math.inf) <= t0 - hist_s + 1e-6 and arrive.get(v, math.inf) > t0 + fut_s + 1e-6
              and not any(t0 - hist_s - 1e-6 <= x <= t0 + fut_s + 1e-6 for x in teleports.get(v, ()))]
        picked = [ok[j] for j in pick_egos(seed, t0, xy[ok].reshape(-1, 2), sampling)]
        out += [SceneSpec(scenario, seed, float(t0), ids[i]) for i in sorted(picked, key=lambda i: ids[i])]
    return spread(out, n)


