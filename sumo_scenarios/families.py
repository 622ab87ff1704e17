"""Network generators of the scenario families, behind one registry.

Each family builds one ``.net.xml`` from its parameters and the seed, inside a working folder, with
relative file names (see ``_sumo``). Networks are kept small (about 1 km across, a few hundred lanes)
so that 600-900 s of traffic simulate in seconds.

- ``grid``: Manhattan grid, a dedicated left-turn lane on every approach; the seed draws the block
  lengths, each street's lanes and priority, each junction's type (traffic lights, priority,
  right-before-left) and the signal plans.
- ``spider``: radial city (arms and rings) with priority junctions; the centre is an unsignalised
  roundabout (ring traffic has right of way, entering arms yield); the seed draws the arm count and
  angles, the ring radii and each arm's lanes.

Every family's network depends on the seed (a test checks that the networks of a suite's train, val and
test scenarios are pairwise distinct), so an unseen seed is an unseen map.
- ``rand``: ``netgenerate --rand`` irregular network with road types of different speeds and lane
  counts, so that junction types mix (traffic lights at big junctions, priority, right-before-left).
- ``arterial``: a main corridor (2 lanes each way) crossed by unsignalised side streets that must
  yield (priority or stop junctions), built from plain .nod/.edg XML with netconvert.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import _sumo

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Param:
    """One family parameter: default value (its type is the parameter's type) and a help line."""

    default: Any
    help: str
    choices: tuple[Any, ...] = ()
    minimum: float | None = None
    maximum: float | None = None


@dataclasses.dataclass(frozen=True)
class LevelTuning:
    """How a family departs from its defaults at one density level (``Family.levels``).

    scale: factor on the level's insertion density instead of the family's ``density_scale`` (None: keep it).
    params: parameter defaults at this level (e.g. more lanes, so that the level's demand flows); given
        parameters still win, and the scenario name counts a parameter as changed only against these.
    """

    scale: float | None = None
    params: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Family:
    """A scenario family: network parameters, a builder, and its demand defaults.

    build(params, seed, workdir) writes the net into ``workdir`` and returns its file name.
    fringe_factor / min_distance [m]: randomTrips defaults for this network shape.
    density_scale: factor on the density level's insertion density (a network's capacity per km of
        road differs: a corridor carries more than a net of small unsignalised crossings).
    levels: per density level, a :class:`LevelTuning` (only ``dense`` has one: there each family is
        tuned to about 15-20 agents within 100 m of an ego without gridlock; light, medium and heavy
        use ``density_scale`` and the parameter defaults).
    """

    name: str
    description: str
    params: dict[str, Param]
    build: Callable[[Params, int, Path], str]
    fringe_factor: float = 5.0
    min_distance: float = 300.0
    density_scale: float = 1.0
    levels: dict[str, LevelTuning] = dataclasses.field(default_factory=dict)

    def scale(self, density: str) -> float:
        """The factor on density level ``density``'s insertion density for this family."""
        tuned = self.levels.get(density)
        return self.density_scale if tuned is None or tuned.scale is None else tuned.scale

    def defaults(self, density: str = "medium") -> Params:
        """The parameter defaults at density level ``density`` (the family's, updated by the level's)."""
        out = {k: p.default for k, p in self.params.items()}
        tuned = self.levels.get(density)
        if tuned is not None:
            out.update(tuned.params)
        return out


# Options every netgenerate / netconvert call gets: no warnings, no validation lookups, fixed precision.
_COMMON = ["--no-warnings", "true", "--xml-validation", "never", "--precision", "2"]


def _jittered(rng: random.Random, start: float, n: int, mean: float, jitter: float, least: float) -> list[float]:
    """``n`` increasing positions from ``start``, gaps of ``mean * U(1 - jitter, 1 + jitter)`` (at least
    ``least``), rounded to 0.1 m."""
    out, pos = [], start
    for i in range(n):
        if i:
            pos += max(least, mean * rng.uniform(1.0 - jitter, 1.0 + jitter))
        out.append(round(pos, 1))
    return out


def _grid(p: Params, seed: int, wd: Path) -> str:
    """Manhattan grid whose layout the seed draws; every approach to an inner junction has a left-turn lane.

    From ``seed``: the spacing of the columns and of the rows (``block_length`` times U(1 - jitter,
    1 + jitter)), the through lanes of every street (``lanes`` or one fewer, each street for its whole
    length), each street's priority, the type of every inner junction (traffic light with probability
    ``tls_share``, right-before-left with ``right_before_left_share``, else priority: the street with more
    lanes has right of way), the cycle of the signal plans (``tls_cycle`` times U(0.75, 1.25), in 5 s) and
    which signals run half a cycle offset. Built from plain .nod/.edg XML with netconvert, which guesses
    the connections (the extra lane of every approach becomes its left-turn lane) and the signal programs.
    """
    rng = random.Random(seed * 6151 + 29)
    nx, ny = int(p["x_number"]), int(p["y_number"])
    turn = float(p["turn_lane_length"])
    least = 2.0 * turn + 20.0
    att = float(p["attach_length"])
    xs = _jittered(rng, att, nx, float(p["block_length"]), float(p["block_jitter"]), least)
    ys = _jittered(rng, att, ny, float(p["block_length"]), float(p["block_jitter"]), least)
    top = int(p["lanes"])
    col_lanes = [top if rng.random() < 0.5 else max(1, top - 1) for _ in range(nx)]
    row_lanes = [top if rng.random() < 0.5 else max(1, top - 1) for _ in range(ny)]
    col_prio = [2 * n + rng.randint(0, 1) for n in col_lanes]
    row_prio = [2 * n + rng.randint(0, 1) for n in row_lanes]
    p_tls, p_rbl = float(p["tls_share"]), float(p["right_before_left_share"])
    nodes: dict[str, tuple[float, float, str]] = {}
    tls: list[str] = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            u = rng.random()
            kind = "traffic_light" if u < p_tls else "right_before_left" if u < p_tls + p_rbl else "priority"
            nid = f"{chr(65 + i)}{j}"
            nodes[nid] = (x, y, kind)
            if kind == "traffic_light":
                tls.append(nid)
    for i, x in enumerate(xs):
        nodes[f"bottom{i}"] = (x, round(ys[0] - att, 1), "priority")
        nodes[f"top{i}"] = (x, round(ys[-1] + att, 1), "priority")
    for j, y in enumerate(ys):
        nodes[f"left{j}"] = (round(xs[0] - att, 1), y, "priority")
        nodes[f"right{j}"] = (round(xs[-1] + att, 1), y, "priority")
    streets: list[tuple[list[str], int, int]] = []  # node chain, through lanes, priority
    for i in range(nx):
        streets.append(([f"bottom{i}", *(f"{chr(65 + i)}{j}" for j in range(ny)), f"top{i}"],
                        col_lanes[i], col_prio[i]))
    for j in range(ny):
        streets.append(([f"left{j}", *(f"{chr(65 + i)}{j}" for i in range(nx)), f"right{j}"],
                        row_lanes[j], row_prio[j]))
    inner = {f"{chr(65 + i)}{j}" for i in range(nx) for j in range(ny)}
    speed = float(p["speed"])
    edges: list[str] = []
    for chain, lanes, prio in streets:
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            for u, v in ((a, b), (b, a)):
                attrs = f'priority="{prio}" speed="{speed:.2f}"'
                if v not in inner:
                    edges.append(f'    <edge id="{u}{v}" from="{u}" to="{v}" numLanes="{lanes}" {attrs}/>')
                    continue
                (ux, uy, _), (vx, vy, _) = nodes[u], nodes[v]
                d = math.hypot(vx - ux, vy - uy)
                split = f"{u}{v}.turn"
                nodes[split] = (round(vx - (vx - ux) * turn / d, 2), round(vy - (vy - uy) * turn / d, 2), "priority")
                edges.append(f'    <edge id="{u}{v}" from="{u}" to="{split}" numLanes="{lanes}" {attrs}/>')
                edges.append(f'    <edge id="{split}" from="{split}" to="{v}" numLanes="{lanes + 1}" {attrs}/>')
    lines = [f'    <node id="{n}" x="{x:.2f}" y="{y:.2f}" type="{k}"/>' for n, (x, y, k) in nodes.items()]
    (wd / "grid.nod.xml").write_text("<nodes>\n" + "\n".join(lines) + "\n</nodes>\n")
    (wd / "grid.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    cycle = max(30, int(round(float(p["tls_cycle"]) * rng.uniform(0.75, 1.25) / 5.0)) * 5)
    shifted = sorted(n for n in tls if rng.random() < 0.5)
    extra = ["--tls.default-type", "static", "--tls.cycle.time", str(cycle),
             "--tls.left-green.time", str(int(p["tls_left_green"]))]
    if shifted:
        extra += ["--tls.half-offset", ",".join(shifted)]
    out = "grid.net.xml"
    _netconvert(wd, "grid.nod.xml", "grid.edg.xml", out, seed, tuple(extra))
    (wd / "grid.nod.xml").unlink()
    (wd / "grid.edg.xml").unlink()
    return out


def _spider(p: Params, seed: int, wd: Path) -> str:
    """Spider net from netgenerate, re-built by netconvert around an unsignalised roundabout centre.

    A plain netgenerate spider gives every edge the same priority: its many-armed centre junction is
    ``unregulated`` (no right of way at all), and with priorities set by hand a one-lane centre of 5-6
    arms gridlocked within minutes. Here the centre is a roundabout: the first ring is pulled in to
    ``centre_radius``, made one-way counter-clockwise and recognised by netconvert as a roundabout (ring
    traffic has right of way, entering arms yield). Radial arms have priority 2, outer rings 1; every
    junction is a ``priority`` junction, none has a signal.

    From ``seed``: the number of arms (``arms`` - 1, ``arms`` or ``arms`` + 1, within 3..8), each arm's angle
    (its even share of the circle plus up to a quarter of it either way), each ring's distance from the one
    inside it (``ring_spacing`` times U(0.75, 1.25)), and each arm's lanes (the other of 1 / 2 lanes than
    ``lanes`` with probability 0.3; rings keep ``lanes``).
    """
    import xml.etree.ElementTree as ET

    rng = random.Random(seed * 3571 + 11)
    arms = min(8, max(3, int(p["arms"]) + rng.choice((-1, 0, 0, 1))))
    circles = int(p["circles"])
    jitter = [rng.uniform(-0.25, 0.25) * 2.0 * math.pi / arms for _ in range(arms)]
    spacing = [float(p["ring_spacing"]) * rng.uniform(0.75, 1.25) for _ in range(circles)]
    other_lanes = 2 if int(p["lanes"]) == 1 else 1
    arm_lanes = [other_lanes if rng.random() < 0.3 else int(p["lanes"]) for _ in range(arms)]
    prefix = "sp"
    _sumo.run([
        _sumo.binary("netgenerate"), "--spider",
        "--spider.arm-number", str(arms), "--spider.circle-number", str(circles),
        "--spider.space-radius", repr(float(p["ring_spacing"])),
        "--spider.attach-length", repr(float(p["attach_length"])),
        "--spider.omit-center",
        "--default.lanenumber", str(p["lanes"]),
        "--default.speed", repr(float(p["speed"])),
        "--default.junctions.type", "priority",
        "--no-turnarounds", "true",
        "--seed", str(seed), *_COMMON, "--plain-output-prefix", prefix,
    ], wd, "netgenerate --spider")
    nod, edg = wd / f"{prefix}.nod.xml", wd / f"{prefix}.edg.xml"
    ntree, etree = ET.parse(nod), ET.parse(edg)
    nodes = list(ntree.getroot().iter("node"))
    cx = sum(float(n.get("x", 0)) for n in nodes) / len(nodes)
    cy = sum(float(n.get("y", 0)) for n in nodes) / len(nodes)
    ring_letter = min(n.get("id", "")[0] for n in nodes)
    ring = {n.get("id") for n in nodes if n.get("id", "")[0] == ring_letter}
    r_c = float(p["centre_radius"])
    letters = sorted({n.get("id", "")[0] for n in nodes if n.get("type") != "dead_end"})
    radius = {ring_letter: r_c}
    for k, letter in enumerate(letters[1:]):
        radius[letter] = radius[letters[k]] + spacing[k]
    old_r: dict[str, float] = {}
    for n in nodes:
        x, y = float(n.get("x", 0)) - cx, float(n.get("y", 0)) - cy
        old_r.setdefault(n.get("id", "")[0], math.hypot(x, y))
    for n in nodes:
        nid = n.get("id", "")
        if n.get("type") != "dead_end":
            n.set("type", "priority")
            r = radius[nid[0]]
        else:  # the attach node keeps its offset from the outer ring
            r = radius[letters[-1]] + old_r[nid[0]] - old_r[letters[-1]]
        x, y = float(n.get("x", 0)) - cx, float(n.get("y", 0)) - cy
        a = math.atan2(y, x) + jitter[int(nid[1:]) - 1]
        n.set("x", f"{cx + r * math.cos(a):.2f}")
        n.set("y", f"{cy + r * math.sin(a):.2f}")

    def arm_of(node: str) -> int:
        return int(node[1:])

    root = etree.getroot()
    for e in list(root.iter("edge")):
        a, b = e.get("from", ""), e.get("to", "")
        if a in ring or b in ring:
            e.attrib.pop("shape", None)
        if a in ring and b in ring:
            if arm_of(b) != arm_of(a) % arms + 1:  # keep the counter-clockwise direction only
                root.remove(e)
                continue
            e.set("priority", "3")
        elif arm_of(a) == arm_of(b):
            e.set("priority", "2")  # radial arm
            e.set("numLanes", str(arm_lanes[arm_of(a) - 1]))
        else:
            e.set("priority", "1")  # outer ring
    ntree.write(nod, encoding="UTF-8", xml_declaration=True)
    etree.write(edg, encoding="UTF-8", xml_declaration=True)
    out = "spider.net.xml"
    _netconvert(wd, nod.name, edg.name, out, seed, ("--roundabouts.guess", "true"))
    return out


def _netconvert(wd: Path, nod: str, edg: str, out: str, seed: int, extra: tuple[str, ...] = ()) -> None:
    _sumo.run([
        _sumo.binary("netconvert"), "--node-files", nod, "--edge-files", edg,
        "--no-turnarounds", "true", "--seed", str(seed), *_COMMON, *extra, "-o", out,
    ], wd, "netconvert")


_RAND_TYPES = """<types>
    <type id="residential" priority="1" numLanes="1" speed="8.33"/>
    <type id="secondary" priority="2" numLanes="1" speed="11.11"/>
    <type id="primary" priority="3" numLanes="2" speed="13.89"/>
</types>
"""


def _rand(p: Params, seed: int, wd: Path) -> str:
    """Random irregular net with mixed road and junction types.

    Road types of different speed, priority and lane count are drawn per edge; junctions with a large
    incoming speed sum get traffic lights (``--tls.guess``). Of the other junctions with 3+ roads, a
    seeded share becomes right-before-left and another share priority_stop; the rest stay priority.
    """
    import xml.etree.ElementTree as ET

    (wd / "rand.typ.xml").write_text(_RAND_TYPES)
    prefix = "rd"
    _sumo.run([
        _sumo.binary("netgenerate"), "--rand",
        "--rand.iterations", str(p["iterations"]),
        "--rand.max-distance", repr(float(p["max_distance"])),
        "--rand.min-distance", repr(float(p["min_distance"])),
        "--rand.connectivity", repr(float(p["connectivity"])),
        "--type-files", "rand.typ.xml", "--random-type",
        "--tls.guess", "true", "--tls.guess.threshold", repr(float(p["tls_threshold"])),
        "--seed", str(seed), *_COMMON, "--plain-output-prefix", prefix,
    ], wd, "netgenerate --rand")
    rng = random.Random(seed * 104729 + 3)
    nod = wd / f"{prefix}.nod.xml"
    tree = ET.parse(nod)
    edges = ET.parse(wd / f"{prefix}.edg.xml").getroot()
    degree: dict[str, int] = {}
    for e in edges.iter("edge"):
        for end in (e.get("from", ""), e.get("to", "")):
            degree[end] = degree.get(end, 0) + 1
    p_rbl, p_stop = float(p["right_before_left_share"]), float(p["stop_share"])
    for n in tree.getroot().iter("node"):
        if n.get("type", "priority") != "priority" or degree.get(n.get("id", ""), 0) < 6:
            continue  # traffic lights, dead ends and plain road bends keep their type
        u = rng.random()
        if u < p_rbl:
            n.set("type", "right_before_left")
        elif u < p_rbl + p_stop:
            n.set("type", "priority_stop")
    tree.write(nod, encoding="UTF-8", xml_declaration=True)
    out = "rand.net.xml"
    _netconvert(wd, nod.name, f"{prefix}.edg.xml", out, seed,
                ("--type-files", "rand.typ.xml", "--no-turnarounds.except-deadend", "true"))
    return out


def _arterial(p: Params, seed: int, wd: Path) -> str:
    """Corridor along x with side streets at seeded spacing; side streets yield at every crossing.

    Main road: ``main_lanes`` lanes each way at ``main_speed``, priority 3. Side streets: 1 lane each
    way at ``side_speed``, priority 1, alternately reaching north and south (some cross both sides).
    Junction type per crossing: ``priority`` (yield) or ``priority_stop`` (stop sign), drawn by seed.
    """
    rng = random.Random(seed * 7919 + 17)
    length = float(p["length"])
    side_len = float(p["side_length"])
    n_side = int(p["side_streets"])
    lo, hi = 0.6, 1.4
    gaps = [rng.uniform(lo, hi) for _ in range(n_side + 1)]
    scale = length / sum(gaps)
    xs, acc = [], 0.0
    for g in gaps[:-1]:
        acc += g * scale
        xs.append(round(acc, 1))
    nodes = ['    <node id="W" x="0.0" y="0.0" type="priority"/>',
             f'    <node id="E" x="{length:.1f}" y="0.0" type="priority"/>']
    edges: list[str] = []
    main_chain = ["W"]
    stop_share = float(p["stop_share"])
    for i, x in enumerate(xs):
        j = f"J{i}"
        jtype = "priority_stop" if rng.random() < stop_share else "priority"
        nodes.append(f'    <node id="{j}" x="{x:.1f}" y="0.0" type="{jtype}"/>')
        main_chain.append(j)
        sides = rng.choice([("n",), ("s",), ("n", "s")])
        for s in sides:
            sid = f"{j}{s}"
            y = side_len * rng.uniform(0.7, 1.3) * (1 if s == "n" else -1)
            dx = rng.uniform(-25.0, 25.0)
            nodes.append(f'    <node id="{sid}" x="{x + dx:.1f}" y="{y:.1f}" type="priority"/>')
            for a, b in ((sid, j), (j, sid)):
                edges.append(f'    <edge id="{a}_{b}" from="{a}" to="{b}" priority="1" numLanes="1" '
                             f'speed="{float(p["side_speed"]):.2f}"/>')
    main_chain.append("E")
    for a, b in zip(main_chain[:-1], main_chain[1:], strict=True):
        for u, v in ((a, b), (b, a)):
            edges.append(f'    <edge id="{u}_{v}" from="{u}" to="{v}" priority="3" '
                         f'numLanes="{int(p["main_lanes"])}" speed="{float(p["main_speed"]):.2f}"/>')
    (wd / "art.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (wd / "art.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    out = "arterial.net.xml"
    _netconvert(wd, "art.nod.xml", "art.edg.xml", out, seed)
    (wd / "art.nod.xml").unlink()
    (wd / "art.edg.xml").unlink()
    return out


FAMILIES: dict[str, Family] = {
    "grid": Family(
        "grid", "Manhattan grid with seeded blocks, lanes per street, junction types (lights, priority, "
                "right-before-left) and signal plans; dedicated left-turn lanes",
        {
            "x_number": Param(4, "junctions along x", minimum=2, maximum=8),
            "y_number": Param(4, "junctions along y", minimum=2, maximum=8),
            "block_length": Param(250.0, "mean distance between junctions [m]", minimum=80, maximum=500),
            "block_jitter": Param(0.35, "each block's length is block_length x U(1 - jitter, 1 + jitter)",
                                  minimum=0, maximum=0.6),
            "attach_length": Param(100.0, "length of the roads leaving the grid [m]", minimum=20, maximum=400),
            "lanes": Param(2, "through lanes per direction of the widest streets (each street has this or one "
                              "fewer; a left-turn lane is added on every approach)", choices=(2, 3)),
            "speed": Param(13.89, "speed limit [m/s]", minimum=5, maximum=30),
            "turn_lane_length": Param(30.0, "length of the left-turn lanes [m]", minimum=10, maximum=100),
            "tls_share": Param(0.6, "share of inner junctions with traffic lights", minimum=0, maximum=1),
            "right_before_left_share": Param(0.15, "share of inner junctions that are right-before-left "
                                             "(the rest: priority, the wider street has right of way)",
                                             minimum=0, maximum=1),
            "tls_cycle": Param(90, "mean traffic-light cycle [s] (each network's: x U(0.75, 1.25))",
                               minimum=30, maximum=180),
            "tls_left_green": Param(6, "protected left-turn green [s] (0 = none)", minimum=0, maximum=30),
        },
        _grid, fringe_factor=5.0, min_distance=300.0,
    ),
    "spider": Family(
        "spider", "radial city: arms and rings, priority junctions, an unsignalised roundabout centre",
        {
            "arms": Param(6, "radial arms (each network: this, one fewer or one more)", minimum=3, maximum=8),
            "centre_radius": Param(25.0, "radius of the central roundabout [m]", minimum=12, maximum=60),
            "circles": Param(4, "rings", minimum=2, maximum=6),
            "ring_spacing": Param(110.0, "mean distance between rings [m] (each ring's: x U(0.75, 1.25))",
                                  minimum=50, maximum=250),
            "attach_length": Param(80.0, "length of the roads leaving the outer ring [m]", minimum=0, maximum=300),
            "lanes": Param(1, "lanes per direction of the rings and most arms (an arm has the other count "
                              "with probability 0.3)", choices=(1, 2)),
            "speed": Param(13.89, "speed limit [m/s]", minimum=5, maximum=30),
        },
        _spider, fringe_factor=3.0, min_distance=250.0, density_scale=1.5,
        # dense: 2 lanes each way and rings 80 m apart (a compact two-lane radial city; one lane gridlocks the
        # rings before 15 agents within 100 m), 260 veh/h/km
        levels={"dense": LevelTuning(scale=1.04, params={"lanes": 2, "ring_spacing": 80.0})},
    ),
    "rand": Family(
        "rand", "random irregular network (netgenerate --rand), mixed road and junction types",
        {
            "iterations": Param(40, "edges added by the generator", minimum=10, maximum=150),
            "max_distance": Param(220.0, "longest edge [m]", minimum=80, maximum=400),
            "min_distance": Param(90.0, "shortest edge [m]", minimum=30, maximum=200),
            "connectivity": Param(0.95, "probability that a road continues at a node", minimum=0, maximum=1),
            "tls_threshold": Param(60.0, "incoming speed sum above which a junction is signalised [m/s]",
                                   minimum=0, maximum=200),
            "right_before_left_share": Param(0.3, "share of unsignalised crossings that are right-before-left",
                                             minimum=0, maximum=1),
            "stop_share": Param(0.2, "share of unsignalised crossings with a stop sign", minimum=0, maximum=1),
        },
        _rand, fringe_factor=2.0, min_distance=250.0, density_scale=0.7,
        # dense: 200 veh/h/km, and fewer right-before-left crossings (their one-lane four-way waits lock up
        # first at this demand)
        levels={"dense": LevelTuning(scale=0.8, params={"right_before_left_share": 0.1})},
    ),
    "arterial": Family(
        "arterial", "main corridor with unsignalised side streets that must yield (priority/stop)",
        {
            "length": Param(1100.0, "corridor length [m]", minimum=300, maximum=3000),
            "side_streets": Param(6, "crossings with side streets", minimum=1, maximum=15),
            "side_length": Param(150.0, "side street length [m] (+-30 %)", minimum=40, maximum=400),
            "main_lanes": Param(2, "corridor lanes per direction", choices=(1, 2, 3)),
            "main_speed": Param(13.89, "corridor speed limit [m/s]", minimum=5, maximum=30),
            "side_speed": Param(8.33, "side street speed limit [m/s]", minimum=3, maximum=20),
            "stop_share": Param(0.3, "share of crossings with a stop sign (else yield)", minimum=0, maximum=1),
        },
        _arterial, fringe_factor=8.0, min_distance=200.0, density_scale=2.5,
        levels={"dense": LevelTuning(scale=2.4)},  # dense: 600 veh/h/km (heavy is already 400)
    ),
}


def resolve_params(family: Family, given: dict[str, Any], density: str = "medium") -> Params:
    """The defaults at density level ``density`` (``Family.defaults``) updated by ``given``; unknown names,
    wrong types and out-of-range values are one line."""
    unknown = sorted(set(given) - set(family.params))
    if unknown:
        raise ValueError(f"family {family.name!r}: unknown parameter(s) {unknown}; "
                         f"expected some of {sorted(family.params)}")
    defaults = family.defaults(density)
    out: Params = {}
    for name, spec in family.params.items():
        v = given.get(name, defaults[name])
        out[name] = _check_param(family.name, name, spec, v)
    return out


def _check_param(fam: str, name: str, spec: Param, v: Any) -> Any:
    want = type(spec.default)
    if want is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, want) or isinstance(v, bool) != isinstance(spec.default, bool):
        raise ValueError(f"family {fam!r}: parameter {name}: expected {want.__name__}, got {v!r}")
    if spec.choices and v not in spec.choices:
        raise ValueError(f"family {fam!r}: parameter {name}: expected one of {list(spec.choices)}, got {v!r}")
    if spec.minimum is not None and v < spec.minimum or spec.maximum is not None and v > spec.maximum:
        raise ValueError(f"family {fam!r}: parameter {name}: expected {spec.minimum}..{spec.maximum}, got {v!r}")
    return v


def parse_param_value(family: Family, name: str, text: str) -> Any:
    """Convert a ``--param k=v`` string to the parameter's type."""
    if name not in family.params:
        raise ValueError(f"--param {name}: family {family.name!r} has no such parameter; "
                         f"expected one of {sorted(family.params)}")
    want = type(family.params[name].default)
    try:
        if want is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        return want(text)
    except ValueError:
        raise ValueError(f"--param {name}={text}: expected a {want.__name__}") from None
