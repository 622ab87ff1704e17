"""Fixtures shared across the test folders (pytest finds them here for every test below)."""

from tests.scenes.test_branch_scenes import study  # noqa: F401 - the module-scoped branch-dataset study
