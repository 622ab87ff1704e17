"""Running SUMO's command-line tools reproducibly: binaries, environment, header stripping, hashes.

SUMO tools write a header comment holding the date, the options and absolute paths. The generators run
every tool inside a temporary folder with relative file names and then strip those comments, so that
the same family, parameters and seed give byte-identical files whatever the output folder.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path


@functools.cache
def sumo_home() -> Path:
    """SUMO_HOME of the installed ``eclipse-sumo`` package (never read from the user's environment)."""
    import sumo  # the eclipse-sumo wheel

    return Path(sumo.SUMO_HOME)


def binary(name: str) -> str:
    """Path of a SUMO binary (``netgenerate``, ``netconvert``, ``duarouter``, ``sumo``)."""
    p = sumo_home() / "bin" / name
    if not p.is_file():
        raise RuntimeError(f"SUMO binary {p} not found (is the eclipse-sumo package installed?)")
    return str(p)


def tool_env() -> dict[str, str]:
    """The environment of a SUMO subprocess: SUMO_HOME from the installed package."""
    env = dict(os.environ)
    env["SUMO_HOME"] = str(sumo_home())
    return env


@functools.cache
def sumo_version() -> str:
    """The SUMO version of the ``sumo`` binary, e.g. ``"1.28.0"``."""
    out = subprocess.run([binary("sumo"), "--version"], capture_output=True, text=True, env=tool_env()).stdout
    m = re.search(r"Version\s+v?([0-9][0-9A-Za-z.+_-]*)", out) or re.search(r"sumo\s+([0-9][0-9.]+)", out)
    return m.group(1) if m else "unknown"


def run(args: Sequence[str], cwd: Path, what: str) -> None:
    """Run a SUMO tool in ``cwd``; a failure raises RuntimeError with the tool's last error line."""
    proc = subprocess.run(list(args), cwd=cwd, capture_output=True, text=True, env=tool_env())
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines() if ln.strip()]
        errs = [ln for ln in lines if ln.startswith("Error")] or [ln for ln in lines if "rror" in ln] or lines
        raise RuntimeError(f"{what} failed (exit {proc.returncode}): {errs[0] if errs else 'no output'}")


def run_python_tool(tool: str, args: Sequence[str], cwd: Path, what: str) -> None:
    """Run ``tools/<tool>`` of SUMO with this Python interpreter."""
    run([sys.executable, str(sumo_home() / "tools" / tool), *args], cwd, what)


_LEADING = re.compile(rb"\A(\s*<\?xml[^>]*\?>)?((?:\s*<!--.*?-->)*)\s*", re.S)


def strip_header_comments(path: Path) -> None:
    """Remove the comments before the root element of an XML file (SUMO's date/options/paths header)."""
    data = path.read_bytes()
    m = _LEADING.match(data)
    if not m or not m.group(2):
        return
    decl = m.group(1) or b""
    rest = data[m.end():]
    path.write_bytes((decl.strip() + b"\n\n" if decl else b"") + rest)


def sumo_errors(text: str) -> str:
    """SUMO's error messages in ``text`` (what it printed), continuation lines included, as one line."""
    lines, keep = [], False
    for line in text.splitlines():
        if line.startswith("Error:"):
            keep = True
            msg = line[len("Error:"):].strip()
            if msg and msg != "Could not parse commandline options.":
                lines.append(msg)
        elif keep and line.startswith(" "):
            lines.append(line.strip())
        else:
            keep = False
    return " ".join(lines)
