"""The branch-point rule: which (t0, ego) pairs become scenes. One rule, three callers.

The recorder applies it to a finished recording (``sim.recorder.sample_scenes``), the counterfactual
harness to a live run of a scenario folder (``sim.sampler.sample_live``) and the co-simulation to its
window of polls; all three call the two functions below, so their scene ids join.

Rule (:class:`common.config.SamplingConfig`): candidate times t0 = warmup, warmup + spacing, ... [s]
(absolute simulation time, on the step grid: :func:`candidate_steps`). At a t0, an ego candidate is a
vehicle of an allowed vClass present and valid at every step of the window [t0 - history, t0 + future]
(what "valid" means is the caller's: the recorder's ``valid`` column, the live run's departures,
arrivals and teleports). Candidates sorted by vehicle id are visited in the order of a permutation drawn
from ``numpy.random.default_rng([seed, round(t0 * 10)])``; one is taken if it is at least
``min_ego_separation`` [m] (centre to centre at t0) from every ego already taken at that t0, up to
``egos_per_t0`` (:func:`pick_egos`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

from attnimp_sumo.common.config import SamplingConfig

T = TypeVar("T")


def time_ms(t: float) -> int:
    """A time [s] in whole milliseconds (the grid arithmetic is done in integers)."""
    return int(round(t * 1000.0))


def step_time(k: int, step_length: float) -> float:
    """The time [s] of step ``k``: ``k * step`` computed in milliseconds, so 230.0 is 230.0."""
    return k * time_ms(step_length) / 1000.0


def candidate_steps(sampling: SamplingConfig, step_length: float, k_max: int) -> list[int]:
    """Steps of the candidate branch points up to step ``k_max`` (inclusive), ascending."""
    dt_ms = time_ms(step_length)
    out = []
    t0 = sampling.warmup
    while time_ms(t0) // dt_ms <= k_max:
        out.append(int(round(time_ms(t0) / dt_ms)))
        t0 += sampling.spacing
    return sorted(set(out))


def pick_egos(seed: int, t0: float, xy: np.ndarray, sampling: SamplingConfig) -> list[int]:
    """Indices of the egos taken among the candidates at ``t0``.

    ``xy`` (n, 2) [m]: the candidates' centres at t0, in the order of their vehicle ids. Returns indices
    into ``xy`` in the order they were taken (callers sort them by id).
    """
    rng = np.random.default_rng([seed, round(t0 * 10)])
    picked: list[int] = []
    for i in rng.permutation(len(xy)):
        i = int(i)
        if all(math.hypot(xy[i, 0] - xy[p, 0], xy[i, 1] - xy[p, 1]) >= sampling.min_ego_separation for p in picked):
            picked.append(i)
            if len(picked) >= sampling.egos_per_t0:
                break
    return picked


def spread(scenes: Sequence[T], n: int | None) -> list[T]:
    """``n`` of ``scenes`` evenly spread over their order (all of them when ``n`` is None or larger): the
    scenes the counterfactual stage re-simulates of a run folder (``--scenes N``), and the ones a study
    scores with every read-out."""
    if n is None or len(scenes) <= n:
        return list(scenes)
    idx = np.unique(np.round(np.linspace(0, len(scenes) - 1, n)).astype(int))
    return [scenes[i] for i in idx]


def hashed_wave(scenes: Sequence[T], n: int, wave: int, key: Callable[[T], str]) -> list[T]:
    """Wave ``wave`` of ``n`` scenes: ``scenes`` in the order of the sha256 of their scene id (``key``), ranks
    ``wave * n`` to ``(wave + 1) * n - 1``, returned in their given order. Waves 0, 1, ... are disjoint
    samples of a run, so labels can grow wave by wave (``attnimp counterfactual --scenes N --wave K``)."""
    import hashlib

    ranked = sorted(range(len(scenes)), key=lambda i: hashlib.sha256(key(scenes[i]).encode()).hexdigest())
    keep = set(ranked[wave * n:(wave + 1) * n])
    return [x for i, x in enumerate(scenes) if i in keep]

