"""The recorder: one SUMO run -> ``vehicles.parquet``; and the branch-point sampler -> ``scenes.parquet``.

Talks to SUMO only through :class:`attnimp_sumo.sim.session.SumoSession` (this module does not import libsumo).

**What a row is.** One vehicle at one step: ``t`` [s] is libsumo's simulation time after the step
(``SumoSession.time``, the time the live co-simulation polls at), x, y [m] the vehicle's centre (SUMO's
front-bumper position shifted back by length / 2 along the heading), yaw = radians(90 - SUMO angle)
[rad], and SUMO's own speed, acceleration, lane, lane position and signal bits. Length, width and vClass
are queried once per vehicle, when it departs. Rows are in time order, vehicles of one step sorted by id
(SUMO's order). Columns and types: :data:`attnimp_sumo.common.scene.VEHICLE_COLUMNS`, :data:`schemas.VEHICLES`.

**Two ways to get the values** (``RecordConfig.method``), measured side by side by ``attnimp bench sim``:

- ``"fcd"`` (default): SUMO writes its floating-car data itself, as Parquet, while it runs
  (``--fcd-output x.parquet --fcd-output.attributes x,y,angle,speed,acceleration,lane,pos,signals``);
  Python only steps and reads the per-step event lists (departures for the static values, teleports),
  and converts the file after the run. SUMO labels an FCD row with the time at the *start* of the step
  that produced it, so ``t = timestep_time + step_length``. Its values are SUMO's own: x, y are the same
  doubles libsumo returns, angle, speed, acceleration and lane position SUMO's values rounded to
  float32 (tests/sim/test_record.py checks them against polling row by row).
- ``"poll"``: libsumo polls seven values of every vehicle every step (``SumoSession.poll_raw``). Exact
  doubles, slower: each value is one libsumo call with a vehicle lookup by id.

**Why "fcd" is the default.** Measured side by side on Bologna Pasubio, t <= 600 s (2.3 M vehicle
updates, ``attnimp bench sim``, CPU time, best of 2, shared 2-core machine): bare ``sumo`` 13.7 s,
libsumo stepping 15.7 s, recorder "fcd" 26.2 s (0.52x the binary), recorder "poll" 29.3 s (0.47x),
subscriptions and the naive per-vehicle ``SumoSession.poll`` loop slower still (see the bench). Every
option pays per value: a libsumo call costs ~0.8 us (a vehicle lookup by id in SUMO plus the Python
call), SUMO's own FCD writer ~0.4 us per value, so with eight values per row the recording costs about
as much as simulating the vehicle. "fcd" is the fastest and its values are SUMO's (float32 where SUMO's
FCD writes float32), so it is the default; "poll" stays as the exact-double reference.

**Teleports.** SUMO removes a vehicle stuck for ``--time-to-teleport`` and reinserts it further on. For
each teleport, the vehicle's rows from ``RecordConfig.teleport_margin`` seconds before the step at which
it left the road to that long after the step at which it came back have ``valid = False`` (a teleport
that never ends, because the vehicle arrived while jumping or the run ended, invalidates the rest of the
vehicle's rows). The margin keeps any finite difference or history window from straddling the jump.

**Traffic lights.** Both methods poll the signal state string of every traffic light after every step
(``SumoSession.tls_states``: one libsumo call per light and step) and write ``tls.parquet`` (one row per
light per step, ``t`` on the vehicles' clock) and the static link table ``tls_links.parquet``
(``SumoSession.tls_links``) beside vehicles.parquet (:data:`schemas.TLS`, :data:`schemas.TLS_LINKS`,
the letters documented there). A network without traffic lights gives two empty tables. Its cost is
measured by ``attnimp bench sim`` (runs ``fcd-notls`` / ``poll-notls`` against ``fcd`` / ``poll``).

**Branch points** (:func:`sample_scenes`): the rule of :class:`attnimp_sumo.common.config.SamplingConfig`,
applied to the recorded table after the run; see the function.
"""

from __future__ import annotations

import dataclasses
import errno
import itertools
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import HorizonConfig, RecordConfig, SamplingConfig, SimConfig
from attnimp_sumo.common.files import check_utf8_path, open_input, refuse_occupied, umask_mode
from attnimp_sumo.common.geometry import sumo_angle_to_yaw
from attnimp_sumo.common.sampling import candidate_steps, pick_egos, step_time, time_ms
from attnimp_sumo.common.scene import make_scene_id
from attnimp_sumo.common.schemas import SCENE_COLUMNS
from attnimp_sumo.sim.session import SumoSession, read_sumocfg
from attnimp_sumo.sim.traffic_stats import traffic_stats

#: SUMO FCD attributes the recorder asks for (besides the time and the vehicle id SUMO always writes).
FCD_ATTRIBUTES = "x,y,angle,speed,acceleration,lane,pos,signals"

#: Steps of the poll recorder buffered before they are converted and written (bounds memory).
_POLL_FLUSH_STEPS = 600


@dataclasses.dataclass(frozen=True)
class RecordResult:
    """What a recording did: ``rows`` vehicle updates over ``steps`` steps of ``vehicles`` vehicles,
    ``teleports`` teleport events; ``sim_seconds`` [s] wall time of the SUMO run (stepping, and for
    "fcd" SUMO writing its file), ``convert_seconds`` [s] turning it into vehicles.parquet; ``end`` [s]
    the last simulated time (earlier than asked when every vehicle had arrived); ``tls_rows`` the rows of
    tls.parquet (0 without traffic lights or when not recorded)."""

    rows: int
    steps: int
    vehicles: int
    teleports: int
    sim_seconds: float
    convert_seconds: float
    end: float
    tls_rows: int = 0

    @property
    def seconds(self) -> float:
        return self.sim_seconds + self.convert_seconds


def fcd_options(path: str | Path, compression: str = "zstd") -> list[str]:
    """SUMO options that make the simulation write the recorder's FCD to ``path`` (a .parquet file)."""
    return ["--fcd-output", str(path), "--fcd-output.attributes", FCD_ATTRIBUTES,
            "--fcd-output.geo", "false", "--output.compression", compression]


def _writer(path: Path, compression: str) -> pq.ParquetWriter:
    """vehicles.parquet's writer. Dictionary encoding only for the string columns: pyarrow's default tries
    it on every column, and on millions of distinct float positions that attempt costs more than the
    whole conversion (0.9 -> 0.4 s CPU per 870k rows, and a smaller file)."""
    return pq.ParquetWriter(path, schemas.VEHICLES, compression=compression,
                            use_dictionary=["vehicle_id", "vclass", "lane_id"])


class Teleports:
    """Teleport intervals per vehicle: [start, end] [s], end = inf until the vehicle is back."""

    def __init__(self) -> None:
        self.spans: dict[str, list[list[float]]] = {}
        self.count = 0

    def start(self, vid: str, t: float) -> None:
        self.spans.setdefault(vid, []).append([t, math.inf])
        self.count += 1

    def end(self, vid: str, t: float) -> None:
        spans = self.spans.get(vid)
        if spans and spans[-1][1] == math.inf:
            spans[-1][1] = t


def note_step(s: SumoSession, static: dict[str, tuple[float, float, str]], teleports: Teleports) -> float:
    """After a step: cache the static values of the vehicles that departed and note teleports starting or
    ending; returns the simulation time [s]. The recorder and the live co-simulation share it, so both
    see the same vehicles with the same validity."""
    now = s.time
    ev = s.events()
    for vid in ev.departed:
        static[vid] = s.static_of(vid)
    for vid in ev.teleport_start:
        teleports.start(vid, now)
    for vid in ev.teleport_end:
        teleports.end(vid, now)
    return now


def tls_table(polls: list[tuple[float, list[str]]], ids: tuple[str, ...]) -> pa.Table:
    """Polled traffic-light states (``(t, [state of each of ids])`` per step) -> a tls.parquet table."""
    n = len(ids)
    t = np.repeat(np.array([p[0] for p in polls], dtype=np.float64), n)
    states = [st for _, sts in polls for st in sts]
    tid = pa.DictionaryArray.from_arrays(pa.array(np.tile(np.arange(n, dtype=np.int32), len(polls))),
                                         pa.array(list(ids), pa.string()))
    return pa.Table.from_pydict({"t": pa.array(t), "tls_id": pc.cast(tid, pa.string()),
                                 "state": pa.array(states, pa.string())}, schema=schemas.TLS)


def tls_links_table(rows: list[tuple[str, int, str, str, str]]) -> pa.Table:
    """``SumoSession.tls_links`` rows -> a tls_links.parquet table."""
    cols = list(zip(*rows, strict=True)) if rows else [[] for _ in schemas.TLS_LINK_COLUMNS]
    return pa.Table.from_pydict({c: pa.array(list(v), schemas.TLS_LINKS.field(c).type)
                                 for c, v in zip(schemas.TLS_LINK_COLUMNS, cols, strict=True)}, schema=schemas.TLS_LINKS)


def record(sumocfg: str | Path, seed: int, end: float, out: str | Path, *, sim: SimConfig | None = None,
           rec: RecordConfig | None = None, progress: bool = True, tls: bool = True) -> RecordResult:
    """Run the scenario of ``sumocfg`` with ``seed`` up to ``end`` [s] and write ``vehicles.parquet`` to
    ``out`` (through a temporary name in the same folder; nothing is left behind on failure). With
    ``tls`` (default), also ``tls.parquet`` and ``tls_links.parquet`` in the same folder (the traffic
    lights' states after every step; ``tls=False`` is for ``attnimp bench sim`` only).

    Stops early when every vehicle of the demand has arrived. Raises ValueError when no vehicle was in
    the simulation up to ``end`` (nothing to record).
    """
    sim = sim or SimConfig()
    rec = rec or RecordConfig()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_name(f".{out.name}.tmp")
    fcd = out.with_name(f".{out.stem}.fcd.parquet")
    try:
        return _record(Path(sumocfg), seed, end, out, tmp_out, fcd, sim, rec, progress, tls)
    finally:
        tmp_out.unlink(missing_ok=True)
        fcd.unlink(missing_ok=True)
        for name in ("tls.parquet", "tls_links.parquet"):
            out.with_name(f".{name}.tmp").unlink(missing_ok=True)


def _record(sumocfg: Path, seed: int, end: float, out: Path, tmp_out: Path, fcd: Path, sim: SimConfig,
            rec: RecordConfig, progress: bool, tls: bool) -> RecordResult:
    from tqdm import tqdm

    dt = sim.step_length
    extra = fcd_options(fcd, rec.compression) if rec.method == "fcd" else []
    static: dict[str, tuple[float, float, str]] = {}
    teleports = Teleports()
    writer: pq.ParquetWriter | None = None
    rows = 0
    buf: list[tuple[float, tuple[str, ...], dict[str, list]]] = []
    tls_polls: list[tuple[float, list[str]]] = []

    def flush() -> None:
        nonlocal writer, rows
        if not buf:
            return
        table = vehicles_table(raw_from_polls(buf), static, teleports, rec.teleport_margin)
        buf.clear()
        if writer is None:
            writer = _writer(tmp_out, rec.compression)
        writer.write_table(table)
        rows += table.num_rows

    t_start = time.perf_counter()
    convert = 0.0
    steps = 0
    with SumoSession(sumocfg, seed=seed, sim=sim, extra=extra) as s:
        begin = s.time
        n_steps = max(0, int(round((end - begin) / dt)))
        bar = tqdm(total=round(n_steps * dt, 1), unit="s", desc="simulate", file=sys.stderr, disable=not progress,
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s simulated [{elapsed}<{remaining}]")
        poll = rec.method == "poll"
        tls_ids = s.tls_ids() if tls else ()
        tls_links = s.tls_links(tls_ids) if tls else []
        now = begin
        for k in range(n_steps):
            try:
                s.step()
            except Exception as e:  # noqa: BLE001 - SUMO's error (a bad route loaded mid-run) as one line
                msg = (str(e).strip().splitlines() or [type(e).__name__])[0]
                raise ValueError(f"{sumocfg}: SUMO stopped at t = {now:.1f} s ({msg})") from None
            steps += 1
            now = note_step(s, static, teleports)
            if tls_ids:
                tls_polls.append((now, s.tls_states(tls_ids)))
            if poll:
                ids = s.vehicle_ids()
                if ids:
                    buf.append((now, ids, s.poll_raw(ids)))
                if len(buf) >= _POLL_FLUSH_STEPS:
                    c0 = time.perf_counter()
                    flush()
                    convert += time.perf_counter() - c0
            if k % 50 == 49:
                bar.update(50 * dt)
                if s.min_expected() == 0:  # the demand is exhausted: every later step is empty
                    break
        bar.update(bar.total - bar.n)
        bar.close()
        last = s.time
        c0 = time.perf_counter()
        flush()
        convert += time.perf_counter() - c0
    sim_seconds = time.perf_counter() - t_start - convert
    c0 = time.perf_counter()
    if rec.method == "fcd":
        for raw in _raw_from_fcd(fcd, dt):
            table = vehicles_table(raw, static, teleports, rec.teleport_margin)
            if writer is None:
                writer = _writer(tmp_out, rec.compression)
            writer.write_table(table)
            rows += table.num_rows
    if writer is not None:
        writer.close()
    if rows == 0:
        raise ValueError(f"--end {end:g} s: no vehicle was in the simulation of {sumocfg} by then "
                         "(choose a later end)")
    tls_rows = 0
    if tls:
        tt = tls_table(tls_polls, tls_ids)
        tls_rows = tt.num_rows
        for name, table in (("tls.parquet", tt), ("tls_links.parquet", tls_links_table(tls_links))):
            pq.write_table(table, out.with_name(f".{name}.tmp"), compression=rec.compression)
        for name in ("tls.parquet", "tls_links.parquet"):
            out.with_name(f".{name}.tmp").replace(out.with_name(name))
    tmp_out.replace(out)
    convert += time.perf_counter() - c0
    return RecordResult(rows=rows, steps=steps, vehicles=len(static), teleports=teleports.count,
                        sim_seconds=sim_seconds, convert_seconds=convert, end=last, tls_rows=tls_rows)


# ------------------------------------------------------------------------------------ the run folder



def simulate(scenario_dir: str | Path, seed: int, out: str | Path, *, end: float | None = None,
             sim: SimConfig | None = None, horizon: HorizonConfig | None = None,
             sampling: SamplingConfig | None = None, rec: RecordConfig | None = None,
             progress: bool = True) -> dict:
    """``attnimp simulate``: record one run of a scenario folder into the run folder ``out``.

    Writes ``schemas.RUN_FILES`` (columns: ``schemas.VEHICLE_COLUMNS``, ``LANE_COLUMNS``, ``SCENE_COLUMNS``)
    into a temporary folder inside ``out`` (held with a lock: a second run on it is refused) and moves
    them into ``out`` when everything is written, run.toml last, so ``out`` is complete when run.toml is
    there; files a user puts into ``out`` meanwhile are kept. ``end`` [s] defaults to the scenario's ``[scenario] end``.
    Refuses an ``out`` that exists and holds other data.
    Returns run.toml's content (its ``traffic`` table: :func:`attnimp_sumo.sim.traffic_stats.traffic_stats`).
    """
    import shutil

    from attnimp_sumo.common.config import write_config
    from attnimp_sumo.scenes.lanegraph import write_lanes
    from sumo_scenarios.folder import MANIFEST, SUMOCFG, StagingDir, read_manifest

    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"--seed: expected an integer, got {seed!r}")
    sim, horizon = sim or SimConfig(), horizon or HorizonConfig()
    sampling, rec = sampling or SamplingConfig(), rec or RecordConfig()
    folder = Path(scenario_dir).absolute()
    check_utf8_path(folder)  # SUMO takes UTF-8 paths only
    check_utf8_path(Path(out).absolute())
    if folder.suffix == ".sumocfg":
        raise ValueError(f"{folder}: expected a scenario folder; make one with `attnimp scenarios import "
                         f"{folder} --out DIR`")
    if not folder.is_dir():
        raise ValueError(f"{folder}: scenario folder not found")
    manifest = read_manifest(folder)
    meta = manifest["scenario"]
    sumocfg = folder / SUMOCFG
    files = check_sumocfg(sumocfg)
    begin = float(meta["begin"])
    end = float(meta["end"]) if end is None else float(end)
    if not math.isfinite(end) or end <= begin + sim.step_length / 2:
        raise ValueError(f"--end {end:g} s: expected a time after the scenario's begin ({begin:g} s)")
    if (Path(out) / "run.toml").is_file():
        raise ValueError(f"{out}: already holds a complete run (run.toml); give a new --out")
    refuse_occupied(out)
    with StagingDir(out) as tmp:
        res = record(sumocfg, seed, end, tmp / "vehicles.parquet", sim=sim, rec=rec, progress=progress)
        write_lanes(files["net-file"][0], tmp / "lanes.parquet")
        scenes = sample_scenes(tmp / "vehicles.parquet", str(meta["name"]), seed, step_length=sim.step_length,
                               horizon=horizon, sampling=sampling)
        sink = pa.BufferOutputStream()
        pq.write_table(pa.Table.from_pandas(scenes, schema=schemas.SCENES, preserve_index=False), sink)
        (tmp / "scenes.parquet").write_bytes(sink.getvalue().to_pybytes())
        write_config(tmp / "config.toml", {"sim": sim, "horizon": horizon, "sampling": sampling, "record": rec})
        shutil.copyfile(folder / MANIFEST, tmp / "scenario.toml")
        run = {"scenario_dir": str(folder), "scenario": str(meta["name"]), "seed": int(seed), "end": float(end),
               "begin": begin, "last_step": res.end, "step_length": sim.step_length, "method": rec.method,
               "rows": res.rows, "tls_rows": res.tls_rows, "vehicles": res.vehicles, "teleports": res.teleports, "scenes": len(scenes),
               "sim_seconds": round(res.sim_seconds, 3), "convert_seconds": round(res.convert_seconds, 3)}
        run["traffic"] = traffic_stats(tmp / "vehicles.parquet", step_length=sim.step_length, n_vehicles=res.vehicles,
                                       teleports=res.teleports, steps=res.steps)  # run.toml's [traffic] table
        write_config(tmp / "run.toml", run)  # top-level keys (contract: scenario_dir, scenario, seed, end)
        for f in tmp.iterdir():
            f.chmod(umask_mode())  # the umask's mode, as every stage (some writers make private temporaries)
    return run



# ------------------------------------------------------------------------------------ input checks


def check_sumocfg(sumocfg: str | Path) -> dict[str, list[Path]]:
    """Check a ``.sumocfg`` and the files it names before SUMO sees them (SUMO's own errors come late,
    mid-run for incrementally loaded routes, and on several lines).

    Returns {"net-file": [...], "route-files": [...], "additional-files": [...]} (resolved paths).
    Raises ValueError with one line naming the file (and the field) when the config or a file it names
    is missing or not well-formed XML, or when the net-file is not a ``<net>``.
    """
    import xml.parsers.expat

    cfg = Path(sumocfg)
    root = read_sumocfg(cfg)
    if root.tag not in ("configuration", "sumoConfiguration"):
        raise ValueError(f"{cfg}: not a SUMO config (root element <{root.tag}>, expected <configuration>)")
    files: dict[str, list[Path]] = {}
    for field in ("net-file", "route-files", "additional-files"):
        node = root.find(f"./input/{field}")
        value = node.get("value", "") if node is not None else ""
        files[field] = [(cfg.parent / v).resolve() for v in value.replace(",", " ").split()]
    if not files["net-file"]:
        raise ValueError(f"{cfg}: no <net-file value=...> in <input>")
    kinds = {"net-file": ("net",)}  # route and additional files use several root names (routes, additional, add)
    for field, paths in files.items():
        for path in paths:
            if not path.is_file():
                raise ValueError(f"{cfg}: {field} {path} does not exist")
            first: list[str] = []
            parser = xml.parsers.expat.ParserCreate()
            parser.StartElementHandler = lambda name, _attrs, first=first: first.append(name) if not first else None
            try:
                with open_input(path) as fh:
                    parser.ParseFile(fh)
            except xml.parsers.expat.ExpatError as e:
                raise ValueError(f"{path}: not valid XML ({xml.parsers.expat.errors.messages.get(e.code, e)} "
                                 f"at line {e.lineno}) [{field} of {cfg.name}]") from None
            if field in kinds and (not first or first[0] not in kinds[field]):
                got = f"<{first[0]}>" if first else "no element"
                raise ValueError(f"{path}: root element {got} is not a SUMO net (expected <net>) "
                                 f"[{field} of {cfg.name}]")
    return files


# ------------------------------------------------------------------------------------ raw -> table


def raw_from_polls(buf: list[tuple[float, tuple[str, ...], dict[str, list]]]) -> dict[str, pa.Array]:
    """Polled steps -> the raw columns (t, vehicle_id, fx, fy, angle, speed, accel, lane_id, lane_pos,
    signals) as Arrow arrays."""
    t = np.concatenate([np.full(len(ids), now) for now, ids, _ in buf])
    ids = [v for _, ids_, _ in buf for v in ids_]
    pos = np.fromiter(itertools.chain.from_iterable(p for _, _, r in buf for p in r["pos"]), dtype=np.float64,
                      count=2 * t.size).reshape(-1, 2)

    def col(k: str, dtype: type) -> np.ndarray:
        return np.fromiter((v for _, _, r in buf for v in r[k]), dtype=dtype, count=t.size)

    return {"t": pa.array(t), "vehicle_id": pa.array(ids, pa.string()), "fx": pa.array(pos[:, 0]),
            "fy": pa.array(pos[:, 1]), "angle": pa.array(col("angle", np.float64)),
            "speed": pa.array(col("speed", np.float64)), "accel": pa.array(col("accel", np.float64)),
            "lane_id": pa.array([v for _, _, r in buf for v in r["lane_id"]], pa.string()),
            "lane_pos": pa.array(col("lane_pos", np.float64)), "signals": pa.array(col("signals", np.int32))}


_FCD_COLUMNS = {"timestep_time": "t", "vehicle_id": "vehicle_id", "vehicle_x": "fx", "vehicle_y": "fy",
                "vehicle_angle": "angle", "vehicle_speed": "speed", "vehicle_acceleration": "accel",
                "vehicle_lane": "lane_id", "vehicle_pos": "lane_pos", "vehicle_signals": "signals"}


def _raw_from_fcd(path: Path, dt: float) -> Iterator[dict[str, pa.Array]]:
    """SUMO's FCD Parquet file -> raw column batches (time relabelled to libsumo's clock)."""
    if not path.is_file():
        return
    try:
        f = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError):  # SUMO goes on when a write of its output fails (a full disk)
        raise OSError(errno.EIO, "SUMO's FCD output is incomplete: is the disk full?", str(path)) from None
    if f.metadata.num_rows == 0:
        return
    if "vehicle_x" not in f.schema_arrow.names:
        return  # only empty time steps (SUMO writes a row per step, vehicle columns exist once one drove)
    missing = [c for c in _FCD_COLUMNS if c not in f.schema_arrow.names]
    if missing:
        raise RuntimeError(f"{path}: SUMO's FCD output lacks column(s) {missing}")
    dt_ms = time_ms(dt)
    for batch in f.iter_batches(batch_size=1 << 18, columns=list(_FCD_COLUMNS)):
        b = pa.Table.from_batches([batch])
        if b.column("vehicle_x").null_count:  # empty steps (and persons, if any) have no vehicle_x
            b = b.filter(pc.is_valid(b.column("vehicle_x")))
        if b.num_rows == 0:
            continue
        raw = {_FCD_COLUMNS[n]: b.column(n).combine_chunks() for n in b.column_names}
        # SUMO's time is integer milliseconds; libsumo's getTime() is that divided by 1000
        ms = np.round(raw["t"].to_numpy() * 1000.0).astype(np.int64) + dt_ms
        raw["t"] = pa.array(ms / 1000.0)
        yield raw


def vehicles_table(raw: dict[str, pa.Array], static: dict[str, tuple[float, float, str]],
                    teleports: Teleports, margin: float) -> pa.Table:
    """Raw columns -> a vehicles.parquet table: centre, yaw, static values, teleport validity."""
    n = len(raw["t"])
    enc = pc.dictionary_encode(raw["vehicle_id"])
    names = enc.dictionary.to_pylist()
    codes = enc.indices.to_numpy(zero_copy_only=False)
    try:
        st = [static[v] for v in names]
    except KeyError as e:
        raise RuntimeError(f"recorder: vehicle {e} has rows but was never seen departing") from None
    length = np.array([s[0] for s in st], dtype=np.float64)[codes]
    width = np.array([s[1] for s in st], dtype=np.float32)[codes]
    vclass = pa.DictionaryArray.from_arrays(enc.indices, pa.array([s[2] for s in st], pa.string()))
    t = raw["t"].to_numpy(zero_copy_only=False)
    yaw = np.asarray(sumo_angle_to_yaw(raw["angle"].to_numpy(zero_copy_only=False).astype(np.float64)))
    fx = raw["fx"].to_numpy(zero_copy_only=False)
    fy = raw["fy"].to_numpy(zero_copy_only=False)
    valid = np.ones(n, dtype=bool)
    eps = 1e-6
    for code, vid in enumerate(names):
        spans = teleports.spans.get(vid)
        if not spans:
            continue
        rows = np.flatnonzero(codes == code)
        for a, b in spans:
            hit = (t[rows] >= a - margin - eps) & (t[rows] <= b + margin + eps)
            valid[rows[hit]] = False
    cols = {
        "t": pa.array(t), "vehicle_id": raw["vehicle_id"],
        "x": pa.array(fx - 0.5 * length * np.cos(yaw)), "y": pa.array(fy - 0.5 * length * np.sin(yaw)),
        "yaw": pa.array(yaw),
        "speed": pc.cast(raw["speed"], pa.float32()), "accel": pc.cast(raw["accel"], pa.float32()),
        "length": pa.array(length.astype(np.float32)), "width": pa.array(width),
        "vclass": pc.cast(vclass, pa.string()), "lane_id": raw["lane_id"],
        "lane_pos": pc.cast(raw["lane_pos"], pa.float32()), "signals": pc.cast(raw["signals"], pa.int32()),
        "valid": pa.array(valid),
    }
    return pa.Table.from_pydict(cols, schema=schemas.VEHICLES)


# ------------------------------------------------------------------------------------ branch points


def sample_scenes(vehicles: str | Path | pd.DataFrame, scenario: str, seed: int, *, step_length: float,
                  horizon: HorizonConfig | None = None, sampling: SamplingConfig | None = None) -> pd.DataFrame:
    """The branch points of a recording (``scenes.parquet`` rows, columns ``common.schemas.SCENES``).

    The rule of :mod:`attnimp_sumo.common.sampling` on the recorded table: an ego candidate at t0 is a
    vehicle of an allowed vClass with a valid row at *every* step of the window [t0 - history_steps * dt,
    t0 + future_steps * dt] (so it departed before the history, does not arrive before the end of the
    future, and does not teleport in between). Rows are sorted by (t0, ego_id).
    """
    horizon = horizon or HorizonConfig()
    sampling = sampling or SamplingConfig()
    if isinstance(vehicles, pd.DataFrame):
        df = vehicles
    else:
        df = pq.read_table(vehicles, columns=["t", "vehicle_id", "x", "y", "vclass", "valid"],
                           read_dictionary=["vehicle_id", "vclass"]).to_pandas()
    empty = pd.DataFrame({c: pd.Series(dtype=d) for c, d in
                          zip(SCENE_COLUMNS, (object, object, np.int64, np.float64, object), strict=True)})
    if df.empty:
        return empty
    dt_ms = time_ms(step_length)
    k = np.round(df["t"].to_numpy(np.float64) * 1000.0 / dt_ms).astype(np.int64)
    vid = pd.Categorical(df["vehicle_id"])
    names = np.asarray(vid.categories, dtype=object)
    code = vid.codes.astype(np.int64)
    ok = df["valid"].to_numpy(bool) & np.isin(np.asarray(df["vclass"], dtype=object), list(sampling.ego_vclasses))
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return empty
    order = rows[np.lexsort((k[rows], code[rows]))]
    kc, cc = k[order], code[order]
    # runs of consecutive valid steps of one vehicle
    brk = np.flatnonzero((np.diff(cc) != 0) | (np.diff(kc) != 1)) + 1
    starts = np.concatenate([[0], brk])
    stops = np.concatenate([brk, [order.size]]) - 1
    h, f = horizon.history_steps, horizon.future_steps
    g = np.array(candidate_steps(sampling, step_length, int(kc.max())), dtype=np.int64)
    lo = np.searchsorted(g, kc[starts] + h, side="left")
    hi = np.searchsorted(g, kc[stops] - f, side="right")
    cnt = np.maximum(hi - lo, 0)
    run_of = np.repeat(np.arange(starts.size), cnt)
    if run_of.size == 0:
        return empty
    gi = lo[run_of] + (np.arange(run_of.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    cand_k = g[gi]
    cand_row = order[starts[run_of] + (cand_k - kc[starts[run_of]])]  # the row of the candidate at t0
    xs = df["x"].to_numpy(np.float64)[cand_row]
    ys = df["y"].to_numpy(np.float64)[cand_row]
    cand_name = names[code[cand_row]]
    out = []
    srt = np.lexsort((cand_name.astype(str), cand_k))
    bounds = np.flatnonzero(np.diff(cand_k[srt])) + 1
    for grp in np.split(srt, bounds):
        k0 = int(cand_k[grp[0]])
        t0 = step_time(k0, step_length)
        picked = [int(grp[j]) for j in pick_egos(seed, t0, np.column_stack([xs[grp], ys[grp]]), sampling)]
        for i in sorted(picked, key=lambda i: str(cand_name[i])):
            ego = str(cand_name[i])
            out.append((make_scene_id(scenario, seed, t0, ego), scenario, int(seed), t0, ego))
    if not out:
        return empty
    res = pd.DataFrame(out, columns=list(SCENE_COLUMNS))
    res["seed"] = res["seed"].astype(np.int64)
    return res
