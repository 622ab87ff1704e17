"""Network identity: which map a scenario runs on, and a registry of every suite preset's maps.

A scenario's *network hash* is the sha256 of its ``.net.xml`` as generated (header comments stripped,
so the same family, parameters, density and seed give the same hash in any folder; an imported
scenario's net is hashed as its bytes, gunzipped if it is gzipped). Two runs on the same network are on
the same map, whatever their demand or seed.

``networks.json`` beside this module records, for every suite preset, each entry's network hash
(``attnimp scenarios networks --write`` rebuilds it from the generators; ``--check`` regenerates and
compares). The benchmark protocol rests on it: :func:`check_tiers_disjoint` refuses a set of runs
whose train, val and test tiers share a network, naming both runs.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from . import _sumo
from .families import FAMILIES, resolve_params

REGISTRY = Path(__file__).parent / "networks.json"
TIERS = ("train", "val", "test")


def network_sha256(family: str, seed: int, density: str = "medium", params: dict[str, Any] | None = None) -> str:
    """The network hash of ``generate(family, seed, ..., density, **params)`` without generating demand."""
    fam = FAMILIES[family]
    p = resolve_params(fam, params or {}, density)
    with tempfile.TemporaryDirectory(prefix="attnimp-net-") as d:
        net = Path(d) / fam.build(p, seed, Path(d))
        _sumo.strip_header_comments(net)
        return hashlib.sha256(net.read_bytes()).hexdigest()


def file_network_sha256(net_file: str | Path) -> str:
    """The network hash of a ``.net.xml`` (or ``.net.xml.gz``) file: the sha256 of its XML bytes."""
    p = Path(net_file)
    with open(p, "rb") as fh:
        head = fh.read(2)
    opener = gzip.open if head == b"\x1f\x8b" else open
    h = hashlib.sha256()
    with opener(p, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def preset_rows(preset: str, progress: bool = False) -> list[dict[str, Any]]:
    """Every entry of suite preset ``preset`` with its network hash (builds each network once)."""
    from .suites import PRESETS, _folder_name

    pre = PRESETS[preset]
    entries = list(pre.entries)
    it: Iterable = entries
    if progress:
        import sys

        from tqdm import tqdm

        it = tqdm(entries, desc=f"networks {preset}", unit="net", file=sys.stderr)
    rows, cache = [], {}
    for e in it:
        density = e.density or pre.density
        key = (e.family, e.seed, density)
        if key not in cache:
            cache[key] = network_sha256(e.family, e.seed, density)
        rows.append({"name": _folder_name(e), "family": e.family, "seed": e.seed, "split": e.split,
                     "density": density, "net_sha256": cache[key]})
    return rows


def read_registry(path: str | Path = REGISTRY) -> dict[str, list[dict[str, Any]]]:
    """{preset: rows} of the registry file (``networks.json``)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: no network registry (rebuild it with `attnimp scenarios networks --write`)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("presets"), dict):
        raise ValueError(f"{p}: expected an object with a 'presets' table")
    return data["presets"]


def write_registry(presets: dict[str, list[dict[str, Any]]], path: str | Path = REGISTRY) -> None:
    import os

    p = Path(path)
    text = json.dumps({"sumo_version": _sumo.sumo_version(), "presets": presets}, indent=1, sort_keys=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _pairs(rows: list[dict[str, Any]]) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    first: dict[str, dict[str, Any]] = {}
    for r in rows:
        seen = first.setdefault(r["net_sha256"], r)
        if seen is not r and seen["split"] != r["split"]:
            yield seen, r


def check_tiers_disjoint(rows: list[dict[str, Any]], what: str = "runs") -> None:
    """Refuse ``rows`` (each with name, split, net_sha256) whose tiers share a network: one line naming
    both runs and their tiers."""
    for a, b in _pairs(rows):
        raise ValueError(f"{what}: {b['split']} run {b['name']} has the network of {a['split']} run {a['name']} "
                         f"(net sha256 {a['net_sha256'][:12]}); a held-out tier must not share a map with another")
