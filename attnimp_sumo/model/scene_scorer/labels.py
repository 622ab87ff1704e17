"""The scene scorer's labels: the placebo rates of its counterfactuals (and the warning when they are high)
and the labelled scenes (:class:`Labelled`, :func:`load_labelled`)."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model import supervised as sup

# --------------------------------------------------------------------------------------------- labels


def placebo_rates(counterfactuals: Sequence[str | Path], threshold: float) -> list[dict[str, Any]]:
    """Per counterfactuals folder and per run (scenario, seed) in it: placebo branches and the share whose
    sim traj delta is above ``threshold`` [m] (a placebo deletes a vehicle too far to matter: a moved ego
    is noise in the labels)."""
    import pandas as pd

    out = []
    for folder in counterfactuals:
        f = Path(folder)
        path = f / "counterfactuals.parquet" if f.is_dir() else f
        cols = ["scenario", "branch", "sim_traj_delta"]
        import pyarrow.parquet as pq

        have = pq.read_schema(path).names
        df = pd.read_parquet(path, columns=cols + (["seed"] if "seed" in have else []))
        pl = df[df["branch"].astype(str) == "placebo"]
        d = pl["sim_traj_delta"].to_numpy(np.float64)
        moved = np.isfinite(d) & (d > threshold)
        runs = []
        keys = ["scenario"] + (["seed"] if "seed" in pl.columns else [])
        for key, grp in pl.assign(moved=moved).groupby(keys, sort=True):
            key = key if isinstance(key, tuple) else (key,)
            runs.append({"run": "/".join(str(k) for k in key), "placebos": len(grp), "rate": float(grp["moved"].mean())})
        out.append({"folder": str(path), "placebos": int(len(d)), "rate": float(moved.mean()) if len(d) else 0.0,
                    "runs": runs})
    return out


def placebo_warning(rates: list[dict[str, Any]], limit: float) -> str | None:
    """One line naming the folders (and their worst runs) whose placebo rate is above ``limit``, or None."""
    bad = [r for r in rates if r["placebos"] and r["rate"] > limit]
    if not bad:
        return None
    parts = []
    for r in bad:
        worst = sorted((x for x in r["runs"] if x["rate"] > limit), key=lambda x: -x["rate"])[:3]
        runs = ", ".join(f"{x['run']} {x['rate']:.1%}" for x in worst)
        parts.append(f"{r['folder']} {r['rate']:.1%} of {r['placebos']} placebos (runs {runs})")
    return (f"warning: placebo rate above {limit:.0%} (the labels hold driver noise; make them with "
            f"--deterministic-drivers): " + "; ".join(parts))


@dataclasses.dataclass
class Labelled:
    """Scenes with labels, in dataset order: ``rows`` (``supervised.Rows``; its x column 0 is the row's
    global agent index into ``local`` / ``scene_pos``), the scenes, and per row the agent's index in its
    scene (``local``) and the scene's position in ``scenes`` (``scene_pos``)."""

    rows: sup.Rows
    scenes: list[Scene]
    local: np.ndarray
    scene_pos: np.ndarray

    def agents_of(self, k: int) -> tuple[int, np.ndarray, slice]:
        """(position in ``scenes``, local agent indices, the row slice) of labelled scene k."""
        a, b = int(self.rows.starts[k]), int(self.rows.starts[k + 1])
        g = self.rows.x[a:b, 0].astype(np.int64)
        return int(self.scene_pos[g[0]]), self.local[g], slice(a, b)


def load_labelled(dataset: str | Path, planned: dict[str, Any], floor: float, lookahead: float,
                  progress: bool = True) -> Labelled:
    """The train-split scenes with loo labels, joined as the supervised scorer joins them."""
    from tqdm import tqdm

    from attnimp_sumo.scenes.shards import detach, load_shard, read_index
    from attnimp_sumo.scoring.baselines import score_lane_relation

    wanted = set(planned["train_scenes"])
    index = read_index(dataset)
    index = index[(index["split"] == "train") & index["scene_id"].isin(wanted)]
    scenes: list[Scene] = []
    sid, aid, local, spos, rule, dist = [], [], [], [], [], []
    with tqdm(total=len(index), unit="scene", desc="load", disable=not progress, file=sys.stderr) as bar:
        for shard, grp in index.groupby("shard", sort=False):
            for sc in load_shard(Path(dataset) / str(shard)):
                if sc.scene_id not in wanted:
                    continue
                k = len(scenes)
                scenes.append(detach(sc))
                n = sc.num_agents - 1
                sid.append(np.full(n, sc.scene_id, dtype=object))
                aid.append(np.asarray(sc.agent_ids[1:]).astype(str).astype(object))
                local.append(np.arange(1, n + 1))
                spos.append(np.full(n, k))
                rule.append(score_lane_relation(sc, None, lookahead))
                dist.append(np.hypot(*sc.hist_xy[1:, -1].astype(np.float64).T) if n else np.zeros(0))
            bar.update(len(grp))

    def cat(v: list[np.ndarray], dtype: Any) -> np.ndarray:
        return np.concatenate(v).astype(dtype) if v else np.zeros(0, dtype)

    scene_ids, agent_ids = cat(sid, object), cat(aid, object)
    glob = np.arange(len(scene_ids), dtype=np.int64)[:, None]
    rows = sup._label_rows(scene_ids, agent_ids, glob, cat(rule, np.float64), cat(dist, np.float64),
                           planned["labels"], floor, planned["scenario_of"])
    return Labelled(rows, scenes, cat(local, np.int64), cat(spos, np.int64))
