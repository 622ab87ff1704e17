"""The one leave-one-out join (attnimp_sumo.common.schemas.loo_rows) and the branch names it reads."""

from __future__ import annotations

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from attnimp_sumo.common import schemas


def _cf(rows: list[tuple[str, str, list[str] | None, float]]) -> pd.DataFrame:
    return pd.DataFrame([{"scene_id": s, "scenario": "grid-s1", "branch": b, "removed_ids": r, "sim_traj_delta": d}
                         for s, b, r, d in rows])


def test_loo_rows_key_every_deletion_by_its_one_removed_vehicle_once() -> None:
    cf = _cf([("a", schemas.CONTROL, [], 0.0), ("a", schemas.LOO, ["car1"], 0.5), ("a", schemas.LOO, ["car2"], 0.1),
              ("a", schemas.LOO, ["car1"], 9.0), ("a", schemas.PLACEBO, ["far"], 0.0),
              ("a", schemas.REMOVE_ALL, ["car1", "car2"], 2.0), ("b", schemas.LOO, [7], 0.3)])
    got = schemas.loo_rows(cf)
    assert list(zip(got["scene_id"], got["agent_id"], got["sim_traj_delta"], strict=True)) == [
        ("a", "car1", 0.5), ("a", "car2", 0.1), ("b", "7", 0.3)]  # the repeat dropped, the first kept; ids as str


@pytest.mark.parametrize("removed", [[], ["car1", "car2"], None])
def test_a_loo_row_removing_other_than_one_vehicle_is_refused_naming_file_and_scene(removed) -> None:
    cf = _cf([("a", schemas.LOO, ["car1"], 0.5), ("scene-b", schemas.LOO, removed, 0.1)])
    with pytest.raises(ValueError, match=r"^cf\.parquet: the loo branch of scene scene-b removes \d vehicles"):
        schemas.loo_rows(cf, "cf.parquet")


def test_the_report_and_the_supervised_labels_join_the_same_pairs(tmp_path) -> None:
    pytest.importorskip("torch")
    from analysis import load
    from attnimp_sumo.model import supervised as sup

    cf = _cf([("a", schemas.LOO, ["car1"], 0.5), ("a", schemas.LOO, ["car2"], 0.1), ("a", schemas.LOO, ["car1"], 9.0),
              ("a", schemas.PLACEBO, ["far"], 0.0)])
    d = tmp_path / "cf"
    d.mkdir()
    full = cf.assign(ego_id="ego", sim_angular_delta=0.0, common_steps=80, ego_x=None, ego_y=None)
    pq.write_table(pa.Table.from_pandas(full, preserve_index=False), d / "counterfactuals.parquet")
    labels, placebo, _ = sup.read_counterfactuals([d])
    want = schemas.loo_rows(load.read_counterfactuals([d]))
    assert list(zip(labels["scene_id"], labels["agent_id"], labels["delta"], strict=True)) == list(
        zip(want["scene_id"], want["agent_id"], want["sim_traj_delta"], strict=True))
    assert placebo.tolist() == [0.0]
