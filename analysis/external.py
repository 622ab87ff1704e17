"""External results (``attnimp report --external FILE... --export EXPORT_DIR``): anyone's scorer or predictor,
keyed by the ids of an ``attnimp export-av2`` folder (docs/av2.md; the contract is
``attnimp_sumo.common.schemas.EXTERNAL_*``). Reads files only.

A file is a **scores table** (scenario_id of a factual scenario, track_id, one or more ``score_<name>``
columns: higher = more important) or a **predictions table** (scenario_id of any exported scenario,
predictor, mode, probability, x, y: the focal track's K future trajectories in the map's frame). Parquet or
CSV (in a CSV, x and y are space-separated numbers). Every problem is one ValueError line naming the file
and the row (1-based, after the header): an unknown scenario or track id, a missing column, a NaN, a
duplicate row, a trajectory of the wrong length.

External scores join the report's agents on (scene, vehicle), so an external scorer appears in every scorer
table beside the shipped ones; predictions feed :mod:`analysis.robustness`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from attnimp_sumo.common import schemas


@dataclasses.dataclass(frozen=True)
class Export:
    """An export folder's index, labels, and the focal track's true future per scenario (world frame)."""

    path: Path
    index: pd.DataFrame
    labels: pd.DataFrame
    future_steps: int

    def future(self, scenario_id: str) -> tuple[np.ndarray, np.ndarray]:
        """(F, 2) true future of the focal track (NaN where it is absent) and the valid mask."""
        return _focal_future(self.path, scenario_id, self.future_steps)


def _focal_future(root: Path, sid: str, f: int) -> tuple[np.ndarray, np.ndarray]:
    df = pd.read_parquet(root / "scenarios" / sid / f"scenario_{sid}.parquet",
                         columns=["track_id", "timestep", "observed", "position_x", "position_y", "focal_track_id",
                                  "num_timestamps"])
    focal = df[df["track_id"] == df["focal_track_id"].iloc[0]]
    h = int(df["num_timestamps"].iloc[0]) - f
    xy = np.full((f, 2), np.nan)
    fut = focal[focal["timestep"] >= h]
    xy[fut["timestep"].to_numpy() - h] = fut[["position_x", "position_y"]].to_numpy(np.float64)
    return xy, np.isfinite(xy[:, 0])


def read_export(path: str | Path) -> Export:
    p = Path(path)
    for f in ("index.parquet", "labels.parquet"):
        if not (p / f).is_file():
            raise ValueError(f"{p}: not an export-av2 folder (no {f}; made by `attnimp export-av2`)")
    index = pd.read_parquet(p / "index.parquet")
    schemas.require(index.columns, schemas.AV2_INDEX.names, p / "index.parquet")
    labels = pd.read_parquet(p / "labels.parquet")
    first = str(index["scenario_id"].iloc[0])
    n = int(pd.read_parquet(p / "scenarios" / first / f"scenario_{first}.parquet",
                            columns=["num_timestamps"])["num_timestamps"].iloc[0])
    obs = pd.read_parquet(p / "scenarios" / first / f"scenario_{first}.parquet", columns=["timestep", "observed"])
    h = int(obs.loc[obs["observed"], "timestep"].max()) + 1
    return Export(p, index, labels, n - h)


def _read_table(p: Path) -> pd.DataFrame:
    if not p.is_file():
        raise ValueError(f"{p}: external results file not found")
    try:
        return pd.read_csv(p) if p.suffix.lower() == ".csv" else pd.read_parquet(p)
    except Exception as e:  # noqa: BLE001 - any reader error is the user's file
        raise ValueError(f"{p}: cannot read ({type(e).__name__}); expected Parquet or CSV") from None


def _row(i: int) -> str:
    return f"row {i + 1}"


def _no_nan(df: pd.DataFrame, cols: list[str], p: Path) -> None:
    for c in cols:
        v = pd.to_numeric(df[c], errors="coerce").to_numpy(np.float64)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise ValueError(f"{p}: {_row(int(bad[0]))}: {c} is {df[c].iloc[bad[0]]!r} (NaN or not a number; "
                             f"{bad.size} row(s) like it)")


def _dupes(df: pd.DataFrame, keys: list[str], p: Path) -> None:
    d = np.flatnonzero(df.duplicated(keys).to_numpy())
    if d.size:
        r = df.iloc[d[0]]
        raise ValueError(f"{p}: {_row(int(d[0]))}: duplicate row for {', '.join(f'{k} {r[k]!r}' for k in keys)}")


def read_scores(p: Path, df: pd.DataFrame, ex: Export) -> pd.DataFrame:
    """A checked scores table: scenario_id, track_id, score_* (floats)."""
    score_cols = [c for c in df.columns if str(c).startswith("score_")]
    missing = [c for c in schemas.EXTERNAL_SCORES_REQUIRED if c not in df.columns]
    if missing or not score_cols:
        raise ValueError(f"{p}: missing column(s) {missing + ([] if score_cols else ['score_<name>'])}; a scores "
                         f"table has scenario_id, track_id and score_<name> columns")
    df = df.assign(scenario_id=df["scenario_id"].astype(str), track_id=df["track_id"].astype(str))
    factual = set(ex.index.loc[ex.index["kind"] == "factual", "scenario_id"].astype(str))
    known = set(ex.index["scenario_id"].astype(str))
    for i, s in enumerate(df["scenario_id"]):
        if s not in factual:
            why = "a perturbation scenario: score the factual one" if s in known else "not in the export's index.parquet"
            raise ValueError(f"{p}: {_row(i)}: unknown scenario_id {s!r} ({why})")
    tracks = set(zip(ex.labels["scenario_id"].astype(str), ex.labels["track_id"].astype(str), strict=True))
    for i, (s, t) in enumerate(zip(df["scenario_id"], df["track_id"], strict=True)):
        if (s, t) not in tracks:
            raise ValueError(f"{p}: {_row(i)}: unknown track_id {t!r} of scenario {s!r} (not a non-focal track there)")
    _no_nan(df, score_cols, p)
    _dupes(df, ["scenario_id", "track_id"], p)
    return df[["scenario_id", "track_id", *score_cols]].assign(**{c: pd.to_numeric(df[c]).astype(float)
                                                                 for c in score_cols})


def _as_list(v: object) -> list[float] | None:
    if isinstance(v, str):
        try:
            return [float(x) for x in v.replace(",", " ").replace(";", " ").split()]
        except ValueError:
            return None
    if v is None or np.ndim(v) == 0:
        return None
    return [float(x) for x in np.asarray(v, dtype=np.float64)]


def read_predictions(p: Path, df: pd.DataFrame, ex: Export) -> pd.DataFrame:
    """A checked predictions table: scenario_id, predictor, mode, probability, x, y (arrays of F floats)."""
    need = list(schemas.EXTERNAL_PREDICTIONS.names)
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; a predictions table has {', '.join(need)}")
    df = df.assign(scenario_id=df["scenario_id"].astype(str), predictor=df["predictor"].astype(str))
    known = set(ex.index["scenario_id"].astype(str))
    for i, s in enumerate(df["scenario_id"]):
        if s not in known:
            raise ValueError(f"{p}: {_row(i)}: unknown scenario_id {s!r} (not in {ex.path / 'index.parquet'})")
    _no_nan(df, ["mode", "probability"], p)
    xs, ys = [], []
    for i, (x, y) in enumerate(zip(df["x"], df["y"], strict=True)):
        lx, ly = _as_list(x), _as_list(y)
        for name, v in (("x", lx), ("y", ly)):
            if v is None or len(v) != ex.future_steps:
                raise ValueError(f"{p}: {_row(i)}: {name} must hold {ex.future_steps} numbers (the future timesteps), "
                                 f"got {0 if v is None else len(v)}")
            if not np.isfinite(v).all():
                raise ValueError(f"{p}: {_row(i)}: {name} holds NaN or infinite values")
        xs.append(np.asarray(lx))
        ys.append(np.asarray(ly))
    if (pd.to_numeric(df["probability"]) < 0).any():
        i = int(np.flatnonzero(pd.to_numeric(df["probability"]).to_numpy() < 0)[0])
        raise ValueError(f"{p}: {_row(i)}: probability {df['probability'].iloc[i]} is negative")
    df = df.assign(mode=pd.to_numeric(df["mode"]).astype(int), probability=pd.to_numeric(df["probability"]).astype(float),
                   x=xs, y=ys)
    _dupes(df, ["scenario_id", "predictor", "mode"], p)
    return df[need]


@dataclasses.dataclass(frozen=True)
class External:
    export: Export
    scores: pd.DataFrame  # scenario_id, track_id, score_* (+ scene_id, agent_id)
    predictions: pd.DataFrame  # the predictions rows of every file
    files: tuple[str, ...]


def read_external(paths: list[str | Path], export: str | Path) -> External:
    """Read and check every external file against the export folder."""
    ex = read_export(export)
    scores, preds = [], []
    for raw in paths:
        p = Path(raw)
        df = _read_table(p)
        if df.empty:
            raise ValueError(f"{p}: holds no rows")
        if "predictor" in df.columns or "mode" in df.columns:
            preds.append(read_predictions(p, df, ex))
        else:
            scores.append(read_scores(p, df, ex))
    sc = pd.DataFrame(columns=["scenario_id", "track_id"])
    for s in scores:
        clash = [c for c in s.columns if c.startswith("score_") and c in sc.columns]
        if clash:
            sc_dup = sc.merge(s[["scenario_id", "track_id"]], on=["scenario_id", "track_id"])
            if len(sc_dup):
                raise ValueError(f"{paths[0]}: {clash[0]} is given by two external files for the same tracks")
        sc = s if sc.empty else sc.merge(s, on=["scenario_id", "track_id"], how="outer")
    if len(sc):
        fact = ex.index[ex.index["kind"] == "factual"].set_index("scenario_id")["scene_id"]
        sc = sc.assign(scene_id=sc["scenario_id"].map(fact), agent_id=sc["track_id"])
    pr = pd.concat(preds, ignore_index=True) if preds else pd.DataFrame(columns=list(schemas.EXTERNAL_PREDICTIONS.names))
    dup = pr.duplicated(["scenario_id", "predictor", "mode"])
    if dup.any():
        r = pr[dup].iloc[0]
        raise ValueError(f"predictor {r['predictor']!r} gives scenario {r['scenario_id']!r} mode {r['mode']} in two "
                         f"external files")
    return External(ex, sc, pr, tuple(str(p) for p in paths))


def add_scores(agents: pd.DataFrame, ext: External) -> tuple[pd.DataFrame, list[str]]:
    """The report's agents with the external score_* columns joined on (scene, vehicle); notes on coverage."""
    cols = [c for c in ext.scores.columns if c.startswith("score_")]
    if not cols:
        return agents, []
    shipped = [c for c in cols if c in agents.columns]
    if shipped:
        raise ValueError(f"{ext.files[0]}: {shipped[0]} is the name of a shipped scorer; rename the external one "
                         f"(e.g. score_my_{shipped[0][6:]})")
    out = agents.merge(ext.scores[["scene_id", "agent_id", *cols]], on=["scene_id", "agent_id"], how="left")
    notes = []
    for c in cols:
        n = int(out[c].notna().sum())
        notes.append(f"External scorer {c[6:]} ({', '.join(ext.files)}): {n} of {len(out)} scored agents covered.")
    return out, notes
