"""The config sections: one frozen dataclass per ``[section]`` of a config TOML, each checking its values
in ``__post_init__`` (a bad value is one ValueError naming ``section.key``). No file I/O here: reading and
writing TOML, the section registry and the unknown-key check are in :mod:`attnimp_sumo.common.config`,
which re-exports everything of this package.

``sim`` the simulation and its branches (sim, horizon, sampling, scene, record, counterfactual, runner,
cosim), ``model`` the predictor and what runs on it (model, train, importance, evaluate), ``study`` a
study and its scenario entries, ``report`` the report; ``base`` the dataclass <-> dict conversion."""

from __future__ import annotations

from attnimp_sumo.common.sections.base import (  # noqa: F401
    T,
    from_dict,
    to_dict,
)
from attnimp_sumo.common.sections.model import (  # noqa: F401
    A2A_KINDS,
    CLS_LOSSES,
    EVAL_BASELINES,
    LR_SCHEDULES,
    PRECISIONS,
    EvaluateConfig,
    ImportanceConfig,
    ModelConfig,
    TrainConfig,
)
from attnimp_sumo.common.sections.report import (  # noqa: F401
    ReportConfig,
)
from attnimp_sumo.common.sections.sim import (  # noqa: F401
    CosimConfig,
    CounterfactualConfig,
    HorizonConfig,
    RecordConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.common.sections.study import (  # noqa: F401
    ScenarioEntry,
    StudyConfig,
)
