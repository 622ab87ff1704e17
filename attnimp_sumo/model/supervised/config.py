"""Settings and format of the supervised importance scorer: :class:`SupervisedConfig` (``[supervised]``
of OUT/config.toml), the checkpoint format and the feature version."""

from __future__ import annotations

import dataclasses

from attnimp_sumo.common.config import checked as _checked

FORMAT = "attnimp-supervised-scorer"
FORMAT_VERSION = 1
#: Bumped whenever :func:`scene_features` changes what a column means (a cache of another version is rebuilt).
FEATURE_VERSION = 1
#: Scene features the scorer reads itself, beyond the predictor's ``[model] inputs``.
SCORER_FEATURES = ("tl_state",)
NUM_LEVELS = 6
NUM_TL_CODES = 6
HORIZON, DT = 8.0, 0.1
_LOG_EPS_GAMMA, _LOG_EPS_DELTA = 1e-6, 1e-4


@dataclasses.dataclass(frozen=True)
class SupervisedConfig:
    """Settings of ``attnimp train-scorer`` (written to OUT/config.toml, ``[supervised]``).

    floor: "auto" (max(99th percentile of the training placebos' sim traj delta, min_floor)) or a delta [m]
    below which a deletion counts as no effect. tau: temperature of the ListNet target softmax(y / tau)
    [log10 m]. reg_weight: weight of the squared error of the score against y. hidden: MLP widths;
    dropout after each. epochs: at most; patience: epochs without a better validation score before stopping.
    select_window: an epoch's validation score is the mean of (precision@1 + Spearman) over it and the epochs
    before it, this many in all (with a few hundred validation scenes one epoch's value is noisy).
    lr, weight_decay: AdamW. batch_scenes: scenes per step. val_share: share of the train split's scenarios
    (per family) used for validation. seed: split, initial weights, batch order, dropout. lane_lookahead [m]:
    of the lane-relation rule's level feature. embeddings: add the predictor's agent features of j and of the
    ego and the last A2A layer's attention vector g(ego, j) (3 x hidden columns; off by default: in 4-fold
    cross-validation by scenario on the default suite's train split they did not help, see metrics.json).
    """

    floor: float | str = "auto"
    min_floor: float = 1e-3
    tau: float = 0.5
    reg_weight: float = 0.1
    hidden: tuple[int, ...] = (64, 64)
    dropout: float = 0.1
    epochs: int = 300
    patience: int = 40
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_scenes: int = 32
    val_share: float = 0.2
    select_window: int = 5
    seed: int = 0
    lane_lookahead: float = 60.0
    embeddings: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.floor, str):
            if self.floor != "auto":
                raise ValueError(f"supervised.floor: expected \"auto\" or a delta in metres, got {self.floor!r}")
        elif not (isinstance(self.floor, int | float) and 0 < float(self.floor) < 10):
            raise ValueError(f"supervised.floor: expected \"auto\" or a delta in (0, 10) m, got {self.floor!r}")
        if not 0 < self.min_floor < 10:
            raise ValueError(f"supervised.min_floor: expected a delta in (0, 10) m, got {self.min_floor}")
        if self.tau <= 0 or self.reg_weight < 0:
            raise ValueError("supervised.tau must be > 0 and supervised.reg_weight >= 0")
        if not self.hidden or any(int(h) < 1 for h in self.hidden) or not 0 <= self.dropout < 1:
            raise ValueError("supervised.hidden: expected widths >= 1; supervised.dropout in [0, 1)")
        if self.epochs < 1 or self.patience < 1 or self.batch_scenes < 1 or self.select_window < 1:
            raise ValueError("supervised.epochs, .patience, .batch_scenes and .select_window: expected >= 1")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError("supervised.lr must be > 0 and supervised.weight_decay >= 0")
        if not 0 < self.val_share < 1:
            raise ValueError(f"supervised.val_share: expected in (0, 1), got {self.val_share}")


_checked("supervised")(SupervisedConfig)  # type and finiteness of every value first (common.config.checked)
