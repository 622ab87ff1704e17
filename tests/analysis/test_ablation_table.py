"""analysis.ablation: evaluate folders side by side (the model card's ablation table)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from analysis import ablation
from attnimp_sumo.model import cf_eval


def _records(seed: int, gain: float) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    n = 40
    sim = np.where(rng.random(n) < 0.3, rng.random(n), 0.0)
    return pd.DataFrame({"scene_id": np.repeat([f"s{i}" for i in range(10)], 4), "scenario": "grid-s1",
                         "population": "generated", "branch": "loo", "removed_ids": [["v"]] * n,
                         "sim_delta": sim, "pred_top": gain * sim + 0.01, "pred_matched": gain * sim + 0.01,
                         "pred_weighted": gain * sim, "cf_ade1": 2.0 + sim, "cf_min_ade": 1.0, "cf_min_fde": 3.0,
                         "factual_ade1": 2.0, "factual_min_ade": 1.0, "factual_min_fde": 3.0})


def test_cf_and_factual_tables_show_each_folder(tmp_path, capsys) -> None:
    for name, g in (("a", 0.0), ("b", 1.0)):
        d = tmp_path / name
        d.mkdir()
        df = _records(0, g)
        res = {"all": cf_eval.summarise(df, 0.001), "generated": cf_eval.summarise(df, 0.001)}
        (d / "counterfactuals.json").write_text(json.dumps(res))
        (d / "metrics.json").write_text(json.dumps({"scenes": 10, "predictors": {
            "model": {"ego": {"8s": {"minADE": 1.0, "minFDE": 3.0, "ADE1": 2.0, "miss": 0.2}}},
            "cv": {"ego": {"8s": {"minADE": 4.0, "minFDE": 12.0, "ADE1": 4.0, "miss": 0.5}}}}}))
    assert ablation.main(["--cf", f"a={tmp_path / 'a'}", f"b={tmp_path / 'b'}",
                          "--factual", f"a={tmp_path / 'a'}"]) == 0
    out = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in out.splitlines() if line.startswith("| a ") or
            line.startswith("| b ")}
    assert rows["b"].split("|")[6].strip() == "1.000"  # b's matched delta is the sim delta + 0.01: Pearson 1
    assert "| 0.250 | 0.500 |" in out  # minFDE6 / CV = 3 / 12, ADE1 / CV = 2 / 4
    assert ablation.main(["--cf", f"c={tmp_path}"]) == 2
    assert "no counterfactuals.json" in capsys.readouterr().err
