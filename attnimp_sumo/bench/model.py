"""``attnimp bench model``: training throughput and inference latency of both A2A kinds, side by side.

Also home of :func:`synthetic_scene`, a small valid :class:`~attnimp_sumo.common.scene.Scene` (a straight
two-way road, constant-velocity traffic) used by this benchmark when no dataset is given and by the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from attnimp_sumo.common.scene import Scene, make_scene_id

LANE_WIDTH = 3.2  # [m]


def synthetic_scene(seed: int, num_agents: int = 8, lanes_per_direction: int = 2, history_steps: int = 20,
                    future_steps: int = 80, dt: float = 0.1, seg: float = 2.0, road_half_length: float = 120.0,
                    scales: tuple[int, ...] = (1, 2, 4, 8, 16, 32)) -> Scene:
    """A straight two-way road along x with ``lanes_per_direction`` lanes each way, the ego at the origin
    heading +x in the rightmost forward lane (y = 0), the others at constant velocity in random lanes
    (forward lanes y >= 0 drive +x, backward lanes y < 0 drive -x). The last agent leaves the recording
    half way through the future (its later steps are invalid) when there are at least three agents.
    """
    rng = np.random.default_rng(seed)
    h, f = history_steps + 1, future_steps
    t_hist = (np.arange(h) - history_steps) * dt  # [s], last = 0
    t_fut = (np.arange(1, f + 1)) * dt
    # lanes: index 0..L-1 forward (y = k * w), L..2L-1 backward (y = -(k + 1) * w)
    lane_y = [k * LANE_WIDTH for k in range(lanes_per_direction)] + [
        -(k + 1) * LANE_WIDTH for k in range(lanes_per_direction)]
    lane_dir = [1.0] * lanes_per_direction + [-1.0] * lanes_per_direction
    n_per_lane = int(2 * road_half_length / seg)
    ctr, vec, lane_of, node_lane = [], [], [], []
    for li, (y, d) in enumerate(zip(lane_y, lane_dir, strict=True)):
        xs = -road_half_length + seg * (np.arange(n_per_lane) + 0.5)
        if d < 0:
            xs = xs[::-1]
        for x in xs:
            ctr.append((x, y))
            vec.append((d * seg, 0.0))
            lane_of.append(li)
            node_lane.append(f"road_{'f' if d > 0 else 'b'}_{li % lanes_per_direction}")
    ctr_a = np.asarray(ctr, np.float32)
    base = np.arange(len(lane_y)) * n_per_lane
    suc = {}
    for s in scales:
        u = np.concatenate([base[li] + np.arange(n_per_lane - s) for li in range(len(lane_y))])
        suc[s] = np.stack([u, u + s], 1).astype(np.int64) if u.size else np.zeros((0, 2), np.int64)
    left, right = [], []
    for li in range(len(lane_y)):
        k = li % lanes_per_direction
        fwd = li < lanes_per_direction
        # left of a forward lane is the next one out (higher y); of a backward lane, the one towards y=0
        lnb = li + 1 if k + 1 < lanes_per_direction else None
        rnb = li - 1 if k > 0 else None
        for idx in range(n_per_lane):
            u = base[li] + idx
            for nb, out in ((lnb, left), (rnb, right)):
                if nb is not None:
                    v = base[nb] + idx  # same x (both directions are built in their driving order)
                    out.append((u, v))
        del fwd
    # agents
    a = num_agents
    lane = np.concatenate([[0], rng.integers(0, len(lane_y), a - 1)]) if a > 1 else np.array([0])
    x0 = np.concatenate([[0.0], rng.uniform(-70, 70, a - 1)])
    speed = rng.uniform(4.0, 14.0, a)
    y0 = np.asarray([lane_y[k] for k in lane])
    d = np.asarray([lane_dir[k] for k in lane])
    t = np.concatenate([t_hist, t_fut])
    xs = x0[:, None] + d[:, None] * speed[:, None] * t[None, :]
    xy = np.stack([xs, np.broadcast_to(y0[:, None], xs.shape)], -1).astype(np.float32)
    yaw = np.where(d > 0, 0.0, np.pi)[:, None].repeat(t.size, 1).astype(np.float32)
    valid = np.ones((a, h + f), dtype=bool)
    if a >= 3:
        valid[-1, h + f // 2:] = False
        if rng.random() < 0.5:
            valid[-1, : h // 2] = False  # also entered late
    xy[~valid] = 0.0
    yaw[~valid] = 0.0
    sp = np.where(valid, speed[:, None], 0.0).astype(np.float32)
    ids = np.asarray(["ego"] + [f"veh{i}" for i in range(1, a)])
    scene = Scene(
        scene_id=make_scene_id("synthetic", seed, 100.0, "ego"), scenario="synthetic", seed=seed, t0=100.0,
        ego_id="ego", origin=np.zeros(2), heading=0.0, agent_ids=ids,
        hist_xy=xy[:, :h].copy(), hist_yaw=yaw[:, :h].copy(), hist_speed=sp[:, :h].copy(),
        hist_valid=valid[:, :h].copy(), fut_xy=xy[:, h:].copy(), fut_yaw=yaw[:, h:].copy(),
        fut_valid=valid[:, h:].copy(),
        agent_size=np.tile(np.asarray([[4.5, 1.8]], np.float32), (a, 1)),
        agent_type=np.zeros(a, np.int64), agent_lane=np.asarray([node_lane[base[k]] for k in lane]),
        node_lane=np.asarray(node_lane), node_ctr=ctr_a, node_vec=np.asarray(vec, np.float32),
        node_width=np.full(len(ctr), LANE_WIDTH, np.float32), node_speed_limit=np.full(len(ctr), 13.9, np.float32),
        node_is_junction=np.zeros(len(ctr), bool), node_tl_controlled=np.zeros(len(ctr), bool),
        suc_edges=suc, left_edges=np.asarray(left, np.int64).reshape(-1, 2),
        right_edges=np.asarray(right, np.int64).reshape(-1, 2),
    )
    return scene.validate()


#: The training settings of the first shipped checkpoints (batch 16, float32, one thread, no extra inputs):
#: the reference every training-throughput ratio of this benchmark is measured against, side by side.
BEFORE = {"batch_size": 16, "precision": "float32", "threads": 1, "inputs": ()}


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser(
        "model", help="predictor training throughput and inference latency, both A2A kinds",
        description="Times a training step (forward + backward + Adam, the trainer's own train_step) for the "
                    "lanegcn and transformer kinds on the same scenes, in the settings given here and in the "
                    "first shipped checkpoints' settings (batch 16, float32, 1 thread, no traffic-light / "
                    "signal / lane inputs), side by side with their ratio; then inference latency with and "
                    "without attention extraction.",
    )
    p.add_argument("--dataset", default=None, help="dataset folder to take scenes from (default: synthetic scenes)")
    p.add_argument("--split", default="train", help="split of --dataset to use (default: train)")
    p.add_argument("--scenes", type=int, default=128, help="number of scenes (default: 128)")
    p.add_argument("--batch-size", type=int, default=64, help="training batch size (default: 64)")
    p.add_argument("--precision", default="bfloat16", choices=("float32", "bfloat16"),
                   help="training precision (default: bfloat16 autocast)")
    p.add_argument("--repeats", type=int, default=2, help="timed passes over the scenes (default: 2)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads for the new settings (default: 2)")
    p.add_argument("--config", default=None,
                   help="TOML with a [model] section to start from (a2a_kind is varied; default: the shipped "
                        "lanegcn config's [model], all scene features as inputs)")
    p.set_defaults(func=run)


def _train_rate(scenes: list, mcfg, batch_size: int, precision: str, threads: int, repeats: int) -> float:
    """Training scenes/s of ``mcfg`` in these settings (one warm-up step, then ``repeats`` passes)."""
    import torch

    from attnimp_sumo.common.config import TrainConfig
    from attnimp_sumo.model.batch import collate
    from attnimp_sumo.model.network import build_model
    from attnimp_sumo.model.train import train_step

    torch.set_num_threads(threads)
    tcfg = TrainConfig(batch_size=batch_size, precision=precision)
    model = build_model(mcfg, seed=0).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    train_step(model, opt, collate(scenes[:batch_size]), tcfg)  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        for i in range(0, len(scenes), batch_size):  # collation timed too: it is part of training
            train_step(model, opt, collate(scenes[i: i + batch_size]), tcfg)
    return repeats * len(scenes) / (time.perf_counter() - t)


def run(args: argparse.Namespace) -> int:
    import torch

    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.common.config import ModelConfig
    from attnimp_sumo.common.scene import SCENE_FEATURES
    from attnimp_sumo.model.batch import collate
    from attnimp_sumo.model.network import build_model, num_parameters

    if args.scenes < 1 or args.batch_size < 1 or args.repeats < 1 or args.threads < 1:
        raise ValueError("bench model: --scenes, --batch-size, --repeats and --threads must be >= 1")
    base = ModelConfig(inputs=SCENE_FEATURES)
    if args.config:
        base = cfgmod.load_section(ModelConfig, cfgmod.read_config(args.config, ("model", "train")), "model")
    if args.dataset:
        from attnimp_sumo.model.checkpoints import check_inputs
        from attnimp_sumo.scenes.shards import load_dataset

        check_inputs(base, args.dataset)
        scenes = load_dataset(args.dataset, split=args.split)[: args.scenes]
        if not scenes:
            raise ValueError(f"{args.dataset}: no scenes in split {args.split!r}")
        src = f"{len(scenes)} scenes of {args.dataset} [{args.split}]"
    else:
        scenes = [synthetic_scene(i, num_agents=12) for i in range(args.scenes)]
        src = f"{len(scenes)} synthetic scenes (12 agents, 4 lanes)"
    h, f = scenes[0].history_len, scenes[0].future_len
    agents = sum(s.num_agents for s in scenes)
    nodes = sum(s.num_nodes for s in scenes)
    now = {"batch_size": args.batch_size, "precision": args.precision, "threads": args.threads,
           "inputs": tuple(base.inputs)}
    print(f"bench model: {src}; {agents / len(scenes):.1f} agents and {nodes / len(scenes):.0f} lane nodes per scene")
    for name, st in (("before", BEFORE), ("now", now)):
        print(f"  {name:<7} batch {st['batch_size']}, {st['precision']}, {st['threads']} thread(s), inputs "
              f"{list(st['inputs']) or 'none'}")
    print(f"{'kind':<12}{'params':>10}{'train before':>14}{'train now':>11}{'ratio':>7}"
          f"{'infer ms/scene':>16}{'infer+attn ms':>15}")
    for kind in ("lanegcn", "transformer"):
        rates = {}
        for name, st in (("before", BEFORE), ("now", now)):
            mcfg = dataclasses.replace(base, a2a_kind=kind, history_steps=h, future_steps=f, inputs=st["inputs"])
            rates[name] = _train_rate(scenes, mcfg, st["batch_size"], st["precision"], st["threads"], args.repeats)
        mcfg = dataclasses.replace(base, a2a_kind=kind, history_steps=h, future_steps=f)
        model = build_model(mcfg, seed=0).eval()
        torch.set_num_threads(1)
        one = [collate([s]) for s in scenes]
        times = {}
        with torch.no_grad():
            for attn in (False, True):
                model(one[0], return_attention=attn)
                t = time.perf_counter()
                for _ in range(args.repeats):
                    for b in one:
                        model(b, return_attention=attn)
                times[attn] = 1000 * (time.perf_counter() - t) / (args.repeats * len(one))
        print(f"{kind:<12}{num_parameters(model):>10,}{rates['before']:>14.1f}{rates['now']:>11.1f}"
              f"{rates['now'] / rates['before']:>6.2f}x{times[False]:>16.2f}{times[True]:>15.2f}")
    print("train: scenes/s (collation included); inference: one scene per pass, 1 thread")
    return 0
