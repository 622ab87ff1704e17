"""Configuration files: reading and writing TOML, and which sections a stage reads. Neither torch nor libsumo:
any process can check any config before it starts work.

The sections themselves (one frozen dataclass per ``[section]``, checks raising ``ValueError``, never
``assert``, which ``python -O`` strips) are in :mod:`attnimp_sumo.common.sections`, without file I/O; they
are re-exported here, so ``from attnimp_sumo.common.config import SimConfig`` is what every stage writes.

Every stage writes its resolved config beside its outputs (``config.toml``), with every default visible, so
that a result folder says exactly how it was made. Sections of a config file map to dataclasses by name
(``[sim]`` -> :class:`SimConfig`, ``[model]`` -> :class:`ModelConfig`, ...; :data:`SECTIONS`). A stage
reads the sections it needs with :func:`load_section`; which sections a stage accepts, and that it refuses
the others, is :func:`check_sections`.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.sections import SECTIONS
from attnimp_sumo.common.sections.base import T, check_fields, check_value, checked, from_dict, to_dict  # noqa: F401


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is one clear ValueError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: config file not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    except RecursionError:
        raise ValueError(f"{p}: nested too deeply to be a config") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def load_section(cls: type[T], data: dict[str, Any], section: str) -> T:
    """The dataclass for ``[section]`` of a parsed config (defaults where the section is absent)."""
    return from_dict(cls, data.get(section, {}), section)




def write_config(path: str | Path, sections: dict[str, Any]) -> None:
    """Write the resolved config: ``{"sim": SimConfig(...), ...}`` -> TOML, atomically."""
    data = {name: (to_dict(v) if dataclasses.is_dataclass(v) else v) for name, v in sections.items()}
    atomic_write_bytes(path, tomli_w.dumps(data).encode())


# ------------------------------------------------------------------------------------- config sections



def check_sections(data: dict[str, Any], path: str | Path | None, uses: tuple[str, ...] | list[str],
                   warn: Any = None) -> None:
    """The one rule for the sections of a ``--config`` file, the same in every subcommand.

    A section name the project does not know (a typo) is refused in one line naming the known ones. A
    known section the stage does not use (``uses``) is ignored, so the resolved ``config.toml`` of any
    stage can be passed to any other; ``warn`` (e.g. ``print`` to stderr) is told which were ignored.
    """
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; this stage reads {sorted(uses)} "
                         f"(known sections: {sorted(SECTIONS)})")
    ignored = sorted(set(data) - set(uses))
    if ignored and warn is not None:
        warn(f"{path}: section(s) {ignored} are not used by this stage and were ignored")
    for name in uses:  # a section that is not a table is refused here, not deep inside a stage
        if name in data and not isinstance(data[name], dict):
            raise ValueError(f"{path}: [{name}] must be a table, got {type(data[name]).__name__}")


def _stderr(line: str) -> None:
    import sys

    print(f"note: {line}", file=sys.stderr)


def read_config(path: str | Path | None, uses: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """A subcommand's ``--config`` (``{}`` without one), its sections checked by :func:`check_sections`."""
    data = read_toml(path) if path else {}
    check_sections(data, path, uses, _stderr)
    return data


# The sections, re-exported: importing them from here is what every stage does.
from attnimp_sumo.common.sections import (  # noqa: E402, F401
    A2A_KINDS,
    CLS_LOSSES,
    EVAL_BASELINES,
    LR_SCHEDULES,
    PRECISIONS,
    CosimConfig,
    CounterfactualConfig,
    EvaluateConfig,
    HorizonConfig,
    ImportanceConfig,
    ModelConfig,
    RecordConfig,
    ReportConfig,
    RunnerConfig,
    SamplingConfig,
    ScenarioEntry,
    SceneConfig,
    SimConfig,
    StudyConfig,
    TrainConfig,
)
