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
    check_fields,
    check_value,
    checked,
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

#: Every section name a config file of this project can hold: the dataclass sections, and the sections
#: that resolved config.toml files write for the record (``inputs``, the run's own inputs; ``dataset`` of
#: ``dataset build``; ``score`` of ``attnimp score``).
SECTIONS: dict[str, type | None] = {
    "sim": SimConfig, "horizon": HorizonConfig, "sampling": SamplingConfig, "scene": SceneConfig,
    "record": RecordConfig, "counterfactual": CounterfactualConfig, "runner": RunnerConfig,
    "model": ModelConfig, "train": TrainConfig, "importance": ImportanceConfig, "cosim": CosimConfig,
    "study": StudyConfig, "evaluate": EvaluateConfig, "report": ReportConfig,
    "inputs": None, "dataset": None, "score": None,
    # `attnimp train-scorer`: [supervised] (the MLP), [scene_scorer] (--kind scene; model.scene_scorer), and
    # the [train_scorer] record of its inputs in OUT/config.toml
    "supervised": None, "scene_scorer": None, "train_scorer": None,
}


# the one check of every value (base.checked): type and finiteness before each section's own range checks
for _name, _cls in SECTIONS.items():
    if _cls is not None:
        checked(_name)(_cls)
checked("study.scenario")(ScenarioEntry)
