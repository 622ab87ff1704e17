"""DESIGN.md's split, checked in fresh interpreters: the simulation side never imports torch, the model side
never imports libsumo, and the report reads files only (neither)."""

from __future__ import annotations

import subprocess
import sys

import pytest

SIM_SIDE = ["sim", "record", "counterfactual", "runner", "cosim", "cosim_holders", "lanegraph", "scenes", "shards", "dataset",
            "baselines", "pipeline", "cli"]
MODEL_SIDE = ["model", "train", "evaluate", "importance", "shared_removal", "cosim_scorer"]
ANALYSIS = ["analysis.report", "analysis.load", "analysis.tables", "analysis.figures", "analysis.stats"]


def loaded_after_import(module: str) -> set[str]:
    code = f"import sys, {module}; print(' '.join(m for m in ('torch', 'libsumo') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return set(out.split())


@pytest.mark.parametrize("name", SIM_SIDE)
def test_simulation_side_does_not_import_torch(name: str) -> None:
    assert "torch" not in loaded_after_import(f"attnimp_sumo.{name}")


@pytest.mark.parametrize("name", MODEL_SIDE)
def test_model_side_does_not_import_libsumo(name: str) -> None:
    assert "libsumo" not in loaded_after_import(f"attnimp_sumo.{name}")


@pytest.mark.parametrize("name", ANALYSIS)
def test_analysis_imports_neither_simulator_nor_model(name: str) -> None:
    assert loaded_after_import(name) == set()


def test_the_probe_sees_what_a_module_imports() -> None:
    assert loaded_after_import("attnimp_sumo.model") == {"torch"}
    assert loaded_after_import("attnimp_sumo.sim") == {"libsumo"}
