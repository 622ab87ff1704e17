"""``attnimp bench importance``: batched leave-one-out vs a loop of forward passes, and the cost of
extracting attention vectors vs a plain forward pass, measured side by side in one run."""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

DESCRIPTION = """\
Two comparisons, each timed interleaved in the same run: median process CPU time of --repeats (on a
shared machine wall time measures the neighbours; the wall-clock ratio of the main comparison is printed too):
 1. the leave-one-out of one scene (A-1 removals, plus the factual pass and the remove-all): a loop of one
    forward pass per removal on the scene rebuilt without the agent (collate + forward) against
    - the masked batch: ONE forward pass over A+1 masked copies of the scene (importance.run_removals,
      method "masked", attention extracted), and
    - the shared-prefix batch (method "shared", the default of `attnimp score`): the factual pass once,
      then for all copies at once only the rows a removal can change;
 2. a forward pass that returns the attention vectors, with gamma extracted (norms of the edges into the
    ego, normalised), against a plain forward pass, on the one-scene batch and on the masked LOO batch.
 3. what `attnimp score` costs on the scene, read-out by read-out (attention: the factual pass with gamma;
    rollout; saliency probes; mode deltas; model leave-one-out: the batched removal pass; the paper's top-k
    removals; baselines; mechanisms: the relation / ego-state labels; the table rows), each one's share of
    the whole (`--readouts all`), and the whole against the model's floor: one factual forward pass plus one
    batched removal pass (target <= 3x); the same for `--readouts report` and `--readouts paper`.
The model is the --checkpoint's, or a randomly initialised one of --kind (same cost); the scene is the
first of --dataset with at least --agents agents (at --t0 when given), or a synthetic 3+3-lane road with
--agents agents. Targets: batched >= 10x the loop; extraction <= 1.1x a plain pass; score <= 3x the floor.
Timings are printed, never asserted.
"""


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("importance", help="batched removal vs loop; attention extraction vs plain pass",
                        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", metavar="CKPT", help="a trained model (default: random weights of --kind)")
    p.add_argument("--kind", choices=("lanegcn", "transformer", "both"), default="both",
                   help="A2A kind of the random model (default both); ignored with --checkpoint")
    p.add_argument("--dataset", metavar="DATASET_DIR", help="take the scene from this dataset")
    p.add_argument("--agents", type=int, default=40, help="agents of the scene, the ego included (default 40, "
                   "about a Bologna Pasubio scene)")
    p.add_argument("--t0", type=float, metavar="S", help="with --dataset: a scene at this branch time [s] "
                   "(e.g. 900 for Bologna Pasubio's busy hour)")
    p.add_argument("--repeats", type=int, default=5, help="timed repetitions (default 5)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the CPU is shared)")
    p.set_defaults(func=main)


def _cpu_time(fn: Callable[[], Any]) -> tuple[float, float]:
    """(process CPU time, wall time) [s] of one call. CPU time is the cost measure here: on a shared machine
    the wall time mostly measures the neighbours."""
    c, w = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c, time.perf_counter() - w


def _pick_scene(args: argparse.Namespace) -> Any:
    if args.dataset:
        from attnimp_sumo.scenes.shards import iter_shards

        best = None
        for shard in iter_shards(args.dataset):
            for sc in shard:
                if args.t0 is not None and abs(sc.t0 - args.t0) > 1e-6:
                    continue
                if sc.num_agents >= args.agents:
                    return sc
                if best is None or sc.num_agents > best.num_agents:
                    best = sc
        if best is None:
            raise ValueError(f"{args.dataset}: the dataset holds no scene"
                             + (f" at t0 = {args.t0:g} s" if args.t0 is not None else ""))
        return best
    from attnimp_sumo.bench.model import synthetic_scene

    return synthetic_scene(0, num_agents=args.agents, lanes_per_direction=3)


def main(args: argparse.Namespace) -> int:
    import torch

    from attnimp_sumo.common.config import ModelConfig
    from attnimp_sumo.model.network import build_model

    if args.agents < 2 or args.repeats < 1:
        raise ValueError("--agents: expected >= 2; --repeats: expected >= 1")
    torch.set_num_threads(args.threads)
    scene = _pick_scene(args)
    if args.checkpoint:
        from attnimp_sumo.model.checkpoints import load_checkpoint

        models = [load_checkpoint(args.checkpoint)]
    else:
        kinds = ("lanegcn", "transformer") if args.kind == "both" else (args.kind,)
        models = [build_model(ModelConfig(a2a_kind=k), seed=0).eval() for k in kinds]
    a = scene.num_agents
    print(f"scene {scene.scene_id}: {a} agents, {scene.num_nodes} lane nodes; torch threads {args.threads}; "
          f"median CPU time of {args.repeats}")
    for model in models:
        _bench_one(model, scene, args.repeats)
        _bench_readouts(model, scene, args.repeats)
    sys.stdout.flush()
    return 0


def _bench_one(model: Any, scene: Any, repeats: int) -> dict[str, float]:
    """Time the comparisons for one model; print them and return the medians [s]."""
    import numpy as np
    import torch

    from attnimp_sumo.model.batch import collate
    from attnimp_sumo.model.importance import run_removals
    from attnimp_sumo.scoring.attention import (
        drop_agents,
        ego_gamma_from_edges,
        normalise_gamma,
        removal_copies,
    )

    a, kind = scene.num_agents, model.cfg.a2a_kind
    copies = removal_copies(a)
    one = collate([scene])
    loo = collate([scene] * len(copies))
    loo_mask = torch.from_numpy(np.concatenate([m for _, m in copies]))

    def loop() -> None:
        for j in range(1, a):
            b = collate([drop_agents(scene, [k for k in range(a) if k != j])])
            model(b)

    def extract(batch: Any, mask: Any) -> Callable[[], None]:
        def run() -> None:  # the attention vectors come with the pass; gamma = norms of the edges into egos
            out = model(batch, agent_mask=mask, return_attention=True)
            off = batch.agent_offset.numpy()
            for rec in out.attention:
                into = torch.isin(rec.dst, batch.ego_index)
                g = ego_gamma_from_edges(rec.dst[into].numpy(), rec.src[into].numpy(),
                                         rec.vectors[into].norm(dim=1).numpy(), off)
                for x in g:
                    normalise_gamma(x[None])
        return run

    cases: dict[str, Callable[[], Any]] = {
        "loop": loop,
        "masked": lambda: run_removals(model, [scene], max_copies=a + 1, method="masked"),
        "shared": lambda: run_removals(model, [scene], max_copies=a + 1, method="shared"),
        "ext1": extract(one, None), "plain1": lambda: model(one),
        "extL": extract(loo, loo_mask), "plainL": lambda: model(loo, agent_mask=loo_mask),
    }
    times: dict[str, list[float]] = {k: [] for k in cases}
    walls: dict[str, list[float]] = {k: [] for k in cases}
    with torch.no_grad():
        for fn in cases.values():  # warm-up
            fn()
        for _ in range(repeats):  # interleaved, so a busy neighbour slows every case alike
            for k, fn in cases.items():
                cpu, wall = _cpu_time(fn)
                times[k].append(cpu)
                walls[k].append(wall)
    m = {k: statistics.median(v) for k, v in times.items()}
    ms = {k: v * 1e3 for k, v in m.items()}
    wall_x = statistics.median(walls["loop"]) / statistics.median(walls["shared"])
    print(f"[{kind}] leave-one-out of {a - 1} agents (+ factual, remove-all): loop of {a - 1} forward passes "
          f"{ms['loop']:.0f} ms | masked batch ({a + 1} copies, 1 pass) {ms['masked']:.0f} ms = "
          f"{m['loop'] / m['masked']:.2f}x | shared-prefix batch {ms['shared']:.0f} ms = "
          f"{m['loop'] / m['shared']:.2f}x the loop (target >= 10x; wall-clock {wall_x:.2f}x)")
    print(f"[{kind}] attention extraction: 1 scene {ms['ext1']:.1f} vs plain {ms['plain1']:.1f} ms = "
          f"{m['ext1'] / m['plain1']:.3f}x | LOO batch {ms['extL']:.0f} vs plain {ms['plainL']:.0f} ms = "
          f"{m['extL'] / m['plainL']:.3f}x (target <= 1.1x)")
    return m


def _bench_readouts(model: Any, scene: Any, repeats: int) -> dict[str, float]:
    """Time each read-out of `attnimp score` on one scene, interleaved; print the shares and the ratios."""
    import contextlib

    import numpy as np
    import torch

    from attnimp_sumo.common.config import ImportanceConfig
    from attnimp_sumo.model.batch import collate
    from attnimp_sumo.model.importance import mode_deltas, run_removals, saliency, score_scenes, scorers
    from attnimp_sumo.scoring.attention import normalise_gamma, rollout
    from attnimp_sumo.scoring.mechanisms import scene_labels
    from attnimp_sumo.scoring.table import scores_table

    cfg = ImportanceConfig()
    kind = model.cfg.a2a_kind
    one = collate([scene])
    view = run_removals(model, [scene], cfg.max_copies, cfg.min_angle_displacement)[0]
    names = list(scorers(kind, cfg))
    baselines = {n: f for n, f in scorers(kind, cfg).items()
                 if n in ("distance", "ttc", "closest_approach", "lane_relation", "lane_relation_mapped")}
    result = score_scenes(model, [scene], cfg)

    def attention() -> None:  # the factual pass with the attention vectors, gamma normalised
        out = model(one, return_attention=True)
        for rec in out.attention:
            into = rec.dst == 0
            g = np.bincount(rec.src[into].numpy(), weights=rec.vectors[into].norm(dim=1).numpy(),
                            minlength=scene.num_agents)
            normalise_gamma(g[None])

    def table(levels: list[str]) -> None:
        res = score_scenes(model, [scene], cfg, levels)
        scores_table([scene], res, kind, names, model.cfg.a2a_layers)

    parts: dict[str, Any] = {
        "attention": attention,
        "rollout": lambda: rollout(view.mats),
        "saliency probes": lambda: saliency(model, [scene], cfg.saliency_probes, cfg.seed, cfg.max_copies),
        "mode deltas": lambda: mode_deltas(view.modes_before, view.probs_before, view.modes_after, view.probs_after),
        "model leave-one-out": lambda: run_removals(model, [scene], cfg.max_copies, cfg.min_angle_displacement),
        "baselines": lambda: [f(scene, None) for f in baselines.values()],
        "mechanisms": lambda: scene_labels(scene),
        "table rows": lambda: scores_table([scene], result, kind, names, model.cfg.a2a_layers),
    }
    wholes = {"score (all)": lambda: table(["all"]), "score (report)": lambda: table(["report"]),
              "score (paper)": lambda: table(["paper"]),
              "paper top-k removals": lambda: run_removals(model, [scene], cfg.max_copies, cfg.min_angle_displacement,
                                                           every_removal=[False]),
              "forward": lambda: model(one)}
    cases = {**parts, **wholes}
    times: dict[str, list[float]] = {k: [] for k in cases}
    with torch.no_grad():
        for k, fn in cases.items():  # warm-up (saliency needs its gradients: enabled inside)
            with torch.enable_grad() if k in ("saliency probes", "score (all)") else contextlib.nullcontext():
                fn()
        for _ in range(repeats):
            for k, fn in cases.items():
                with torch.enable_grad() if k in ("saliency probes", "score (all)") else contextlib.nullcontext():
                    times[k].append(_cpu_time(fn)[0])
    m = {k: statistics.median(v) for k, v in times.items()}
    total = sum(m[k] for k in parts)
    print(f"[{kind}] attnimp score on this scene, read-out by read-out (median CPU ms, share of their sum "
          f"{total * 1e3:.0f} ms):")
    print("    " + " | ".join(f"{k} {m[k] * 1e3:.1f} ({100 * m[k] / total:.0f}%)" for k in parts))
    floor = m["forward"] + m["model leave-one-out"]
    print(f"[{kind}] floor = one factual forward pass {m['forward'] * 1e3:.1f} ms + one batched removal pass "
          f"{m['model leave-one-out'] * 1e3:.1f} ms = {floor * 1e3:.1f} ms; score --readouts all "
          f"{m['score (all)'] * 1e3:.0f} ms = {m['score (all)'] / floor:.2f}x the floor (target <= 3x) | report "
          f"{m['score (report)'] * 1e3:.0f} ms = {m['score (report)'] / floor:.2f}x | paper "
          f"{m['score (paper)'] * 1e3:.0f} ms = {m['score (paper)'] / floor:.2f}x (its top-k removals "
          f"{m['paper top-k removals'] * 1e3:.1f} ms)")
    return m
