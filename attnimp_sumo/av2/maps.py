"""A run's lane graph as an Argoverse 2 vector map (``log_map_archive_<scenario id>.json``, the schema
``av2.map.map_api.ArgoverseStaticMap.from_json`` reads in av2 0.3.6).

From ``lanes.parquet`` (``attnimp_sumo.scenes.lanegraph``: SUMO's lane shapes, widths, connections and
neighbours) and the net's junction shapes, cropped to the lanes with a shape point within ``radius`` of
the ego's position at t0:

- ``lane_segments``: one per SUMO lane a road vehicle may use (junction lanes included, ``is_intersection``
  = a junction lane), id = its row in the crop (int); left / right boundaries = the centreline moved by
  width / 2 to either side (z = 0); successors / predecessors through junction lanes as SUMO drives them;
  left / right neighbours = the lanes of index + 1 / - 1 of the same edge. ``lane_type``: BUS for a lane
  whose SUMO id says bus-only is not known here, so every one is VEHICLE. Marks: DASHED_WHITE towards a
  neighbour of the same edge, SOLID_WHITE at an edge's outer side, NONE on junction lanes (SUMO has no
  painted markings). ``sumo_lane_id`` is an extra key (av2 ignores it) naming the SUMO lane.
- ``pedestrian_crossings``: SUMO's crossing lanes (``:<junction>_c<k>``): edge1 / edge2 = the two long
  sides of the crossing (two points each).
- ``drivable_areas``: one polygon per exported lane segment (its boundary) plus one per junction shape of
  the net (``<junction shape>``) inside the crop; their union is the drivable area.

What Argoverse 2 cannot express is exported as closely as it allows and counted in :class:`MapReport`:
successors or neighbours outside the crop are left out (the crop's edge), SUMO lanes without any
successor (dead ends, the net's border) have an empty list, lanes no road vehicle may use (sidewalks,
bicycle lanes, rail) are not lane segments, and walking areas are not exported.
"""

from __future__ import annotations

import dataclasses
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from attnimp_sumo.common.files import open_input

CROSSING = re.compile(r"^:.+_c\d+$")
WALKINGAREA = re.compile(r"^:.+_w\d+$")


@dataclasses.dataclass
class MapReport:
    """Counts of what the crop exported and what Argoverse 2 could not hold as SUMO has it."""

    lane_segments: int = 0
    crossings: int = 0
    junction_areas: int = 0
    successors_cut_by_crop: int = 0
    neighbours_cut_by_crop: int = 0
    lanes_without_successor: int = 0
    lanes_without_predecessor: int = 0
    non_vehicle_lanes_not_exported: int = 0
    walking_areas_not_exported: int = 0

    def add(self, other: MapReport) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


def junction_shapes(net_file: str | Path) -> list[np.ndarray]:
    """Every non-internal ``<junction>``'s shape of a SUMO net as an (n, 2) array (n >= 3)."""
    out = []
    with open_input(Path(net_file)) as fh:
        for _ev, el in ET.iterparse(fh, events=("end",)):
            if el.tag == "junction":
                shape = el.get("shape", "")
                if el.get("type") != "internal" and shape:
                    pts = np.array([[float(v) for v in p.split(",")[:2]] for p in shape.split()])
                    if len(pts) >= 3:
                        out.append(pts)
            if el.tag in ("edge", "junction", "connection", "tlLogic"):
                el.clear()
    return out


def _offset(xy: np.ndarray, d: float) -> np.ndarray:
    """The polyline moved by ``d`` [m] to its left (negative: right), along the mean normal at each point."""
    seg = np.diff(xy, axis=0)
    n = np.stack([-seg[:, 1], seg[:, 0]], 1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    pn = np.vstack([n[:1], n[:-1] + n[1:], n[-1:]]) if len(seg) > 1 else np.vstack([n, n])
    pn /= np.maximum(np.linalg.norm(pn, axis=1, keepdims=True), 1e-9)
    return xy + d * pn


def _points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in xy]


def _clean(xy: np.ndarray) -> np.ndarray:
    """Consecutive duplicate points dropped (a zero-length piece has no normal)."""
    keep = np.ones(len(xy), bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6
    out = xy[keep]
    return out if len(out) >= 2 else np.vstack([xy[0], xy[-1] + [1e-3, 0.0]])


def build_map(lanes: pd.DataFrame, center: np.ndarray, radius: float,
              junctions: list[np.ndarray] | None = None) -> tuple[dict[str, Any], MapReport]:
    """The map JSON dict of the lanes with a shape point within ``radius`` [m] of ``center`` (world), and its
    report."""
    rep = MapReport()
    center = np.asarray(center, np.float64)
    near = []
    for r in lanes.itertuples(index=False):
        xy = np.stack([np.asarray(r.shape_x, np.float64), np.asarray(r.shape_y, np.float64)], 1)
        if np.min(np.hypot(*(xy - center).T)) <= radius:
            near.append((r, xy))
    veh = [(r, xy) for r, xy in near if r.allows_vehicles and not CROSSING.match(r.lane_id)
           and not WALKINGAREA.match(r.lane_id)]
    ids = {r.lane_id: i for i, (r, _) in enumerate(veh)}
    segs: dict[str, Any] = {}
    areas: dict[str, Any] = {}
    for r, xy in veh:
        i = ids[r.lane_id]
        xy = _clean(xy)
        w = float(r.width) / 2
        left, right = _offset(xy, w), _offset(xy, -w)
        succ = [ids[s] for s in r.successors if s in ids]
        pred = [ids[p] for p in r.predecessors if p in ids]
        rep.successors_cut_by_crop += len(r.successors) - len(succ)
        rep.lanes_without_successor += not len(r.successors)
        rep.lanes_without_predecessor += not len(r.predecessors)
        lid = ids.get(r.left) if r.left else None
        rid = ids.get(r.right) if r.right else None
        rep.neighbours_cut_by_crop += (bool(r.left) and lid is None) + (bool(r.right) and rid is None)
        junction = bool(r.is_internal)
        segs[str(i)] = {
            "id": i, "is_intersection": junction, "lane_type": "VEHICLE",
            "left_lane_boundary": _points(left), "right_lane_boundary": _points(right),
            "left_lane_mark_type": "NONE" if junction else ("DASHED_WHITE" if r.left else "SOLID_WHITE"),
            "right_lane_mark_type": "NONE" if junction else ("DASHED_WHITE" if r.right else "SOLID_WHITE"),
            "left_neighbor_id": lid, "right_neighbor_id": rid,
            "predecessors": pred, "successors": succ, "sumo_lane_id": str(r.lane_id),
        }
        areas[str(len(areas))] = {"id": len(areas), "area_boundary": _points(np.vstack([left, right[::-1]])),
                                  "source": f"lane {r.lane_id}"}
    rep.lane_segments = len(segs)
    crossings: dict[str, Any] = {}
    for r, xy in near:
        if CROSSING.match(r.lane_id):
            xy = _clean(xy)
            w = float(r.width) / 2
            a, b = _offset(xy, w), _offset(xy, -w)
            crossings[str(len(crossings))] = {"id": len(crossings), "edge1": _points(a[[0, -1]]),
                                              "edge2": _points(b[[0, -1]]), "sumo_lane_id": str(r.lane_id)}
        elif WALKINGAREA.match(r.lane_id):
            rep.walking_areas_not_exported += 1
        elif not r.allows_vehicles:
            rep.non_vehicle_lanes_not_exported += 1
    rep.crossings = len(crossings)
    for shape in junctions or []:
        if np.min(np.hypot(*(shape - center).T)) <= radius:
            areas[str(len(areas))] = {"id": len(areas), "area_boundary": _points(shape), "source": "junction"}
            rep.junction_areas += 1
    return {"drivable_areas": areas, "lane_segments": segs, "pedestrian_crossings": crossings}, rep
