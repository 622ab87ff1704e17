"""The lane graph of a SUMO net: ``*.net.xml`` -> the ``lanes.parquet`` table (no libsumo).

One row per ``<lane>`` of the net, internal junction lanes included, with the columns of
:data:`attnimp_sumo.common.scene.LANE_COLUMNS` (schema in the docstring of :mod:`attnimp_sumo.common.scene`).

Relations, as SUMO drives them:

- successors: from the net's ``<connection>`` elements. A connection from lane A to lane B through a
  junction lane V (``via``) gives A -> V; the connections that leave internal edges give V -> B (or
  V -> V2 -> B when a junction lane is split at an internal stop line). Without ``via`` (a net built
  with ``--no-internal-links``) the connection gives A -> B directly.
- predecessors: the same pairs reversed.
- left / right: the lanes of index + 1 / index - 1 of the same edge (SUMO numbers lanes from the
  right, 0 = rightmost); "" when there is none.
- tl_controlled: a connection leaving the lane carries a ``tl`` attribute, or the lane is the junction
  lane (or a following piece of it) of such a connection.
- allows_vehicles: some road motor-vehicle class may use it (False for sidewalks, crossings, bicycle
  lanes, rail).

The net is parsed with ``xml.etree.ElementTree.iterparse`` (elements are dropped as they are read, so a
large net does not sit in memory as a tree).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.files import atomic_write_bytes, open_input
from attnimp_sumo.common.schemas import LANE_COLUMNS

#: SUMO's default lane width [m] (a lane without a ``width`` attribute has it).
DEFAULT_LANE_WIDTH = 3.2

#: SUMO vehicle classes that are road motor vehicles (what "allows_vehicles" means).
ROAD_VEHICLE_CLASSES = frozenset({
    "private", "emergency", "authority", "army", "vip", "passenger", "hov", "taxi", "bus", "coach",
    "delivery", "truck", "trailer", "motorcycle", "moped", "evehicle", "custom1", "custom2",
})

def _allows_vehicles(allow: str | None, disallow: str | None) -> bool:
    """Whether a lane with SUMO ``allow`` / ``disallow`` attributes admits a road motor vehicle."""
    if allow is not None:
        classes = set(allow.split())
        return "all" in classes or bool(classes & ROAD_VEHICLE_CLASSES)
    if disallow is not None:
        classes = set(disallow.split())
        return "all" not in classes and not classes >= ROAD_VEHICLE_CLASSES
    return True


def _shape(text: str, where: str) -> tuple[list[float], list[float]]:
    xs: list[float] = []
    ys: list[float] = []
    for pt in text.split():
        parts = pt.split(",")
        try:
            xs.append(float(parts[0]))
            ys.append(float(parts[1]))
        except (IndexError, ValueError):
            raise ValueError(f"{where}: malformed shape point {pt!r} (expected x,y[,z])") from None
    if len(xs) < 2:
        raise ValueError(f"{where}: a lane shape needs at least two points, got {text!r}")
    return xs, ys


def lanes_of_net(net_file: str | Path) -> pd.DataFrame:
    """The lane table of a SUMO net (columns :data:`~attnimp_sumo.common.scene.LANE_COLUMNS`, one row per lane).

    Rows are in the net file's order. Raises ValueError naming the file when it is missing, not XML, or
    not a SUMO net (no lanes).
    """
    p = Path(net_file)
    if not p.is_file():
        raise ValueError(f"{p}: net file not found")
    rows: list[dict] = []
    succ: dict[str, list[str]] = defaultdict(list)
    tl_lanes: set[str] = set()
    via_chain: dict[str, str] = {}  # junction lane -> the junction lane it continues into (split at a stop line)
    try:
        with open_input(p) as fh:
            for _event, el in ET.iterparse(fh, events=("end",)):
                tag = el.tag
                if tag == "edge":
                    rows += _edge_rows(el, p)
                    el.clear()
                elif tag == "connection":
                    frm, to = el.get("from", ""), el.get("to", "")
                    a = f"{frm}_{el.get('fromLane', '0')}"
                    b = f"{to}_{el.get('toLane', '0')}"
                    via = el.get("via")
                    succ[a].append(via or b)
                    if via and frm.startswith(":"):
                        via_chain[a] = via
                    if el.get("tl"):
                        tl_lanes.add(a)
                        if via:
                            tl_lanes.add(via)
                    el.clear()
                elif tag in ("junction", "tlLogic", "roundabout", "type"):
                    el.clear()
    except ET.ParseError as e:
        raise ValueError(f"{p}: not valid XML ({e})") from None
    if not rows:
        raise ValueError(f"{p}: no <lane> elements (is this a SUMO .net.xml?)")
    # a tl-controlled junction lane that is split continues into more tl-controlled pieces
    for lid in list(tl_lanes):
        nxt = via_chain.get(lid)
        while nxt and nxt not in tl_lanes:
            tl_lanes.add(nxt)
            nxt = via_chain.get(nxt)
    known = {r["lane_id"] for r in rows}
    pred: dict[str, set[str]] = defaultdict(set)
    for a, bs in succ.items():
        for b in bs:
            if b in known and a in known:
                pred[b].add(a)
    by_edge_index = {(r["edge_id"], r["index"]): r["lane_id"] for r in rows}
    for r in rows:
        lid = r["lane_id"]
        r["successors"] = sorted({b for b in succ.get(lid, ()) if b in known})
        r["predecessors"] = sorted(pred.get(lid, ()))
        r["tl_controlled"] = lid in tl_lanes
        r["left"] = by_edge_index.get((r["edge_id"], r["index"] + 1), "")
        r["right"] = by_edge_index.get((r["edge_id"], r["index"] - 1), "")
    return pd.DataFrame(rows, columns=list(LANE_COLUMNS))


def _edge_rows(edge: ET.Element, net: Path) -> list[dict]:
    """The lane rows of one ``<edge>`` element (relations filled in later)."""
    eid = edge.get("id", "")
    internal = edge.get("function") in ("internal", "crossing", "walkingarea")
    out = []
    for el in edge.findall("lane"):
        lid = el.get("id", "")
        where = f"{net}: lane {lid!r}"
        xs, ys = _shape(el.get("shape", ""), where)
        try:
            out.append({
                "lane_id": lid, "edge_id": eid, "index": int(el.get("index", "0")),
                "shape_x": xs, "shape_y": ys,
                "width": float(el.get("width", DEFAULT_LANE_WIDTH)),
                "speed_limit": float(el.get("speed", "nan")), "length": float(el.get("length", "nan")),
                "is_internal": internal,
                "allows_vehicles": _allows_vehicles(el.get("allow"), el.get("disallow")),
            })
        except ValueError as e:
            raise ValueError(f"{where}: malformed attribute ({e})") from None
    return out


def lanes_table(df: pd.DataFrame) -> pa.Table:
    """The lane frame as an Arrow table with the contract's types (:data:`schemas.LANES`)."""
    missing = [c for c in LANE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"lanes: missing column(s) {missing}; expected {list(LANE_COLUMNS)}")
    return pa.Table.from_pandas(df[list(LANE_COLUMNS)], schema=schemas.LANES, preserve_index=False)


def write_lanes(net_file: str | Path, out: str | Path) -> pd.DataFrame:
    """Read the lane graph of ``net_file`` and write it to ``out`` (``lanes.parquet``) atomically."""
    df = lanes_of_net(net_file)
    sink = pa.BufferOutputStream()
    pq.write_table(lanes_table(df), sink, compression="zstd")
    atomic_write_bytes(out, sink.getvalue().to_pybytes())
    return df


def read_lanes_table(path: str | Path) -> pd.DataFrame:
    """Read ``lanes.parquet``, refusing a file without the contract's columns."""
    p = Path(path)
    try:
        df = pd.read_parquet(p)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    missing = [c for c in LANE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; expected {list(LANE_COLUMNS)}")
    return df
