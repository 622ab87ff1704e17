"""One project scene as an Argoverse 2 motion-forecasting scenario (the Parquet of av2 0.3.6's
``serialize_argoverse_scenario_parquet``: one row per track and observed time step).

Columns, as av2 writes and reads them (``av2/datasets/motion_forecasting/scenario_serialization.py``):
observed bool (True on the history steps, t0 included), track_id str (the SUMO vehicle id),
object_type str (``ObjectType`` values), object_category int64 (``TrackCategory``: 3 focal, 2 scored,
1 unscored, 0 fragment), timestep int64 (0 .. H + F - 1), position_x, position_y [m], heading [rad],
velocity_x, velocity_y [m/s] float64, then per row the scenario's scenario_id, start_timestamp,
end_timestamp [ns] int64, num_timestamps int64, focal_track_id, city.

Frame: the SUMO net's coordinates (the world frame of the scene, ``world = R(heading) local + origin``),
the frame of the map JSON. Time: 10 Hz, t0 at timestep H - 1 (H = 21 history steps, F = 80 future);
timestamps [ns] are the simulation clock (start = (t0 - 2 s) * 1e9). Only valid steps are written (a
vehicle that arrives, leaves or teleports inside the window has no rows there).

Velocity: on history steps the recorded speed along the recorded yaw; on future steps (the scene holds no
future speed) the central difference of the positions (one-sided at a gap or the end of the track).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from attnimp_sumo.common.geometry import wrap_angle
from attnimp_sumo.common.scene import Scene

#: Argoverse 2 object types by the project's vClass code (``common.scene.VCLASS_CODES``).
OBJECT_TYPES = {0: "vehicle", 1: "vehicle", 2: "vehicle", 3: "bus", 4: "motorcyclist", 5: "cyclist", 6: "unknown"}
FOCAL, SCORED, UNSCORED, FRAGMENT = 3, 2, 1, 0
COLUMNS = ("observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
           "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "end_timestamp",
           "num_timestamps", "focal_track_id", "city")
DT = 0.1


def world_tracks(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xy (A, T, 2), yaw (A, T), speed (A, T) (NaN on future steps), valid (A, T)) in the world frame,
    history then future (T = H + F)."""
    xy = np.concatenate([scene.hist_xy, scene.fut_xy], 1).astype(np.float64)
    yaw = np.concatenate([scene.hist_yaw, scene.fut_yaw], 1).astype(np.float64)
    valid = np.concatenate([scene.hist_valid, scene.fut_valid], 1)
    c, s = np.cos(scene.heading), np.sin(scene.heading)
    rot = np.array([[c, -s], [s, c]])
    wxy = xy @ rot.T + np.asarray(scene.origin, np.float64)
    wyaw = wrap_angle(yaw + scene.heading)
    speed = np.concatenate([scene.hist_speed.astype(np.float64),
                            np.full(scene.fut_valid.shape, np.nan)], 1)
    return wxy, wyaw, speed, valid


def _velocity(xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(T, 2) [m/s]: speed along yaw where speed is known, else the central difference of valid positions."""
    t = len(valid)
    v = np.zeros((t, 2))
    for k in range(t):
        if not valid[k]:
            continue
        if np.isfinite(speed[k]):
            v[k] = speed[k] * np.array([np.cos(yaw[k]), np.sin(yaw[k])])
            continue
        a = k - 1 if k > 0 and valid[k - 1] else k
        b = k + 1 if k + 1 < t and valid[k + 1] else k
        if b > a:
            v[k] = (xy[b] - xy[a]) / ((b - a) * DT)
    return v


def scenario_frame(scene: Scene, scenario_id: str, city: str) -> pd.DataFrame:
    """The scenario's rows (:data:`COLUMNS`), the ego the focal track; ready for ``to_parquet``."""
    xy, yaw, speed, valid = world_tracks(scene)
    h = scene.hist_valid.shape[1]
    t = valid.shape[1]
    parts = []
    for a in range(scene.num_agents):
        ok = np.flatnonzero(valid[a])
        if ok.size == 0:
            continue
        vel = _velocity(xy[a], yaw[a], speed[a], valid[a])
        if a == 0:
            cat = FOCAL
        elif valid[a].all():
            cat = SCORED
        elif valid[a, h - 1]:
            cat = UNSCORED
        else:
            cat = FRAGMENT
        parts.append(pd.DataFrame({
            "observed": ok < h, "track_id": str(scene.agent_ids[a]),
            "object_type": OBJECT_TYPES.get(int(scene.agent_type[a]), "unknown"), "object_category": np.int64(cat),
            "timestep": ok.astype(np.int64), "position_x": xy[a, ok, 0], "position_y": xy[a, ok, 1],
            "heading": yaw[a, ok], "velocity_x": vel[ok, 0], "velocity_y": vel[ok, 1]}))
    df = pd.concat(parts, ignore_index=True)
    start = round((scene.t0 - (h - 1) * DT) * 1e9)
    df["scenario_id"] = scenario_id
    df["start_timestamp"] = np.int64(start)
    df["end_timestamp"] = np.int64(start + round((t - 1) * DT * 1e9))
    df["num_timestamps"] = np.int64(t)
    df["focal_track_id"] = str(scene.agent_ids[0])
    df["city"] = city
    return df[list(COLUMNS)]
