"""Counterfactual branches as scenes (``attnimp dataset branches``): the simulator's own counterfactuals as
training and evaluation data. Numpy and pyarrow only (neither torch nor libsumo).

A branch scene is its factual scene (built by :func:`attnimp_sumo.scenes.build.build_scene`, read from the
factual dataset) with the branch applied (:func:`branch_scene`):

- the same history, map, ego frame and every per-scene field: the deletion happens at t0, before the first
  future step, so nothing before it changes;
- the deleted agent(s) absent from every agent field (:func:`attnimp_sumo.scoring.attention.drop_agents`,
  the model-side removal's own slicing);
- every remaining agent's future (``fut_xy``, ``fut_yaw``, ``fut_valid``, at the scene's future steps) is
  what it drove in the branch, from the branch's recorded agent tracks (``[counterfactual] record_agents``;
  the ego's from ``ego_x`` / ``ego_y`` / ``ego_yaw``). An agent that left the simulation in the branch is
  invalid from then on (zeros).

**Anchored to the factual scene.** The harness records in its own ego frame (the pose polled at t0 in double
precision), the dataset in the recording's (SUMO's FCD output writes the angle as float32), so a control branch's
tracks equal the factual future only to ~2e-5 m (measured: 117 of 519 agents bit-identical on
``/work/data/sup``). A branch is therefore applied per agent from its first *divergence* from the table's
control branch: up to the first step at which the agent's recorded state (valid flag, x, y) differs in any
bit from the control's, the future is the factual scene's (fork is exact, so that is the same state); from
that step on it is the branch's recording. The control's scene is the factual scene array for array, an
agent the deletion never reached keeps its factual future exactly (teleport masks included), and every
difference between a branch scene and its factual scene is a difference the simulation made.

**Yaw.** The recorded agent tracks hold no yaw (``COUNTERFACTUAL_AGENT_FIELDS``: x, y, valid), so after its
divergence an agent's ``fut_yaw`` is the direction of its motion (the central difference of its recorded
centres, one-sided at a gap or the end; held while it moves less than ``YAW_MIN_STEP`` per step, starting
from its last known yaw). Applied to the factual futures of the default suite's train split (2,137 agents,
167,136 valid steps) this rule is within 0.030 rad of SUMO's yaw at the 95th percentile, 0.13 rad at the 99th
(1.6 % of steps off by more than 0.1 rad: turns at junctions, lane changes). The ego's yaw is recorded
(``ego_yaw``) and used as is. No consumer reads ``fut_yaw`` today (the model's losses and metrics use
``fut_xy``). A table that also carries ``agent_yaw`` (list<list<float32>>, ego frame) is used instead.

**Skipped, never silently** (``build_report.json`` counts them by reason, with the first 1,000 listed): a branch
in which the ego left the simulation before the last future step (``ego_left_in_branch``: a scene needs the ego
over its whole window; 21 of 8,438 branches of the default suite's train split, so the deletions that let the
ego reach its destination sooner are under-represented), recorded agents that are not the factual scene's
(``agents_differ``), a control that does not replay the factual scene's future within ``REPLAY_TOLERANCE``
(``control_not_factual``: then the counterfactual run is not the recorded one, and an anchored branch would
splice two runs; 5 of the 1,296 scenes there, all of ``spider-s2`` (t0 = 280, 480, 560, 580 s), off by up to
2.5 m, the other 1,291 replay it to 5e-5 m), a second copy of a branch (``duplicate_branch``).

**A branch whose factual scene is not in the dataset** is skipped, counted and listed by id (with the reason
``dataset build`` gave, when its report has one) in ``OUT/missing_factual.txt`` and ``build_report.json``, and the
CLI prints the count and the first ids. Not refused: a branch point the dataset builder skipped (an ego that
teleports in the window, a window past the recording) legitimately has branches but no scene, and one such scene
must not block the rest. Counterfactuals none of whose scenes is in the dataset are refused (the wrong dataset).

A teleport of an agent after its divergence is not masked with ``record.teleport_margin`` (the branch records
presence only).

**Ids.** ``<factual scene id>#<branch>[:<removed id>]``: ``...#control``, ``...#loo:car3``,
``...#placebo:car40``, ``...#remove_all``, ``...#set:top3_distance``. The scenario, seed, t0 and ego fields
stay the factual scene's, so the split, the population and the bootstrap block (``analysis.stats.block_key``
reads the t0 part) are those of the factual scene. The index carries the factual scene id, the branch and
the removed ids (:data:`BRANCH_INDEX_COLUMNS`) so no consumer has to parse the id; a dataset without those
columns is all factual."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from attnimp_sumo.common import schemas
from attnimp_sumo.common.geometry import wrap_angle
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.scenes.build import SceneError
from attnimp_sumo.scoring.attention import drop_agents

#: The branch kinds ``--branches`` takes (``set`` = every ``set:<name>`` branch; ``set:<name>`` one of them).
BRANCH_KINDS = (*schemas.BRANCH_ORDER, schemas.SET)
DEFAULT_BRANCHES = (schemas.LOO, schemas.REMOVE_ALL, schemas.CONTROL)
#: The counterfactuals columns a branch scene needs beyond the ego's (``[counterfactual] record_agents``).
AGENT_TRACK_COLUMNS = tuple(schemas.COUNTERFACTUAL_AGENT_FIELDS.names)
_NEEDED = ("scene_id", "branch", "removed_ids", "ego_x", "ego_y", "ego_yaw", *AGENT_TRACK_COLUMNS)
#: The extra columns of a branch dataset's index.parquet (after ``schemas.INDEX_COLUMNS``).
BRANCH_INDEX = schemas.BRANCH_INDEX
BRANCH_INDEX_COLUMNS = tuple(BRANCH_INDEX.names)
SEPARATOR = "#"
#: A control branch must replay the factual scene's future to this [m] (the two ego frames differ by float32
#: round-off, at most 5e-5 m measured), else the scene's branches are skipped (``control_not_factual``).
REPLAY_TOLERANCE = 1e-3
#: Below this displacement per step [m] an agent's derived yaw is held (its heading is undefined at rest).
YAW_MIN_STEP = 0.02
RERUN_HINT = ("re-run `attnimp counterfactual` into a new --out with `[counterfactual] record_agents = true` in "
              "its --config")


def branch_scene_id(factual_id: str, branch: str, removed_ids: Sequence[str] = ()) -> str:
    """``<factual id>#<branch>``, with ``:<removed id>`` for the one-vehicle branches (loo, placebo)."""
    tag = branch
    if branch in (schemas.LOO, schemas.PLACEBO) and len(removed_ids) == 1:
        tag += f":{removed_ids[0]}"
    return f"{factual_id}{SEPARATOR}{tag}"


def wanted(branch: str, kinds: Sequence[str]) -> bool:
    """Whether ``branch`` (a table's branch name) is one of ``kinds`` (``BRANCH_KINDS`` or ``set:<name>``)."""
    return branch in kinds or (schemas.SET in kinds and branch.startswith(f"{schemas.SET}:"))


def parse_kinds(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"loo,remove_all,control"`` -> a tuple; an unknown kind is one ValueError naming the known ones."""
    items = [k.strip() for k in (text.split(",") if isinstance(text, str) else text) if k.strip()]
    bad = [k for k in items if k not in BRANCH_KINDS and not (k.startswith("set:") and len(k) > 4)]
    if bad or not items:
        raise ValueError(f"--branches: unknown branch kind(s) {bad or [text]}; expected a comma-separated list of "
                         f"{', '.join(BRANCH_KINDS)} (or set:<name>)")
    return tuple(dict.fromkeys(items))


# ========================================================================================== one branch


@dataclasses.dataclass(frozen=True)
class BranchTracks:
    """One branch of counterfactuals.parquet with the agents' tracks, as arrays (the harness's ego frame).

    ego_xy (n, 2) float32 [m], ego_yaw (n,) float32 [rad]: the ego after each of the n steps it was present.
    agent_ids: the scene's other agents (every branch of a scene records the same list, the deleted ones
    invalid); agent_xy (M, n, 2) float32 [m], agent_valid (M, n) bool; agent_yaw (M, n) float32 or None.
    """

    scene_id: str
    branch: str
    removed_ids: tuple[str, ...]
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    agent_ids: tuple[str, ...]
    agent_xy: np.ndarray
    agent_valid: np.ndarray
    agent_yaw: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(self.ego_xy.shape[0])

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> BranchTracks:
        """From one row of counterfactuals.parquet (a mapping of its columns, e.g. ``df.iloc[i]``)."""
        missing = [c for c in _NEEDED if c not in row]
        if missing:
            if set(missing) & set(AGENT_TRACK_COLUMNS):
                raise ValueError(f"branch {row.get('scene_id', '?')} {row.get('branch', '?')}: made without the "
                                 f"agents' tracks (no {', '.join(AGENT_TRACK_COLUMNS)}); {RERUN_HINT}")
            raise ValueError(f"branch row: missing column(s) {missing}")
        n = len(row["ego_x"])
        ids = tuple(str(a) for a in row["agent_ids"])

        def stack(key: str, dtype: Any) -> np.ndarray:
            vals = [np.asarray(v, dtype=dtype) for v in row[key]]
            if any(v.shape != (n,) for v in vals):
                raise ValueError(f"branch {row['scene_id']} {row['branch']}: {key} is not {len(ids)} x {n} steps")
            return np.stack(vals) if vals else np.zeros((0, n), dtype=dtype)

        has_yaw = "agent_yaw" in row and row["agent_yaw"] is not None
        return cls(str(row["scene_id"]), str(row["branch"]), tuple(str(x) for x in row["removed_ids"]),
                   np.column_stack([np.asarray(row["ego_x"], np.float32), np.asarray(row["ego_y"], np.float32)]),
                   np.asarray(row["ego_yaw"], np.float32), ids,
                   np.stack([stack("agent_x", np.float32), stack("agent_y", np.float32)], axis=-1),
                   stack("agent_valid", bool), stack("agent_yaw", np.float32) if has_yaw else None)


def _as_tracks(x: BranchTracks | Mapping[str, Any]) -> BranchTracks:
    return x if isinstance(x, BranchTracks) else BranchTracks.from_row(x)


def _all_agents(t: BranchTracks, f: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, f, 2) float32 xy and (A, f) bool valid, the ego first (padded invalid past the recorded steps)."""
    m, n = t.agent_valid.shape[0], t.steps
    xy = np.zeros((m + 1, f, 2), np.float32)
    valid = np.zeros((m + 1, f), bool)
    k = min(n, f)
    xy[0, :k] = t.ego_xy[:k]
    valid[0, :k] = True
    xy[1:, :k] = t.agent_xy[:, :k]
    valid[1:, :k] = t.agent_valid[:, :k]
    return np.where(valid[..., None], xy, np.float32(0.0)), valid


def motion_yaw(p0: np.ndarray, v0: np.ndarray, xy: np.ndarray, valid: np.ndarray,
               min_step: float = YAW_MIN_STEP) -> np.ndarray:
    """(A, F) float64 direction of motion [rad] at each future step, NaN where undefined.

    p0 (A, 2) / v0 (A,): the positions and validity at t0; xy (A, F, 2) / valid (A, F) the future. The
    central difference of the neighbouring valid positions (one-sided when a neighbour is invalid); NaN
    when the agent moved less than ``min_step`` [m] per step or has no valid neighbour.
    """
    p = np.concatenate([p0[:, None, :].astype(np.float64), xy.astype(np.float64)], axis=1)  # (A, F + 1, 2)
    v = np.concatenate([v0[:, None], valid], axis=1)
    nxt_p = np.concatenate([p[:, 1:], p[:, -1:]], axis=1)
    nxt_v = np.concatenate([v[:, 1:], np.zeros_like(v[:, :1])], axis=1)
    prv_p = np.concatenate([p[:, :1], p[:, :-1]], axis=1)
    prv_v = np.concatenate([np.zeros_like(v[:, :1]), v[:, :-1]], axis=1)
    a = np.where((nxt_v & v)[..., None], nxt_p, p)  # the later end of the difference
    b = np.where((prv_v & v)[..., None], prv_p, p)  # the earlier end
    span = (nxt_v & v).astype(np.float64) + (prv_v & v)
    d = a - b
    ok = v & (span > 0) & (np.hypot(d[..., 0], d[..., 1]) > min_step * np.maximum(span, 1.0))
    out = np.where(ok, np.arctan2(d[..., 1], d[..., 0]), np.nan)
    return out[:, 1:]


def branch_scene(factual: Scene, branch: BranchTracks | Mapping[str, Any],
                 control: BranchTracks | Mapping[str, Any] | None = None) -> Scene:
    """The scene of one branch of ``factual``: the deleted agents absent, the others' futures as driven in the
    branch (module docstring). ``branch`` and ``control`` are rows of counterfactuals.parquet recorded with
    ``record_agents`` (the control may be omitted when ``branch`` is the control). Validated.

    Raises :class:`SceneError` (a ValueError with a ``reason``) when the branch cannot be a scene: the ego left
    the simulation before the last future step (``ego_left_in_branch``), the recorded agents are not the
    factual scene's (``agents_differ``: the dataset and the counterfactuals were made with another [scene]), or
    the control does not replay the factual future to ``REPLAY_TOLERANCE`` (``control_not_factual``).
    """
    b = _as_tracks(branch)
    c = _as_tracks(control) if control is not None else b
    if c.branch != schemas.CONTROL:
        raise ValueError(f"branch {b.scene_id} {b.branch}: branch_scene needs the scene's control branch")
    sid = factual.scene_id
    if b.scene_id != sid or c.scene_id != sid:
        raise ValueError(f"branch of scene {b.scene_id} (control of {c.scene_id}) applied to scene {sid}")
    new_id = branch_scene_id(sid, b.branch, b.removed_ids)
    others = tuple(str(x) for x in factual.agent_ids[1:])
    for t in (b, c):
        if t.agent_ids != others:
            raise SceneError("agents_differ", f"scene {new_id}: the {t.branch} branch recorded agents "
                                              f"{list(t.agent_ids)[:6]}, the factual scene has {list(others)[:6]} "
                                              f"(made with another [scene] radius or max_agents?)")
    f = factual.future_len
    if c.steps < f:
        raise SceneError("ego_left_in_control", f"scene {new_id}: the ego left the control branch after {c.steps} "
                                                f"of {f} steps (the counterfactuals do not replay the dataset's run)")
    if b.steps < f:
        raise SceneError("ego_left_in_branch", f"scene {new_id}: the ego left the simulation after {b.steps} of {f} "
                                               f"steps in the branch (a scene needs the ego over the whole window)")
    bxy, bval = _all_agents(b, f)
    cxy, cval = _all_agents(c, f)
    off = factual.fut_valid & (~cval | (np.abs(cxy - factual.fut_xy).max(-1) > REPLAY_TOLERANCE))
    if off.any():  # the counterfactual run is not the recorded one: its branches are not this scene's
        a, k = np.argwhere(off)[np.argmin(np.argwhere(off)[:, 1])]
        gap = float(np.abs(cxy[a, k] - factual.fut_xy[a, k]).max()) if cval[a, k] else math.inf
        raise SceneError("control_not_factual", f"scene {new_id}: the control branch does not replay the recorded "
                                                f"run ({factual.agent_ids[a]} off by {gap:.3g} m at future step "
                                                f"{k + 1}); its branches are not branches of the dataset's scene")
    same = (bval == cval) & (~bval | (bxy == cxy).all(-1))
    undiverged = np.logical_and.accumulate(same, axis=1)  # (A, F): before the agent's first divergence
    fut_valid = np.where(undiverged, factual.fut_valid, bval)
    fut_xy = np.where(undiverged[..., None], factual.fut_xy, bxy).astype(np.float32)
    # yaw: the factual's before the divergence; after it the ego's recorded yaw, the others' recorded one
    # (agent_yaw) or their direction of motion; held over steps where it is undefined
    known = undiverged & factual.fut_valid
    val = np.where(known, factual.fut_yaw, np.float32(0.0)).astype(np.float64)
    rec = np.full(known.shape, np.nan)
    rec[0] = wrap_angle(b.ego_yaw[:f].astype(np.float64))
    if b.agent_yaw is not None:
        rec[1:] = wrap_angle(b.agent_yaw[:, :f].astype(np.float64))
    else:
        rec[1:] = motion_yaw(factual.hist_xy[:, -1], factual.hist_valid[:, -1], fut_xy, fut_valid)[1:]
    take = ~known & fut_valid & np.isfinite(rec)
    val[take] = rec[take]
    known = known | take
    full = np.concatenate([factual.hist_yaw[:, -1:].astype(np.float64), val], axis=1)
    idx = np.where(np.concatenate([np.ones_like(known[:, :1]), known], axis=1), np.arange(f + 1), 0)
    held = np.take_along_axis(full, np.maximum.accumulate(idx, axis=1), axis=1)[:, 1:]
    fut_yaw = np.where(known, val, held)
    fut_yaw = np.where(fut_valid, fut_yaw, 0.0).astype(np.float32)
    fut_yaw = np.where(undiverged & factual.fut_valid, factual.fut_yaw, fut_yaw)  # bit for bit
    scene = dataclasses.replace(factual, scene_id=new_id, fut_xy=fut_xy, fut_yaw=fut_yaw, fut_valid=fut_valid)
    removed = set(b.removed_ids)
    keep = [0] + [i for i in range(1, factual.num_agents) if str(factual.agent_ids[i]) not in removed]
    return drop_agents(scene, keep).validate()


# ====================================================================================== the tables


def check_cf_dir(path: str | Path) -> Path:
    """A counterfactuals folder whose table holds the agents' tracks, or one ValueError saying how to re-run."""
    p = Path(path)
    f = p / "counterfactuals.parquet"
    if not p.is_dir():
        raise ValueError(f"{p}: counterfactuals folder not found")
    if not f.is_file():
        why = (" (its run is unfinished: rerun the same `attnimp counterfactual` command)"
               if (p / "parts").is_dir() else "")
        raise ValueError(f"{p}: no counterfactuals.parquet{why}; expected a folder written by `attnimp counterfactual`")
    try:
        names = pq.read_schema(f).names
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a file that is not Parquet
        raise ValueError(f"{f}: not a readable Parquet file ({type(e).__name__})") from None
    if not set(AGENT_TRACK_COLUMNS) <= set(names):
        raise ValueError(f"{f}: made without the agents' tracks (no {', '.join(AGENT_TRACK_COLUMNS)}); {RERUN_HINT}")
    schemas.require(names, _NEEDED, f)
    return p


def _offsets(arr: pa.Array) -> np.ndarray:
    lengths = pc.fill_null(pc.list_value_length(arr), 0).to_numpy(zero_copy_only=False).astype(np.int64)
    return np.concatenate([[0], np.cumsum(lengths)])


class BranchTable:
    """The rows of one counterfactuals.parquet (filtered to the wanted branches and the controls) as flat
    numpy arrays with offsets; :meth:`tracks` gives one row as :class:`BranchTracks`."""

    def __init__(self, path: Path, kinds: Sequence[str]) -> None:
        self.path = path
        names = pq.read_schema(path).names
        cols = [*_NEEDED, *(["agent_yaw"] if "agent_yaw" in names else [])]
        t = pq.read_table(path, columns=cols)
        br = t.column("branch").to_pylist()
        keep = np.array([x == schemas.CONTROL or wanted(x, kinds) for x in br], dtype=bool)
        t = t.filter(pa.array(keep)).combine_chunks()
        self.scene_id = [str(x) for x in t.column("scene_id").to_pylist()]
        self.branch = [str(x) for x in t.column("branch").to_pylist()]
        self.removed = [tuple(x or ()) for x in t.column("removed_ids").to_pylist()]
        self.agent_ids = [tuple(x or ()) for x in t.column("agent_ids").to_pylist()]
        ex = t.column("ego_x").combine_chunks()
        self.ego_off = _offsets(ex)
        self.ego = {k: t.column(k).combine_chunks().flatten().to_numpy(zero_copy_only=False).astype(np.float32)
                    for k in ("ego_x", "ego_y", "ego_yaw")}
        self.agent: dict[str, np.ndarray] = {}
        offs = []
        for k in ("agent_x", "agent_y", "agent_valid", *(["agent_yaw"] if "agent_yaw" in cols else [])):
            outer = t.column(k).combine_chunks()
            inner = outer.flatten()
            offs.append((_offsets(outer), _offsets(inner)))
            self.agent[k] = inner.flatten().to_numpy(zero_copy_only=False)
        self.outer_off, self.inner_off = offs[0]
        if any(not (np.array_equal(o, self.outer_off) and np.array_equal(q, self.inner_off)) for o, q in offs):
            raise ValueError(f"{path}: agent_x, agent_y and agent_valid do not have the same shapes (a damaged table)")
        self.num_rows = t.num_rows

    def tracks(self, i: int) -> BranchTracks:
        """Row ``i`` as arrays (every agent of a row has the row's n steps: one contiguous (m, n) block)."""
        e0, e1 = int(self.ego_off[i]), int(self.ego_off[i + 1])
        n = e1 - e0
        a0, a1 = int(self.outer_off[i]), int(self.outer_off[i + 1])
        m = a1 - a0
        v0, v1 = int(self.inner_off[a0]), int(self.inner_off[a1])
        if v1 - v0 != m * n or m != len(self.agent_ids[i]):
            raise ValueError(f"{self.path}: row {i} ({self.scene_id[i]} {self.branch[i]}): the agents' tracks are "
                             f"not {len(self.agent_ids[i])} agents x {n} steps (a damaged table)")

        def get(k: str, dtype: Any) -> np.ndarray:
            return self.agent[k][v0:v1].astype(dtype, copy=False).reshape(m, n)

        return BranchTracks(self.scene_id[i], self.branch[i], self.removed[i],
                            np.column_stack([self.ego["ego_x"][e0:e1], self.ego["ego_y"][e0:e1]]),
                            self.ego["ego_yaw"][e0:e1], self.agent_ids[i],
                            np.stack([get("agent_x", np.float32), get("agent_y", np.float32)], axis=-1),
                            get("agent_valid", bool),
                            get("agent_yaw", np.float32) if "agent_yaw" in self.agent else None)


__all__ = ["BRANCH_INDEX_COLUMNS", "BRANCH_KINDS", "BranchTable", "BranchTracks", "branch_scene", "branch_scene_id",
           "check_cf_dir", "motion_yaw", "parse_kinds"]
