"""analysis.paired: the paired difference of two scores files of the same scenes, on synthetic inputs."""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis import paired
from analysis.synthetic import make_synthetic


def _write(tmp_path, scores: pd.DataFrame, name: str) -> str:
    p = tmp_path / f"{name}.parquet"
    scores.to_parquet(p, index=False)
    return str(p)


def test_a_file_against_itself_differs_by_zero_and_an_oracle_wins(tmp_path, capsys) -> None:
    scores, cfs, _ = make_synthetic(n_scenes=60, seed=1, agents=(4, 7))
    (tmp_path / "cf").mkdir()
    cfs.to_parquet(tmp_path / "cf" / "counterfactuals.parquet", index=False)
    a = _write(tmp_path, scores, "a")
    same = paired.compare([str(tmp_path / "cf")], a, a, scorers=("score_attention_last",))
    assert len(same) == 3 and (same["A"] == same["B"]).all()
    assert np.allclose(same[["B - A low", "B - A high"]].to_numpy(float), 0.0)
    # B's attention is the simulated effect itself: precision@1 1 on every scene with an effect
    loo = cfs[cfs["branch"] == "loo"].copy()
    loo["agent_id"] = loo["removed_ids"].map(lambda v: v[0])
    sim = loo.set_index(["scene_id", "agent_id"])["sim_traj_delta"]
    oracle = scores.copy()
    ag = oracle["row_kind"] == "agent"
    key = list(zip(oracle.loc[ag, "scene_id"], oracle.loc[ag, "agent_id"], strict=True))
    oracle.loc[ag, "score_attention_last"] = [float(sim.get(k, 0.0)) for k in key]
    b = _write(tmp_path, oracle, "b")
    got = paired.compare([str(tmp_path / "cf")], a, b, scorers=("score_attention_last",)).set_index("metric")
    assert got.loc["precision@1", "B"] == 1.0
    assert got.loc["precision@1", "B - A low"] > 0
    assert paired.main(["--counterfactuals", str(tmp_path / "cf"), "--a", a, "--b", b]) == 0
    assert "precision@1" in capsys.readouterr().out
    assert paired.main(["--counterfactuals", str(tmp_path), "--a", a, "--b", b]) == 2
    assert "error" in capsys.readouterr().err
