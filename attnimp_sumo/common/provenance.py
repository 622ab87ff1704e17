"""What every shipped checkpoint was trained on, and the checks of the benchmark protocol.

``attnimp_sumo/checkpoints/PROVENANCE.json`` records per shipped checkpoint its file's sha256, a line
on its data, and the network hashes (``sumo_scenarios.networks``) of every map it was trained and
validated on. A study refuses, before anything runs, to evaluate a run whose network is one a checkpoint
it scores was trained on, or one that its own train runs use (:func:`check_study_networks`, called by
``attnimp_sumo.pipeline``); a study records the sha256 of every checkpoint file it scores, and a rerun
of the study (its report included) with a checkpoint file whose sha256 differs is refused, naming both
(:func:`check_recorded_checkpoints`). Neither torch nor libsumo: the checks read JSON, TOML and file bytes.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from attnimp_sumo.common.files import sha256_file

PROVENANCE = Path(__file__).resolve().parents[1] / "checkpoints" / "PROVENANCE.json"


def read_provenance(path: str | Path = PROVENANCE) -> dict[str, dict[str, Any]]:
    """{checkpoint name: record} of the provenance file; a malformed file is one line naming it."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{p}: no checkpoint provenance file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or data.get("format") != "attnimp-provenance" or data.get("version") != 1:
        raise ValueError(f"{p}: not an attnimp-provenance file of version 1")
    recs = data.get("checkpoints")
    if not isinstance(recs, dict):
        raise ValueError(f"{p}: expected a 'checkpoints' table")
    for name, r in recs.items():
        for key in ("file", "sha256", "training_networks", "validation_networks"):
            if key not in r:
                raise ValueError(f"{p}: checkpoint {name!r} has no {key!r}")
    return recs


def record_for(checkpoint: str | Path, path: str | Path = PROVENANCE) -> tuple[str, dict[str, Any]] | None:
    """(name, record) of the shipped checkpoint whose file has ``checkpoint``'s sha256 (a copy of a shipped
    file is recognised wherever it lies), or None for a checkpoint the provenance file does not know."""
    sha = sha256_file(Path(checkpoint))
    for name, r in read_provenance(path).items():
        if r["sha256"] == sha:
            return name, r
    return None


def network_clashes(runs: Iterable[dict[str, Any]], checkpoints: Iterable[str | Path],
                    provenance: str | Path = PROVENANCE) -> list[str]:
    """One line per clash: an evaluated run (name, split, net_sha256) whose network a checkpoint (a path)
    was trained on, or whose network a train run of the same study uses."""
    runs = list(runs)
    out: list[str] = []
    train = {}
    for r in runs:
        if r["split"] == "train":
            train.setdefault(r["net_sha256"], r)
    for r in runs:
        t = train.get(r["net_sha256"])
        if r["split"] != "train" and t is not None:
            out.append(f"{r['split']} run {r['name']} has the network of train run {t['name']} "
                       f"(net sha256 {r['net_sha256'][:12]})")
    for c in checkpoints:
        found = record_for(c, provenance)
        if found is None:
            continue
        name, rec = found
        trained = set(rec["training_networks"])
        for r in runs:
            if r["split"] != "train" and r["net_sha256"] in trained:
                out.append(f"{r['split']} run {r['name']} runs on a network checkpoint {name} ({c}) was trained on "
                           f"(net sha256 {r['net_sha256'][:12]})")
    return out


def checkpoint_shas(checkpoints: dict[str, Path]) -> dict[str, str]:
    """{name: sha256 of the file} for a study's record."""
    return {name: sha256_file(p) for name, p in checkpoints.items()}


def check_recorded_checkpoints(recorded: dict[str, str], now: dict[str, str], where: str) -> None:
    """Refuse a study folder whose recorded checkpoint sha256 differs from the file given now."""
    for name, sha in now.items():
        old = recorded.get(name)
        if old is not None and old != sha:
            raise ValueError(f"{where}: checkpoint {name} was recorded with sha256 {old[:12]}… but the file given "
                             f"now has sha256 {sha[:12]}…; its scores and report belong to the recorded file "
                             f"(use another --out, or the recorded checkpoint)")
