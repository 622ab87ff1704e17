"""The lane graph read from a net: successors through junction lanes, neighbours, flags, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from attnimp_sumo.common import schemas
from attnimp_sumo.common.schemas import LANE_COLUMNS
from attnimp_sumo.scenes.lanegraph import lanes_of_net, read_lanes_table, write_lanes

TINY = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny"
CROSS_NET = TINY / "cross" / "cross.net.xml"
PASUBIO_NET = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "data" / "bologna-pasubio" / "pasubio_buslanes.net.xml"


@pytest.fixture(scope="module")
def cross():
    return lanes_of_net(CROSS_NET).set_index("lane_id", drop=False)


def _reachable_normal_lanes(lanes, start: str) -> tuple[set[str], set[str]]:
    """Normal lanes reached from ``start`` through junction lanes only, and the junction lanes passed."""
    reached, passed, todo = set(), set(), list(lanes.loc[start, "successors"])
    while todo:
        lid = todo.pop()
        if lanes.loc[lid, "is_internal"]:
            passed.add(lid)
            todo += list(lanes.loc[lid, "successors"])
        else:
            reached.add(lid)
    return reached, passed


def test_west_approach_right_lane_leads_through_junction_lanes_to_south_and_east(cross):
    reached, passed = _reachable_normal_lanes(cross, "w2c_0")
    assert reached == {"c2s_0", "c2e_0"}  # right turn and straight on
    assert passed and all(lid.startswith(":c_") for lid in passed)
    # successors of an approach lane are junction lanes, never the exit lanes directly
    assert all(cross.loc[s, "is_internal"] for s in cross.loc["w2c_0", "successors"])


def test_west_approach_left_lane_goes_straight_or_turns_left_north_over_a_split_junction_lane(cross):
    reached, passed = _reachable_normal_lanes(cross, "w2c_1")
    assert reached == {"c2e_1", "c2n_0"}
    # the left turn waits inside the junction: its junction lane is split in two pieces in a chain
    chains = [s for s in cross.loc["w2c_1", "successors"] if any(cross.loc[n, "is_internal"]
                                                                  for n in cross.loc[s, "successors"])]
    assert len(chains) == 1


def test_predecessors_are_the_successor_pairs_reversed(cross):
    for lid, succ in zip(cross.lane_id, cross.successors, strict=True):
        for s in succ:
            assert lid in cross.loc[s, "predecessors"]
    for lid, pred in zip(cross.lane_id, cross.predecessors, strict=True):
        for p in pred:
            assert lid in cross.loc[p, "successors"]


def test_exit_lane_has_no_successor_and_its_predecessors_are_junction_lanes(cross):
    assert list(cross.loc["c2e_0", "successors"]) == []
    assert cross.loc["c2e_0", "predecessors"] and all(cross.loc[p, "is_internal"] for p in cross.loc["c2e_0", "predecessors"])


def test_left_and_right_neighbours_are_the_lanes_of_the_same_edge(cross):
    assert cross.loc["w2c_0", "left"] == "w2c_1" and cross.loc["w2c_0", "right"] == ""
    assert cross.loc["w2c_1", "right"] == "w2c_0" and cross.loc["w2c_1", "left"] == ""
    assert cross.loc["s2c_0", "left"] == "" and cross.loc["s2c_0", "right"] == ""


def test_signal_controls_approach_and_junction_lanes_but_not_exit_lanes(cross):
    assert cross.loc["w2c_0", "tl_controlled"] and cross.loc["n2c_0", "tl_controlled"]
    assert not cross.loc["c2e_0", "tl_controlled"]
    assert cross.loc[cross.is_internal, "tl_controlled"].all()


def test_lane_rows_carry_shape_width_speed_and_length(cross):
    assert tuple(cross.columns) == LANE_COLUMNS
    row = cross.loc["w2c_0"]
    assert row.edge_id == "w2c" and row["index"] == 0 and not row.is_internal and row.allows_vehicles
    assert row.width == pytest.approx(3.2) and row.speed_limit == pytest.approx(13.89)
    seg = np.hypot(np.diff(row.shape_x), np.diff(row.shape_y)).sum()
    assert seg == pytest.approx(row.length, abs=0.05)
    # an east-going lane: its centreline runs towards +x at constant y
    assert row.shape_x[-1] > row.shape_x[0] and np.ptp(row.shape_y) == pytest.approx(0.0)


def test_sidewalks_and_crossings_do_not_allow_vehicles(tmp_path):
    from sumo_scenarios import _sumo

    (tmp_path / "n.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="100" y="0" '
                                        'type="traffic_light"/><node id="c" x="200" y="0"/>'
                                        '<node id="d" x="100" y="100"/></nodes>')
    (tmp_path / "n.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="1"/>'
                                        '<edge id="bc" from="b" to="c" numLanes="1"/>'
                                        '<edge id="bd" from="b" to="d" numLanes="1"/></edges>')
    _sumo.run([_sumo.binary("netconvert"), "-n", "n.nod.xml", "-e", "n.edg.xml", "--sidewalks.guess", "true",
               "--crossings.guess", "true", "-o", "n.net.xml"], tmp_path, "netconvert")
    lanes = lanes_of_net(tmp_path / "n.net.xml").set_index("lane_id")
    assert not lanes.loc["ab_0", "allows_vehicles"]  # the sidewalk is lane 0
    assert lanes.loc["ab_1", "allows_vehicles"]
    crossings = [lid for lid in lanes.index if lid.startswith(":b_c")]
    assert crossings and not lanes.loc[crossings, "allows_vehicles"].any()


def test_written_lanes_parquet_has_the_contract_types_and_reads_back(tmp_path):
    df = write_lanes(CROSS_NET, tmp_path / "lanes.parquet")
    assert pq.read_schema(tmp_path / "lanes.parquet").equals(schemas.LANES, check_metadata=False)
    back = read_lanes_table(tmp_path / "lanes.parquet")
    assert list(back.lane_id) == list(df.lane_id)
    assert [list(s) for s in back.successors] == [list(s) for s in df.successors]


def test_pasubio_every_successor_is_a_known_lane_and_junction_lanes_have_one_successor():
    lanes = lanes_of_net(PASUBIO_NET)
    known = set(lanes.lane_id)
    assert len(lanes) == 491 and len(known) == len(lanes)
    assert all(set(s) <= known for s in lanes.successors)
    internal = lanes[lanes.is_internal & lanes.allows_vehicles]
    assert (internal.successors.str.len() == 1).all()  # a junction lane is one connection


@pytest.mark.parametrize("content, expected", [
    (None, "net file not found"),
    ("<net><edge id='a'><lane id='a_0'", "not valid XML"),
    ("<routes/>", "no <lane> elements"),
    ("<net><edge id='a'><lane id='a_0' index='0' shape='0,0'/></edge></net>", "at least two points"),
])
def test_bad_net_file_is_one_line_naming_it(tmp_path, content, expected):
    net = tmp_path / "bad.net.xml"
    if content is not None:
        net.write_text(content)
    with pytest.raises(ValueError, match=expected) as e:
        lanes_of_net(net)
    assert str(net) in str(e.value) and "\n" not in str(e.value)
