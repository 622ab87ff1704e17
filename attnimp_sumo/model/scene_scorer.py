"""The scene scorer ``supervised_scene``: a learned importance scorer that reads the same scene tensors as
the predictor (``model.batch.collate``: every agent's history, the lane graph, the lights and the signals
its ``[model] inputs`` name), never a hand-made feature row (torch, never libsumo).

Network (:class:`SceneScorerNet`):

* a **trunk**: the predictor's encoder (ActorNet -> MapNet -> A2M -> M2M -> M2A -> A2A,
  ``network.Predictor.encode``) without its trajectory head. ``trunk = "predictor"`` starts from the
  weights of a trained predictor (``freeze_trunk`` keeps them fixed, else they are fine-tuned at
  ``trunk_lr``); ``trunk = "own"`` is a freshly initialised network of the ``[model]`` config given;
* a **head** of its own (always trained): ``head_layers`` x (attention of every agent over the lane
  nodes near it, LaneGCN's ``Att`` as M2A; then multi-head attention over the agents, ``TransformerA2A``),
  then per (ego, j) an MLP on [h_j, h_ego, h_j * h_ego, g(ego, j) of the last head layer (0 without an
  edge), its mean softmax weight, the pair's geometry in the ego frame from the batch tensors (offset,
  distance, relative heading, both speeds, relative velocity, closing speed, history validity, size) and,
  with the ``lanes`` input, the lane-membership flags the predictor's A2A edges carry (same lane, j's lane a
  successor of the ego's, the ego's of j's)] -> one score, read as the predicted log10 of the simulated traj
  delta [m] of deleting j.

Labels, loss and selection are the supervised scorer's (``model.supervised``, reused, not copied): the loo
branches of counterfactuals folders joined on (scene_id, removed_ids == [j]) (``read_counterfactuals``,
``_label_rows``), y = log10(max(delta, floor)) with the placebo floor (``resolve_floor``); per batch of
scenes ListNet (``listnet_loss``) over the scenes with an effect plus ``reg_weight`` x the squared error of
the score against y; validation scenarios split per family (``split_scenarios``); after every epoch
precision@1 + per-scene Spearman (``ranking_summary``) on them, the best epoch (averaged over
``select_window`` epochs) kept, early stop after ``patience`` epochs.

Training (:func:`train_scene_scorer`) resumes after a kill: the state (weights, optimiser, history, the
step reached inside the epoch) is saved to OUT/state.pt every ``save_every_steps`` steps and at the end of
every epoch; the batch order is fixed by (seed, epoch) and dropout reseeded by (seed, epoch, step), so a
resumed run reaches the same weights. Every line of progress also goes to OUT/train.log.

The checkpoint (:func:`save_scene_scorer`) holds tensors and plain types only (``torch.load(...,
weights_only=True)`` reads it): the scorer config, the trunk's model config, the weights, the scene
settings of the data it was trained on (``[horizon]``, ``[scene]``, the input features) and what it was
trained on. Applied to a dataset whose horizon, scene settings or input features differ, it is refused in
one line naming both (:meth:`SceneScorer.check_dataset`). It carries its own trunk, so it scores beside
any ``--checkpoint`` of ``attnimp score``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from attnimp_sumo.common.config import ModelConfig, from_dict, to_dict
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model import supervised as sup
from attnimp_sumo.model.batch import EDGE_DIM, LANE_EDGE_DIM, Batch, collate
from attnimp_sumo.model.layers import Att, TransformerA2A
from attnimp_sumo.model.network import Predictor, _lane_pair_in

FORMAT = "attnimp-scene-scorer"
FORMAT_VERSION = 1
#: The scorer's name in scores.parquet (score_supervised_scene / rank_supervised_scene).
NAME = "supervised_scene"
TRUNKS = ("predictor", "own")
#: Geometry columns of a pair (ego, j), then LANE_PAIR_DIM lane flags with the ``lanes`` input.
PAIR_DIM = 16
LANE_PAIR_DIM = 3
#: The [horizon] and [scene] keys of a dataset's config.toml that a scorer must see unchanged.
SCENE_KEYS = {"horizon": ("history_steps", "future_steps"),
              "scene": ("radius", "lane_segment_length", "dilation_scales", "max_agents")}


@dataclasses.dataclass(frozen=True)
class SceneScorerConfig:
    """Settings of ``attnimp train-scorer --kind scene`` (``[scene_scorer]`` of its --config; written to
    OUT/config.toml).

    trunk: "predictor" (start from the weights of --predictor's encoder) or "own" (a fresh encoder of the
    config's ``[model]`` table). freeze_trunk: keep the trunk's weights fixed (only the head learns; with
    "own" this is refused, a random frozen trunk is useless). head_layers: the head's own (M2A lane
    attention, A2A agent attention) pairs. head_hidden: width of the pair MLP (two hidden layers), dropout
    after each. floor, min_floor, tau, reg_weight, val_share, select_window, patience, seed: as the
    supervised scorer's (``model.supervised.SupervisedConfig``). lr: AdamW learning rate of the head (and of
    an own trunk); trunk_lr: of a fine-tuned predictor trunk (smaller: it starts trained). batch_scenes:
    scenes per step. grad_clip: max gradient norm. save_every_steps: the state is also saved inside an
    epoch this often. max_placebo_rate: the share of placebo branches above min_floor past which the
    labels of a counterfactuals folder are reported as noisy (a warning naming the folders and runs).
    lane_lookahead [m]: of the lane-relation rule reported beside it on validation (not an input).
    """

    trunk: str = "predictor"
    freeze_trunk: bool = False
    head_layers: int = 1
    head_hidden: int = 64
    dropout: float = 0.1
    floor: float | str = "auto"
    min_floor: float = 1e-3
    tau: float = 0.5
    reg_weight: float = 0.1
    epochs: int = 60
    patience: int = 10
    lr: float = 1e-3
    trunk_lr: float = 2e-4
    weight_decay: float = 1e-4
    batch_scenes: int = 16
    grad_clip: float = 5.0
    val_share: float = 0.2
    select_window: int = 3
    save_every_steps: int = 200
    max_placebo_rate: float = 0.01
    seed: int = 0
    lane_lookahead: float = 60.0

    def __post_init__(self) -> None:
        w = "scene_scorer"
        if self.trunk not in TRUNKS:
            raise ValueError(f"{w}.trunk: expected one of {list(TRUNKS)}, got {self.trunk!r}")
        if self.trunk == "own" and self.freeze_trunk:
            raise ValueError(f"{w}.freeze_trunk: an own trunk starts random; freezing it leaves only the head to "
                             f"learn (use trunk = \"predictor\" to freeze a trained one)")
        if isinstance(self.floor, str):
            if self.floor != "auto":
                raise ValueError(f"{w}.floor: expected \"auto\" or a delta in metres, got {self.floor!r}")
        elif not (isinstance(self.floor, int | float) and 0 < float(self.floor) < 10):
            raise ValueError(f"{w}.floor: expected \"auto\" or a delta in (0, 10) m, got {self.floor!r}")
        if not 0 < self.min_floor < 10:
            raise ValueError(f"{w}.min_floor: expected a delta in (0, 10) m, got {self.min_floor}")
        if self.tau <= 0 or self.reg_weight < 0:
            raise ValueError(f"{w}.tau must be > 0 and {w}.reg_weight >= 0")
        if self.head_layers < 0 or self.head_hidden < 1 or not 0 <= self.dropout < 1:
            raise ValueError(f"{w}: expected head_layers >= 0, head_hidden >= 1, dropout in [0, 1)")
        if min(self.epochs, self.patience, self.batch_scenes, self.select_window, self.save_every_steps) < 1:
            raise ValueError(f"{w}.epochs, .patience, .batch_scenes, .select_window, .save_every_steps: expected >= 1")
        if self.lr <= 0 or self.trunk_lr <= 0 or self.weight_decay < 0 or self.grad_clip <= 0:
            raise ValueError(f"{w}.lr, .trunk_lr and .grad_clip must be > 0 and .weight_decay >= 0")
        if not 0 < self.val_share < 1:
            raise ValueError(f"{w}.val_share: expected in (0, 1), got {self.val_share}")
        if not 0 <= self.max_placebo_rate < 1:
            raise ValueError(f"{w}.max_placebo_rate: expected in [0, 1), got {self.max_placebo_rate}")


# ---------------------------------------------------------------------------------------------- network


def _rot(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x, y) rotated by minus the angle of (c, s): into a frame with that heading."""
    return c * x + s * y, -s * x + c * y


def pair_features(batch: Batch, ego: torch.Tensor, lanes: bool) -> torch.Tensor:
    """(A, PAIR_DIM [+ LANE_PAIR_DIM]) the pair (ego of its scene, agent) from the batch tensors, in the
    ego's frame at t0: offset / 50, distance / 50, log1p distance, cos / sin of the relative heading, both
    speeds / 10, relative velocity / 10, closing speed / 10, share of valid history, both valid at t0,
    length / 5, width / 2, the agent's acceleration over the last second / 3; with ``lanes``: on the ego's
    lane, on a successor lane of the ego's, the ego on a successor of its."""
    pos, yaw = batch.agent_pos, batch.agent_yaw
    valid = batch.hist_valid
    spd = batch.hist_speed[:, -1] * valid[:, -1]
    c, s = torch.cos(yaw[ego]), torch.sin(yaw[ego])
    rx, ry = _rot(pos[:, 0] - pos[ego, 0], pos[:, 1] - pos[ego, 1], c, s)
    dist = torch.sqrt(rx * rx + ry * ry + 1e-12)
    dyaw = yaw - yaw[ego]
    vx, vy = spd * torch.cos(yaw), spd * torch.sin(yaw)
    dvx, dvy = _rot(vx - vx[ego], vy - vy[ego], c, s)
    closing = -(rx * dvx + ry * dvy) / dist.clamp_min(1e-3)
    k = min(10, valid.shape[1] - 1)
    ok = valid[:, -1] & valid[:, -1 - k]
    acc = torch.where(ok, (batch.hist_speed[:, -1] - batch.hist_speed[:, -1 - k]) / (0.1 * k), torch.zeros_like(spd))
    cols = [rx / 50, ry / 50, dist / 50, torch.log1p(dist), torch.cos(dyaw), torch.sin(dyaw), spd / 10,
            spd[ego] / 10, dvx / 10, dvy / 10, closing / 10, valid.float().mean(1),
            (valid[:, -1] & valid[ego, -1]).float(), batch.agent_size[:, 0] / 5, batch.agent_size[:, 1] / 2,
            acc / 3]
    if lanes:
        la, le = batch.agent_lane, batch.agent_lane[ego]
        known = (la >= 0) & (le >= 0)
        cols += [(known & (la == le)).float(), (known & _lane_pair_in(le, la, batch.lane_succ)).float(),
                 (known & _lane_pair_in(la, le, batch.lane_succ)).float()]
    return torch.stack(cols, 1)


class SceneScorerNet(nn.Module):
    """Trunk (the predictor's encoder, without its head) + the scorer's head; see the module docstring.
    ``forward(batch)`` -> (A,) scores, the score of agent j being that of the pair (its scene's ego, j); the
    egos' own entries are meaningless."""

    def __init__(self, model_cfg: ModelConfig, cfg: SceneScorerConfig) -> None:
        super().__init__()
        self.model_cfg, self.cfg = model_cfg, cfg
        self.trunk = Predictor(model_cfg)
        del self.trunk.pred_net  # the trajectory head is not part of the scorer
        n = model_cfg.hidden
        self.lanes = "lanes" in model_cfg.inputs
        ed = EDGE_DIM + LANE_EDGE_DIM * self.lanes
        heads = model_cfg.heads if n % model_cfg.heads == 0 else 1
        self.head_m2a = nn.ModuleList([Att(n, n, ed) for _ in range(cfg.head_layers)])
        self.head_a2a = nn.ModuleList([TransformerA2A(n, heads, ed) for _ in range(cfg.head_layers)])
        d_in = 4 * n + 1 + PAIR_DIM + LANE_PAIR_DIM * self.lanes
        h = cfg.head_hidden
        self.mlp = nn.Sequential(nn.Linear(d_in, h), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(h, h), nn.ReLU(),
                                 nn.Dropout(cfg.dropout), nn.Linear(h, 1))

    def trunk_parameters(self) -> list[nn.Parameter]:
        return list(self.trunk.parameters())

    def head_parameters(self) -> list[nn.Parameter]:
        ids = {id(p) for p in self.trunk.parameters()}
        return [p for p in self.parameters() if id(p) not in ids]

    def forward(self, batch: Batch) -> torch.Tensor:
        frozen = self.cfg.freeze_trunk
        if frozen:
            self.trunk.eval()
        with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
            actors, nodes, _, edges = self.trunk.encode(batch)
        g_last = w_last = None
        e = edges["a2a"]
        for m2a, a2a in zip(self.head_m2a, self.head_a2a, strict=True):
            actors = m2a(actors, nodes, edges["m2a"])[0]
            actors, g_last, w_last, _ = a2a(actors, e)
        ego = batch.agent_offset[batch.agent_scene]  # (A,) the ego of each agent's scene
        n = actors.shape[1]
        g = torch.zeros(actors.shape[0], n)
        w = torch.zeros(actors.shape[0], 1)
        if g_last is not None and e.dst.numel():
            into = e.dst == ego[e.src]  # edges j -> ego of j's scene (one per j within a2a_dist)
            g = g.index_copy(0, e.src[into], g_last[into])
            w = w.index_copy(0, e.src[into], w_last[into].mean(1, keepdim=True))
        x = torch.cat([actors, actors[ego], actors * actors[ego], g, w, pair_features(batch, ego, self.lanes)], 1)
        return self.mlp(x).squeeze(-1)


def build_net(model_cfg: ModelConfig, cfg: SceneScorerConfig, predictor: Predictor | None = None) -> SceneScorerNet:
    """A fresh net (weights seeded by ``cfg.seed``); with ``trunk = "predictor"`` its trunk is a copy of
    ``predictor``'s encoder."""
    torch.manual_seed(cfg.seed)
    net = SceneScorerNet(model_cfg, cfg)
    if cfg.trunk == "predictor":
        if predictor is None:
            raise ValueError("scene_scorer.trunk = \"predictor\" needs a predictor checkpoint (--predictor)")
        state = {k: v for k, v in predictor.state_dict().items() if not k.startswith("pred_net.")}
        net.trunk.load_state_dict(state, strict=True)
    return net


def num_parameters(net: nn.Module, trainable: bool = False) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad or not trainable)


# ------------------------------------------------------------------------------------- scene settings


def scene_settings(dataset: str | Path) -> dict[str, Any]:
    """What a scorer must see unchanged in the scenes it scores: the dataset's [horizon] and [scene] keys
    (:data:`SCENE_KEYS`) and its input features (from its config.toml; plain types)."""
    from attnimp_sumo.common.config import read_toml
    from attnimp_sumo.scenes.shards import dataset_features

    p = Path(dataset) / "config.toml"
    data = read_toml(p) if p.is_file() else {}
    out: dict[str, Any] = {}
    for sec, keys in SCENE_KEYS.items():
        got = data.get(sec, {})
        out[sec] = {k: got[k] for k in keys if k in got}
    out["features"] = list(dataset_features(dataset))
    return json.loads(json.dumps(out))


def check_scene_settings(trained: dict[str, Any], dataset: str | Path, who: str) -> None:
    """Refuse, in one line naming both, a dataset whose horizon, scene radius (or another [scene] key) or
    input features differ from those the scorer was trained on."""
    have = scene_settings(dataset)
    for sec, keys in SCENE_KEYS.items():
        for k in keys:
            a, b = trained.get(sec, {}).get(k), have.get(sec, {}).get(k)
            if a is not None and b is not None and a != b:
                raise ValueError(f"{who}: trained on scenes with [{sec}] {k} = {a!r}, but the dataset {dataset} has "
                                 f"{k} = {b!r}; rebuild the dataset with the scorer's settings or retrain the scorer")
    need = [f for f in trained.get("inputs", []) if f not in have["features"]]
    if need:
        raise ValueError(f"{who}: reads the scene features {list(trained.get('inputs', []))}, but the dataset "
                         f"{dataset} was built with {have['features'] or 'none'} (missing {need[0]!r}); rebuild it "
                         f"with `attnimp dataset build`")


# ------------------------------------------------------------------------------------------ checkpoint


def _plain(x: Any) -> Any:
    """Plain Python (json round trip: numpy scalars -> float / int), for a weights_only checkpoint."""
    return json.loads(json.dumps(x, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


def save_scene_scorer(path: str | Path, net: SceneScorerNet, meta: dict[str, Any]) -> None:
    """Write the checkpoint atomically: tensors and plain types only (loadable with weights_only=True)."""
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": _plain(to_dict(net.cfg)),
               "model_config": _plain(to_dict(net.model_cfg)),
               "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}, **_plain(meta)}
    sup._atomic_torch_save(payload, Path(path))


def read_torch_plain(p: Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` of ``p``, or one ValueError line naming it."""
    if not p.is_file():
        raise ValueError(f"{p}: {what} not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"{p}: not a readable {what} (torch.load weights_only: {type(e).__name__})") from None


@dataclasses.dataclass
class SceneScorer:
    """A trained scene scorer (eval mode) with what it was trained on; the interface of ``attnimp score``'s
    scorers (``name``, ``check_predictor``, ``check_dataset``, ``score``)."""

    net: SceneScorerNet
    meta: dict[str, Any]
    path: str = ""
    name: str = NAME

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.net.model_cfg.inputs)

    def check_predictor(self, model: Predictor, checkpoint: str | Path) -> None:
        """Nothing to check: the scene scorer carries its own trunk and reads no predictor output."""

    def check_dataset(self, dataset: str | Path) -> None:
        check_scene_settings(self.meta["scene"], dataset, f"the scene scorer {self.path}".rstrip())

    def score_scenes(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        """(A-1,) float64 per scene, higher = more important (a predicted log10 sim traj delta [m])."""
        if not scenes:
            return []
        self.net.eval()
        with torch.no_grad():
            batch = collate(list(scenes))
            s = self.net(batch).double().numpy()
        off = batch.agent_offset.numpy()
        return [s[int(off[k]) + 1:int(off[k + 1])] for k in range(len(scenes))]

    def score(self, predictor: Any, scenes: Sequence[Scene], views: Any = None) -> list[np.ndarray]:
        return self.score_scenes(scenes)


def load_scene_scorer(path: str | Path) -> SceneScorer:
    """A scene scorer checkpoint, read strictly with weights_only=True: another format or version, a config
    that is not valid here, weights that do not fit or NaN weights are refused in one line."""
    p = Path(path)
    ck = read_torch_plain(p, "scene scorer checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else None
        raise ValueError(f"{p}: not a scene scorer checkpoint (format {fmt!r}; `attnimp train-scorer --kind scene` "
                         f"writes {FORMAT!r})")
    if ck.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{p}: scene scorer format_version {ck.get('format_version')!r}, this attnimp-sumo reads "
                         f"{FORMAT_VERSION}; retrain with `attnimp train-scorer --kind scene`")
    try:
        cfg = from_dict(SceneScorerConfig, ck.get("config") or {}, "config")
        model_cfg = from_dict(ModelConfig, ck.get("model_config") or {}, "model_config")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    for key in ("scene", "training"):
        if key not in ck:
            raise ValueError(f"{p}: scene scorer checkpoint lacks {key!r}")
    state = ck.get("state_dict") or {}
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{p}: scene scorer holds NaN or infinite weights in {bad[0]}")
    net = SceneScorerNet(model_cfg, cfg)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{p}: weights do not fit the scorer's config ({str(e).splitlines()[0]})") from None
    net.eval()
    meta = {k: v for k, v in ck.items() if k not in ("format", "format_version", "config", "model_config",
                                                      "state_dict")}
    return SceneScorer(net, meta, str(p))


def load_any_scorer(path: str | Path) -> Any:
    """A scorer checkpoint of either kind (``attnimp score --supervised``): a scene scorer (this module) or
    the MLP of ``model.supervised``, told apart by its format; a shipped name ("supervised") resolves to
    attnimp_sumo/checkpoints/<name>.pt."""
    p = Path(path)
    if not p.exists() and "/" not in str(path):
        shipped = Path(__file__).resolve().parent.parent / "checkpoints" / f"{str(path).removesuffix('.pt')}.pt"
        if shipped.is_file():
            p = shipped
    if p.is_file():
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - not a plain checkpoint: the supervised loader reports it
            ck = None
        if isinstance(ck, dict) and ck.get("format") == FORMAT:
            return load_scene_scorer(p)
    scorer = sup.load_scorer(p)
    scorer.name = "supervised"
    return scorer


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


# ------------------------------------------------------------------------------------------- training


def _batch(lab: Labelled, ks: Sequence[int]) -> tuple[Batch, torch.Tensor, np.ndarray]:
    """Collate labelled scenes ks: (batch, global batch indices of their labelled agents, row indices)."""
    picked = [lab.agents_of(int(k)) for k in ks]
    batch = collate([lab.scenes[p] for p, _, _ in picked])
    off = batch.agent_offset.numpy()
    idx = np.concatenate([off[i] + loc for i, (_, loc, _) in enumerate(picked)])
    rows = np.concatenate([np.arange(sl.start, sl.stop) for _, _, sl in picked])
    return batch, torch.from_numpy(idx.astype(np.int64)), rows


def batch_loss(net: SceneScorerNet, lab: Labelled, ks: Sequence[int], floor_y: float, cfg: SceneScorerConfig
               ) -> tuple[torch.Tensor, float, float]:
    """ListNet over the scenes with an effect + reg_weight x squared error, as ``supervised._batch_loss``."""
    batch, idx, rows = _batch(lab, ks)
    sizes = np.array([lab.rows.starts[k + 1] - lab.rows.starts[k] for k in ks])
    y = torch.from_numpy(lab.rows.y[rows].astype(np.float32))
    seg = torch.from_numpy(np.repeat(np.arange(len(ks)), sizes))
    ymax = np.array([lab.rows.y[lab.rows.starts[k]:lab.rows.starts[k + 1]].max() for k in ks])
    signal = torch.from_numpy((ymax > floor_y + 1e-9) & (sizes >= 2))
    s = net(batch)[idx]
    rank = sup.listnet_loss(s, y, seg, len(ks), cfg.tau, signal)
    reg = ((s - y) ** 2).mean()
    return rank + cfg.reg_weight * reg, float(rank.detach()), float(reg.detach())


def predict(net: SceneScorerNet, lab: Labelled, ks: Sequence[int], batch_scenes: int = 16) -> np.ndarray:
    """Scores of the labelled rows of scenes ks, in row order."""
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(ks), batch_scenes):
            batch, idx, _ = _batch(lab, ks[i:i + batch_scenes])
            out.append(net(batch)[idx].double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def _optimizer(net: SceneScorerNet, cfg: SceneScorerConfig) -> torch.optim.Optimizer:
    groups = [{"params": net.head_parameters(), "lr": cfg.lr}]
    if not cfg.freeze_trunk:
        groups.append({"params": net.trunk_parameters(), "lr": cfg.trunk_lr if cfg.trunk == "predictor" else cfg.lr})
    else:
        for p in net.trunk_parameters():
            p.requires_grad_(False)
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)


class Log:
    """Progress lines to stderr (unless quiet) and, always, appended to a log file."""

    def __init__(self, path: Path | None, echo: bool) -> None:
        self.path, self.echo = path, echo

    def __call__(self, line: str) -> None:
        if self.echo:
            print(line, file=sys.stderr)
        if self.path is not None:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {line}\n")


def fit(net: SceneScorerNet, lab: Labelled, fit_ks: np.ndarray, val_ks: np.ndarray, floor: float,
        cfg: SceneScorerConfig, state_path: Path | None = None, log: Callable[[str], None] = lambda s: None,
        on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Train ``net`` in place (see the module docstring); the best epoch's weights are loaded at the end.
    With ``state_path`` the state is saved every ``save_every_steps`` steps and after every epoch, and an
    existing one is continued (the same weights as an uninterrupted run). ``on_step(epoch, step)`` is
    called after every saved step (tests kill a run there)."""
    opt = _optimizer(net, cfg)
    floor_y = math.log10(floor)
    history: list[dict[str, Any]] = []
    best, best_epoch, best_state, epoch0, step0, sums0 = -math.inf, -1, None, 0, 0, [0.0, 0.0, 0.0]
    if state_path is not None and state_path.is_file():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        net.load_state_dict(st["net"])
        opt.load_state_dict(st["opt"])
        history, best, best_epoch, best_state = st["history"], st["best"], st["best_epoch"], st["best_state"]
        epoch0, step0, sums0 = st["epoch"], st["step"], list(st["sums"])
    val_rows = np.concatenate([np.arange(lab.rows.starts[k], lab.rows.starts[k + 1]) for k in val_ks])
    val_starts = np.r_[0, np.cumsum([lab.rows.starts[k + 1] - lab.rows.starts[k] for k in val_ks])].astype(np.int64)

    def save(epoch: int, step: int, sums: list[float]) -> None:
        if state_path is not None:
            sup._atomic_torch_save({"net": net.state_dict(), "opt": opt.state_dict(), "history": _plain(history),
                                    "best": float(best), "best_epoch": int(best_epoch), "best_state": best_state,
                                    "epoch": int(epoch), "step": int(step), "sums": [float(x) for x in sums]},
                                   state_path)

    stopped = "epochs"
    resumed = {"epoch": epoch0, "step": step0}
    n_fit = len(fit_ks)
    steps_per_epoch = math.ceil(n_fit / cfg.batch_scenes)
    for epoch in range(epoch0, cfg.epochs):
        if best_epoch >= 0 and epoch - best_epoch > cfg.patience:
            stopped = "patience"
            break
        t = time.time()
        order = fit_ks[np.random.default_rng([cfg.seed, epoch]).permutation(n_fit)]
        first = step0 if epoch == epoch0 else 0
        sums = list(sums0) if epoch == epoch0 else [0.0, 0.0, 0.0]
        for step in range(first, steps_per_epoch):
            net.train()
            torch.manual_seed(cfg.seed * 1_000_003 + epoch * 10_007 + step)  # dropout: the same when resumed
            loss, rk, rg = batch_loss(net, lab, order[step * cfg.batch_scenes:(step + 1) * cfg.batch_scenes],
                                      floor_y, cfg)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], cfg.grad_clip)
            opt.step()
            sums = [sums[0] + float(loss.detach()), sums[1] + rk, sums[2] + rg]
            if (step + 1) % cfg.save_every_steps == 0 and step + 1 < steps_per_epoch:
                save(epoch, step + 1, sums)
                log(f"train-scorer: epoch {epoch + 1} step {step + 1}/{steps_per_epoch}: loss "
                    f"{sums[0] / (step + 1):.4f}")
                if on_step is not None:
                    on_step(epoch, step + 1)
        val = sup.ranking_summary(predict(net, lab, val_ks, cfg.batch_scenes), lab.rows.delta[val_rows], val_starts,
                                  floor)
        rec = {"epoch": epoch + 1, "loss": sums[0] / steps_per_epoch, "rank_loss": sums[1] / steps_per_epoch,
               "reg_loss": sums[2] / steps_per_epoch, "val_p_at_1": val["p_at_1"], "val_spearman": val["spearman"],
               "seconds": time.time() - t}
        history.append(rec)
        recent = history[-cfg.select_window:]
        sel = float(np.mean([(h["val_p_at_1"] or 0.0) + (h["val_spearman"] or 0.0) for h in recent]))
        rec["val_selection"] = sel
        if sel > best:
            best, best_epoch = sel, epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        log(f"train-scorer: epoch {epoch + 1}: loss {rec['loss']:.4f} (rank {rec['rank_loss']:.4f}, reg "
            f"{rec['reg_loss']:.4f}); val p@1 {val['p_at_1'] or math.nan:.3f}, Spearman "
            f"{val['spearman'] or math.nan:.3f}; best epoch {best_epoch + 1} ({rec['seconds']:.0f} s, "
            f"{(n_fit - first * cfg.batch_scenes) / max(rec['seconds'], 1e-9):.2f} fit scenes/s with validation)")
        save(epoch + 1, 0, [0.0, 0.0, 0.0])
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    return {"history": history, "best_epoch": best_epoch + 1, "best_selection": best, "stopped": stopped,
            "resumed_at": resumed}


def train_scene_scorer(predictor: Predictor | None, predictor_path: str | Path | None, model_cfg: ModelConfig,
                       dataset: str | Path, counterfactuals: Sequence[str | Path], out: Path,
                       cfg: SceneScorerConfig, progress: bool = True, planned: dict[str, Any] | None = None,
                       on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Load the labelled train-split scenes, train (state in OUT/state.pt, log in OUT/train.log), write
    OUT/scene_scorer.pt and OUT/metrics.json (validation beside the lane rule and distance); remove the
    state when done. Returns the metrics."""
    from attnimp_sumo.common.files import atomic_write_bytes, sha256_file

    t_start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    log = Log(out / "train.log", progress)
    pl = planned or sup.plan(dataset, counterfactuals)
    settings = scene_settings(dataset)
    check_scene_settings({"inputs": list(model_cfg.inputs)}, dataset, "the scene scorer")
    hist = settings["horizon"].get("history_steps")
    if hist is not None and int(hist) + 1 != model_cfg.history_steps:
        raise ValueError(f"{dataset}: scenes of {int(hist) + 1} history steps ([horizon] history_steps = {hist}), the "
                         f"scorer's trunk reads {model_cfg.history_steps} ([model] history_steps)")
    rates = placebo_rates(counterfactuals, cfg.min_floor)
    warn = placebo_warning(rates, cfg.max_placebo_rate)
    if warn:
        print(f"train-scorer: {warn}", file=sys.stderr)  # always shown, --quiet or not
        Log(out / "train.log", False)(warn)
    floor = sup.resolve_floor(cfg, pl["placebo"])  # type: ignore[arg-type]  # duck-typed: floor, min_floor
    lab = load_labelled(dataset, pl, floor, cfg.lane_lookahead, progress)
    val_scen = sup.split_scenarios(lab.rows.scenarios, cfg.val_share, cfg.seed)
    is_val = np.array([s in val_scen for s in lab.rows.scenarios])
    fit_ks, val_ks = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    net = build_net(model_cfg, cfg, predictor)
    log(f"train-scorer: scene scorer (trunk {cfg.trunk}{', frozen' if cfg.freeze_trunk else ''}; "
        f"{num_parameters(net)} parameters): {len(fit_ks)} fit scenes ({int(sum(np.diff(lab.rows.starts)[fit_ks]))} "
        f"agents) of {len(set(lab.rows.scenarios) - val_scen)} scenarios, {len(val_ks)} validation scenes of "
        f"{len(val_scen)} scenarios; floor {floor:.3g} m -> {out}")
    t_fit = time.time()
    info = fit(net, lab, fit_ks, val_ks, floor, cfg, out / "state.pt", log, on_step)
    t_fit = time.time() - t_fit
    rv = lab.rows.select(val_ks)
    val = {NAME: sup.ranking_summary(predict(net, lab, val_ks, cfg.batch_scenes), rv.delta, rv.starts, floor),
           "lane_relation": sup.ranking_summary(rv.rule, rv.delta, rv.starts, floor),
           "distance": sup.ranking_summary(-rv.distance, rv.delta, rv.starts, floor)}
    deterministic = {path: c.get("sim", {}).get("deterministic_drivers") for path, c in pl["cf_configs"].items()}
    training = {"dataset": str(Path(dataset).resolve()),
                "counterfactuals": [str(Path(c).resolve()) for c in counterfactuals], "floor": floor,
                "scenes": len(lab.rows.scene_ids), "agents": int(len(lab.rows.y)),
                "fit_scenarios": sorted(set(lab.rows.scenarios) - val_scen), "val_scenarios": sorted(val_scen),
                "best_epoch": info["best_epoch"], "val": val, "deterministic_drivers": deterministic,
                "placebo": rates,
                "predictor": None if predictor_path is None else {
                    "path": str(Path(predictor_path).resolve()), "file_sha256": sha256_file(predictor_path)}}
    meta = {"scene": {**settings, "inputs": list(model_cfg.inputs)}, "training": training}
    save_scene_scorer(out / "scene_scorer.pt", net, meta)
    effect = [float((lab.rows.delta[lab.rows.starts[k]:lab.rows.starts[k + 1]] > floor).any())
              for k in range(len(lab.rows.scene_ids))]
    metrics = {
        "kind": "scene", "trunk": cfg.trunk, "freeze_trunk": cfg.freeze_trunk,
        "scenes": {"train_split_used": len(lab.rows.scene_ids), "fit": int(len(fit_ks)), "val": int(len(val_ks)),
                   "skipped_not_train": pl["skipped"], "with_effect_above_floor": int(sum(effect))},
        "agents": {"fit": int(sum(np.diff(lab.rows.starts)[fit_ks])), "val": int(len(rv.y))},
        "floor_m": floor, "deterministic_drivers": deterministic, "placebo": rates, "placebo_warning": warn,
        "fit_scenarios": training["fit_scenarios"], "val_scenarios": training["val_scenarios"],
        "parameters": num_parameters(net), "trainable_parameters": num_parameters(net, trainable=True),
        "best_epoch": info["best_epoch"], "stopped": info["stopped"], "resumed_at": info["resumed_at"], "val": val,
        "history": info["history"], "seconds": {"fit": t_fit, "total": time.time() - t_start},
    }
    atomic_write_bytes(out / "metrics.json", (json.dumps(_plain(metrics), indent=1) + "\n").encode())
    (out / "state.pt").unlink(missing_ok=True)
    return metrics


__all__ = ["FORMAT", "NAME", "SceneScorer", "SceneScorerConfig", "SceneScorerNet", "build_net", "check_scene_settings",
           "fit", "load_any_scorer", "load_scene_scorer", "pair_features", "placebo_rates", "placebo_warning",
           "save_scene_scorer", "scene_settings", "train_scene_scorer"]
