"""Traffic statistics of a recorded run: the ``[traffic]`` table of ``run.toml``.

Computed from ``vehicles.parquet`` (columns ``t``, ``vehicle_id``, ``speed``, ``lane_id``, ``valid``; one row
per vehicle per step, as the recorder writes it), numpy and pandas only, vectorised:

- ``vehicles``: vehicles inserted (the recorder's count of departures; without it, the distinct ids of the
  table).
- ``teleports``: teleport events (the recorder's count); ``teleported_vehicles``: vehicles with at least one
  row marked invalid (the recorder marks rows invalid around teleports only); ``teleport_share`` =
  teleported_vehicles / vehicles.
- ``mean_speed`` [m/s]: mean of ``speed`` over the valid vehicle-steps.
- ``stop_share``: share of the valid vehicle-steps with speed < :data:`STOP_SPEED` (0.1 m/s): queues at
  lights, yielding, jams.
- ``mean_present``: vehicle rows per simulated step (all rows, valid or not); ``steps``: the simulated
  steps (the recorder's count; without it, the distinct times of the table).
- ``lane_changes``: changes of lane between two consecutive steps of one vehicle where both rows are valid
  and both lanes are normal lanes (ids not starting with ``:``) *of the same edge* (same id up to the last
  ``_<index>``). Restricting to one edge keeps out the edge-to-edge moves over a junction whose internal
  lane is so short that no step falls on it (then lane A_0 is followed directly by B_0, which is no lane
  change). ``lane_changes_per_vehicle`` = lane_changes / vehicles.

A vehicle's rows are taken in time order (the table is time-ordered; a stable sort by vehicle keeps it),
"consecutive" meaning one step apart (rows of a vehicle that left and came back are not paired).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

#: Speed [m/s] below which a vehicle-step counts as stopped.
STOP_SPEED = 0.1

COLUMNS = ("t", "vehicle_id", "speed", "lane_id", "valid")


def read_vehicles(path: str | Path) -> pd.DataFrame:
    """The columns of ``vehicles.parquet`` the statistics need (ids and lanes as categoricals)."""
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=list(COLUMNS), read_dictionary=["vehicle_id", "lane_id"]).to_pandas()


def traffic_stats(vehicles: str | Path | pd.DataFrame, *, step_length: float, n_vehicles: int | None = None,
                  teleports: int | None = None, steps: int | None = None) -> dict[str, float | int]:
    """The ``[traffic]`` table of a run (see the module docstring) from ``vehicles`` (a vehicles.parquet path
    or a frame with :data:`COLUMNS`). ``step_length`` [s] defines consecutive steps; ``n_vehicles``,
    ``teleports`` and ``steps`` are the recorder's counts (taken from the table when None; teleport events
    are then counted as teleported vehicles)."""
    df = vehicles if isinstance(vehicles, pd.DataFrame) else read_vehicles(vehicles)
    n = len(df)
    vid = pd.Categorical(df["vehicle_id"])
    code = vid.codes.astype(np.int64)
    valid = df["valid"].to_numpy(bool)
    speed = df["speed"].to_numpy(np.float64)
    k = np.round(df["t"].to_numpy(np.float64) / step_length).astype(np.int64)
    n_veh = int(np.unique(code).size) if n_vehicles is None else int(n_vehicles)
    n_steps = int(np.unique(k).size) if steps is None else int(steps)
    teleported = int(np.unique(code[~valid]).size)
    n_tele = teleported if teleports is None else int(teleports)
    n_valid = int(valid.sum())

    lane = pd.Categorical(df["lane_id"])
    cats = np.asarray(lane.categories, dtype=str)
    normal = ~np.char.startswith(cats, ":") if cats.size else np.zeros(0, bool)
    edge_of_cat = pd.factorize(pd.Series(cats).str.rsplit("_", n=1).str[0])[0] if cats.size else np.zeros(0, int)
    lc = lane.codes.astype(np.int64)
    changes = 0
    if n > 1 and cats.size:
        order = np.argsort(code, kind="stable")  # per vehicle, in time order
        c, kk, li, ok = code[order], k[order], lc[order], valid[order] & (lc[order] >= 0)
        a, b = slice(None, -1), slice(1, None)
        pair = (c[a] == c[b]) & (kk[b] - kk[a] == 1) & ok[a] & ok[b]
        la, lb = li[a][pair], li[b][pair]
        changes = int(np.count_nonzero((la != lb) & normal[la] & normal[lb] & (edge_of_cat[la] == edge_of_cat[lb])))
    return {
        "vehicles": n_veh,
        "teleports": n_tele,
        "teleported_vehicles": teleported,
        "teleport_share": round(teleported / n_veh, 5) if n_veh else 0.0,
        "mean_speed": round(float(speed[valid].mean()), 4) if n_valid else 0.0,
        "stop_share": round(float(np.count_nonzero(speed[valid] < STOP_SPEED) / n_valid), 5) if n_valid else 0.0,
        "steps": n_steps,
        "mean_present": round(n / n_steps, 3) if n_steps else 0.0,
        "lane_changes": changes,
        "lane_changes_per_vehicle": round(changes / n_veh, 4) if n_veh else 0.0,
    }
