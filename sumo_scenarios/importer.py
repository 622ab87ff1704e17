"""Import any existing SUMO scenario (a ``.sumocfg``) as a scenario folder.

Accepted is what SUMO accepts: any root element (``<configuration>``, ``<sumoConfiguration>``), options by
their name or a synonym (``<net value=...>``), in any section, as ``value=`` or as text; file lists
separated by commas (spaces around them are ignored, as SUMO does; a space-only list such as ``"a.rou.xml
b.rou.xml"`` is also taken when each part names a file, although SUMO itself would look for one file of
that name); paths relative to the config's folder or absolute, in other folders too; gzipped files
(copied as they are); times in seconds or SUMO's ``h:m:s`` / ``d:h:m:s``.

What is kept: the inputs (``net-file``, ``route-files``, ``additional-files``, and ``weight-files``,
``load-state``, ``astar.*-distances``, ``device.fcd-replay.files``), the time window and every option
that changes the traffic (``step-length``, ``ignore-route-errors``, ``time-to-teleport``, ...). What is
dropped: the sections ``output``, ``report`` (logs), ``gui_only`` (GUI settings), ``traci_server`` and
``configuration``, every other ``*output*`` / ``device.*.file`` option and the random-number options
(``seed``, ``random``, ``thread-rngs``) and ``threads`` (they fight the session's explicit settings).
Detector and data outputs *inside* additional files (``<e1Detector file=...>``, ``<edgeData file=...>``,
``<calibrator output=...>``, ...) are redirected to SUMO's null device ``NUL``, so that running the
scenario writes nothing into its folder.

Layout of the folder: files in the config's folder (or below it) keep their relative path; the files of
each other folder go to ``ext/<folder name>/`` (``ext/<folder name>-2/`` for a second folder of that name),
so files of the same name from different folders stay distinct. The references between files that SUMO
resolves relative to the referring file -- ``<include href=...>``, the ``file=`` of ``<variableSpeedSign>``,
``<rerouter>`` and ``<calibrator>``, the ``imgFile=`` of ``<poly>`` / ``<poi>`` -- are followed: the files
they name are copied too (recursively) and the attribute is rewritten when the new layout changes the
relative path. Not followed: references inside the net file and inside ``<param>`` values.

Refusals are SUMO's: before copying, SUMO parses the original config (``sumo -c CFG
--save-configuration``, which checks every option name, synonym, duplicate and value and loads nothing);
after copying into the staging folder SUMO loads the imported scenario with all of its demand at once
(``--route-steps 0``) for one second of simulated time. What it refuses is a ValueError of one line: the
config and SUMO's ``Error:`` messages (paths of the staging folder are reported as the original files).
A file that the config or a copied file names and that does not exist is one line naming the entry and
the file. The imported scenario gets family "imported", seed 0, split "test".
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import os
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
import xml.parsers.expat
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape, unescape

from . import _sumo
from .files import check_utf8_path, open_input
from .folder import MANIFEST, SUMOCFG, StagingDir, write_manifest, write_sumocfg

#: File options whose files are copied into the folder (in this order; the first three are the inputs).
COPIED_OPTIONS = ("net-file", "route-files", "additional-files", "weight-files", "load-state",
                  "astar.all-distances", "astar.landmark-distances", "device.fcd-replay.files")
_SCANNED = ("route-files", "additional-files")  # files read for references, outputs and departures
_DROP_SECTIONS = {"configuration", "output", "report", "gui_only", "traci_server"}
_DROP_OPTIONS = {"seed", "random", "threads", "thread-rngs"}
_OUTPUT_NAME = re.compile(r".*output.*|device\.[\w.-]+\.file|save-state\..*")
_GENERIC_CFG_NAMES = {"run", "scenario", "sim", "simulation", "config", "osm", "test", "sumo", "main"}
_RESERVED = {SUMOCFG, MANIFEST, "run.toml"}

# (element, attribute) pairs in additional files that name an output file.
_OUTPUT_ATTRS = {
    "e1Detector": "file", "inductionLoop": "file", "instantInductionLoop": "file", "e2Detector": "file",
    "laneAreaDetector": "file", "e3Detector": "file", "entryExitDetector": "file", "edgeData": "file",
    "laneData": "file", "meanData": "file", "edgeEmissions": "file", "laneEmissions": "file",
    "edgeNoise": "file", "laneNoise": "file", "routeProbe": "file", "vTypeProbe": "file",
    "calibrator": "output", "timedEvent": "dest",
}
# (element, attribute) pairs naming an input file relative to the referring file; True: XML to follow.
_REF_ATTRS = {
    ("include", "href"): True, ("variableSpeedSign", "file"): True, ("rerouter", "file"): True,
    ("calibrator", "file"): True, ("poly", "imgFile"): False, ("poi", "imgFile"): False,
}
_REF_BY_TAG: dict[str, list[str]] = {}
for _tag, _attr in _REF_ATTRS:
    _REF_BY_TAG.setdefault(_tag, []).append(_attr)
_NULL = {"NUL", "nul", "/dev/null"}


def _attr_re(pairs: Iterable[tuple[str, str]]) -> list[tuple[re.Pattern[bytes], set[str]]]:
    """One regex per attribute: ``<tag ... attr="value"`` for the tags of that attribute (groups: the
    text up to the quote, the quote, the raw value), with those tags."""
    by_attr: dict[str, set[str]] = {}
    for tag, attr in pairs:
        by_attr.setdefault(attr, set()).add(tag)
    out = []
    for attr, tags in by_attr.items():
        alt = b"|".join(re.escape(t.encode()) for t in sorted(tags))
        out.append((re.compile(rb"(<(?:" + alt + rb")\b[^>]*?\s" + attr.encode() + rb"\s*=\s*)([\"'])(.*?)\2",
                               re.S), tags))
    return out


_OUTPUT_PATTERNS = _attr_re(_OUTPUT_ATTRS.items())
_REF_PATTERNS = _attr_re(_REF_ATTRS)


# ------------------------------------------------------------------------------ SUMO's options and checks


@functools.cache
def sumo_options() -> dict[str, tuple[str, str, str]]:
    """SUMO's options (``sumo --save-template``): every name and synonym -> (name, section, type)."""
    with tempfile.TemporaryDirectory() as d:
        tmpl = Path(d) / "template.xml"
        _sumo.run([_sumo.binary("sumo"), "--save-template", str(tmpl)], Path(d), "sumo --save-template")
        root = ET.parse(tmpl).getroot()
    out: dict[str, tuple[str, str, str]] = {}
    for section in root:
        for opt in section:
            info = (opt.tag, section.tag, opt.get("type", ""))
            for name in [opt.tag, *(opt.get("synonymes") or "").split()]:
                out.setdefault(name, info)
    return out


def _sumo_refusal(args: list[str]) -> str | None:
    """Run ``sumo ARGS`` in an empty temporary folder (``{tmp}`` in an argument: that folder): None when it
    succeeds, else SUMO's reason (its ``Error:`` lines as one line)."""
    with tempfile.TemporaryDirectory() as d:
        proc = subprocess.run([_sumo.binary("sumo"), *(a.replace("{tmp}", d) for a in args)], cwd=d,
                              capture_output=True, text=True, env=_sumo.tool_env(), stdin=subprocess.DEVNULL)
    if proc.returncode == 0:
        return None
    text = "\n".join(ln for ln in (proc.stderr + "\n" + proc.stdout).splitlines()
                     if not re.match(r"Error: Could not load configuration '.*'\.$", ln))
    reason = _sumo.sumo_errors(text)
    if not reason:
        lines = [ln.strip() for ln in text.splitlines() if ln.strip() and ln.strip() != "Quitting (on error)."]
        reason = lines[-1] if lines else f"exit status {proc.returncode}"
    return reason


# ------------------------------------------------------------------------------------------- the config


def _option_value(el: ET.Element) -> str:
    v = el.get("value")
    return (v if v is not None else (el.text or "")).strip()


def _join(base: Path, rel: str) -> Path:
    """``rel`` as SUMO resolves it against the folder ``base`` (absolute paths stay), normalised."""
    return Path(os.path.normpath(base / rel))


def _file_list(value: str, base: Path) -> list[tuple[str, Path]]:
    """(entry, path) of a file list: comma-separated like SUMO; an entry holding spaces that is no file
    is split at the spaces when one of its parts names a file."""
    out: list[tuple[str, Path]] = []
    for item in (t.strip() for t in value.split(",")):
        if not item:
            continue
        p = _join(base, item)
        parts = item.split()
        if p.is_file() or len(parts) == 1 or not any(_join(base, q).is_file() for q in parts):
            out.append((item, p))
        else:
            out += [(q, _join(base, q)) for q in parts]
    return out


@dataclass
class ParsedConfig:
    """What :func:`parse_sumocfg` reads of a config: the file options {name: [(entry, path)]}, the kept
    (section, option, value), the time options {begin, end} as given, and the dropped option names."""

    files: dict[str, list[tuple[str, Path]]]
    kept: list[tuple[str, str, str]]
    time: dict[str, str]
    dropped: list[str]


def parse_sumocfg(cfg: Path) -> ParsedConfig:
    """Read a ``.sumocfg`` the way SUMO does (option names and synonyms from SUMO's own option list,
    sections ignored); one-line ValueError on a missing or malformed config or no net-file."""
    if not cfg.is_file():
        raise ValueError(f"{cfg}: SUMO config not found")
    try:
        root = ET.parse(cfg).getroot()
    except ET.ParseError as e:
        raise ValueError(f"{cfg}: not valid XML ({e})") from None
    known = sumo_options()
    base = cfg.parent
    pc = ParsedConfig({k: [] for k in COPIED_OPTIONS}, [], {}, [])
    for parent, opt in _options(root):
        name, section, kind = known.get(opt.tag, (opt.tag, parent, ""))
        value = _option_value(opt)
        if name in pc.files:
            pc.files[name] += _file_list(value, base)
        elif name in ("begin", "end"):
            pc.time[name] = value
        elif section in _DROP_SECTIONS or name in _DROP_OPTIONS or _OUTPUT_NAME.fullmatch(name):
            pc.dropped.append(name)
        else:
            if kind == "FILE" and value and not os.path.isabs(value):
                value = str(_join(base, value)) + ("/" if value.endswith(("/", os.sep)) else "")  # phemlight-path
            pc.kept.append((section, name, value))
    if len(pc.files["net-file"]) != 1:
        got = [e for e, _ in pc.files["net-file"]] or "none"
        raise ValueError(f"{cfg}: expected one <net-file value=...> in <input>, got {got}")
    return pc


def _options(root: ET.Element) -> list[tuple[str, ET.Element]]:
    """(section, element) of every option of a config: elements with a value, or leaves, at any depth."""
    out = []

    def walk(el: ET.Element, section: str) -> None:
        for child in el:
            if not isinstance(child.tag, str):
                continue
            if child.get("value") is not None or len(child) == 0:
                out.append((section, child))
            else:
                walk(child, child.tag)

    walk(root, "")
    return out


def _seconds(text: str) -> float:
    """A SUMO time: seconds, ``h:m:s`` or ``d:h:m:s``."""
    parts = text.strip().split(":")
    if len(parts) == 1:
        return float(parts[0])
    if len(parts) not in (3, 4):
        raise ValueError(text)
    total = float(parts[-1])
    for p, unit in zip(reversed(parts[:-1]), (60, 3600, 86400), strict=False):
        total += float(p) * unit
    return total


# ----------------------------------------------------------------------------------------- the files


@dataclass
class _File:
    src: Path
    field: str  # the config entry it comes from (or the one of the file referring to it)
    follow: bool  # XML read for references, outputs and departures
    dest: str = ""
    last_depart: float = -1.0
    outputs: bool = False  # holds output attributes to redirect to NUL
    refs: list[tuple[str, str, str]] = field(default_factory=list)  # (tag, attr, value)


class _Root(Exception):
    pass


def _scan(f: _File, roots: tuple[str, ...] | None) -> None:
    """Stream-parse ``f.src`` (gzip allowed): one line on malformed XML or a wrong root element; collect
    the latest departure [s] (vehicle/trip/person/container depart, flow end), references and outputs."""
    parser = xml.parsers.expat.ParserCreate()
    state: dict[str, Any] = {"root": None}
    only_root = not f.follow

    def start(tag: str, attrs: dict[str, str]) -> None:
        if state["root"] is None:
            state["root"] = tag
            if only_root:
                raise _Root
        t = attrs.get("end") if tag in ("flow", "personFlow", "containerFlow") else attrs.get("depart")
        if t is not None and tag in ("vehicle", "trip", "flow", "person", "container", "personFlow",
                                     "containerFlow"):
            with contextlib.suppress(ValueError):  # "triggered" and the like
                f.last_depart = max(f.last_depart, _seconds(t))
        out = _OUTPUT_ATTRS.get(tag)
        if out is not None and attrs.get(out) not in (None, "", *_NULL):
            f.outputs = True
        for rattr in _REF_BY_TAG.get(tag, ()):
            if attrs.get(rattr):
                f.refs.append((tag, rattr, attrs[rattr]))

    parser.StartElementHandler = start
    try:
        with open_input(f.src) as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                parser.Parse(chunk, False)
            parser.Parse(b"", True)
    except _Root:
        pass
    except (xml.parsers.expat.ExpatError, OSError, EOFError) as e:
        raise ValueError(f"{f.src}: {f.field} is not valid XML ({e})") from None
    if roots is not None and state["root"] not in roots:
        raise ValueError(f"{f.src}: {f.field}: expected root element {' or '.join(f'<{r}>' for r in roots)}, "
                         f"got <{state['root']}>")


def _collect(cfg: Path, pc: ParsedConfig) -> dict[Path, _File]:
    """Every file to copy (the config's entries, then what they refer to), checked and scanned."""
    files: dict[Path, _File] = {}
    todo: list[_File] = []
    for opt, entries in pc.files.items():
        for entry, src in entries:
            if not src.is_file():
                raise ValueError(f"{cfg}: {opt} {entry!r} does not exist ({src})")
            if src not in files:
                files[src] = _File(src, opt, follow=opt in _SCANNED)
                if opt == "net-file":
                    _scan(files[src], ("net",))
                elif opt in _SCANNED:
                    _scan(files[src], ("routes", "additional", "add"))
                    todo.append(files[src])
    while todo:
        f = todo.pop(0)
        for tag, attr, value in f.refs:
            src = _join(f.src.parent, value)
            xml_ref = _REF_ATTRS[(tag, attr)]
            if not src.is_file():
                if not xml_ref:
                    continue  # a missing image: SUMO (without GUI) does not read it either
                raise ValueError(f"{f.src}: <{tag} {attr}={value!r}> does not exist ({src}) [{f.field} of "
                                 f"{cfg.name}]")
            if src not in files:
                files[src] = _File(src, f.field, follow=xml_ref)
                if xml_ref:
                    _scan(files[src], None)
                    todo.append(files[src])
    return files


def _place(cfg: Path, files: dict[Path, _File]) -> None:
    """Set each file's path in the folder: relative to the config's folder when below it, else under
    ``ext/<folder name>[-k]/``."""
    base = Path(os.path.normpath(cfg.parent))
    outside: list[_File] = []
    for f in files.values():
        try:
            rel = f.src.relative_to(base).as_posix()
        except ValueError:
            rel = ""
        if rel and rel not in _RESERVED and not rel.startswith("ext/"):
            f.dest = rel
        else:
            outside.append(f)
    taken = {f.dest for f in files.values() if f.dest}
    folders: dict[Path, str] = {}
    for f in outside:
        d = f.src.parent
        if d not in folders:
            stem = re.sub(r"[^A-Za-z0-9_.-]+", "-", d.name).strip("-.") or "root"
            k, name = 1, f"ext/{stem}"
            while name in folders.values() or any(t.startswith(name + "/") for t in taken):
                k += 1
                name = f"ext/{stem}-{k}"
            folders[d] = name
        f.dest = f"{folders[d]}/{f.src.name}"


def _rewrite(f: _File, files: dict[Path, _File]) -> tuple[bytes | None, bool, bool]:
    """The new bytes of a followed file (None: unchanged), whether outputs were redirected and whether
    references were rewritten."""
    with open_input(f.src) as fh:
        data = fh.read()
    new = data
    if f.outputs:
        for pat, tags in _OUTPUT_PATTERNS:
            def to_nul(m: re.Match[bytes], tags: set[str] = tags) -> bytes:
                tag = re.match(rb"<([\w.-]+)", m.group(1)).group(1).decode()  # type: ignore[union-attr]
                if tag not in tags or m.group(3).decode(errors="replace") in _NULL:
                    return m.group(0)
                return m.group(1) + m.group(2) + b"NUL" + m.group(2)
            new = pat.sub(to_nul, new)
    redirected = new != data
    before = new
    if f.refs:
        here = Path(f.dest).parent

        def relink(m: re.Match[bytes]) -> bytes:
            raw = m.group(3).decode("utf-8", errors="surrogateescape")
            value = unescape(raw, {"&quot;": '"', "&apos;": "'"})
            target = files.get(_join(f.src.parent, value))
            if target is None:
                return m.group(0)
            rel = os.path.relpath(target.dest, here.as_posix() or ".").replace(os.sep, "/")
            if rel == value:
                return m.group(0)
            quoted = escape(rel, {'"': "&quot;", "'": "&apos;"}).encode("utf-8", errors="surrogateescape")
            return m.group(1) + m.group(2) + quoted + m.group(2)

        for pat, _tags in _REF_PATTERNS:
            new = pat.sub(relink, new)
    if new == data:
        return None, False, False
    return new, redirected, new != before


def _copy(f: _File, files: dict[Path, _File], tmp: Path) -> tuple[bool, bool]:
    """Copy one file into the staging folder (byte for byte unless it has outputs or references to
    change; a gzipped file that changes is gzipped again): (outputs redirected, references rewritten)."""
    dest = tmp / f.dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    new, redirected, relinked = _rewrite(f, files) if f.follow else (None, False, False)
    if new is None:
        shutil.copyfile(f.src, dest)
        return False, False
    with f.src.open("rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
    dest.write_bytes(gzip.compress(new, mtime=0) if gz else new)
    return redirected, relinked


def _default_name(cfg: Path) -> str:
    base = cfg.parent.name if cfg.stem.lower() in _GENERIC_CFG_NAMES else cfg.stem
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", base).strip("-") or "imported"


# ------------------------------------------------------------------------------------------- import


def import_scenario(sumocfg: str | Path, out_dir: str | Path, name: str | None = None,
                    begin: float | None = None, end: float | None = None) -> Path:
    """Copy the SUMO scenario of ``sumocfg`` into the scenario folder ``out_dir`` (must be new or empty).

    begin / end [s]: override the config's time window (as ``sumo --begin/--end`` would). Without them:
    the config's, else begin 0 and end = the latest departure in the route files (3600 s if none is found).
    Raises ValueError (one line) on a missing or malformed config, a missing or malformed file it names,
    or a scenario SUMO refuses (with SUMO's reason); nothing is written then.
    """
    cfg = Path(sumocfg).absolute()
    check_utf8_path(cfg)  # SUMO takes UTF-8 paths only
    check_utf8_path(Path(out_dir).absolute())
    pc = parse_sumocfg(cfg)
    reason = _sumo_refusal(["-c", str(cfg), "--save-configuration", "{tmp}/parsed.sumocfg"])
    if reason is not None:
        raise ValueError(f"{cfg}: SUMO refuses the config: {reason}")
    files = _collect(cfg, pc)
    _place(cfg, files)
    last_depart = max([f.last_depart for f in files.values()] or [-1.0])

    def _time(key: str, given: float | None, fallback: float) -> float:
        if given is not None:
            return float(given)
        if key in pc.time and pc.time[key]:
            try:
                t = _seconds(pc.time[key])
            except ValueError:
                raise ValueError(f"{cfg}: <time><{key} value={pc.time[key]!r}>: expected seconds or "
                                 f"h:m:s") from None
            if not (key == "end" and t < 0):  # end -1: SUMO's "until the demand is done"
                return t
        return fallback

    t_begin = _time("begin", begin, 0.0)
    t_end = _time("end", end, last_depart if last_depart > t_begin else 3600.0)
    if not t_end > t_begin:
        raise ValueError(f"--end: expected a time after begin {t_begin} s, got {t_end}")
    name = name or _default_name(cfg)
    out = Path(out_dir).absolute()
    disabled: list[str] = []
    relinked: list[str] = []
    with StagingDir(out) as tmp:
        for f in files.values():
            redirected, changed = _copy(f, files, tmp)
            if redirected:
                disabled.append(f.dest)
            if changed:
                relinked.append(f.dest)
        dests = {opt: [files[src].dest for _, src in entries] for opt, entries in pc.files.items()}
        extra = [(sumo_options()[opt][1], opt, ",".join(d)) for opt, d in dests.items()
                 if d and opt not in ("net-file", "route-files", "additional-files")]
        write_sumocfg(tmp, dests["net-file"][0], dests["route-files"], dests["additional-files"], t_begin,
                      t_end, pc.kept + extra)
        reason = _sumo_refusal(["-c", str(tmp / SUMOCFG), "--end", repr(t_begin + 1.0), "--route-steps", "0",
                                "--no-step-log", "true", "--duration-log.disable", "true",
                                "--no-warnings", "true"])
        if reason is not None:
            for f in sorted(files.values(), key=lambda f: -len(f.dest)):
                reason = reason.replace(str(tmp / f.dest), str(f.src))
            raise ValueError(f"{cfg}: SUMO refuses the scenario: {reason.replace(str(tmp), str(out))}")
        params: dict[str, Any] = {
            "source": str(cfg),
            "kept_options": [f"{s}.{o}={v}" for s, o, v in pc.kept],
            "dropped_options": pc.dropped,
            "outputs_disabled": disabled,
            "references_rewritten": relinked,
            "relocated": {f.dest: str(f.src) for f in files.values() if f.dest.startswith("ext/")},
        }
        write_manifest(tmp, name=name, family="imported", seed=0, split="test", begin=t_begin, end=t_end,
                       params=params)
    return Path(out_dir)


_DATA = Path(__file__).parent / "data"


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in ``sumo_scenarios/data/``."""
    return sorted(p.name for p in _DATA.iterdir() if p.is_dir()) if _DATA.is_dir() else []


def builtin_scenario_cfg(name: str) -> Path:
    """The ``.sumocfg`` of a scenario shipped in ``sumo_scenarios/data/`` (e.g. "bologna-pasubio")."""
    data = _DATA
    known = builtin_names()
    if name not in known:
        raise ValueError(f"builtin scenario: expected one of {known}, got {name!r}")
    cfgs = sorted((data / name).glob("*.sumocfg"))
    if len(cfgs) != 1:
        raise ValueError(f"{data / name}: expected one .sumocfg, found {len(cfgs)}")
    return cfgs[0]


__all__ = ["builtin_names", "builtin_scenario_cfg", "import_scenario", "parse_sumocfg", "sumo_options"]
