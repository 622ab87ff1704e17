"""``attnimp train-scorer``: fit the supervised importance scorer on the simulated leave-one-out effects of a
dataset's train split (``attnimp_sumo.model.supervised``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from attnimp_sumo.cli import args as args_

SHIPPED_PREDICTOR = Path(__file__).resolve().parent.parent / "checkpoints" / "lanegcn.pt"
#: What OUT may hold: this command's own files (and the lock of a live run).
OWN = ("config.toml", "cache", "state.pt", "supervised.pt", "metrics.json", ".lock")

DESCRIPTION = """\
Train the `supervised` importance scorer: a small MLP that ranks the agents of a scene by how far deleting
each one moves the ego in the simulation. Its inputs per (scene, agent): the frozen predictor's attention
of the agent into the ego per A2A layer, its rollout and the predictor's own leave-one-out reaction,
geometry at t0 in the ego frame (position, distance, relative heading, speeds, closing speed,
constant-velocity closest approach and TTC), the lane-relation rule's level and the traffic-light state of
the ego's and the agent's lanes; with --embeddings also the predictor's agent features of the agent and of
the ego and the last layer's attention vector. Labels:
log10(max(sim_traj_delta, floor)) of the agent's loo branch in the counterfactuals. Loss: ListNet per scene
(target softmax(label / tau)) plus reg_weight x squared error. Early stopping on the validation scenarios'
precision@1 + per-scene Spearman.

Only scenes of the dataset's train split are used: counterfactual scenes of another split are skipped
(and counted); none in the train split is refused. Writes OUT/supervised.pt (the checkpoint, recording the
predictor's weights sha256 and the dataset features it needs), OUT/metrics.json (per-epoch history,
validation numbers beside the lane-relation rule's and distance's) and OUT/config.toml. Features are
cached per dataset shard in OUT/cache and the training state in OUT/state.pt: rerunning the same command
after a kill continues where it stopped (both are removed when done). Score with
`attnimp score --checkpoint PREDICTOR --supervised OUT/supervised.pt`.

--kind scene trains the `supervised_scene` scorer instead (attnimp_sumo/model/scene_scorer/): a network
that reads the scene tensors the predictor reads (every agent's history, the lane graph, lights, signals;
no hand-made features): a trunk (the predictor's encoder: --predictor's weights, fine-tuned or with
--freeze-trunk kept fixed, or with --trunk own a fresh one of [model] in --config), then attention of every
agent over the lanes and the agents, then per (ego, agent) an MLP predicting the log10 of the agent's
deletion effect. Same labels, loss and early stopping as the MLP. Writes OUT/scene_scorer.pt (tensors and
plain types: torch.load(weights_only=True) reads it; it records the dataset's [horizon], [scene] and
input features, and scoring a dataset that differs is refused naming both), OUT/metrics.json,
OUT/config.toml and OUT/train.log; the state is saved to OUT/state.pt every save_every_steps steps and
every epoch, so the same command after a kill continues, to the same weights. Labels whose placebo branches
moved the ego in more than max_placebo_rate (1 %) of cases are warned about, naming the folders and runs.
Shipped configs: scene-scorer (fine-tuned), scene-scorer-frozen, scene-scorer-own. Score with
`attnimp score --checkpoint CKPT --supervised OUT/scene_scorer.pt` (any CKPT: it carries its own trunk).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-scorer", help="train the supervised importance scorer on simulated deletions",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, metavar="DATASET_DIR", help="a folder of `attnimp dataset build`")
    p.add_argument("--counterfactuals", required=True, action="append", metavar="CF_DIR",
                   help="a folder of `attnimp counterfactual` on scenes of DATASET_DIR (repeat for several)")
    p.add_argument("--predictor", default=str(SHIPPED_PREDICTOR), metavar="CKPT",
                   help="the frozen predictor whose features the scorer reads (default: the shipped lanegcn.pt)")
    p.add_argument("--out", required=True, metavar="DIR", help="new (or empty) output folder; the same command "
                   "on it again resumes a killed run")
    p.add_argument("--threads", type=args_.positive_int, default=1, metavar="N", help="torch CPU threads (default 1)")
    p.add_argument("--epochs", type=args_.positive_int, metavar="N", help="at most (default 300; scene: 60)")
    p.add_argument("--patience", type=args_.positive_int, metavar="N",
                   help="stop after N epochs without a better validation score (default 40; scene: 10)")
    p.add_argument("--floor", metavar="M|auto",
                   help="sim traj delta [m] below which a deletion counts as no effect; auto (default): max(99th "
                        "percentile of the placebo branches, 1 mm), the report's noise floor")
    p.add_argument("--tau", type=float, help="ListNet target temperature [log10 m] (default 0.5)")
    p.add_argument("--reg-weight", type=float, help="weight of the squared-error term (default 0.1)")
    p.add_argument("--val-share", type=args_.share, help="validation share of the train scenarios, "
                   "per family (default 0.2)")
    p.add_argument("--seed", type=args_.seed, help="split, weights, batch order (default 0)")
    p.add_argument("--embeddings", action="store_true", help="also read the predictor's agent features of the "
                   "agent and the ego and the last A2A layer's attention vector (3 x hidden more inputs)")
    p.add_argument("--batch-size", type=args_.positive_int, default=8, metavar="N",
                   help="scenes per predictor pass while extracting features (default 8)")
    p.add_argument("--kind", choices=("mlp", "scene"), default="mlp",
                   help="mlp (default): the `supervised` MLP on per-agent features of the frozen predictor; scene: "
                        "the `supervised_scene` scorer, a network on the scene tensors themselves (histories, "
                        "lanes, lights, signals) with attention over agents and lanes (see below)")
    p.add_argument("--config", metavar="FILE", help="--kind scene: a shipped name (scene-scorer, scene-scorer-frozen, "
                   "scene-scorer-own) or a TOML with [scene_scorer] (trunk, freeze_trunk, "
                   "head_layers, epochs, lr, ...; model.scene_scorer.SceneScorerConfig) and, for trunk = \"own\", "
                   "[model] (the trunk's architecture); the flags above override it")
    p.add_argument("--trunk", choices=("predictor", "own"), help="--kind scene: start from --predictor's encoder "
                   "(default) or train an own one ([model] of --config)")
    p.add_argument("--freeze-trunk", action="store_true", help="--kind scene: keep the predictor trunk's weights "
                   "fixed (only the head learns); default: fine-tune them")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _common(args: argparse.Namespace) -> dict:
    """The options both kinds share, None where not given."""
    return {"floor": None if args.floor is None else _floor(args.floor), "tau": args.tau,
            "reg_weight": args.reg_weight, "epochs": args.epochs, "patience": args.patience,
            "val_share": args.val_share, "seed": args.seed}


def _floor(text: str) -> float | str:
    if text == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"--floor: expected a delta in metres or auto, got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.common.files import lock_folder, refuse_occupied, sha256_file
    from attnimp_sumo.model import supervised as sup
    from attnimp_sumo.model.checkpoints import load_checkpoint

    if args.kind == "scene":
        return run_scene(args)
    if args.config or args.trunk or args.freeze_trunk:
        raise ValueError("--config, --trunk and --freeze-trunk are options of --kind scene")
    try:
        cfg = sup.SupervisedConfig(**{k: v for k, v in _common(args).items() if v is not None},
                                   embeddings=args.embeddings)
    except ValueError as e:
        raise ValueError(f"{e} (options of train-scorer)") from None
    out = Path(args.out)
    if out.exists():
        refuse_occupied(out, OWN, hint=" (not a train-scorer folder)")
    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.predictor)
    sup.check_dataset_features(sup.needed_features(model.cfg.inputs), args.dataset,
                               f"the supervised scorer on the predictor {args.predictor}")
    planned = sup.plan(args.dataset, args.counterfactuals)
    cf_files = list(dict.fromkeys(planned["labels"]["folder"]))
    resolved = {
        "supervised": cfgmod.to_dict(cfg),
        "train_scorer": {
            "dataset": str(Path(args.dataset).resolve()),
            "dataset_index_sha256": sha256_file(Path(args.dataset) / "index.parquet"),
            "counterfactuals": [str(Path(c).resolve()) for c in args.counterfactuals],
            "counterfactuals_sha256": [sha256_file(c) for c in cf_files],
            "predictor": str(Path(args.predictor).resolve()), "predictor_digest": sup.predictor_digest(model),
            "batch_size": args.batch_size, "feature_version": sup.FEATURE_VERSION,
        },
    }
    if (out / "config.toml").is_file():
        from attnimp_sumo.common.resume import check_same_config

        check_same_config(out / "config.toml", cfgmod.read_toml(out / "config.toml"), resolved, "a train-scorer run",
                          hint="rerun with the same options and inputs to resume, or give a new --out")
        if (out / "supervised.pt").is_file() and (out / "metrics.json").is_file():
            print(f"train-scorer: {out} is complete ({out / 'supervised.pt'}); nothing to do", file=sys.stderr)
            return 0
    elif out.is_dir() and any(q.name != ".lock" for q in out.iterdir()):
        raise ValueError(f"{out}: holds train-scorer files but no config.toml; give a new or empty --out")
    out.mkdir(parents=True, exist_ok=True)
    fd = lock_folder(out)
    try:
        resumed = (out / "state.pt").is_file() or (out / "cache").is_dir()
        cfgmod.write_config(out / "config.toml", resolved)
        skipped = planned["skipped"]
        if not args.quiet:
            note = (f"; skipped {sum(skipped.values())} counterfactual scenes not in the train split ("
                    + ", ".join(f"{k} {v}" for k, v in sorted(skipped.items())) + ")") if skipped else ""
            print(f"train-scorer: {len(planned['train_scenes'])} train-split scenes with counterfactuals{note}; "
                  f"predictor {args.predictor} ({model.cfg.a2a_kind}){'; resuming' if resumed else ''} -> {out}",
                  file=sys.stderr)
        m = sup.train_scorer(model, args.predictor, args.dataset, args.counterfactuals, out,
                             dataclasses.replace(cfg), batch_size=args.batch_size, progress=not args.quiet,
                             planned=planned)
    finally:
        import os

        os.close(fd)
        (out / ".lock").unlink(missing_ok=True)
    v = m["val"]

    def fmt(d: dict) -> str:
        p1, rho = d["p_at_1"], d["spearman"]
        return (f"p@1 {'n/a' if p1 is None else f'{p1:.3f}'}, Spearman {'n/a' if rho is None else f'{rho:.3f}'}")

    resumed = f"; resumed after epoch {m['resumed_after_epoch']}" if m["resumed_after_epoch"] else ""
    print(f"train-scorer: done in {m['seconds']['total']:.0f} s (features {m['seconds']['features']:.0f} s, fit "
          f"{m['seconds']['fit']:.0f} s{resumed}), best epoch {m['best_epoch']} of {len(m['history'])}; validation "
          f"({m['scenes']['val']} scenes): supervised {fmt(v['supervised'])}, lane_relation "
          f"{fmt(v['lane_relation'])}; {out / 'supervised.pt'}", file=sys.stderr)
    return 0


SCENE_OWN = ("config.toml", "state.pt", "scene_scorer.pt", "metrics.json", "train.log", ".lock")


def run_scene(args: argparse.Namespace) -> int:
    """``--kind scene``: train ``model.scene_scorer`` (resumable; OUT/train.log)."""
    import os

    import torch

    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.common.files import lock_folder, refuse_occupied, sha256_file
    from attnimp_sumo.model import scene_scorer as ss
    from attnimp_sumo.model import supervised as sup
    from attnimp_sumo.model.checkpoints import load_checkpoint

    if args.embeddings:
        raise ValueError("--embeddings is an option of --kind mlp (the scene scorer reads the scene itself)")
    from attnimp_sumo.cli.train import resolve_config

    cfg_path = resolve_config(args.config) if args.config else None  # a path or a shipped name (scene-scorer)
    data = cfgmod.read_config(cfg_path, ("scene_scorer", "model"))
    over = {k: v for k, v in _common(args).items() if v is not None}
    if args.trunk:
        over["trunk"] = args.trunk
    if args.freeze_trunk:
        over["freeze_trunk"] = True
    try:
        cfg = cfgmod.from_dict(ss.SceneScorerConfig, {**data.get("scene_scorer", {}), **over}, "scene_scorer")
    except ValueError as e:
        raise ValueError(f"{args.config or 'train-scorer'}: {e}") from None
    out = Path(args.out)
    if out.exists():
        refuse_occupied(out, SCENE_OWN, hint=" (not a train-scorer --kind scene folder)")
    torch.set_num_threads(args.threads)
    predictor = None
    if cfg.trunk == "predictor":
        if "model" in data:
            raise ValueError(f"{args.config}: [model] is the architecture of an own trunk; with trunk = \"predictor\" "
                             f"the trunk is --predictor's")
        predictor = load_checkpoint(args.predictor)
        model_cfg = predictor.cfg
    else:
        model_cfg = cfgmod.load_section(cfgmod.ModelConfig, data, "model")
    planned = sup.plan(args.dataset, args.counterfactuals)
    ss.check_scene_settings({"inputs": list(model_cfg.inputs)}, args.dataset, "the scene scorer")
    cf_files = list(dict.fromkeys(planned["labels"]["folder"]))
    resolved = {
        "scene_scorer": cfgmod.to_dict(cfg),
        "model": cfgmod.to_dict(model_cfg),
        "train_scorer": {
            "kind": "scene",
            "dataset": str(Path(args.dataset).resolve()),
            "dataset_index_sha256": sha256_file(Path(args.dataset) / "index.parquet"),
            "counterfactuals": [str(Path(c).resolve()) for c in args.counterfactuals],
            "counterfactuals_sha256": [sha256_file(c) for c in cf_files],
            "predictor": str(Path(args.predictor).resolve()) if predictor is not None else "",
            "predictor_digest": sup.predictor_digest(predictor) if predictor is not None else "",
        },
    }
    if (out / "config.toml").is_file():
        from attnimp_sumo.common.resume import check_same_config

        check_same_config(out / "config.toml", cfgmod.read_toml(out / "config.toml"), resolved, "a train-scorer run",
                          hint="rerun with the same options and inputs to resume, or give a new --out")
        if (out / "scene_scorer.pt").is_file() and (out / "metrics.json").is_file():
            print(f"train-scorer: {out} is complete ({out / 'scene_scorer.pt'}); nothing to do", file=sys.stderr)
            return 0
    elif out.is_dir() and any(q.name != ".lock" for q in out.iterdir()):
        raise ValueError(f"{out}: holds train-scorer files but no config.toml; give a new or empty --out")
    out.mkdir(parents=True, exist_ok=True)
    fd = lock_folder(out)
    try:
        resumed = (out / "state.pt").is_file()
        cfgmod.write_config(out / "config.toml", resolved)
        if resumed:
            ss.Log(out / "train.log", not args.quiet)(f"train-scorer: resuming from {out / 'state.pt'}")
        m = ss.train_scene_scorer(predictor, args.predictor if predictor is not None else None, model_cfg,
                                  args.dataset, args.counterfactuals, out, cfg, progress=not args.quiet,
                                  planned=planned)
    finally:
        os.close(fd)
        (out / ".lock").unlink(missing_ok=True)
    v = m["val"]

    def fmt(d: dict) -> str:
        p1, rho = d["p_at_1"], d["spearman"]
        return f"p@1 {'n/a' if p1 is None else f'{p1:.3f}'}, Spearman {'n/a' if rho is None else f'{rho:.3f}'}"

    print(f"train-scorer: done in {m['seconds']['total']:.0f} s, best epoch {m['best_epoch']} of "
          f"{len(m['history'])}; validation ({m['scenes']['val']} scenes): {ss.NAME} {fmt(v[ss.NAME])}, "
          f"lane_relation {fmt(v['lane_relation'])}, distance {fmt(v['distance'])}; {out / 'scene_scorer.pt'}",
          file=sys.stderr)
    return 0
