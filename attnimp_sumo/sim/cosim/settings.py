"""The settings of one co-simulation (:class:`CosimSettings`, no torch).

Here, not in :mod:`~attnimp_sumo.sim.cosim.run`, so the holders, the loop and the run driver all import
them from one module that imports none of them (no import cycle).
"""

from __future__ import annotations

import dataclasses

from attnimp_sumo.common.config import (
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    ImportanceConfig,
    RecordConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)


@dataclasses.dataclass(frozen=True)
class CosimSettings:
    """Everything a co-simulation task needs (picklable, sent to runner workers)."""

    sim: SimConfig
    horizon: HorizonConfig
    scene: SceneConfig
    sampling: SamplingConfig
    counterfactual: CounterfactualConfig
    record: RecordConfig
    cosim: CosimConfig
    importance: ImportanceConfig
    runner: RunnerConfig

    def __post_init__(self) -> None:
        if not isinstance(self.importance, ImportanceConfig):  # a raw dict would skip the section's checks
            raise TypeError(f"CosimSettings.importance: expected an ImportanceConfig, got {type(self.importance).__name__}")
