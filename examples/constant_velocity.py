"""An external predictor and scorer written only against the exported Argoverse 2 files and the protocol of
``attnimp_sumo.api`` (docs/av2.md): a constant-velocity predictor and a distance scorer.

    attnimp run-external EXPORT_DIR --model examples/constant_velocity.py:ConstantVelocity --out cv.parquet
    attnimp run-external EXPORT_DIR --model examples/constant_velocity.py:Distance --out distance.parquet
    attnimp report ... --export EXPORT_DIR --external cv.parquet --external distance.parquet

Each reads only the scenario's rows (the Argoverse 2 columns), never the simulator or the project's scenes.
"""

from __future__ import annotations

import numpy as np

DT = 0.1  # Argoverse 2's 10 Hz


def _last_observed(scenario, track_id: str):  # noqa: ANN001 - an attnimp_sumo.api.ExportedScenario
    """The track's last observed row (the t0 state), or None."""
    obs = scenario.observed()
    rows = obs[obs["track_id"] == track_id]
    return None if rows.empty else rows.sort_values("timestep").iloc[-1]


class ConstantVelocity:
    """One mode: the focal track keeps its last observed velocity for the whole future."""

    name = "constant_velocity"

    def predict(self, scenario):  # noqa: ANN001, ANN201
        r = _last_observed(scenario, scenario.focal_track_id)
        t = DT * np.arange(1, scenario.future_steps + 1)
        p0 = np.array([r["position_x"], r["position_y"]], float)
        v = np.array([r["velocity_x"], r["velocity_y"]], float)
        return (p0 + t[:, None] * v)[None], np.ones(1)


class Distance:
    """Importance = minus the distance to the focal track at the last observed step (nearer = more important)."""

    name = "ext_distance"

    def score(self, scenario):  # noqa: ANN001, ANN201
        ego = _last_observed(scenario, scenario.focal_track_id)
        out = {}
        for tid in scenario.other_track_ids():
            r = _last_observed(scenario, tid)
            out[tid] = -1e9 if r is None else -float(np.hypot(r["position_x"] - ego["position_x"],
                                                              r["position_y"] - ego["position_y"]))
        return out
