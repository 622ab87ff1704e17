"""The report's table of the scorers' ordering under each ground-truth delta (analysis/deltas.py)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from analysis import deltas as dl

# (scene, agent, mean disp [m], final disp [m], max disp [m], arrival delay [s], score_near, score_slow)
# "near" puts first the vehicle that displaces the ego most; "slow" the one that delays it most.
ROWS = [
    ("S1", "a", 2.0, 3.0, 3.0, 0.2, 3.0, 1.0),
    ("S1", "b", 0.5, 0.4, 0.6, -1.5, 2.0, 3.0),
    ("S1", "c", 0.0, 0.0, 0.0, 0.0, 1.0, 2.0),
    ("S2", "d", 1.0, 2.0, 2.0, 0.0, 2.0, 1.0),
    ("S2", "e", 0.2, 0.1, 0.3, 0.8, 1.0, 2.0),
    ("S2", "f", 0.0, 0.0, 0.0, 0.0, 0.5, 0.5),
]
COLS = ["sim_traj_delta", "sim_final_disp", "sim_max_disp", "sim_arrival_delay"]


def agents() -> pd.DataFrame:
    df = pd.DataFrame(ROWS, columns=["scene_id", "agent_id", *COLS, "score_near", "score_slow"])
    return df.assign(a2a_kind="lanegcn")


def placebo(arrival: bool = True) -> pd.DataFrame:
    cf = pd.DataFrame({"branch": ["placebo", "placebo", "loo"], "sim_traj_delta": [0.0, 0.0, 5.0],
                       "sim_final_disp": 0.0, "sim_max_disp": 0.0, "sim_arrival_delay": [0.0, -0.05, 9.0]})
    return cf if arrival else cf.drop(columns=["sim_arrival_delay"])


def by(rows: list[dict], delta: str) -> dict[str, dict]:
    return {r["scorer"]: r for r in rows if r["delta"] == delta}


def test_the_ordering_flips_under_the_arrival_delay_and_each_delta_has_its_own_floor() -> None:
    rows = dl.delta_ordering(agents(), placebo(), ["score_near", "score_slow"], n_boot=0)
    mean = by(rows, "mean displacement")
    assert mean["near"]["precision@1"].value == 1.0 and mean["slow"]["precision@1"].value == 0.0
    assert mean["near"]["rank by precision@1"] == 1 and mean["slow"]["rank by precision@1"] == 2
    assert by(rows, "final displacement")["near"]["rank by precision@1"] == 1
    late = by(rows, "arrival delay (first 50 m)")
    assert late["slow"]["precision@1"].value == 1.0 and late["near"]["precision@1"].value == 0.0  # |-1.5| counts
    assert late["slow"]["rank by precision@1"] == 1 and late["near"]["rank by Spearman"] == 2
    # the delay's floor: the 99th percentile of the placebos' |delay| (0.05 s), above the 0.01 s minimum;
    # the loo row's value does not count
    assert late["slow"]["floor"] == "0.0495 s" and mean["near"]["floor"] == "0.001 m"
    assert late["slow"]["judged scenes"] == 2


def test_a_counterfactuals_file_without_the_arrival_delay_makes_that_delta_unavailable() -> None:
    old = agents().drop(columns=["sim_arrival_delay"])
    rows = dl.delta_ordering(old, placebo(arrival=False), ["score_near", "score_slow"], n_boot=0)
    late = [r for r in rows if r["delta"] == "arrival delay (first 50 m)"]
    assert len(late) == 1 and not late[0]["precision@1"].ok and "unavailable" in late[0]["precision@1"].reason
    assert by(rows, "mean displacement")["near"]["precision@1"].value == 1.0
    table = dl.delta_table(old, placebo(arrival=False), ["score_near"], n_boot=0)
    assert table.name == "delta_ordering" and "unavailable" in table.to_markdown()


def test_floor_rule() -> None:
    assert dl.delta_floor(np.array([]), "m", 99.0, 0.001) == 0.001
    assert dl.delta_floor(np.array([np.nan]), "s", 99.0, 0.001) == dl.MIN_DELAY_FLOOR
    assert dl.delta_floor(np.array([0.0, 2.0]), "m", 100.0, 0.001) == pytest.approx(2.0)
