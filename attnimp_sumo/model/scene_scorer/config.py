"""Settings and format of the scene scorer: :class:`SceneScorerConfig` and the checkpoint format."""

from __future__ import annotations

import dataclasses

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
