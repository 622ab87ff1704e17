"""Every file the stages exchange, defined once: its columns, their Arrow types and units.

Writers build their tables with these schemas and readers check against them (:func:`require`), so a
file written by one stage is read by the next, and by the report, through one definition. Numpy and
pyarrow only (neither torch nor libsumo).

Files of a run folder (``attnimp simulate``):

``vehicles.parquet`` (:data:`VEHICLES`) one row per vehicle per step:
    t [s] float64 (libsumo's clock after the step), vehicle_id str, x, y [m] float64 (the vehicle's
    *centre*, not SUMO's front bumper), yaw [rad] float64 (counter-clockwise from +x: radians(90 - SUMO
    angle), wrapped to (-pi, pi]), speed [m/s] float32, accel [m/s^2] float32, length, width [m]
    float32, vclass str, lane_id str, lane_pos [m] float32 (SUMO's lane position of the front bumper),
    signals int32 (SUMO's bit set), valid bool (False on the steps around a teleport: never feed those
    to a model as motion).
``lanes.parquet`` (:data:`LANES`) one row per lane of the net (internal junction lanes included):
    lane_id, edge_id str, index int32, shape_x, shape_y list<float64> [m] (the centreline), width [m],
    speed_limit [m/s], length [m], is_internal bool (a junction lane), tl_controlled bool (a traffic
    light controls a connection leaving or inside it), allows_vehicles bool (False for sidewalks, rail,
    bicycle-only), successors, predecessors list<str>, left, right str ("" when none; the neighbouring
    lane of the same edge).
``tls.parquet`` (:data:`TLS`) one row per traffic light per step (after the step, like vehicles.parquet):
    t [s] float64 (the same clock as vehicles.parquet), tls_id str, state str: SUMO's
    ``trafficlight.getRedYellowGreenState``, one letter per link index of the light. The letters
    (:data:`TLS_LETTERS`): ``r`` red; ``y`` yellow (amber: stop if possible); ``G`` green with priority;
    ``g`` green without priority (yield to prioritised streams); ``s`` green right-turn arrow (stop, then
    go: yield); ``u`` red+yellow (about to turn green); ``o`` off, blinking (yield); ``O`` off, no signal
    (right of way by the junction's rules). A scenario without traffic lights writes an empty table.
``tls_links.parquet`` (:data:`TLS_LINKS`) the static link table, one row per controlled connection
    (``trafficlight.getControlledLinks``): tls_id str, link_index int32, incoming, outgoing, via str (lane
    ids; via is the junction lane, "" without internal links). The state of a link at a step is
    ``state[link_index]`` of that light's row. Several connections can share one link index.
``scenes.parquet`` (:data:`SCENES`) the branch points: scene_id str (``scene.make_scene_id``),
    scenario str, seed int64, t0 [s] float64, ego_id str.

A dataset folder (``attnimp dataset build``): ``index.parquet`` (:data:`DATASET_INDEX`) one row per
scene: scene_id, scenario, split, shard (file name), num_agents, num_nodes, seed, t0 [s], ego_id.
Its shards carry, per lane node, ``node_tl_state`` (N, H) int8 over the history steps and
``node_tl_since`` (N,) float32 [s], read from tls.parquet and tls_links.parquet (codes: 0 no signal,
1 red, 2 yellow / red+yellow, 3 green minor (g, s), 4 green major (G), 5 off (o, O); the node rule and
the cap of ``node_tl_since`` are on ``common.scene.Scene``). A run folder without tls.parquet (recorded
by an older version) is refused by the dataset builder.

``scores.parquet`` (``attnimp score``, ``attnimp cosim``; :func:`scores`) one row per scene and non-ego
agent (``row_kind = "agent"``) plus one ``remove_all`` row per scene: ids, the agent's ego-frame
position x, y [m] and distance [m] at t0, the normalised attention gamma_l<k> of each A2A layer and the
self-edge's share self_share_l<k>, attention_last / max / mean, score_<name> and rank_<name> of every
scorer (rank 1 = most important), and the model-side removal: pred_traj_delta [m], pred_error_delta
[m], pred_angular_delta [rad], the ego's top-mode prediction before and after (pred_*_x / _y, 80
float32 each, ego frame). Undefined values are null, never NaN.

``counterfactuals.parquet`` (``attnimp counterfactual``, ``attnimp cosim``; :data:`COUNTERFACTUALS`)
one row per scene and branch: ids, branch (control, control2, placebo, loo, remove_all, set:<name>),
removed_ids, the ego's deltas against the control (``sim.counterfactual.deltas``: sim_traj_delta,
sim_final_disp, sim_max_disp [m], sim_angular_delta [rad], sim_speed_mad [m/s], lane_seq_changed),
common_steps, ego_arrived, identical_to_control, and the ego over the horizon in the ego frame (ego_x,
ego_y [m], ego_yaw [rad], ego_speed [m/s], ego_lanes). With ``counterfactual.record_agents`` the
:data:`COUNTERFACTUAL_AGENT_FIELDS` follow (the scene's agents over the branch; absent steps invalid).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import pyarrow as pa

_f32, _f64, _i32, _i64, _s, _b = pa.float32(), pa.float64(), pa.int32(), pa.int64(), pa.string(), pa.bool_()

VEHICLES = pa.schema([
    ("t", _f64), ("vehicle_id", _s), ("x", _f64), ("y", _f64), ("yaw", _f64), ("speed", _f32), ("accel", _f32),
    ("length", _f32), ("width", _f32), ("vclass", _s), ("lane_id", _s), ("lane_pos", _f32), ("signals", _i32),
    ("valid", _b),
])
LANES = pa.schema([
    ("lane_id", _s), ("edge_id", _s), ("index", _i32), ("shape_x", pa.list_(_f64)), ("shape_y", pa.list_(_f64)),
    ("width", _f64), ("speed_limit", _f64), ("length", _f64), ("is_internal", _b), ("tl_controlled", _b),
    ("allows_vehicles", _b), ("successors", pa.list_(_s)), ("predecessors", pa.list_(_s)), ("left", _s),
    ("right", _s),
])
TLS = pa.schema([("t", _f64), ("tls_id", _s), ("state", _s)])
TLS_LINKS = pa.schema([("tls_id", _s), ("link_index", _i32), ("incoming", _s), ("outgoing", _s), ("via", _s)])
#: SUMO's signal letters (``getRedYellowGreenState``) and their meaning.
TLS_LETTERS: dict[str, str] = {
    "r": "red", "y": "yellow (amber)", "G": "green with priority", "g": "green without priority (yield)",
    "s": "green right-turn arrow (stop, then go)", "u": "red+yellow (about to turn green)",
    "o": "off, blinking (yield)", "O": "off, no signal",
}
SCENES = pa.schema([("scene_id", _s), ("scenario", _s), ("seed", _i64), ("t0", _f64), ("ego_id", _s)])
DATASET_INDEX = pa.schema([
    ("scene_id", _s), ("scenario", _s), ("split", _s), ("shard", _s), ("num_agents", _i64), ("num_nodes", _i64),
    ("seed", _i64), ("t0", _f64), ("ego_id", _s),
])
COUNTERFACTUALS = pa.schema([
    ("scene_id", _s), ("scenario", _s), ("seed", _i64), ("t0", _f64), ("ego_id", _s), ("branch", _s),
    ("removed_ids", pa.list_(_s)),
    ("sim_traj_delta", _f64), ("sim_final_disp", _f64), ("sim_max_disp", _f64), ("sim_angular_delta", _f64),
    ("sim_speed_mad", _f64), ("lane_seq_changed", _b), ("common_steps", _i64), ("ego_arrived", _b),
    ("identical_to_control", _b),
    ("ego_x", pa.list_(_f32)), ("ego_y", pa.list_(_f32)), ("ego_yaw", pa.list_(_f32)), ("ego_speed", pa.list_(_f32)),
    ("ego_lanes", pa.list_(_s)),
])
COUNTERFACTUAL_AGENT_FIELDS = pa.schema([
    ("agent_ids", pa.list_(_s)), ("agent_x", pa.list_(pa.list_(_f32))), ("agent_y", pa.list_(pa.list_(_f32))),
    ("agent_valid", pa.list_(pa.list_(_b))),
])

VEHICLE_COLUMNS: tuple[str, ...] = tuple(VEHICLES.names)
LANE_COLUMNS: tuple[str, ...] = tuple(LANES.names)
SCENE_COLUMNS: tuple[str, ...] = tuple(SCENES.names)
INDEX_COLUMNS: tuple[str, ...] = tuple(DATASET_INDEX.names)
COUNTERFACTUAL_COLUMNS: tuple[str, ...] = tuple(COUNTERFACTUALS.names)

#: The files of a run folder (``attnimp simulate``).
RUN_FILES = ("vehicles.parquet", "lanes.parquet", "scenes.parquet", "config.toml", "scenario.toml", "run.toml",
             "tls.parquet", "tls_links.parquet")
TLS_COLUMNS: tuple[str, ...] = tuple(TLS.names)
TLS_LINK_COLUMNS: tuple[str, ...] = tuple(TLS_LINKS.names)

AGGREGATIONS = ("last", "max", "mean")
#: Model-side removal columns of scores.parquet.
PRED_COLUMNS = ("pred_traj_delta", "pred_error_delta", "pred_angular_delta")
PRED_TRACK_COLUMNS = ("pred_after_x", "pred_after_y", "pred_before_x", "pred_before_y")
#: Model-side deltas over every mode (a top-mode flip cannot make them jump; ``model.importance.mode_deltas``).
#: Written since the mode-matched report; older scores files lack them (the report then says so).
PRED_MODE_COLUMNS = ("pred_traj_delta_matched", "pred_traj_delta_weighted")
#: Why a vehicle matters (``scoring.mechanisms``): ``relation`` the agent's relation class to the ego ("" on the
#: remove_all row), ``ego_state`` the ego's state at t0 (every row). Older scores files lack them (the report
#: then reads "unknown").
MECHANISM_COLUMNS = ("relation", "ego_state")


def counterfactuals(record_agents: bool = False) -> pa.Schema:
    """The schema of counterfactuals.parquet (with the agents' tracks when ``record_agents``)."""
    if not record_agents:
        return COUNTERFACTUALS
    return pa.schema(list(COUNTERFACTUALS) + list(COUNTERFACTUAL_AGENT_FIELDS))


def scores(names: Sequence[str], layers: int) -> pa.Schema:
    """The schema of scores.parquet for these scorer names and A2A layer count."""
    lst = pa.list_(_f32)
    fields = [("scene_id", _s), ("scenario", _s), ("row_kind", _s), ("agent_id", _s), ("a2a_kind", _s),
              ("x", _f64), ("y", _f64), ("distance", _f64)]
    fields += [(f"gamma_l{k + 1}", _f64) for k in range(layers)]
    fields += [(f"self_share_l{k + 1}", _f64) for k in range(layers)]
    fields += [(f"attention_{h}", _f64) for h in AGGREGATIONS]
    fields += [(f"score_{n}", _f64) for n in names] + [(f"rank_{n}", _i32) for n in names]
    fields += [(c, _f64) for c in PRED_COLUMNS] + [(c, lst) for c in PRED_TRACK_COLUMNS]
    fields += [(c, _f64) for c in PRED_MODE_COLUMNS] + [(c, _s) for c in MECHANISM_COLUMNS]
    return pa.schema(fields)


def score_names(columns: Iterable[str]) -> list[str]:
    """The scorer names of a scores table (its ``rank_<name>`` columns)."""
    return sorted(c[len("rank_"):] for c in columns if c.startswith("rank_"))


def score_layers(columns: Iterable[str]) -> int:
    """The A2A layer count of a scores table (its ``gamma_l<k>`` columns)."""
    return sum(1 for c in columns if c.startswith("gamma_l"))


#: The columns every scores.parquet has, whatever its scorers (two A2A layers: the shipped predictors).
SCORES_REQUIRED: tuple[str, ...] = tuple(
    c for c in scores([], 2).names
    if not c.startswith("self_share") and c not in PRED_MODE_COLUMNS and c not in MECHANISM_COLUMNS)
#: The counterfactuals columns the report needs.
COUNTERFACTUALS_REQUIRED = ("scene_id", "scenario", "ego_id", "branch", "removed_ids", "sim_traj_delta",
                            "sim_angular_delta", "common_steps", "ego_x", "ego_y")


def require(columns: Iterable[str], required: Iterable[str], path: str | Path, what: str = "") -> None:
    """Raise one ValueError line naming the file and the missing columns."""
    have = set(columns)
    missing = [c for c in required if c not in have]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}" + (f" ({what})" if what else ""))


# ---------------------------------------------------------------- Argoverse 2 export (attnimp export-av2)
#: ``index.parquet`` of an export: one row per exported scenario. kind: factual | remove_noncausal |
#: remove_causal | loo; factual_scenario_id: the scenario it perturbs (itself for a factual one); scene_id:
#: the project's scene id (``<factual>#loo:<id>``, ``#set:causal``, ``#set:noncausal`` for branches);
#: removed_track_ids: the deleted tracks; future: "factual" (recorded) | "resimulated"; sim_effect_m [m]: how far
#: the deletion moved the ego's simulated future (sim_traj_delta against the control; 0 for factual);
#: floor_m [m]: the noise floor the causal / non-causal split used.
AV2_INDEX = pa.schema([
    ("scenario_id", _s), ("kind", _s), ("factual_scenario_id", _s), ("scene_id", _s),
    ("removed_track_ids", pa.list_(_s)), ("split", _s), ("scenario", _s), ("num_tracks", _i64), ("future", _s),
    ("sim_effect_m", _f64), ("floor_m", _f64),
])
#: ``labels.parquet`` of an export: per factual scenario and non-focal track: sim_effect_m [m] (its own
#: leave-one-out deletion; NaN when it has no branch, ``labelled`` False), relation (its relation class to the
#: ego, ``scoring.mechanisms``), floor_m [m], causal (sim_effect_m > floor_m).
AV2_LABELS = pa.schema([
    ("scenario_id", _s), ("track_id", _s), ("sim_effect_m", _f64), ("relation", _s), ("floor_m", _f64),
    ("causal", _b), ("labelled", _b),
])
#: External results (``attnimp report --external FILE``; docs/av2.md), Parquet or CSV, keyed by the exported
#: ids. A scores table: scenario_id (a factual scenario), track_id, then one or more ``score_<name>`` float
#: columns (higher = more important). A predictions table: scenario_id (any exported scenario), predictor str,
#: mode int, probability float, x, y (list<float>, the focal track's future positions at the scenario's future
#: timesteps, the map's frame [m]); one row per mode, K modes per (scenario, predictor).
EXTERNAL_SCORES_REQUIRED = ("scenario_id", "track_id")
EXTERNAL_PREDICTIONS = pa.schema([
    ("scenario_id", _s), ("predictor", _s), ("mode", _i64), ("probability", _f64), ("x", pa.list_(_f64)),
    ("y", pa.list_(_f64)),
])
