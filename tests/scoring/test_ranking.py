"""The per-scene ranking metrics (attnimp_sumo.scoring.ranking) against scipy and hand-made scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from attnimp_sumo.scoring import ranking


def test_average_ranks_and_spearman_are_scipys() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 10))
        a = rng.integers(0, 4, n).astype(float)  # many ties
        b = np.where(rng.random(n) < 0.4, 0.0, rng.random(n))
        np.testing.assert_array_equal(ranking.avg_rank(a), sps.rankdata(a, method="average"))
        want = sps.spearmanr(a, b).statistic if n >= 3 and np.ptp(a) > 0 and np.ptp(b) > 0 else math.nan
        np.testing.assert_allclose(ranking.spearman(a, b), want, rtol=0, atol=1e-12, equal_nan=True)
        want_tau = sps.kendalltau(a, b).statistic if n >= 3 and np.ptp(a) > 0 and np.ptp(b) > 0 else math.nan
        np.testing.assert_allclose(ranking.kendall(a, b), want_tau, rtol=0, atol=1e-12, equal_nan=True)


def test_precision_at_1_shares_ties_and_is_undefined_without_gain() -> None:
    gain = np.array([0.0, 2.0, 1.0, 0.0])
    assert ranking.precision_at_1(np.array([0.1, 0.9, 0.5, 0.2]), gain) == 1.0
    assert ranking.precision_at_1(np.array([0.9, 0.1, 0.5, 0.2]), gain) == 0.0
    assert ranking.precision_at_1(np.array([0.9, 0.9, 0.5, 0.2]), gain) == 0.5
    assert math.isnan(ranking.precision_at_1(np.array([1.0, 2.0]), np.zeros(2)))


def test_ranking_summary_averages_the_scenes_where_each_metric_is_defined() -> None:
    # scene 0: three agents, the top-scored one moved the ego most; scene 1: nothing above the floor
    score = np.array([3.0, 2.0, 1.0, 5.0, 4.0])
    delta = np.array([0.5, 0.2, 0.0005, 0.0002, 0.0001])
    out = ranking.ranking_summary(score, delta, np.array([0, 3, 5]), floor=0.001)
    assert out["p_at_1"] == 1.0 and out["scenes_p_at_1"] == 1 and out["scenes"] == 2
    assert out["spearman"] == pytest.approx(1.0) and out["scenes_spearman"] == 1
