"""Bring your own predictor or scorer: the Python entry point to an ``attnimp export-av2`` folder.

A **Scorer** gets one exported factual scenario and returns an importance per non-focal track (higher = more
important); a **Predictor** gets any exported scenario and returns the focal track's K future trajectories
(K, F, 2) in the map's frame with K probabilities. Both see only what the exported files hold
(:class:`ExportedScenario`: the Argoverse 2 scenario rows and the map JSON), so code written for Argoverse 2
runs on them. :func:`run` applies one to every scenario and writes the external-results table that
``attnimp report --external FILE --export DIR`` reads (docs/av2.md). Neither torch nor libsumo.

An object is named by ``module:attribute`` (``my_pkg.models:predictor``) or ``path/to/file.py:attribute``
(:func:`load_object`); the attribute may be a class or factory, called without arguments. ``attnimp
run-external EXPORT_DIR --model SPEC --out FILE`` is the same from the shell.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.files import atomic_write_bytes


@dataclasses.dataclass(frozen=True)
class ExportedScenario:
    """One exported scenario as its files hold it.

    tracks: the scenario Parquet's rows (Argoverse 2 columns: track_id, timestep, observed, position_x/_y,
    heading, velocity_x/_y, object_type, object_category, ...); map: the map JSON (lane_segments,
    pedestrian_crossings, drivable_areas); kind: factual | remove_noncausal | remove_causal | loo.
    """

    scenario_id: str
    kind: str
    folder: Path
    tracks: pd.DataFrame
    focal_track_id: str
    history_steps: int
    future_steps: int

    @property
    def map(self) -> dict[str, Any]:
        return json.loads((self.folder / f"log_map_archive_{self.scenario_id}.json").read_text())

    def observed(self) -> pd.DataFrame:
        """The history rows only (what a predictor may read)."""
        return self.tracks[self.tracks["observed"]]

    def other_track_ids(self) -> list[str]:
        """Every track but the focal one (what a scorer scores), in file order."""
        ids = self.tracks["track_id"].astype(str)
        return list(dict.fromkeys(ids[ids != self.focal_track_id]))


@runtime_checkable
class Scorer(Protocol):
    """``name`` (the ``score_<name>`` column) and ``score(scenario) -> {track_id: importance}``."""

    name: str

    def score(self, scenario: ExportedScenario) -> Mapping[str, float]: ...


@runtime_checkable
class Predictor(Protocol):
    """``name`` and ``predict(scenario) -> (trajectories (K, F, 2) [m] map frame, probabilities (K,))``."""

    name: str

    def predict(self, scenario: ExportedScenario) -> tuple[np.ndarray, np.ndarray]: ...


def scenarios(export: str | Path, kinds: Sequence[str] | None = None) -> Iterator[ExportedScenario]:
    """Every scenario of an export folder (of ``kinds`` when given), in index order."""
    root = Path(export)
    if not (root / "index.parquet").is_file():
        raise ValueError(f"{root}: not an export-av2 folder (no index.parquet)")
    index = pd.read_parquet(root / "index.parquet")
    for r in index.itertuples():
        if kinds is not None and r.kind not in kinds:
            continue
        d = root / "scenarios" / r.scenario_id
        tracks = pd.read_parquet(d / f"scenario_{r.scenario_id}.parquet")
        n = int(tracks["num_timestamps"].iloc[0])
        h = int(tracks.loc[tracks["observed"], "timestep"].max()) + 1
        yield ExportedScenario(str(r.scenario_id), str(r.kind), d, tracks, str(tracks["focal_track_id"].iloc[0]), h, n - h)


def load_object(spec: str) -> Any:
    """``module:attribute`` or ``file.py:attribute`` -> the object (a class or argument-free factory is called).
    One ValueError line when it cannot be found or is neither a Scorer nor a Predictor."""
    mod_name, sep, attr = spec.rpartition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"{spec!r}: expected module:attribute or path/to/file.py:attribute")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name)
            if not path.is_file():
                raise ValueError(f"{spec!r}: {path} not found")
            s = importlib.util.spec_from_file_location(f"attnimp_external_{path.stem}", path)
            mod = importlib.util.module_from_spec(s)
            sys.modules[s.name] = mod
            s.loader.exec_module(mod)
        else:
            mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise ValueError(f"{spec!r}: cannot import {mod_name} ({e})") from None
    if not hasattr(mod, attr):
        raise ValueError(f"{spec!r}: {mod_name} has no attribute {attr!r}")
    obj = getattr(mod, attr)
    if isinstance(obj, type) or (callable(obj) and not isinstance(obj, Scorer | Predictor)):
        obj = obj()
    if not isinstance(obj, Scorer | Predictor):
        raise ValueError(f"{spec!r}: neither a Scorer (name, score) nor a Predictor (name, predict)")
    return obj


def run(export: str | Path, obj: Scorer | Predictor, out: str | Path) -> int:
    """Apply a scorer (to the factual scenarios) or a predictor (to every scenario) and write its external
    table to ``out`` (.parquet or .csv); returns the rows written. A wrong shape is one ValueError line."""
    name = str(obj.name)
    if isinstance(obj, Predictor):
        rows: dict[str, list] = {k: [] for k in schemas.EXTERNAL_PREDICTIONS.names}
        for sc in scenarios(export):
            traj, prob = obj.predict(sc)
            traj, prob = np.asarray(traj, np.float64), np.asarray(prob, np.float64).reshape(-1)
            if traj.ndim != 3 or traj.shape[1:] != (sc.future_steps, 2) or len(prob) != len(traj):
                raise ValueError(f"{name}: predict({sc.scenario_id}) returned trajectories {traj.shape} and "
                                 f"probabilities {prob.shape}; expected (K, {sc.future_steps}, 2) and (K,)")
            for k in range(len(traj)):
                for key, v in (("scenario_id", sc.scenario_id), ("predictor", name), ("mode", k),
                               ("probability", float(prob[k])), ("x", traj[k, :, 0].tolist()),
                               ("y", traj[k, :, 1].tolist())):
                    rows[key].append(v)
        table = pa.table(rows, schema=schemas.EXTERNAL_PREDICTIONS)
    else:
        recs = []
        for sc in scenarios(export, kinds=("factual",)):
            got = obj.score(sc)
            for t in sc.other_track_ids():
                if t not in got:
                    raise ValueError(f"{name}: score({sc.scenario_id}) has no score for track {t!r}")
                recs.append({"scenario_id": sc.scenario_id, "track_id": t, f"score_{name}": float(got[t])})
        table = pa.Table.from_pandas(pd.DataFrame(recs), preserve_index=False)
    out = Path(out)
    if out.suffix.lower() == ".csv":
        df = table.to_pandas()
        for c in ("x", "y"):
            if c in df:
                df[c] = df[c].map(lambda v: " ".join(repr(float(x)) for x in v))
        atomic_write_bytes(out, df.to_csv(index=False).encode())
    else:
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        atomic_write_bytes(out, sink.getvalue().to_pybytes())
    return table.num_rows
