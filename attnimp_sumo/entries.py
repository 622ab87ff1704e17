"""A study's own scenario entries (``[[study.scenario]]``), checked and made into scenario folders before
any stage runs: where an entry's scenario comes from (:func:`entry_source`), the checks a user's config and
files must pass (:func:`check_entry`: one line naming the entry and the file), the split and time window
of a copied folder. Used by :mod:`attnimp_sumo.pipeline`."""

from __future__ import annotations

import contextlib
import gzip
import shutil
import tomllib
import xml.etree.ElementTree as ET
import xml.parsers.expat
from pathlib import Path
from typing import Any

import tomli_w

from attnimp_sumo.common.config import (
    ScenarioEntry,
)
from attnimp_sumo.common.files import atomic_write_bytes, sha256_file

#: An entry path ``builtin:<name>`` is a scenario shipped in ``sumo_scenarios/data/`` (``builtin:bologna-pasubio``).
BUILTIN = "builtin:"


# ------------------------------------------------------------------------------------- scenario entries


def entry_source(entry: ScenarioEntry) -> tuple[str, Path]:
    """("sumocfg", the config) or ("folder", the scenario folder) an entry's path names; one ValueError
    line naming the entry and the path when it names neither."""
    where = f"study.scenario {entry.name!r}"
    if entry.path.startswith(BUILTIN):
        from sumo_scenarios import builtin_scenario_cfg

        try:
            return "sumocfg", builtin_scenario_cfg(entry.path[len(BUILTIN):])
        except ValueError as e:
            raise ValueError(f"{where}: path {entry.path!r}: {e}") from None
    p = Path(entry.path)
    if p.is_dir():
        if not (p / "scenario.toml").is_file():
            cfgs = sorted(p.glob("*.sumocfg"))
            hint = f"; to import its SUMO config give path = {str(cfgs[0])!r}" if cfgs else ""
            raise ValueError(f"{where}: {p}: not a scenario folder (no scenario.toml){hint}")
        return "folder", p
    if not p.is_file():
        raise ValueError(f"{where}: {p}: not found (expected a .sumocfg, a scenario folder or builtin:<name>)")
    return "sumocfg", p


class _Found(Exception):
    pass


def _scan_xml(path: Path, wanted: frozenset[str]) -> tuple[str | None, bool]:
    """(root element, whether an element named in ``wanted`` occurs) of an XML file (gzip allowed),
    reading only as far as needed (up to the root when ``wanted`` is empty)."""
    parser = xml.parsers.expat.ParserCreate()
    root: list[str] = []

    def start(tag: str, _attrs: dict[str, str]) -> None:
        if not root:
            root.append(tag)
        if not wanted or tag in wanted:
            raise _Found

    parser.StartElementHandler = start
    opener: Any = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 16), b""):
                parser.Parse(chunk, False)
            parser.Parse(b"", True)
    except _Found:
        return root[0], True
    return (root[0] if root else None), False


#: The elements that put a vehicle into a simulation (a route file with none drives nothing); an
#: ``<include>`` may bring some, so a file with one is never called empty.
VEHICLE_ELEMENTS = frozenset({"vehicle", "trip", "flow", "include"})


def check_entry(entry: ScenarioEntry) -> None:
    """Check one entry before anything runs: its .sumocfg or scenario folder exists, every file the config
    names (net-file, route-files, additional-files) exists, the net is a ``<net>``, the route and
    additional files are XML and hold at least one ``<vehicle>``, ``<trip>`` or ``<flow>``, and the time
    window is not empty. Raises one ValueError line naming the entry and the file."""
    where = f"study.scenario {entry.name!r}"
    kind, src = entry_source(entry)
    window: dict[str, Any] = {}
    if kind == "folder":
        from sumo_scenarios.folder import SUMOCFG, read_manifest

        try:
            window = dict(read_manifest(src)["scenario"])
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        cfg = src / SUMOCFG
        if not cfg.is_file():
            raise ValueError(f"{where}: {cfg}: not found (a scenario folder holds {SUMOCFG} and scenario.toml)")
    else:
        cfg = src
    try:
        inputs, cfg_time = _sumocfg_inputs(cfg)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    files: list[tuple[str, Path]] = []
    for field in ("net-file", "route-files", "additional-files"):
        for rel, f in inputs[field]:
            if not f.is_file():
                raise ValueError(f"{where}: {cfg}: {field} {rel!r} does not exist ({f})")
            if kind == "folder" and not f.resolve().is_relative_to(src.resolve()):
                raise ValueError(f"{where}: {cfg}: {field} {rel!r} lies outside the scenario folder ({f}); give "
                                 f"path = {str(cfg)!r} to import the config with its files")
            files.append((field, f))
    found = False
    for field, f in files:  # the net's root element; the route and additional files up to a first vehicle
        try:
            root, found = _scan_xml(f, frozenset() if field == "net-file" else VEHICLE_ELEMENTS)
        except (xml.parsers.expat.ExpatError, OSError, EOFError) as e:
            raise ValueError(f"{where}: {f}: {field} of {cfg.name} is not valid XML ({e})") from None
        if field == "net-file":
            if root != "net":
                raise ValueError(f"{where}: {f}: net-file of {cfg.name}: root element <{root}> is not a SUMO net "
                                 f"(expected <net>)")
            found = False
        elif found:
            break
    if not found:
        names = ", ".join(f.name for field, f in files if field != "net-file") or "none"
        raise ValueError(f"{where}: {cfg}: no <vehicle>, <trip> or <flow> in its route-files or additional-files "
                         f"({names}): nothing would drive")
    if kind == "sumocfg":  # plain seconds only; other forms (h:m:s, end -1) are the importer's to read
        for key in ("begin", "end"):
            with contextlib.suppress(KeyError, TypeError, ValueError):
                t = float(cfg_time[key])
                if t >= 0:
                    window[key] = t
    begin = entry.begin if entry.begin is not None else window.get("begin", 0.0)
    end = entry.end if entry.end is not None else window.get("end")
    if end is not None and not float(end) > float(begin):
        raise ValueError(f"{where}: {cfg}: end {end} s is not after begin {begin} s")


def _sumocfg_inputs(cfg: Path) -> tuple[dict[str, list[tuple[str, Path]]], dict[str, str]]:
    """{net-file, route-files, additional-files: [(entry as written, resolved path)]} and the <time> options
    of a .sumocfg, read by the importer's own parser (so what is checked here is what it will copy)."""
    from sumo_scenarios.importer import parse_sumocfg

    parsed = parse_sumocfg(cfg)
    return ({k: list(parsed.files.get(k, [])) for k in ("net-file", "route-files", "additional-files")},
            dict(parsed.time))


def set_split(folder: Path, split: str) -> None:
    """Record ``split`` in a scenario folder's ``scenario.toml`` (idempotent; ``attnimp scenarios import``
    writes "test"). The file holds no hash of itself, so the folder's [files] stay valid."""
    p = folder / "scenario.toml"
    data = tomllib.loads(p.read_text(encoding="utf-8"))
    if data.get("scenario", {}).get("split") != split:
        data["scenario"]["split"] = split
        atomic_write_bytes(p, tomli_w.dumps(data).encode())


def _set_time(cfg: Path, begin: float | None, end: float | None) -> None:
    """Set ``<time><begin>``/``<end>`` of a .sumocfg (only the given ones)."""
    root = ET.parse(cfg).getroot()
    t = root.find("time")
    if t is None:
        t = ET.SubElement(root, "time")
    for key, short, value in (("begin", "b", begin), ("end", "e", end)):
        if value is None:
            continue
        for old in t.findall(short):
            t.remove(old)
        el = t.find(key)
        if el is None:
            el = ET.SubElement(t, key)
        el.text = None
        el.set("value", repr(float(value)))
    ET.ElementTree(root).write(cfg, encoding="UTF-8", xml_declaration=True)


def copy_scenario_folder(src: Path, out: Path, entry: ScenarioEntry) -> None:
    """A scenario folder entry into ``out`` as it is: its scenario.toml, its scenario.sumocfg, the files that
    names and the files its [files] lists, byte for byte; then the entry's name and split (and begin / end
    when the entry gives them, in scenario.toml and scenario.sumocfg) are set. ``out`` appears complete."""
    from sumo_scenarios.folder import MANIFEST, SUMOCFG, StagingDir

    data = tomllib.loads((src / MANIFEST).read_text(encoding="utf-8"))
    inputs, _ = _sumocfg_inputs(src / SUMOCFG)
    names = {MANIFEST, SUMOCFG, *data.get("files", {})}
    names |= {str(p.resolve().relative_to(src.resolve())) for field in inputs.values() for _, p in field}
    with StagingDir(out) as tmp:
        for name in sorted(names):
            if (src / name).is_file():
                (tmp / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src / name, tmp / name)
        sc = data["scenario"]
        sc["name"], sc["split"] = entry.name, entry.split
        if entry.begin is not None or entry.end is not None:
            _set_time(tmp / SUMOCFG, entry.begin, entry.end)
            sc.update({k: float(v) for k, v in (("begin", entry.begin), ("end", entry.end)) if v is not None})
            data.setdefault("files", {})[SUMOCFG] = sha256_file(tmp / SUMOCFG)
        (tmp / MANIFEST).write_bytes(tomli_w.dumps(data).encode())
