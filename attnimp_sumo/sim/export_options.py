"""The SUMO side of an exported branch, as text: the options of the simulation's command and of its
``.sumocfg`` (which to keep, in which section) and deterministic drivers (``sigma = 0``) in vType XML
(:func:`zero_sigma`)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from attnimp_sumo.sim import session as simmod

# ------------------------------------------------------------------------------------ the SUMO options

# Options a branch config never carries: outputs and logs (it writes nothing), what the export sets itself.
_DROP = re.compile(r"^(configuration-file|begin|end|load-state(\..*)?|save-state\..*|save-configuration(\..*)?|"
                   r"save-template(\..*)?|save-schema|output-prefix|log|log-file|message-log|error-log|"
                   r"netstate-dump(\..*)?|.*-output(\..*)?|.*\.output)$")
_SECTION_ORDER = ("input", "time", "processing", "routing", "report", "random_number")


def command_options(command: Sequence[str]) -> list[tuple[str, str]]:
    """``--name value`` pairs of a SUMO command line (``sumo -c FILE`` skipped; a flag alone is "true")."""
    out: list[tuple[str, str]] = []
    toks = list(command[1:])
    i = 0
    while i < len(toks):
        t = toks[i]
        if t in ("-c", "--configuration-file"):
            i += 2
            continue
        if not t.startswith("--"):
            raise ValueError(f"SUMO command line: {t!r} is not a long option (--name value); write [sim] "
                             f"extra_args with long option names")
        name, eq, val = t[2:].partition("=")
        if not eq:
            if i + 1 < len(toks) and not toks[i + 1].startswith("--"):
                val = toks[i + 1]
                i += 1
            else:
                val = "true"
        out.append((name, val))
        i += 1
    return out


def _config_options(sumocfg: Path) -> list[tuple[str, str, str]]:
    """(section, name, value) of every option of a .sumocfg, in file order."""
    root = simmod.read_sumocfg(sumocfg)
    out = []
    for sec in root:
        if not isinstance(sec.tag, str):
            continue
        if "value" in sec.attrib:
            out.append(("processing", sec.tag, sec.get("value", "")))
        for el in sec.iter():
            if el is not sec and isinstance(el.tag, str) and "value" in el.attrib:
                out.append((sec.tag, el.tag, el.get("value", "")))
    return out


def _option_section(name: str) -> str:
    """The section of a SUMO option in SUMO's own template (``importer.sumo_options``), else processing."""
    from sumo_scenarios.importer import sumo_options

    return sumo_options().get(name, (name, "processing", ""))[1]


def _is_input_file(section: str, name: str) -> bool:
    return name in ("net-file", "route-files", "additional-files", "weight-files") or (
        section == "input" and (name.endswith("-file") or name.endswith("-files")))


# ------------------------------------------------------------------------- deterministic drivers in XML

_TAG = r"(?:[^>\"']|\"[^\"]*\"|'[^']*')*"
_VTYPE = re.compile(rf"<vType\b{_TAG}>")
_CF_CHILD = re.compile(rf"<carFollowing-[A-Za-z0-9]+\b{_TAG}>")
_SIGMA = re.compile(r"(\ssigma\s*=\s*)(\"[^\"]*\"|'[^']*')")
_CF_MODEL = re.compile(r"\scarFollowModel\s*=\s*[\"']([^\"']*)[\"']")
# Car-following models whose sigma is the driver imperfection libsumo's setImperfection sets (Krauss family).
_KRAUSS = ("", "Krauss", "KraussOrig1", "KraussPS", "KraussX", "SKOrig")


def zero_sigma(text: str) -> tuple[str, int]:
    """``text`` (a route or additional file) with sigma="0" on every vType (and carFollowing-* child) that
    has a sigma or uses a Krauss-family model; returns the text and how many tags changed."""
    count = 0

    def fix(tag: str, may_add: bool) -> str:
        nonlocal count
        if _SIGMA.search(tag):
            new = _SIGMA.sub(r'\g<1>"0"', tag)
        elif may_add:
            m = _CF_MODEL.search(tag)
            if (m.group(1) if m else "") not in _KRAUSS:
                return tag
            head = tag.index("vType") + len("vType")
            new = tag[:head] + ' sigma="0"' + tag[head:]
        else:
            return tag
        count += new != tag
        return new

    text = _VTYPE.sub(lambda m: fix(m.group(0), True), text)
    text = _CF_CHILD.sub(lambda m: fix(m.group(0), False), text)
    return text, count
