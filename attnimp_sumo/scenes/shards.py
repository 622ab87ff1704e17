"""The scene dataset on disk: ``shard-NNNNN.npz`` files of concatenated scene arrays with offsets (numpy
only, loaded with ``allow_pickle=False``) and ``index.parquet`` (one row per scene: ``common.schemas.DATASET_INDEX``).

Written by :mod:`attnimp_sumo.scenes.dataset` (``attnimp dataset build``) and by ``attnimp cosim``; read by the
model side (train, evaluate, score) and the report's gallery.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from attnimp_sumo.common import schemas
from attnimp_sumo.common.scene import AGENT_FIELDS as _AGENT_FIELDS
from attnimp_sumo.common.scene import NODE_FIELDS as _NODE_FIELDS
from attnimp_sumo.common.scene import Scene

SHARD_FORMAT = 1
_STR_FIELDS = {"agent_ids", "agent_lane", "node_lane"}


def _offsets(sizes: Sequence[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def _strings(a: np.ndarray) -> np.ndarray:
    """Object str array -> fixed-width unicode (storable without pickle)."""
    return np.asarray(a, dtype=str) if len(a) else np.zeros(0, dtype="<U1")


def shard_bytes(scenes: Sequence[Scene]) -> bytes:
    """Scenes -> one ``.npz`` payload: every field concatenated over scenes, with offsets."""
    import io

    if not scenes:
        raise ValueError("shard_bytes: no scenes")
    scales = sorted(scenes[0].suc_edges)
    arrays: dict[str, np.ndarray] = {
        "format": np.array(SHARD_FORMAT), "scales": np.array(scales, dtype=np.int64),
        "scene_id": _strings(np.array([s.scene_id for s in scenes], dtype=object)),
        "scenario": _strings(np.array([s.scenario for s in scenes], dtype=object)),
        "ego_id": _strings(np.array([s.ego_id for s in scenes], dtype=object)),
        "seed": np.array([s.seed for s in scenes], dtype=np.int64),
        "t0": np.array([s.t0 for s in scenes], dtype=np.float64),
        "heading": np.array([s.heading for s in scenes], dtype=np.float64),
        "origin": np.stack([s.origin for s in scenes]).astype(np.float64),
        "agent_offsets": _offsets([s.num_agents for s in scenes]),
        "node_offsets": _offsets([s.num_nodes for s in scenes]),
    }
    for name in (*_AGENT_FIELDS, *_NODE_FIELDS):
        cat = np.concatenate([getattr(s, name) for s in scenes])
        arrays[name] = _strings(cat) if name in _STR_FIELDS else cat
    if any(sorted(s.suc_edges) != scales for s in scenes):
        raise ValueError("shard_bytes: scenes of one shard must share dilation scales")
    edge_sets = {f"suc_{k}": [s.suc_edges[k] for s in scenes] for k in scales}
    edge_sets["left"] = [s.left_edges for s in scenes]
    edge_sets["right"] = [s.right_edges for s in scenes]
    for key, es in edge_sets.items():
        arrays[key] = np.concatenate(es).astype(np.int32) if es else np.zeros((0, 2), np.int32)
        arrays[f"{key}_offsets"] = _offsets([e.shape[0] for e in es])
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def load_shard(path: str | Path) -> list[Scene]:
    """The scenes of one shard file (numpy arrays only: loaded with ``allow_pickle=False``)."""
    p = Path(path)
    try:
        z = np.load(p, allow_pickle=False)
        d = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{p}: not a readable scene shard ({e})") from None
    if int(d.get("format", -1)) != SHARD_FORMAT:
        raise ValueError(f"{p}: shard format {d.get('format')}, expected {SHARD_FORMAT}")
    for name in _STR_FIELDS:
        d[name] = d[name].astype(object)
    ao, no = d["agent_offsets"], d["node_offsets"]
    # node_tl_state / node_tl_since came later: a shard written before them loads with zeros
    if "node_tl_state" not in d and "hist_xy" in d:
        d["node_tl_state"] = np.zeros((int(no[-1]), d["hist_xy"].shape[1]), dtype=np.int8)
    if "node_tl_since" not in d:
        d["node_tl_since"] = np.zeros(int(no[-1]), dtype=np.float32)
    # hist_signals / hist_node likewise (zeros / -1: "not known")
    if "hist_signals" not in d and "hist_xy" in d:
        d["hist_signals"] = np.zeros(d["hist_xy"].shape[:2], dtype=np.int32)
    if "hist_node" not in d and "hist_xy" in d:
        d["hist_node"] = np.full(d["hist_xy"].shape[:2], -1, dtype=np.int64)
    scales = [int(k) for k in d["scales"]]
    n_scenes = d["scene_id"].shape[0]
    groups = [("agent_offsets", _AGENT_FIELDS), ("node_offsets", _NODE_FIELDS),
              *[(f"{k}_offsets", (k,)) for k in (*(f"suc_{s}" for s in scales), "left", "right")]]
    for off_key, fields in groups:
        off = d[off_key]
        if off.shape != (n_scenes + 1,) or off[0] != 0 or np.any(np.diff(off) < 0) or any(
                d[f].shape[0] != off[-1] for f in fields):
            raise ValueError(f"{p}: corrupt shard ({off_key} does not match its arrays)")

    def edges(key: str, i: int) -> np.ndarray:
        o = d[f"{key}_offsets"]
        return d[key][o[i]: o[i + 1]].astype(np.int64)

    out = []
    for i in range(n_scenes):
        a0, a1, n0, n1 = ao[i], ao[i + 1], no[i], no[i + 1]
        out.append(Scene(
            scene_id=str(d["scene_id"][i]), scenario=str(d["scenario"][i]), seed=int(d["seed"][i]),
            t0=float(d["t0"][i]), ego_id=str(d["ego_id"][i]), origin=d["origin"][i].copy(),
            heading=float(d["heading"][i]),
            **{f: d[f][a0:a1] for f in _AGENT_FIELDS}, **{f: d[f][n0:n1] for f in _NODE_FIELDS},
            suc_edges={k: edges(f"suc_{k}", i) for k in scales},
            left_edges=edges("left", i), right_edges=edges("right", i),
        ))
    return out


def read_index(path: str | Path) -> pd.DataFrame:
    """A dataset's ``index.parquet`` (one row per scene: scene_id, scenario, split, shard, ...)."""
    p = Path(path) / "index.parquet"
    if not p.is_file():
        raise ValueError(f"{Path(path)}: not a dataset folder (no index.parquet)")
    try:
        df = pd.read_parquet(p)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a file that is not Parquet
        raise ValueError(f"{p}: not a readable Parquet file ({type(e).__name__}); rebuild the dataset with "
                         f"`attnimp dataset build`") from None
    schemas.require(df.columns, ("scene_id", "scenario", "split", "shard", "num_agents", "num_nodes"), p,
                    "a damaged dataset index; rebuild the dataset with `attnimp dataset build`")
    return df


def dataset_features(path: str | Path) -> tuple[str, ...]:
    """The scene features (``common.scene.SCENE_FEATURES``) the dataset at ``path`` was built with: its
    config.toml's ``[dataset] features``; none for a dataset built before features were listed."""
    import tomllib

    p = Path(path) / "config.toml"
    if not p.is_file():
        return ()
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    return tuple(str(f) for f in data.get("dataset", {}).get("features", ()))


def _shards_of(path: str | Path, split: str | None) -> list[str]:
    idx = read_index(path)
    if split is not None:
        if split not in {"train", "val", "test"}:
            raise ValueError(f"split: expected train, val or test, got {split!r}")
        idx = idx[idx["split"] == split]
    return list(dict.fromkeys(idx["shard"]))


def iter_shards(path: str | Path, split: str | None = None) -> Iterator[list[Scene]]:
    """The dataset's scenes shard by shard (one list per shard), optionally of one split only."""
    for name in _shards_of(path, split):
        yield load_shard(Path(path) / name)


def detach(scene: Scene) -> Scene:
    """The scene with its own copies of every array: a loaded scene's arrays are views into its whole shard, so
    keeping a few scenes of many shards would keep all of them in memory."""
    def cp(v):  # noqa: ANN001, ANN202
        if isinstance(v, np.ndarray):
            return v.copy()
        if isinstance(v, dict):
            return {k: cp(x) for k, x in v.items()}
        return v
    return dataclasses.replace(scene, **{f.name: cp(getattr(scene, f.name)) for f in dataclasses.fields(scene)})


def load_dataset(path: str | Path, split: str | None = None) -> list[Scene]:
    """Every scene of the dataset at ``path`` (or of one ``split``: "train" | "val" | "test")."""
    return [s for shard in iter_shards(path, split) for s in shard]


# =================================================================================== dataset build
