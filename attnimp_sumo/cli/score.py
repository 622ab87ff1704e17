"""``attnimp score``: a checkpoint + a dataset -> scores.parquet (importance scores and model-side removals)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from attnimp_sumo.cli import args as args_
from attnimp_sumo.common.config import load_section, read_config, write_config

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

With --supervised SUP.pt (a checkpoint of `attnimp train-scorer`, or the shipped name `supervised`;
repeat it for several) its scorer is added: `supervised` for the MLP (OUT/supervised.pt; score_supervised:
the predicted log10 of the simulated traj delta [m]; rank_supervised), refused for a CKPT other than the
predictor it was trained with; `supervised_scene` for the scene scorer of `--kind scene`
(OUT/scene_scorer.pt; it carries its own trunk, so any CKPT goes), refused for a dataset whose
[horizon], [scene] radius (or another [scene] setting) or input features differ from its training
data's. Either is refused for a dataset without a feature it reads.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="importance scores and model-side removals of every scene",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="a checkpoint of `attnimp train`")
    p.add_argument("--dataset", required=True, metavar="DATASET_DIR", help="a folder of `attnimp dataset build`")
    p.add_argument("--out", required=True, metavar="FILE", help="the scores table to write (e.g. scores.parquet)")
    p.add_argument("--split", choices=("train", "val", "test"), help="score one split only (default: all)")
    p.add_argument("--batch-size", type=args_.positive_int, default=8, metavar="N",
                   help="scenes scored together; their masked copies share forward passes (default 8)")
    p.add_argument("--config", metavar="FILE", help="TOML with an [importance] section (max_copies, "
                   "relevant_threshold, min_angle_displacement, horizon, dt, lane_lookahead, saliency_probes, seed)")
    p.add_argument("--threads", type=args_.non_negative_int, default=1, metavar="N",
                   help="torch CPU threads (default 1: these small tensors gain little from more, and on 2 "
                        "shared cores a second thread made scoring 5x slower)")
    p.add_argument("--supervised", metavar="SUP_PT", action="append",
                   help="a scorer checkpoint of `attnimp train-scorer` (OUT/supervised.pt, trained with CKPT, adds "
                        "score_supervised; OUT/scene_scorer.pt adds score_supervised_scene), or `supervised` for the "
                        "shipped one; repeat for several")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import torch

    from attnimp_sumo.common.config import ImportanceConfig
    from attnimp_sumo.model.checkpoints import load_checkpoint
    from attnimp_sumo.model.score_dataset import config_path, write_scores
    from attnimp_sumo.scenes.shards import read_index

    data = read_config(args.config, ("importance", "score"))
    cfg = load_section(ImportanceConfig, data, "importance")
    if args.batch_size < 1:
        raise ValueError(f"--batch-size: expected >= 1, got {args.batch_size}")
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"{out}: is a folder; --out names the scores file to write (e.g. {out}/scores.parquet)")
    if out.exists() and not config_path(out).is_file():  # only a scores file this command wrote is replaced
        raise ValueError(f"{out}: exists and was not written by `attnimp score` (no {config_path(out).name} "
                         f"beside it); choose a new --out")
    index = read_index(args.dataset)
    if args.split:
        index = index[index["split"] == args.split]
    if index.empty:
        raise ValueError(f"{args.dataset}: no scenes to score" + (f" in split {args.split!r}" if args.split else "")
                         + " (`attnimp dataset info` lists the splits)")
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint)
    supervised = []
    if args.supervised:
        from attnimp_sumo.model.scene_scorer import load_any_scorer

        for path in args.supervised:
            scorer = load_any_scorer(path)
            scorer.check_predictor(model, args.checkpoint)
            scorer.check_dataset(args.dataset)
            if scorer.name in {s.name for s in supervised}:
                raise ValueError(f"--supervised {path}: a second {scorer.name!r} scorer; give each kind once")
            supervised.append(scorer)
    n = write_scores(model, args.dataset, out, cfg, args.split, args.batch_size, total=len(index),
                     progress=not args.quiet, supervised=supervised)
    write_config(config_path(out), {
        "importance": cfg,
        "score": {"checkpoint": str(Path(args.checkpoint).resolve()), "dataset": str(Path(args.dataset).resolve()),
                  "split": args.split or "", "batch_size": args.batch_size, "a2a_kind": model.cfg.a2a_kind,
                  "supervised": ",".join(s.path for s in supervised)},
        "model": model.cfg,
    })
    print(f"{out}: {n['scenes']} scenes, {n['agent_rows']} agent rows (+{n['scenes']} remove_all rows)",
          file=sys.stderr)
    return 0












