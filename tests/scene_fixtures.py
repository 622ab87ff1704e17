"""Synthetic recordings and lane tables, named for the situation they set up (tests of scenes.py).

The road: a straight two-lane edge ``e0`` (lanes ``e0_0`` right, ``e0_1`` left, 200 m, plus a sidewalk
``e0_2`` that allows no vehicles), a junction lane ``:j_0_0`` (10 m) and a straight edge ``e1`` after
it. The whole road is rotated by ``ROAD_ANGLE`` and shifted by ``ROAD_OFFSET`` in the world, so the ego
frame has something to undo.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from attnimp_sumo.common.schemas import LANE_COLUMNS, VEHICLE_COLUMNS
from attnimp_sumo.scenes.tracks import Tracks

ROAD_ANGLE = math.radians(30.0)  # [rad] direction of travel on e0 in the world
ROAD_OFFSET = np.array([1000.0, -500.0])  # [m]
LANE_WIDTH = 3.2  # [m]
DT = 0.1  # [s]


def to_world(s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Road coordinates (s along e0 [m], d to the left [m]) -> world x, y [m]."""
    c, si = math.cos(ROAD_ANGLE), math.sin(ROAD_ANGLE)
    s, d = np.asarray(s, float), np.asarray(d, float)
    return ROAD_OFFSET[0] + c * s - si * d, ROAD_OFFSET[1] + si * s + c * d


def _lane(lane_id: str, edge: str, index: int, s0: float, s1: float, d: float, *, internal: bool = False,
          allows: bool = True, successors: tuple[str, ...] = (), predecessors: tuple[str, ...] = (),
          left: str = "", right: str = "", tl: bool = False, speed: float = 13.89) -> dict:
    s = np.linspace(s0, s1, 5)
    x, y = to_world(s, np.full_like(s, d))
    return dict(lane_id=lane_id, edge_id=edge, index=index, shape_x=list(x), shape_y=list(y),
                width=LANE_WIDTH, speed_limit=speed, length=s1 - s0, is_internal=internal, tl_controlled=tl,
                allows_vehicles=allows, successors=list(successors), predecessors=list(predecessors),
                left=left, right=right)


def straight_two_lane_road_with_junction() -> pd.DataFrame:
    """Lanes table: e0 (2 vehicle lanes + sidewalk, 0..200 m) -> junction lane -> e1 (210..400 m)."""
    rows = [
        _lane("e0_0", "e0", 0, 0, 200, -LANE_WIDTH / 2, successors=(":j_0_0",), left="e0_1", tl=True),
        _lane("e0_1", "e0", 1, 0, 200, LANE_WIDTH / 2, right="e0_0", left="e0_2"),
        _lane("e0_2", "e0", 2, 0, 200, 1.5 * LANE_WIDTH, allows=False, right="e0_1"),
        _lane(":j_0_0", ":j", 0, 200, 210, -LANE_WIDTH / 2, internal=True, successors=("e1_0",),
              predecessors=("e0_0",), tl=True),
        _lane("e1_0", "e1", 0, 210, 400, -LANE_WIDTH / 2, predecessors=(":j_0_0",)),
    ]
    return pd.DataFrame(rows, columns=list(LANE_COLUMNS))


def track(vehicle_id: str, t: np.ndarray, s: np.ndarray, d: float | np.ndarray, *, backwards: bool = False,
          lane: str = "e0_0", vclass: str = "passenger", length: float = 5.0, width: float = 1.8,
          valid: np.ndarray | None = None) -> pd.DataFrame:
    """Rows of one vehicle at times ``t`` [s], road position ``s`` [m], offset ``d`` [m]."""
    t = np.asarray(t, float)
    s = np.asarray(s, float)
    x, y = to_world(s, np.broadcast_to(d, s.shape))
    yaw = ROAD_ANGLE + (math.pi if backwards else 0.0)
    yaw = -(((-yaw) + math.pi) % (2 * math.pi) - math.pi)
    speed = np.abs(np.gradient(s, t)) if t.size > 1 else np.zeros_like(t)
    return pd.DataFrame(dict(
        t=t, vehicle_id=vehicle_id, x=x, y=y, yaw=np.full(t.size, yaw), speed=speed.astype(np.float32),
        accel=np.zeros(t.size, np.float32), length=np.float32(length), width=np.float32(width), vclass=vclass,
        lane_id=lane, lane_pos=s.astype(np.float32), signals=np.int32(0),
        valid=np.ones(t.size, bool) if valid is None else valid,
    ), columns=list(VEHICLE_COLUMNS))


T_ALL = np.round(np.arange(0, 151) * DT, 10)  # 0 .. 15 s
T0 = 5.0  # [s] window 3.0 .. 13.0 s with H = 20, F = 80
S_EGO = 143.0  # [m] the ego's position along e0 at t0 (the junction at 200 m is within 100 m)


def leader_ahead_of_ego() -> pd.DataFrame:
    """Ego on e0_0 at 10 m/s (s = S_EGO at t0); a truck leader 20 m ahead on the same lane; a car on the
    left lane heading the other way; a car 150 m behind (outside R = 100 m)."""
    return pd.concat([
        track("ego", T_ALL, S_EGO + 10 * (T_ALL - T0), -LANE_WIDTH / 2),
        track("leader", T_ALL, S_EGO + 20 + 10 * (T_ALL - T0), -LANE_WIDTH / 2, vclass="truck", length=12.0, width=2.5),
        track("oncoming", T_ALL, S_EGO + 40 - 8 * (T_ALL - T0), LANE_WIDTH / 2, backwards=True, lane="e0_1"),
        track("far_behind", T_ALL, S_EGO - 150 + 10 * (T_ALL - T0), -LANE_WIDTH / 2, lane="e0_0"),
    ], ignore_index=True)


def vehicle_arrives_mid_window() -> pd.DataFrame:
    """The ego as above; ``late`` is inserted 1 s after t0 (so it is absent at t0: not an agent), and
    ``joiner`` appears 1 s before t0 (an agent whose early history is missing)."""
    t_late = T_ALL[T_ALL >= T0 + 1.0 - 1e-9]
    t_join = T_ALL[T_ALL >= T0 - 1.0 - 1e-9]
    return pd.concat([
        track("ego", T_ALL, S_EGO + 10 * (T_ALL - T0), -LANE_WIDTH / 2),
        track("late", t_late, S_EGO - 30 + 10 * (t_late - T0), LANE_WIDTH / 2, lane="e0_1"),
        track("joiner", t_join, S_EGO - 15 + 10 * (t_join - T0), LANE_WIDTH / 2, lane="e0_1"),
    ], ignore_index=True)


def vehicle_leaves_mid_window() -> pd.DataFrame:
    """The ego as above; ``leaver`` is 10 m ahead and disappears 2 s after t0 (it arrived)."""
    t_leave = T_ALL[T_ALL <= T0 + 2.0 + 1e-9]
    return pd.concat([
        track("ego", T_ALL, S_EGO + 10 * (T_ALL - T0), -LANE_WIDTH / 2),
        track("leaver", t_leave, S_EGO + 10 + 10 * (t_leave - T0), LANE_WIDTH / 2, lane="e0_1"),
    ], ignore_index=True)


def vehicle_teleports_after_t0() -> pd.DataFrame:
    """The ego as above; ``stuck`` ahead has invalid rows (a teleport) from t0 + 3 s to t0 + 4 s."""
    valid = ~((T_ALL > T0 + 3.0 - 1e-9) & (T_ALL < T0 + 4.0 + 1e-9))
    s = np.where(valid, S_EGO + 30.0, 5000.0)  # the jump lands somewhere far: never feed it as motion
    return pd.concat([
        track("ego", T_ALL, S_EGO + 10 * (T_ALL - T0), -LANE_WIDTH / 2),
        track("stuck", T_ALL, s, -LANE_WIDTH / 2, valid=valid),
    ], ignore_index=True)


def crowd_around_ego(n: int) -> pd.DataFrame:
    """The ego plus ``n`` cars driving with it on its lane, 5, 10, 15 ... m ahead of it."""
    parts = [track("ego", T_ALL, S_EGO + 10 * (T_ALL - T0), -LANE_WIDTH / 2)]
    for i in range(n):
        ahead = S_EGO + 10 * (T_ALL - T0) + 5.0 * (i + 1)
        parts.append(track(f"car{i:02d}", T_ALL, ahead, -LANE_WIDTH / 2))
    return pd.concat(parts, ignore_index=True)


def tracks_from_polls(polls: Sequence[tuple[float, Sequence[str], dict[str, np.ndarray]]],
                      static: dict[str, tuple[float, float, str]], step_length: float) -> Tracks:
    """Tracks from states polled live, step by step (the co-simulation's path to :func:`build_scene`).

    ``polls``: one (t [s], ids, state) per step, ``state`` as :meth:`sim.SumoSession.poll` returns it
    (x, y [m] centre, yaw [rad], speed [m/s], lane_id, valid; a vehicle not in the simulation has
    valid False and is left out, as a recording has no row for it). An optional boolean ``invalid``
    entry marks steps around a teleport (the recorder's ``valid = False``). ``static``: vehicle id ->
    (length [m], width [m], vClass), e.g. :meth:`sim.SumoSession.static_of`.
    """
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "id", "x", "y", "yaw", "speed", "lane", "valid")}
    for t, ids, st in polls:
        present = np.asarray(st["valid"], dtype=bool)
        ids_p = np.asarray(ids, dtype=object)[present]
        cols["t"].append(np.full(ids_p.size, float(t)))
        cols["id"].append(ids_p)
        for k in ("x", "y", "yaw", "speed"):
            cols[k].append(np.asarray(st[k], dtype=np.float64)[present])
        cols["lane"].append(np.asarray(st["lane_id"], dtype=object)[present])
        bad = np.asarray(st.get("invalid", np.zeros(present.size, bool)), dtype=bool)[present]
        cols["valid"].append(~bad)
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in cols.items()}
    ids_all = cat["id"].astype(object)
    try:
        stat = [static[str(v)] for v in ids_all]
    except KeyError as e:
        raise ValueError(f"tracks_from_polls: no static values (length, width, vClass) for vehicle {e}") from None
    return Tracks.from_arrays(
        t=cat["t"], vehicle_id=ids_all, x=cat["x"], y=cat["y"], yaw=cat["yaw"], speed=cat["speed"],
        length=np.array([s[0] for s in stat], dtype=np.float32), width=np.array([s[1] for s in stat], dtype=np.float32),
        vclass=np.array([s[2] for s in stat], dtype=object), lane_id=cat["lane"].astype(object),
        valid=cat["valid"].astype(bool), step_length=step_length)
