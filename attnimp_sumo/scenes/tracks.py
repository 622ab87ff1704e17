"""Recorded (or live) vehicle states indexed for slicing scenes out of them (numpy and pandas only).

:class:`Tracks` holds vehicle states on the step grid, sorted by step, with per-step row offsets, so a
scene's window [t0 - H dt, t0 + F dt] is one contiguous slice found by binary search. Built from a recorded
``vehicles.parquet`` (:meth:`Tracks.from_frame`, :func:`read_vehicles`) or from states polled live
(:meth:`Tracks.from_arrays`); the scene builder (:mod:`attnimp_sumo.scenes.build`) has one code path for
both.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common.scene import VCLASS_CODES, VCLASS_OTHER
from attnimp_sumo.common.schemas import VEHICLE_COLUMNS

# The columns of schemas.VEHICLE_COLUMNS a scene uses (accel and lane_pos are not read).
TRACK_COLUMNS = ("t", "vehicle_id", "x", "y", "yaw", "speed", "length", "width", "vclass", "lane_id", "signals",
                 "valid")


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Vehicle states on the step grid, sorted by step. Shapes: M rows.

    step (M,) int64: round(t / step_length); vid (M,) int32: index into ``vehicle_names``;
    x, y [m], yaw [rad] (M,) float64 (vehicle centre, world frame); speed [m/s], length, width [m]
    (M,) float32; vclass (M,) int64: VCLASS_CODES; lane (M,) int32: index into ``lane_names``
    (-1 = unknown); signals (M,) int32: SUMO's signal bit set; valid (M,) bool. ``step_values`` (S,) the distinct steps present and
    ``step_offsets`` (S + 1,) their row ranges.
    """

    step_length: float
    step: np.ndarray
    vid: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    vclass: np.ndarray
    lane: np.ndarray
    signals: np.ndarray
    valid: np.ndarray
    vehicle_names: np.ndarray
    lane_names: np.ndarray
    step_values: np.ndarray
    step_offsets: np.ndarray

    @property
    def num_rows(self) -> int:
        return int(self.step.shape[0])

    @classmethod
    def from_arrays(cls, *, t: np.ndarray, vehicle_id: Sequence[str] | np.ndarray, x: np.ndarray,
                    y: np.ndarray, yaw: np.ndarray, speed: np.ndarray, length: np.ndarray,
                    width: np.ndarray, vclass: Sequence[str] | np.ndarray,
                    lane_id: Sequence[str] | np.ndarray, valid: np.ndarray,
                    step_length: float, signals: np.ndarray | None = None) -> Tracks:
        """Tracks from flat per-row arrays (any order).

        t [s] (M,), vehicle_id (M,) str, x, y [m] centre, yaw [rad], speed [m/s], length, width [m],
        vclass (M,) SUMO vClass str, lane_id (M,) str, valid (M,) bool, signals (M,) int (zeros if None).
        """
        vid_codes, vnames = pd.factorize(np.asarray(vehicle_id, dtype=object), sort=True)
        lane_codes, lnames = pd.factorize(np.asarray(lane_id, dtype=object), sort=True)
        vc_codes, vc_names = pd.factorize(np.asarray(vclass, dtype=object))
        return cls._build(step_length, np.asarray(t, dtype=np.float64), vid_codes, np.asarray(vnames, dtype=object),
                          x, y, yaw, speed, length, width, vc_codes, np.asarray(vc_names, dtype=object),
                          lane_codes, np.asarray(lnames, dtype=object), valid,
                          np.zeros(len(t), np.int32) if signals is None else signals)

    @classmethod
    def from_frame(cls, df: pd.DataFrame, step_length: float) -> Tracks:
        """Tracks from a vehicles table (columns :data:`schemas.VEHICLE_COLUMNS`; categorical string
        columns, as :func:`read_vehicles` gives, are used without decoding)."""
        missing = [c for c in TRACK_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"vehicles table: missing column(s) {missing}; expected {list(VEHICLE_COLUMNS)}")

        def codes(col: str) -> tuple[np.ndarray, np.ndarray]:
            s = df[col]
            if isinstance(s.dtype, pd.CategoricalDtype):
                return s.cat.codes.to_numpy(), np.asarray(s.cat.categories, dtype=object)
            c, names = pd.factorize(s.to_numpy(dtype=object), sort=True)
            return c, np.asarray(names, dtype=object)

        vid_codes, vnames = codes("vehicle_id")
        lane_codes, lnames = codes("lane_id")
        vc_codes, vc_names = codes("vclass")
        return cls._build(step_length, df["t"].to_numpy(np.float64), vid_codes, vnames,
                          df["x"].to_numpy(), df["y"].to_numpy(), df["yaw"].to_numpy(), df["speed"].to_numpy(),
                          df["length"].to_numpy(), df["width"].to_numpy(), vc_codes, vc_names,
                          lane_codes, lnames, df["valid"].to_numpy(bool), df["signals"].to_numpy())

    @classmethod
    def _build(cls, step_length: float, t: np.ndarray, vid: np.ndarray, vnames: np.ndarray, x: Any, y: Any,
               yaw: Any, speed: Any, length: Any, width: Any, vc_codes: np.ndarray, vc_names: np.ndarray,
               lane_codes: np.ndarray, lnames: np.ndarray, valid: Any, signals: Any) -> Tracks:
        if not step_length > 0:
            raise ValueError(f"step_length: expected > 0 s, got {step_length}")
        step = np.rint(t / step_length).astype(np.int64)
        vid = np.asarray(vid, dtype=np.int32)
        # Sort once by step (stable); a recording is usually in step order already, then nothing moves.
        order = slice(None) if step.size < 2 or bool(np.all(np.diff(step) >= 0)) else np.argsort(step, kind="stable")
        step = step[order]
        vid = vid[order]
        key = np.sort(step * (int(vid.max()) + 1 if vid.size else 1) + vid)
        if key.size > 1 and np.any(key[1:] == key[:-1]):
            raise ValueError("vehicles table: a vehicle has two rows at one time step")
        vclass_map = np.array([VCLASS_CODES.get(str(n), VCLASS_OTHER) for n in vc_names] + [VCLASS_OTHER],
                              dtype=np.int64)
        # An empty lane id ("" = unknown) is code -1, like a missing value.
        lane_codes = np.asarray(lane_codes, dtype=np.int32)
        if lnames.size and "" in set(lnames.tolist()):
            empty = int(np.flatnonzero(lnames == "")[0])
            lane_codes = np.where(lane_codes == empty, -1, lane_codes).astype(np.int32)
        step_values, first = np.unique(step, return_index=True)
        step_offsets = np.append(first, step.size).astype(np.int64)

        def f64(a: Any) -> np.ndarray:
            return np.asarray(a, dtype=np.float64)[order]

        def f32(a: Any) -> np.ndarray:
            return np.asarray(a, dtype=np.float32)[order]

        return cls(
            step_length=float(step_length), step=step, vid=vid, x=f64(x), y=f64(y), yaw=f64(yaw),
            speed=f32(speed), length=f32(length), width=f32(width),
            vclass=vclass_map[np.asarray(vc_codes, dtype=np.int64)[order]],
            lane=lane_codes[order], signals=np.asarray(signals, dtype=np.int32)[order],
            valid=np.asarray(valid, dtype=bool)[order],
            vehicle_names=vnames, lane_names=lnames, step_values=step_values, step_offsets=step_offsets,
        )

    def rows_between(self, k_lo: int, k_hi: int) -> slice:
        """Row slice of steps k_lo..k_hi (inclusive)."""
        i = int(np.searchsorted(self.step_values, k_lo, side="left"))
        j = int(np.searchsorted(self.step_values, k_hi, side="right"))
        return slice(int(self.step_offsets[i]), int(self.step_offsets[j]))

    @functools.cached_property
    def name_rank(self) -> np.ndarray:
        """(V,) int64: the rank of each vehicle code's name in sorted order (a row-order-free tie-break)."""
        rank = np.empty(self.vehicle_names.size, dtype=np.int64)
        rank[np.argsort(self.vehicle_names.astype(str), kind="stable")] = np.arange(self.vehicle_names.size)
        return rank

    @functools.cached_property
    def _code_of(self) -> dict[str, int]:
        return {str(n): i for i, n in enumerate(self.vehicle_names)}

    def vehicle_code(self, vehicle_id: str) -> int:
        """Code of ``vehicle_id`` (-1 when the tracks never saw it)."""
        return self._code_of.get(vehicle_id, -1)


def read_vehicles(path: str | Path) -> pd.DataFrame:
    """Read the :data:`TRACK_COLUMNS` of ``vehicles.parquet``, string columns as categoricals (a run of
    millions of rows stays a few hundred MB); refuses a file without the contract's columns."""
    import pyarrow.parquet as pq

    p = Path(path)
    try:
        schema = pq.read_schema(p)
    except Exception as e:  # noqa: BLE001 - any unreadable file is one user-facing line
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    missing = [c for c in VEHICLE_COLUMNS if c not in schema.names]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; expected {list(VEHICLE_COLUMNS)}")
    table = pq.read_table(p, columns=list(TRACK_COLUMNS), read_dictionary=["vehicle_id", "vclass", "lane_id"])
    return table.to_pandas()
