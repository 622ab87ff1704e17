"""The report's config section ``[report]`` and the one noise floor (:meth:`ReportConfig.noise_floor`). No file I/O."""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Settings of ``attnimp report`` (section ``[report]`` of a config file).

    bootstrap: resamples for every 95% interval (0 = no intervals).
    seed: seed of the bootstrap.
    block_seconds [s]: the bootstrap resamples blocks of scenes: the scenes of one run (scenario and seed)
        whose t0 falls in the same window of this many seconds (several egos per branch time and horizons
        that overlap make them dependent); 0 = every scene its own block.
    hierarchical: every resample first draws the runs (scenario and seed) with replacement, then the blocks
        within each drawn run (so the intervals carry the variance between runs); false = blocks only.
    attention: the layer aggregation used outside Table 3 ("attention_last" | "attention_max" |
        "attention_mean").
    headline_attention: the attention scorer the answer names (a scorer of the scores files: "rollout",
        "attention_mean", "attention_paper", ...), the one chosen on the val tier; "" = ``attention``. The
        others are reported as secondary.
    relevant_attention: normalised attention at or above which an agent counts as relevant (Table 2).
    placebo_quantile [%]: the noise floor is this percentile of the placebo branches' sim traj delta...
    min_floor [m]: ...but never below this (used alone when every placebo is 0 or there is none).
    cell [m]: side of the cells of the ego-frame maps; map_extent [m]: the maps cover +-this.
    gallery: number of scenes drawn in the gallery (half large effects, half small).
    """

    bootstrap: int = 1000
    seed: int = 0
    block_seconds: float = 30.0
    hierarchical: bool = True
    attention: str = "attention_last"
    headline_attention: str = ""
    relevant_attention: float = 0.1
    placebo_quantile: float = 99.0
    min_floor: float = 0.001
    cell: float = 4.0
    map_extent: float = 60.0
    gallery: int = 4

    def __post_init__(self) -> None:
        if self.bootstrap < 0:
            raise ValueError(f"report.bootstrap: expected >= 0 resamples, got {self.bootstrap}")
        if not self.block_seconds >= 0:
            raise ValueError(f"report.block_seconds: expected >= 0 s, got {self.block_seconds}")
        if self.attention not in ("attention_last", "attention_max", "attention_mean"):
            raise ValueError(f"report.attention: expected attention_last|attention_max|attention_mean, got {self.attention!r}")
        if self.headline_attention and not self.headline_attention.replace("_", "").isalnum():
            raise ValueError(f"report.headline_attention: expected a scorer name such as rollout, got "
                             f"{self.headline_attention!r}")
        if not (0 < self.placebo_quantile <= 100):
            raise ValueError(f"report.placebo_quantile: expected a percentile in (0, 100], got {self.placebo_quantile}")
        if self.min_floor <= 0 or self.cell <= 0 or self.map_extent <= 0:
            raise ValueError("report.min_floor, report.cell and report.map_extent must be > 0 m")
        if self.gallery < 0:
            raise ValueError(f"report.gallery: expected >= 0 scenes, got {self.gallery}")

    def noise_floor(self, placebo: Any) -> float:
        """The noise floor [m] of a run: max(``placebo_quantile`` of its placebo branches' finite sim traj deltas,
        ``min_floor``), or ``min_floor`` when there is none (the report's and ``attnimp evaluate``'s)."""
        import numpy as np

        p = np.asarray(placebo, dtype=np.float64)
        p = p[np.isfinite(p)]
        return max(float(np.percentile(p, self.placebo_quantile)), self.min_floor) if p.size else self.min_floor
