"""Values of the counterfactual summary (``runner.store.merge``) on parts written from hand-made outcomes:
``placebo_ego_changed``, ``control_pairs_bit_identical`` and the counts beside them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from attnimp_sumo.sim import counterfactual as cf
from attnimp_sumo.sim import runner

STEPS = 5


def _track(shift: float = 0.0) -> cf.BranchTrack:
    """The ego driving +x at 10 m/s, moved sideways by ``shift`` [m] from the second step on."""
    x = 1.0 * np.arange(1, STEPS + 1)
    y = np.where(np.arange(STEPS) >= 1, shift, 0.0)
    return cf.BranchTrack(x, y, np.zeros(STEPS), np.full(STEPS, 10.0), ("e_0",) * STEPS, False)


def _outcome(t0: float, placebo: bool | None, control2_identical: bool = True) -> cf.SceneOutcome:
    """A scene with control, control2 and (unless ``placebo`` is None) a placebo branch that leaves the ego
    identical (True) or moves it (False), and one leave-one-out branch that moves it (never counted)."""
    spec = cf.SceneSpec("hand", 1, t0, "ego")
    branches = [cf.Branch("control"), cf.Branch("control2")]
    tracks = [_track(), _track(0.0 if control2_identical else 1e-9)]
    if placebo is not None:
        branches.append(cf.Branch("placebo", ("far",)))
        tracks.append(_track(0.0 if placebo else 0.02))
    branches.append(cf.Branch("loo", ("near",)))
    tracks.append(_track(1.5))
    rows = cf.make_rows(spec, branches, tracks, np.zeros(2), 0.0)
    return cf.SceneOutcome(spec, rows, placebo_id="far" if placebo is not None else "", num_agents=1,
                           seconds=0.1, branch_seconds=[0.01] * len(branches))


def test_placebo_ego_changed_is_the_share_of_placebo_branches_that_moved_the_ego(tmp_path) -> None:
    outcomes = [_outcome(10.0, placebo=True), _outcome(20.0, placebo=False), _outcome(30.0, placebo=True),
                _outcome(40.0, placebo=None), _outcome(50.0, placebo=True, control2_identical=False)]
    failed = cf.SceneOutcome(cf.SceneSpec("hand", 1, 60.0, "ego"), [], error="injected")
    # the rows say what the summary must count: identical_to_control as built
    flags = {(o.spec.t0, r["branch"]): r["identical_to_control"] for o in outcomes for r in o.rows}
    assert [flags[(t, "placebo")] for t in (10.0, 20.0, 30.0, 50.0)] == [True, False, True, True]
    assert [flags[(t, "control2")] for t in (10.0, 20.0, 30.0, 40.0, 50.0)] == [True, True, True, True, False]
    assert not any(flags[(t, "loo")] for t in (10.0, 20.0, 30.0, 40.0, 50.0))
    for o in [*outcomes, failed]:
        runner.write_outcome(tmp_path, o, ())
    summary = runner.merge(tmp_path, [o.spec for o in [*outcomes, failed]], {}, wall_seconds=1.0)
    assert summary == json.loads((tmp_path / "summary.json").read_text())
    # 4 placebo branches (the scene without one and the failed scene have none), 1 moved the ego: 1/4;
    # the moving leave-one-out branches are not placebos
    assert summary["placebo_branches"] == 4
    assert summary["placebo_ego_changed"] == pytest.approx(0.25)
    # 5 control pairs, one not bit-identical (a 1 nm difference counts): 4/5
    assert summary["control_pairs"] == 5
    assert summary["control_pairs_bit_identical"] == pytest.approx(0.8)
    assert summary["placebo_unavailable"] == [outcomes[3].spec.scene_id]
    assert (summary["scenes_total"], summary["scenes_done"], summary["scenes_failed"]) == (6, 5, 1)
    assert summary["failed"] == [{"scene_id": failed.spec.scene_id, "error": "injected"}]
    assert summary["branches"] == 4 * 4 + 3  # control, control2, placebo, loo; the one without a placebo 3


def test_placebo_ego_changed_is_null_without_placebo_branches_and_1_when_every_one_moved(tmp_path) -> None:
    none = [_outcome(10.0, placebo=None), _outcome(20.0, placebo=None)]
    for o in none:
        runner.write_outcome(tmp_path / "none", o, ())
    s = runner.merge(tmp_path / "none", [o.spec for o in none], {})
    assert s["placebo_branches"] == 0 and s["placebo_ego_changed"] is None
    moved = [_outcome(10.0, placebo=False), _outcome(20.0, placebo=False)]
    for o in moved:
        runner.write_outcome(tmp_path / "moved", o, ())
    s = runner.merge(tmp_path / "moved", [o.spec for o in moved], {})
    assert s["placebo_branches"] == 2 and s["placebo_ego_changed"] == 1.0
