"""``attnimp score``: a checkpoint + a dataset -> scores.parquet (importance scores and model-side removals)."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import load_section, read_toml, write_config

DESCRIPTION = """\
Score every scene of DATASET_DIR with the predictor of CKPT and write one Parquet table
(scores.parquet; README, "Importance scores"): one row per (scene, non-ego agent) with row_kind "agent", plus one row per scene with
row_kind "remove_all" (agent_id "").

Per agent: x, y [m] (centre in the ego frame at t0), distance [m]; gamma_l1, gamma_l2 = ||g_l(ego, j)||
normalised over all edges into the ego, the self-edge included, and self_share_l1/_l2 (the self-edge's
share, per scene); attention_last/max/mean (aggregations over layers); score_<name> and rank_<name> for
every scorer (higher score = more important, rank 1 = most important, the ego never ranked, ties by
distance): attention_last, attention_max, attention_mean, distance (-distance), ttc and closest_approach
(constant velocity, oriented boxes), lane_relation (leader 5, conflicting approach 4, adjacent lane ahead 3,
further ahead on the path 2, behind 1, else 0; + 1/(1+distance)), softmax (transformer only: last layer,
mean over heads), rollout (Abnar & Zuidema 2020 over the two A2A layers), saliency (||d ego prediction /
d agent input||_F) and model_loo (the model's own leave-one-out pred traj delta). Then the model-side
removal of that agent (masked, all removals of a scene batched in one forward pass): pred_traj_delta [m],
pred_error_delta [m] (ADE vs the factual future), pred_angular_delta [rad], pred_after_x/_y (the ego's
top-mode prediction after the removal) and pred_before_x/_y (before). The remove_all row holds the deltas
of removing every other agent and gamma_* = the attention removed (1 - self share). Undefined values are
null, never NaN. The resolved config is written beside the table (scores.config.toml).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="importance scores and model-side removals of every scene",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a checkpoint of `attnimp train`")
    p.add_argument("--dataset", required=True, metavar="DATASET_DIR", help="a folder of `attnimp dataset build`")
    p.add_argument("--out", required=True, metavar="FILE", help="the scores table to write (e.g. scores.parquet)")
    p.add_argument("--split", choices=("train", "val", "test"), help="score one split only (default: all)")
    p.add_argument("--batch-size", type=int, default=8, metavar="N",
                   help="scenes scored together; their masked copies share forward passes (default 8)")
    p.add_argument("--config", metavar="FILE", help="TOML with an [importance] section (max_copies, "
                   "relevant_threshold, min_angle_displacement, horizon, dt, lane_lookahead, saliency_probes, seed)")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="torch CPU threads (default 1: these small tensors gain little from more, and on 2 "
                        "shared cores a second thread made scoring 5x slower)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import torch

    from ..importance import ImportanceConfig
    from ..shards import read_index
    from ..train import load_checkpoint

    data = read_toml(args.config) if args.config else {}
    unknown = sorted(set(data) - {"importance", "score"})
    if unknown:
        raise ValueError(f"{args.config}: unknown section(s) {unknown}; expected [importance]")
    cfg = load_section(ImportanceConfig, data, "importance")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size: expected >= 1, got {args.batch_size}")
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"{out}: is a folder; --out names the scores file to write (e.g. {out}/scores.parquet)")
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint)
    index = read_index(args.dataset)
    if args.split:
        index = index[index["split"] == args.split]
    n = write_scores(model, args.dataset, out, cfg, args.split, args.batch_size, total=len(index),
                     progress=not args.quiet)
    write_config(config_path(out), {
        "importance": cfg,
        "score": {"checkpoint": str(Path(args.checkpoint).resolve()), "dataset": str(Path(args.dataset).resolve()),
                  "split": args.split or "", "batch_size": args.batch_size, "a2a_kind": model.cfg.a2a_kind},
        "model": model.cfg,
    })
    print(f"{out}: {n['scenes']} scenes, {n['agent_rows']} agent rows (+{n['scenes']} remove_all rows)",
          file=sys.stderr)
    return 0


def config_path(out: Path) -> Path:
    """scores.parquet -> scores.config.toml beside it."""
    return out.with_name(f"{out.stem}.config.toml")


def _scene_groups(dataset: str | Path, split: str | None, size: int) -> Iterator[list[Any]]:
    from ..shards import iter_shards, read_index

    index = read_index(dataset)
    wanted = set(index["scene_id"][index["split"] == split]) if split else None
    group: list[Any] = []
    for shard in iter_shards(dataset, split):
        for sc in shard:
            if wanted is not None and sc.scene_id not in wanted:
                continue
            group.append(sc)
            if len(group) == size:
                yield group
                group = []
    if group:
        yield group


def write_scores(model: Any, dataset: str | Path, out: Path, cfg: Any, split: str | None, batch_size: int,
                 total: int | None = None, progress: bool = True) -> dict[str, int]:
    """Score the dataset into ``out`` (written to a temporary name, renamed when complete)."""
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from ..importance import score_scenes, scorers

    kind = model.cfg.a2a_kind
    names = list(scorers(kind, cfg))
    schema = scores_schema(names, model.cfg.a2a_layers)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    counts = {"scenes": 0, "agent_rows": 0}
    try:
        with pq.ParquetWriter(tmp, schema) as writer, tqdm(total=total, unit="scene", desc="score",
                                                           disable=not progress, file=sys.stderr) as bar:
            for group in _scene_groups(dataset, split, batch_size):
                results = score_scenes(model, group, cfg)
                table = scores_table(group, results, kind, names, model.cfg.a2a_layers)
                writer.write_table(table)
                counts["scenes"] += len(group)
                counts["agent_rows"] += sum(sc.num_agents - 1 for sc in group)
                bar.update(len(group))
            if counts["scenes"] == 0:
                writer.write_table(schema.empty_table())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return counts


def scores_schema(names: Sequence[str], layers: int) -> Any:
    """The pyarrow schema of scores.parquet for these scorer names and A2A layer count."""
    import pyarrow as pa

    f64, i32, s = pa.float64(), pa.int32(), pa.string()
    lst = pa.list_(pa.float32())
    fields = [("scene_id", s), ("scenario", s), ("row_kind", s), ("agent_id", s), ("a2a_kind", s),
              ("x", f64), ("y", f64), ("distance", f64)]
    fields += [(f"gamma_l{k + 1}", f64) for k in range(layers)]
    fields += [(f"self_share_l{k + 1}", f64) for k in range(layers)]
    fields += [("attention_last", f64), ("attention_max", f64), ("attention_mean", f64)]
    fields += [(f"score_{n}", f64) for n in names] + [(f"rank_{n}", i32) for n in names]
    fields += [("pred_traj_delta", f64), ("pred_error_delta", f64), ("pred_angular_delta", f64),
               ("pred_after_x", lst), ("pred_after_y", lst), ("pred_before_x", lst), ("pred_before_y", lst)]
    return pa.schema(fields)


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def scores_table(scenes: Sequence[Any], results: Sequence[tuple[Any, dict[str, np.ndarray]]], kind: str,
                 names: Sequence[str], layers: int) -> Any:
    """Rows of scores.parquet for scored scenes (``importance.score_scenes`` results), NaN -> null."""
    import pyarrow as pa

    from ..importance import aggregate, rank_scores

    schema = scores_schema(names, layers)
    cols: dict[str, list[Any]] = {f.name: [] for f in schema}
    for sc, (view, scores) in zip(scenes, results, strict=True):
        a = sc.num_agents
        xy = sc.hist_xy[1:, -1].astype(np.float64)
        dist = np.hypot(xy[:, 0], xy[:, 1])
        agg = {h: aggregate(view.gamma_hat, h) for h in ("last", "max", "mean")}
        removed = 1.0 - view.self_share[:, None]  # (L, 1): the attention removed by remove_all
        ranks = {n: rank_scores(scores[n], dist) for n in names}
        before = view.pred_before.astype(np.float32)
        for j in range(a):  # j = 0..A-2 the agents 1..A-1, j = A-1 the remove_all row
            agent = j < a - 1
            cols["scene_id"].append(sc.scene_id)
            cols["scenario"].append(sc.scenario)
            cols["row_kind"].append("agent" if agent else "remove_all")
            cols["agent_id"].append(str(sc.agent_ids[j + 1]) if agent else "")
            cols["a2a_kind"].append(kind)
            cols["x"].append(_num(xy[j, 0]) if agent else None)
            cols["y"].append(_num(xy[j, 1]) if agent else None)
            cols["distance"].append(_num(dist[j]) if agent else None)
            for k in range(layers):
                cols[f"gamma_l{k + 1}"].append(_num(view.gamma_hat[k, j] if agent else removed[k, 0]))
                cols[f"self_share_l{k + 1}"].append(_num(view.self_share[k]))
            for h in ("last", "max", "mean"):
                cols[f"attention_{h}"].append(_num(agg[h][j] if agent else aggregate(removed, h)[0]))
            for n in names:
                cols[f"score_{n}"].append(_num(scores[n][j]) if agent else None)
                r = int(ranks[n][j]) if agent else 0
                cols[f"rank_{n}"].append(r if r > 0 else None)
            cols["pred_traj_delta"].append(_num(view.traj_delta[j]))
            cols["pred_error_delta"].append(_num(view.error_delta[j]))
            cols["pred_angular_delta"].append(_num(view.angular_delta[j]))
            after = view.pred_after[j].astype(np.float32)
            cols["pred_after_x"].append(after[:, 0].tolist())
            cols["pred_after_y"].append(after[:, 1].tolist())
            cols["pred_before_x"].append(before[:, 0].tolist())
            cols["pred_before_y"].append(before[:, 1].tolist())
    return pa.Table.from_pydict(cols, schema=schema)
