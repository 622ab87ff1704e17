"""Scenario families for attnimp-sumo: generated urban networks with demand, and the importer.

Public API::

    generate(family, seed, out_dir, density="medium", **params) -> Path   # one scenario folder
    FAMILIES, list_families()                                          # the registry
    import_scenario(sumocfg, out_dir, name=None, begin=None, end=None) -> Path   # a user's .sumocfg
    builtin_scenario_cfg("bologna-pasubio") -> Path                    # shipped real-city scenario
    suite(out_dir, preset="default"|"demo"|"large") -> Path            # many scenarios + suite.toml
"""

from __future__ import annotations

from typing import Any

from .families import FAMILIES, Family, Param
from .folder import read_manifest
from .generate import DEFAULT_END, generate
from .importer import builtin_scenario_cfg, import_scenario
from .suites import PRESETS, read_suite, suite


def list_families() -> dict[str, dict[str, Any]]:
    """Family name -> {"description": str, "params": {name: (default, help)}}."""
    return {n: {"description": f.description, "params": {k: (p.default, p.help) for k, p in f.params.items()}}
            for n, f in FAMILIES.items()}


__all__ = [
    "DEFAULT_END", "FAMILIES", "Family", "Param", "builtin_scenario_cfg", "generate", "import_scenario",
    "list_families", "PRESETS", "read_manifest", "read_suite", "suite",
]
