"""Traffic demand: a vehicle-type mix and randomTrips.py trips routed by duarouter.

One seeded randomTrips run draws validated trips; each trip draws its type from the mix with a seeded
generator and gets a unique, stable id: ``car12``, ``van3``, ``truck0``, ``bus1``. duarouter routes them
once; the route file keeps the vehicles only (the types live in ``vtypes.add.xml``, loaded as an
additional file).
"""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

from . import _sumo


@dataclasses.dataclass(frozen=True)
class VehicleType:
    """One vehicle type of the mix (SUMO vType attributes; units [m], [m/s], [m/s^2]).

    share: fraction of the inserted vehicles of this type.
    """

    id: str
    vclass: str
    share: float
    length: float
    width: float
    min_gap: float
    accel: float
    decel: float
    emergency_decel: float
    max_speed: float
    speed_factor: str
    sigma: float = 0.5
    gui_shape: str = ""

    def xml(self) -> str:
        shape = f' guiShape="{self.gui_shape}"' if self.gui_shape else ""
        return (f'    <vType id="{self.id}" vClass="{self.vclass}" length="{self.length}" width="{self.width}" '
                f'minGap="{self.min_gap}" accel="{self.accel}" decel="{self.decel}" '
                f'emergencyDecel="{self.emergency_decel}" maxSpeed="{self.max_speed}" '
                f'speedFactor="{self.speed_factor}" sigma="{self.sigma}"{shape}/>')


VEHICLE_MIX: tuple[VehicleType, ...] = (
    VehicleType("car", "passenger", 0.75, 4.5, 1.8, 2.5, 2.6, 4.5, 9.0, 50.0, "normc(1.0,0.1,0.2,2.0)",
                gui_shape="passenger"),
    VehicleType("van", "delivery", 0.12, 6.5, 2.1, 2.5, 2.0, 4.0, 8.0, 36.1, "normc(0.95,0.08,0.2,2.0)",
                gui_shape="delivery"),
    VehicleType("truck", "truck", 0.08, 12.0, 2.5, 3.0, 1.1, 4.0, 7.0, 25.0, "normc(0.9,0.05,0.2,2.0)",
                gui_shape="truck"),
    VehicleType("bus", "bus", 0.05, 12.0, 2.5, 3.0, 1.2, 4.0, 7.0, 22.2, "normc(0.9,0.05,0.2,2.0)",
                gui_shape="bus"),
)

# Insertion density [vehicles / h / km of road] of each level (randomTrips --insertion-density), times the
# family's scale (families.Family.scale). "dense" is the real-city level: tuned per family (its own scale
# and, for some families, parameter defaults: families.Family.levels) so that scenes average at least 15
# agents within 100 m of the ego (Bologna Pasubio: 27) with queues but no gridlock (measured numbers in
# families.py).
DENSITIES: dict[str, float] = {"light": 50.0, "medium": 100.0, "heavy": 160.0, "dense": 250.0}

VTYPES_FILE = "vtypes.add.xml"
ROUTES_FILE = "routes.rou.xml"


def write_vtypes(wd: Path, mix: tuple[VehicleType, ...] = VEHICLE_MIX) -> str:
    text = "<additional>\n" + "\n".join(vt.xml() for vt in mix) + "\n</additional>\n"
    (wd / VTYPES_FILE).write_text('<?xml version="1.0" encoding="UTF-8"?>\n\n' + text)
    return VTYPES_FILE


def build_routes(wd: Path, net: str, seed: int, density: float, end: float, fringe_factor: float,
                 min_distance: float, mix: tuple[VehicleType, ...] = VEHICLE_MIX) -> str:
    """Trips over [0, end) [s] on ``net``, typed by the mix, routed by duarouter; returns the route file.

    density [veh/h/km]: insertion density of all types together (randomTrips --insertion-density).
    One randomTrips run draws validated origin-destination pairs; each trip then draws its type from
    the mix with a seeded generator and is named ``<type><n>`` (n counts that type in departure order).
    The generated networks allow every vehicle class on every lane; duarouter routes each vehicle with
    its own type and fails loudly if one could not be routed.
    """
    import random

    write_vtypes(wd, mix)
    _sumo.run_python_tool("randomTrips.py", [
        "-n", net, "-o", "trips.xml", "--prefix", "t", "--seed", str(seed),
        "--begin", "0", "--end", repr(float(end)), "--insertion-density", repr(float(density)),
        "--fringe-factor", repr(float(fringe_factor)), "--min-distance", repr(float(min_distance)),
        "--vclass", "passenger", "--validate",
        "--trip-attributes", 'departLane="best" departSpeed="max"',
    ], wd, "randomTrips.py")
    root = ET.parse(wd / "trips.xml").getroot()
    rng = random.Random(seed * 1_000_003 + 11)
    types = [vt for vt in mix if vt.share > 0]
    weights = [vt.share for vt in types]
    counts = dict.fromkeys((vt.id for vt in types), 0)
    trips = sorted(root.iter("trip"), key=lambda t: float(t.get("depart", "0")))  # stable: ties keep order
    if not trips:
        raise ValueError(f"randomTrips found no trip of at least {min_distance:g} m on {net} before "
                         f"{end:g} s; make the network larger or the end later")
    typed = ET.Element("routes")
    for trip in trips:
        vt = rng.choices(types, weights)[0]
        trip.set("id", f"{vt.id}{counts[vt.id]}")
        trip.set("type", vt.id)
        counts[vt.id] += 1
        typed.append(trip)
    ET.ElementTree(typed).write(wd / "typed.xml", encoding="UTF-8", xml_declaration=True)
    _sumo.run([
        _sumo.binary("duarouter"), "-n", net, "--route-files", "typed.xml", "--additional-files", VTYPES_FILE,
        "-o", "routed.xml", "--alternatives-output", "NUL", "--seed", str(seed),
        "--no-step-log", "true", "--no-warnings", "true", "--xml-validation", "never",
        "--ignore-errors", "false",
    ], wd, "duarouter")
    root = ET.parse(wd / "routed.xml").getroot()
    out = ET.Element("routes")
    for veh in root.iter("vehicle"):
        out.append(veh)
    ET.indent(out, space="    ")
    ET.ElementTree(out).write(wd / ROUTES_FILE, encoding="UTF-8", xml_declaration=True)
    for f in ("trips.xml", "typed.xml", "routed.xml"):
        (wd / f).unlink()
    return ROUTES_FILE
