"""``attnimp predict-av2``: a predictor checkpoint on every scenario of an ``attnimp export-av2`` folder, written
as the external predictions table (:data:`attnimp_sumo.common.schemas.EXTERNAL_PREDICTIONS`), so the shipped
predictors enter ``attnimp report --external`` exactly as anyone's predictor does.

The scenes are the export's own: the factual scenes from the study's dataset and the perturbation scenes from
``EXPORT/attnimp/branches`` (the same arrays the Argoverse 2 files were written from), matched by the
index's ``scene_id``. The ego's K trajectories go into the map's (world) frame; probabilities = softmax of the
mode logits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from attnimp_sumo.common import schemas
from attnimp_sumo.common.config import read_toml
from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.checkpoints import load_checkpoint

#: The scenario kinds of an export's index.parquet (docs/av2.md).
KINDS = ("factual", "remove_noncausal", "remove_causal", "loo")
#: What the robustness table reads: the shipped predictors' own deletion effects come from `attnimp score`.
ROBUSTNESS_KINDS = ("factual", "remove_noncausal", "remove_causal")


def export_scenes(export: str | Path, kinds: tuple[str, ...] = KINDS) -> tuple[pd.DataFrame, dict]:
    """(the export's index, {scene_id: Scene}) for every scenario of an export folder whose kind is in
    ``kinds``."""
    from attnimp_sumo.scenes.shards import load_dataset

    ex = Path(export)
    if not (ex / "index.parquet").is_file():
        raise ValueError(f"{ex}: not an export-av2 folder (no index.parquet)")
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"predict-av2 --kinds: unknown kind {bad[0]!r}; expected some of {', '.join(KINDS)}" if bad
                         else f"predict-av2 --kinds: give at least one of {', '.join(KINDS)}")
    index = pd.read_parquet(ex / "index.parquet")
    index = index[index["kind"].isin(kinds)].reset_index(drop=True)
    ds = Path(read_toml(ex / "export.toml").get("inputs", {}).get("dataset", ""))
    want = set(index["scene_id"].astype(str))
    scenes = {s.scene_id: s for s in load_dataset(ds) if s.scene_id in want}
    scenes.update({s.scene_id: s for s in load_dataset(ex / "attnimp" / "branches") if s.scene_id in want})
    missing = sorted(want - set(scenes))
    if missing:
        raise ValueError(f"{ex}: {len(missing)} scene(s) of index.parquet are in neither {ds} nor "
                         f"{ex / 'attnimp' / 'branches'} (e.g. {missing[0]!r})")
    return index, scenes


@torch.no_grad()
def predict_export(export: str | Path, checkpoint: str | Path, out: str | Path, name: str, *, batch_size: int = 16,
                   progress: bool = True, kinds: tuple[str, ...] = KINDS) -> int:
    """Write the predictions table of ``checkpoint`` on every scenario of ``export`` whose kind is in
    ``kinds`` to ``out``; returns the number of scenarios."""
    from tqdm import tqdm

    index, scenes = export_scenes(export, kinds)
    model = load_checkpoint(checkpoint)
    sids = index["scene_id"].astype(str).tolist()
    av2_ids = index["scenario_id"].astype(str).tolist()
    rows: dict[str, list] = {k: [] for k in schemas.EXTERNAL_PREDICTIONS.names}
    for i in tqdm(range(0, len(sids), batch_size), disable=not progress, desc="predict-av2", unit="batch"):
        chunk = [scenes[s] for s in sids[i: i + batch_size]]
        b = collate(chunk)
        o = model(b)
        ego = b.agent_offset[:-1]
        traj = o.traj[ego].numpy().astype(np.float64)  # (S, K, F, 2) scene frame
        prob = torch.softmax(o.mode_logits[ego], -1).numpy().astype(np.float64)
        for j, sc in enumerate(chunk):
            c, s = np.cos(sc.heading), np.sin(sc.heading)
            w = traj[j] @ np.array([[c, -s], [s, c]]).T + np.asarray(sc.origin, np.float64)
            for k in range(w.shape[0]):
                rows["scenario_id"].append(av2_ids[i + j])
                rows["predictor"].append(name)
                rows["mode"].append(k)
                rows["probability"].append(float(prob[j, k]))
                rows["x"].append(w[k, :, 0].tolist())
                rows["y"].append(w[k, :, 1].tolist())
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(rows, schema=schemas.EXTERNAL_PREDICTIONS), sink)
    atomic_write_bytes(out, sink.getvalue().to_pybytes())
    return len(sids)
