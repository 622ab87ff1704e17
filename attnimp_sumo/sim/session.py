"""The one module that imports libsumo: a session on a running SUMO simulation.

libsumo runs SUMO inside this process (no socket, unlike TraCI) and holds one simulation per
process, so :class:`SumoSession` refuses a second live session. Everything else in the project talks
to SUMO through a session object: explicit seed, explicit close, no environment read at import.

Conventions (docs/DESIGN.md): step 0.1 s; positions are vehicle *centres* (SUMO reports the front bumper;
we shift back by length/2 along the heading); yaw = radians(90 - SUMO angle), counter-clockwise from +x.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import libsumo
import numpy as np

from attnimp_sumo.common.config import SimConfig
from attnimp_sumo.common.files import read_input_bytes
from attnimp_sumo.common.geometry import sumo_angle_to_yaw
from attnimp_sumo.sim.randomness import PIN_OPTIONS
from sumo_scenarios._sumo import sumo_errors

_LIVE_SESSION: SumoSession | None = None


def read_sumocfg(sumocfg: str | Path) -> ET.Element:
    """The root element of a ``.sumocfg``; a missing or malformed file is one ValueError naming it."""
    cfg = Path(sumocfg)
    if not cfg.is_file():
        raise ValueError(f"{cfg}: SUMO config not found")
    try:
        return ET.parse(cfg).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{cfg}: not valid XML ({e})") from None


def net_file_of(sumocfg: str | Path) -> Path:
    """The ``net-file`` a ``.sumocfg`` names, resolved against the config's folder.

    Raises ValueError naming the file and the field when it is missing or malformed.
    """
    cfg = Path(sumocfg)
    root = read_sumocfg(cfg)
    node = root.find("./input/net-file")
    if node is None:
        node = root.find(".//net-file")
    if node is None or not node.get("value"):
        raise ValueError(f"{cfg}: no <net-file value=...> in <input>")
    net = (cfg.parent / node.get("value", "")).resolve()
    if not net.is_file():
        raise ValueError(f"{cfg}: net-file {net} does not exist")
    return net


_LANE_RE = re.compile(rb"<lane\s")


def count_lanes(net_file: str | Path) -> int:
    """Number of ``<lane>`` elements of a net (internal junction lanes included); a fast text scan."""
    data = read_input_bytes(net_file)
    return len(_LANE_RE.findall(data))


def thread_rngs_for(sumocfg: str | Path, sim: SimConfig) -> int:
    """``--thread-rngs`` for this scenario: the configured value, or (auto) at least the lane count."""
    if sim.thread_rngs:
        return sim.thread_rngs
    return max(64, count_lanes(net_file_of(sumocfg)))


def sumo_command(sumocfg: str | Path, seed: int, sim: SimConfig, extra: Sequence[str] = ()) -> list[str]:
    """The SUMO command line of a session (without outputs; callers add them explicitly)."""
    cmd = [
        "sumo", "-c", str(Path(sumocfg).resolve()),
        "--seed", str(int(seed)),
        "--step-length", repr(float(sim.step_length)),
        "--thread-rngs", str(thread_rngs_for(sumocfg, sim)),
        "--time-to-teleport", repr(float(sim.time_to_teleport)),
        "--threads", "1",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
    ]
    cmd += list(sim.extra_args) + (list(PIN_OPTIONS) if sim.pin_randomness else []) + list(extra)
    return cmd


class SumoSession:
    """A live libsumo simulation. Use as a context manager::

        with SumoSession(cfg, seed=1, sim=SimConfig()) as s:
            while s.time < 60.0:
                s.step()

    ``extra`` adds SUMO options (e.g. ``["--fcd-output", path]`` when a caller asks for an output file).
    """

    def __init__(self, sumocfg: str | Path, seed: int, sim: SimConfig | None = None,
                 extra: Sequence[str] = ()) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        self.sumocfg = Path(sumocfg)
        self.seed = seed
        self.sim = sim or SimConfig()
        self.command = sumo_command(self.sumocfg, seed, self.sim, extra)
        self._open = False
        self._static: dict[str, tuple[float, float, str]] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SumoSession:
        global _LIVE_SESSION
        if _LIVE_SESSION is not None and _LIVE_SESSION._open:
            raise RuntimeError("a libsumo session is already open in this process (libsumo holds one)")
        try:
            _start_capturing_stderr(self.command)
        except ValueError as e:
            raise ValueError(f"{self.sumocfg}: SUMO refused to start ({e})") from None
        self._open = True
        _LIVE_SESSION = self
        if self.sim.deterministic_drivers:
            for vt in libsumo.vehicletype.getIDList():
                libsumo.vehicletype.setImperfection(vt, 0.0)
        return self

    def close(self) -> None:
        global _LIVE_SESSION
        if self._open:
            try:
                libsumo.close()
            finally:
                self._open = False
                if _LIVE_SESSION is self:
                    _LIVE_SESSION = None

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def forget_after_fork(self) -> None:
        """In a forked child: this process owns its copy of the simulation (nothing to reopen)."""
        global _LIVE_SESSION
        _LIVE_SESSION = self

    # ------------------------------------------------------------------ stepping
    @property
    def time(self) -> float:
        """Current simulation time [s]."""
        return float(libsumo.simulation.getTime())

    def step(self) -> None:
        """Advance one step; under deterministic drivers, new vehicles get sigma = 0 before they move."""
        libsumo.simulationStep()
        if self.sim.deterministic_drivers:
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.setImperfection(vid, 0.0)

    def step_until(self, t: float) -> None:
        """Step until the simulation time reaches ``t`` [s] (to the nearest step)."""
        eps = 0.5 * self.sim.step_length
        while self.time + eps < t:
            self.step()

    def min_expected(self) -> int:
        """Vehicles still running or waiting to be inserted (0 when the demand is exhausted)."""
        return int(libsumo.simulation.getMinExpectedNumber())

    # ------------------------------------------------------------------ vehicles
    def vehicle_ids(self) -> tuple[str, ...]:
        return tuple(libsumo.vehicle.getIDList())

    def remove(self, vehicle_ids: Iterable[str]) -> list[str]:
        """Delete vehicles now (those already gone are skipped); returns the ids actually removed."""
        present = set(libsumo.vehicle.getIDList())
        done = []
        for vid in vehicle_ids:
            if vid in present:
                libsumo.vehicle.remove(vid)
                done.append(vid)
        return done

    def route_ahead(self, vid: str) -> tuple[str, ...]:
        """The edges of ``vid``'s route from the one it is on (or last left, inside a junction) to its end."""
        route = libsumo.vehicle.getRoute(vid)
        return tuple(route[max(0, int(libsumo.vehicle.getRouteIndex(vid))):])

    def leader_of(self, vid: str, distance: float) -> str:
        """The vehicle SUMO sees as ``vid``'s leader now (``vehicle.getLeader``: the nearest vehicle ahead on
        its lane and the lanes its route continues on, looking at least ``distance`` [m] ahead); "" when none."""
        got = libsumo.vehicle.getLeader(vid, float(distance))
        return str(got[0]) if got and got[0] else ""

    def static_of(self, vid: str) -> tuple[float, float, str]:
        """(length [m], width [m], vClass) of a vehicle, queried once and cached."""
        s = self._static.get(vid)
        if s is None:
            s = (float(libsumo.vehicle.getLength(vid)), float(libsumo.vehicle.getWidth(vid)),
                 str(libsumo.vehicle.getVehicleClass(vid)))
            self._static[vid] = s
        return s

    def poll(self, ids: Sequence[str]) -> dict[str, np.ndarray]:
        """The state of vehicles ``ids`` now: centre x, y [m], yaw [rad], speed [m/s], lane id.

        A vehicle not in the simulation gets valid = False and zeros.
        """
        n = len(ids)
        x = np.zeros(n)
        y = np.zeros(n)
        yaw = np.zeros(n)
        speed = np.zeros(n)
        valid = np.zeros(n, dtype=bool)
        lane = np.full(n, "", dtype=object)
        present = set(libsumo.vehicle.getIDList())
        v = libsumo.vehicle
        for i, vid in enumerate(ids):
            if vid not in present:
                continue
            length = self.static_of(vid)[0]
            fx, fy = v.getPosition(vid)
            h = float(sumo_angle_to_yaw(v.getAngle(vid)))
            x[i] = fx - 0.5 * length * math.cos(h)
            y[i] = fy - 0.5 * length * math.sin(h)
            yaw[i] = h
            speed[i] = v.getSpeed(vid)
            lane[i] = v.getLaneID(vid)
            valid[i] = True
        return {"x": x, "y": y, "yaw": yaw, "speed": speed, "lane_id": lane, "valid": valid}

    def poll_centres(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(states (n, 4): centre x, y [m], yaw [rad], speed [m/s]; valid (n,) bool) of vehicles ``ids`` now:
        :meth:`poll`'s numbers (to float round-off: the trigonometry is vectorised) at a fraction of its cost,
        one id list, then libsumo's raw getters through ``map`` for the vehicles present (a branch recording every
        agent's future calls this after every step: 8 ms per 80-step horizon for 80 vehicles against 26 ms
        with a Python loop). A vehicle not in the simulation is invalid with NaN states."""
        present = set(libsumo.vehicle.getIDList())
        valid = np.fromiter((v in present for v in ids), dtype=bool, count=len(ids))
        here = [v for v, ok in zip(ids, valid, strict=True) if ok]
        out = np.full((len(ids), 4), np.nan)
        if here:
            n = len(here)
            pos = np.array(list(map(_GET_POS, here)), dtype=np.float64).reshape(n, 2)
            h = np.asarray(sumo_angle_to_yaw(np.fromiter(map(_GET_ANGLE, here), np.float64, n)), np.float64)
            half = 0.5 * np.fromiter((self.static_of(v)[0] for v in here), np.float64, n)
            out[valid] = np.column_stack([pos[:, 0] - half * np.cos(h), pos[:, 1] - half * np.sin(h), h,
                                          np.fromiter(map(_GET_SPEED, here), np.float64, n)])
        return out, valid

    # ------------------------------------------------------------------ recorder (attnimp_sumo.sim.recorder)
    def events(self) -> StepEvents:
        """What happened in the last step: departures, arrivals, teleports starting and ending."""
        sim = libsumo.simulation
        return StepEvents(tuple(sim.getDepartedIDList()), tuple(sim.getArrivedIDList()),
                          tuple(sim.getStartingTeleportIDList()), tuple(sim.getEndingTeleportIDList()))

    def arrived(self) -> tuple[str, ...]:
        """Vehicles that left the simulation during the last step (one call: cheaper than :meth:`events`)."""
        return tuple(libsumo.simulation.getArrivedIDList())

    def network_max_speed(self) -> float:
        """The largest lane speed limit of the loaded network [m/s] (internal lanes included)."""
        lane = libsumo.lane
        return max((float(lane.getMaxSpeed(lid)) for lid in lane.getIDList()), default=0.0)

    def ego_state(self, vid: str, length: float) -> tuple[float, float, float, float, str]:
        """(centre x [m], centre y [m], yaw [rad], speed [m/s], lane id) of one vehicle now.

        Cheaper than :meth:`poll` for a single vehicle (no id list); the same centre and yaw conventions.
        Raises ``libsumo.TraCIException`` when the vehicle is not in the simulation.
        """
        v = libsumo.vehicle
        fx, fy = v.getPosition(vid)
        h = float(sumo_angle_to_yaw(v.getAngle(vid)))
        return (fx - 0.5 * length * math.cos(h), fy - 0.5 * length * math.sin(h), h,
                float(v.getSpeed(vid)), str(v.getLaneID(vid)))

    # ------------------------------------------------------------------ traffic lights
    def tls_ids(self) -> tuple[str, ...]:
        """The traffic lights of the loaded network, sorted by id (empty without any)."""
        return tuple(sorted(libsumo.trafficlight.getIDList()))

    def tls_states(self, ids: Sequence[str]) -> list[str]:
        """SUMO's signal state string of each light ``ids`` now (``getRedYellowGreenState``: one letter per
        link index; the letters are documented in :data:`attnimp_sumo.common.schemas.TLS_LETTERS`)."""
        return list(map(_TLS_STATE, ids))

    def tls_links(self, ids: Sequence[str]) -> list[tuple[str, int, str, str, str]]:
        """The controlled links of the lights ``ids``: (tls_id, link_index, incoming lane, outgoing lane,
        via lane) per connection (``getControlledLinks``; an unused link index has no row)."""
        rows = []
        for tid in ids:
            for k, conns in enumerate(libsumo.trafficlight.getControlledLinks(tid)):
                for c in conns:
                    rows.append((str(tid), k, str(c[0]), str(c[1]), str(c[2])))
        return rows

    def save_state(self, path: str | Path) -> None:
        """Write the simulation state to ``path`` (exact only if the session was started with
        :data:`EXACT_STATE_OPTIONS`)."""
        libsumo.simulation.saveState(str(path))

    def reload_state(self, path: str | Path, t0: float) -> None:
        """Restart the simulation from a saved state with ``simulation.load`` (exact, ~50-200 ms).

        The command line is the session's own plus ``--load-state``/``--begin``; under deterministic
        drivers sigma is set to 0 again for every type and vehicle (a reload reads the files afresh).
        """
        libsumo.simulation.load(list(self.command[1:]) + ["--load-state", str(path), "--begin", repr(float(t0))])
        if self.sim.deterministic_drivers:
            for vt in libsumo.vehicletype.getIDList():
                libsumo.vehicletype.setImperfection(vt, 0.0)
            for vid in libsumo.vehicle.getIDList():
                libsumo.vehicle.setImperfection(vid, 0.0)

    def load_state_in_process(self, path: str | Path) -> None:
        """``simulation.loadState``: fast but NOT exact with random drivers (docs/DESIGN.md); benchmarks only."""
        libsumo.simulation.loadState(str(path))

    def poll_raw(self, ids: Sequence[str]) -> dict[str, list]:
        """SUMO's own per-vehicle values now, for vehicles ``ids`` that are all in the simulation.

        Keys (lists of len(ids)): ``pos`` (front-bumper x, y) [m] tuples, ``angle`` [deg, clockwise
        from north], ``speed`` [m/s], ``accel`` [m/s^2], ``lane_id``, ``lane_pos`` [m] (of the front
        bumper), ``signals`` (bit set). The fastest polling libsumo allows: one C call per value
        through ``map`` over the raw SWIG functions (no Python frame per vehicle).
        """
        return {k: list(map(f, ids)) for k, f in _RAW_GETTERS}

    def statics_of(self, ids: Iterable[str]) -> dict[str, tuple[float, float, str]]:
        """:meth:`static_of` of several vehicles (each queried once per session)."""
        return {vid: self.static_of(vid) for vid in ids}

    def vehicle_count(self) -> int:
        """Vehicles in the simulation now (one call, no id list)."""
        return int(libsumo.vehicle.getIDCount())

    def subscribe_raw(self, ids: Iterable[str]) -> None:
        """Subscribe vehicles to the seven values of :meth:`poll_raw` (benchmarks: libsumo subscriptions
        are slower than polling there, see ``attnimp bench sim``)."""
        for vid in ids:
            libsumo.vehicle.subscribe(vid, _RAW_VARS)

    def subscription_results(self) -> dict[str, dict[int, object]]:
        """Values of the subscribed vehicles after the last step: id -> {variable code: value}."""
        return libsumo.vehicle.getAllSubscriptionResults()


class StepEvents(NamedTuple):
    """Vehicle ids of the events of one step (see :meth:`SumoSession.events`)."""

    departed: tuple[str, ...]
    arrived: tuple[str, ...]
    teleport_start: tuple[str, ...]
    teleport_end: tuple[str, ...]


def _raw(name: str):  # noqa: ANN202 - a SWIG builtin or the wrapper of the same name
    """libsumo's SWIG builtin ``vehicle_<name>`` (no Python wrapper frame), or the wrapper."""
    try:
        from libsumo.libsumo import _libsumo  # noqa: PLC0415 - private module of the libsumo wheel

        return getattr(_libsumo, f"vehicle_{name}")
    except (ImportError, AttributeError):
        return getattr(libsumo.vehicle, name)


_GET_POS, _GET_ANGLE, _GET_SPEED = _raw("getPosition"), _raw("getAngle"), _raw("getSpeed")
_RAW_GETTERS = (
    ("pos", _raw("getPosition")), ("angle", _raw("getAngle")), ("speed", _raw("getSpeed")),
    ("accel", _raw("getAcceleration")), ("lane_id", _raw("getLaneID")), ("lane_pos", _raw("getLanePosition")),
    ("signals", _raw("getSignals")),
)


def _tls_state_getter():  # noqa: ANN202 - a SWIG builtin or the wrapper of the same name
    try:
        from libsumo.libsumo import _libsumo  # noqa: PLC0415 - private module of the libsumo wheel

        return _libsumo.trafficlight_getRedYellowGreenState
    except (ImportError, AttributeError):
        return libsumo.trafficlight.getRedYellowGreenState


_TLS_STATE = _tls_state_getter()

_C = libsumo.constants
_RAW_VARS = (_C.VAR_POSITION, _C.VAR_ANGLE, _C.VAR_SPEED, _C.VAR_ACCELERATION, _C.VAR_LANE_ID,
             _C.VAR_LANEPOSITION, _C.VAR_SIGNALS)


def _start_capturing_stderr(command: Sequence[str]) -> None:
    """``libsumo.start`` with SUMO's stderr captured: passed on when it starts, and on a refusal turned
    into the ValueError's reason (libsumo's exception keeps only SUMO's last message)."""
    import os
    import sys
    import tempfile

    err: Exception | None = None
    with tempfile.TemporaryFile() as cap:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(cap.fileno(), 2)
        try:
            libsumo.start(list(command))
        except libsumo.TraCIException as e:
            err = e
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        cap.seek(0)
        text = cap.read().decode(errors="replace")
    if err is not None:
        raise ValueError(sumo_errors(text) or str(err))
    if text:
        sys.stderr.write(text)


def sumo_binary() -> str:
    """Path of the ``sumo`` binary of the installed eclipse-sumo wheel (for side-by-side benchmarks)."""
    import sumo  # noqa: PLC0415 - the eclipse-sumo wheel

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


# ---- branching: the libsumo calls of the counterfactual harness (the logic is in sim/branching.py)

#: SUMO options that make a saved state reload exactly (docs/DESIGN.md, Exactness of branches).
EXACT_STATE_OPTIONS = ("--save-state.rng", "true", "--save-state.precision", "17")


def network_max_speed() -> float:
    """The largest lane speed limit of the loaded network [m/s] (internal lanes included)."""
    lane = libsumo.lane
    return max((float(lane.getMaxSpeed(lid)) for lid in lane.getIDList()), default=0.0)
