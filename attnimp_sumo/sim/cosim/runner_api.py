"""The batch runner's names the co-simulation uses, taken from the runner package in one place.

``attnimp_sumo.sim.runner`` is being split into modules; its package is to re-export the names below.
Until it does, they come from ``runner.batch``. Once ``runner/__init__.py`` exports all of them, the
fallback can go and the cosim modules can use ``from attnimp_sumo.sim import runner as rn`` directly.
"""

from __future__ import annotations

from attnimp_sumo.sim import runner as _runner

NAMES = ("Source", "resolve_source", "part_path", "scene_key", "write_outcome", "merge", "topk_removal_sets",
         "make_executor", "check_out")

if all(hasattr(_runner, n) for n in NAMES):
    rn = _runner
else:  # the package does not re-export them (yet)
    from attnimp_sumo.sim.runner import batch as rn

__all__ = ["NAMES", "rn"]
