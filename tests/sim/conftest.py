"""Fixtures shared by the sim tests."""

from pathlib import Path

import pytest

from tests.sim.test_counterfactual import make_grid


@pytest.fixture(scope="session")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small generated grid scenario (the counterfactual and runner tests read it, never write into it)."""
    return make_grid(tmp_path_factory.mktemp("cf-scenarios"))
