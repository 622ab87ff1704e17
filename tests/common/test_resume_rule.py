"""The one rule of a resumable --out (attnimp_sumo.common.resume) and the stages that use it."""

from __future__ import annotations

import pytest

from attnimp_sumo.common.resume import check_same_config, differences


def test_differences_name_the_first_section_and_its_keys() -> None:
    old = {"sim": {"seed": 1, "end": 300.0}, "scene": {"radius": 100.0}}
    assert differences(old, old) is None
    assert differences(old, {"sim": {"seed": 2, "end": 300.0, "step": 0.1}, "scene": {"radius": 50.0}}) == (
        "sim", ["seed", "step"])
    assert differences(old, {**old, "scene": {"radius": 50.0}}, sections=["scene"]) == ("scene", ["radius"])
    assert differences(old, {**old, "scene": {"radius": 50.0}}, sections=["sim"]) is None
    assert differences({"a": 1}, {"a": 2}) == ("a", [])


def test_a_folder_of_another_config_is_refused_in_one_line() -> None:
    check_same_config("out/config.toml", {"s": {"k": 1}}, {"s": {"k": 1}}, "results")  # same: resumes
    with pytest.raises(ValueError, match=r"^out/config.toml: holds results of another config \(\[s\] differs: k\); "
                                         r"use another --out$"):
        check_same_config("out/config.toml", {"s": {"k": 1}}, {"s": {"k": 2}}, "results")


def test_a_suite_run_of_another_seed_is_not_skipped(tmp_path) -> None:
    from attnimp_sumo.sim.suite_runs import _complete

    (tmp_path / "run.toml").write_text("seed = 2\n")
    assert _complete(tmp_path, 2) is None
    why = _complete(tmp_path, 1)
    assert why.startswith(f"{tmp_path / 'run.toml'}: holds a run (seed 2, not 1) of another config ([run] differs: seed)")
    assert _complete(tmp_path / "missing", 1) == ""
