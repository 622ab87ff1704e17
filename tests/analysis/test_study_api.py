"""``analysis.study.open_study``: a study folder's joined tables, on synthetic inputs laid out as a study
folder (fast; tests/pipeline/test_study.py opens a real one and compares it with the report's join)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.load import load_inputs
from analysis.study import StudyTables, open_study, population_of, study_scores
from analysis.synthetic import write_synthetic


def _study_folder(tmp: Path, kinds: tuple[str, ...] = ("lanegcn",)) -> Path:
    """A synthetic scores file and counterfactuals folder where a study folder keeps them."""
    d = tmp / "study"
    sp, cd, _ = write_synthetic(tmp / "syn", n_scenes=30, seed=4, a2a_kinds=kinds)
    d.mkdir()
    shutil.move(sp, d / "scores-lanegcn.parquet")
    shutil.move(cd, d / "counterfactuals")
    return d


def test_population_is_the_family_for_generated_scenarios_and_the_name_for_every_other() -> None:
    assert population_of("grid-s3") == "grid" and population_of("arterial_s1") == "arterial"
    assert population_of("bologna-pasubio") == "bologna-pasubio"
    assert population_of("my-city") == "my-city" and population_of("gridlock-town") == "gridlock-town"


def test_open_study_joins_like_the_report_and_adds_populations(tmp_path: Path) -> None:
    d = _study_folder(tmp_path)
    t = open_study(d)
    assert isinstance(t, StudyTables)
    inp = load_inputs([d / "scores-lanegcn.parquet"], [d / "counterfactuals"])
    pd.testing.assert_frame_equal(t.agents.drop(columns=["population", "split"]), inp.agents)
    pd.testing.assert_frame_equal(t.remove_all.drop(columns=["population", "split"]), inp.remove_all)
    pd.testing.assert_frame_equal(t.counterfactuals.drop(columns=["population", "split"]), inp.cf)
    assert np.array_equal(np.sort(t.placebo["sim_traj_delta"].to_numpy(float)), np.sort(inp.placebo))
    assert (t.placebo["branch"] == "placebo").all()
    assert set(t.agents["population"]) == {"grid", "spider", "rand", "arterial", "bologna-pasubio"}
    assert (t.agents["population"] == t.agents["scenario"].map(population_of)).all()
    assert t.agents["split"].isna().all()  # no dataset/ in this folder
    assert t.counterfactuals_dir == str(d / "counterfactuals")


def test_split_comes_from_the_dataset_index(tmp_path: Path) -> None:
    d = _study_folder(tmp_path)
    cf = pd.read_parquet(d / "counterfactuals" / "counterfactuals.parquet")
    ids = sorted(set(cf["scene_id"]))
    (d / "dataset").mkdir()
    split = {s: ("train" if i % 2 else "test") for i, s in enumerate(ids)}
    pd.DataFrame({"scene_id": ids, "split": [split[s] for s in ids]}).to_parquet(d / "dataset" / "index.parquet")
    t = open_study(d)
    assert (t.agents["split"] == t.agents["scene_id"].map(split)).all()
    assert (t.remove_all["split"] == t.remove_all["scene_id"].map(split)).all()


def test_which_scores_files_are_joined(tmp_path: Path) -> None:
    d = _study_folder(tmp_path)
    shutil.copyfile(d / "scores-lanegcn.parquet", d / "scores-other.parquet")
    (d / "study.toml").write_text('[study]\ncheckpoints = ["other", "lanegcn"]\n')
    assert [p.name for p in study_scores(d)] == ["scores-other.parquet", "scores-lanegcn.parquet"]
    # the report's own inputs win when they are in the folder
    (d / "report").mkdir()
    (d / "report" / "config.toml").write_text(f'[inputs]\nscores = ["{d / "scores-lanegcn.parquet"}"]\n')
    assert [p.name for p in study_scores(d)] == ["scores-lanegcn.parquet"]
    assert [Path(p).name for p in open_study(d).scores_paths] == ["scores-lanegcn.parquet"]
    assert [p.name for p in study_scores(d, ["other"])] == ["scores-other.parquet"]
    # two files scoring the same scenes with the same kind and no checkpoint names to tell them apart do not
    # join (one line naming the file)
    with pytest.raises(ValueError, match="scores-other.parquet: another scores file holds the A2A kind 'lanegcn'"):
        open_study(d, ["other", "lanegcn"])


def test_a_folder_that_is_no_study_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="study folder not found"):
        open_study(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no counterfactuals/counterfactuals.parquet"):
        open_study(tmp_path / "empty")
    d = _study_folder(tmp_path)
    (d / "scores-lanegcn.parquet").unlink()
    with pytest.raises(ValueError, match=r"no scores-\*.parquet"):
        open_study(d)


def test_analysis_study_imports_neither_torch_nor_libsumo() -> None:
    code = "import sys, analysis.study; print(sorted(m for m in ('torch', 'libsumo') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    assert out == "[]"
