"""Read and join the report's inputs: scores files (``attnimp score``) and counterfactuals folders
(``attnimp counterfactual``), following their file contracts (``attnimp_sumo.common.schemas``: the definition
the writers use).

The join: agent rows of a scores file meet the ``loo`` branch whose ``removed_ids == [agent_id]`` of the
same scene; the scene's ``remove_all`` score row meets the ``remove_all`` branch; the ``control`` branch
is the factual simulated future; ``placebo`` branches give the run's noise floor. Every problem with an
input is one ``ValueError`` line naming the file and what was expected.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from attnimp_sumo.common import schemas
from attnimp_sumo.common.scene import family_of
from sumo_scenarios.families import FAMILIES as _GENERATED

SCORE_REQUIRED = schemas.SCORES_REQUIRED
CF_REQUIRED = schemas.COUNTERFACTUALS_REQUIRED
FAMILIES = tuple(_GENERATED)  # the generated families, in the report's order


@dataclasses.dataclass(frozen=True)
class Inputs:
    """The joined inputs.

    agents: one row per (a2a_kind, scene, non-ego agent): the score columns plus ``sim_*`` of its loo
        branch (NaN where no loo branch exists), ``ego_id``, ``family``, ``cf_ade`` / ``cf_ade_before``
        [m] (the model's ADE against the simulated future after / without the removal),
        ``cf_error_delta`` = cf_ade - cf_ade_before [m], and ``score_nearest_ahead`` (a baseline derived
        here from x and distance: vehicles ahead, x > 0, nearest first, then those behind).
    remove_all: one row per (a2a_kind, scene): the remove_all score row plus its branch's sim deltas.
    cf: every counterfactual row (all branches).
    placebo: the sim_traj_delta [m] of every placebo branch.
    notes: lines for the report about what did not join.
    """

    agents: pd.DataFrame
    remove_all: pd.DataFrame
    cf: pd.DataFrame
    placebo: np.ndarray
    notes: tuple[str, ...]
    scores_paths: tuple[str, ...]
    cf_dirs: tuple[str, ...]


def _read_parquet(path: Path, what: str) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{path}: {what} not found")
    try:
        return pd.read_parquet(path)
    except Exception as e:  # pyarrow raises several types for a file that is not Parquet
        raise ValueError(f"{path}: not a readable Parquet file ({type(e).__name__})") from None


def _check_columns(df: pd.DataFrame, path: Path, required: tuple[str, ...]) -> None:
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}")


def read_counterfactuals(dirs: list[str | Path]) -> pd.DataFrame:
    frames = []
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise ValueError(f"{d}: counterfactuals folder not found")
        p = d / "counterfactuals.parquet"
        df = _read_parquet(p, "counterfactuals.parquet (the output of `attnimp counterfactual`)")
        _check_columns(df, p, CF_REQUIRED)
        frames.append(df.assign(cf_source=str(d)))
    cf = pd.concat(frames, ignore_index=True)
    cf["removed_ids"] = cf["removed_ids"].map(lambda v: [] if v is None else [str(x) for x in v])
    check_duplicates_agree(cf)
    return cf


def scores_seed(path: Path) -> int | None:
    """The training seed of the checkpoint behind a scores file: ``[score] train_seed`` of its
    scores.config.toml (``attnimp score`` records it), else ``[train] seed`` of the config.toml beside the
    checkpoint it names; None when neither records one (e.g. synthetic inputs)."""
    own = read_toml_or_empty(path.with_name(f"{path.stem}.config.toml")).get("score", {})
    seed = own.get("train_seed")
    if isinstance(seed, int) and seed >= 0:
        return seed
    ck = own.get("checkpoint")
    if ck:
        seed = read_toml_or_empty(Path(ck).parent / "config.toml").get("train", {}).get("seed")
        if isinstance(seed, int):
            return seed
    return None


def scores_model(path: Path) -> dict:
    """The ``[model]`` section of a scores file's scores.config.toml ({} when it records none)."""
    return read_toml_or_empty(path.with_name(f"{path.stem}.config.toml")).get("model", {})


def variant_tag(model: dict, others: list[dict]) -> str:
    """How a model config differs from the other configs of its A2A kind, as a short tag: the inputs it lacks
    that another has (``no-lanes``: the input ablation), then any other field that differs (``hidden=64``);
    "" when it only has more inputs than the others (the full model keeps the kind's own name)."""
    mine = set(model.get("inputs", []))
    union = set().union(*(set(o.get("inputs", [])) for o in others))
    parts = [f"no-{x}" for x in sorted(union - mine)]
    for k in sorted(set(model) | {k for o in others for k in o}):
        if k in ("inputs", "a2a_kind"):
            continue
        if any(o.get(k) != model.get(k) for o in others):
            parts.append(f"{k}={model.get(k)}")
    return "-".join(parts)


def seed_label(kind: str, seed: int) -> str:
    """The A2A label of one seed of a kind given with several seeds: ``transformer-seed2``."""
    return f"{kind}-seed{seed}"


def check_duplicates_agree(cf: pd.DataFrame) -> None:
    """A branch (scene, branch, removed ids) found in two counterfactuals folders must have the same
    simulated ego there (``sim_traj_delta``, ``sim_final_disp``): the report keeps one of them, so two that
    disagree (another config, another driver noise) are refused in one line naming both folders."""
    if cf["cf_source"].nunique() < 2:
        return
    key = cf["scene_id"].astype(str) + "\x1f" + cf["branch"].astype(str) + "\x1f" + cf["removed_ids"].map(" ".join)
    dup = key.duplicated(keep=False)
    if not dup.any():
        return
    cols = [c for c in ("sim_traj_delta", "sim_final_disp") if c in cf.columns]
    d = cf[dup].assign(_key=key[dup])
    for _, g in d.groupby("_key", sort=False):
        first = g.iloc[0]
        for _, r in g.iloc[1:].iterrows():
            for c in cols:
                a, b = float(first[c]), float(r[c])
                if not (a == b or (np.isnan(a) and np.isnan(b)) or abs(a - b) <= 1e-9 * max(1.0, abs(a))):
                    raise ValueError(f"{r['cf_source']}: scene {first['scene_id']!r} branch {first['branch']!r} is also "
                                     f"in {first['cf_source']} with another {c} ({b:.6g} vs {a:.6g} m); give "
                                     f"counterfactuals folders that agree (made with one config)")


def read_scores(paths: list[str | Path], cf_scenes: set[str], cf_desc: str) -> pd.DataFrame:
    """Every scores file, concatenated. Several files of one A2A kind trained with different seeds
    (:func:`scores_seed`) are told apart: their ``a2a_kind`` becomes :func:`seed_label`, and ``a2a_base`` /
    ``train_seed`` keep the kind and the seed (every table is then per seed, and ``analysis.seeds`` adds the
    mean over seeds and the spread)."""
    frames = []
    for p in paths:
        p = Path(p)
        df = _read_parquet(p, "scores file (the output of `attnimp score`)")
        _check_columns(df, p, SCORE_REQUIRED)
        for c in schemas.PRED_MODE_COLUMNS:  # scores written before the mode-matched deltas: unknown, not 0
            if c not in df:
                df[c] = np.nan
        for c in schemas.MECHANISM_COLUMNS:  # scores written before the relation / ego-state labels
            if c not in df:
                df[c] = "unknown"
        ids = set(df["scene_id"].astype(str))
        if not ids:
            raise ValueError(f"{p}: holds no rows")
        if not ids & cf_scenes:
            ex_s, ex_c = sorted(ids)[0], (sorted(cf_scenes)[0] if cf_scenes else "none")
            raise ValueError(f"{p}: none of its {len(ids)} scene ids is in the counterfactuals ({cf_desc}); "
                             f"e.g. {ex_s!r} vs {ex_c!r}")
        frames.append(df.assign(scores_source=str(p), a2a_base=df["a2a_kind"].astype(str),
                                train_seed=-1 if (sd := scores_seed(p)) is None else sd))
    # models of one kind that differ beyond the seed (e.g. the input ablation without lane flags) are kinds of
    # their own: <kind>-<how it differs>
    models = {str(f["scores_source"].iloc[0]): scores_model(Path(f["scores_source"].iloc[0])) for f in frames}
    by_kind: dict[str, list[dict]] = {}
    for f in frames:
        for k in set(f["a2a_base"]):
            m = models[str(f["scores_source"].iloc[0])]
            if m not in by_kind.setdefault(k, []):
                by_kind[k].append(m)
    for f in frames:
        m = models[str(f["scores_source"].iloc[0])]
        for k in set(f["a2a_base"]):
            if len(by_kind[k]) > 1:
                tag = variant_tag(m, [o for o in by_kind[k] if o != m])
                lab = f"{k}-{tag}" if tag else k
                f.loc[f["a2a_base"] == k, ["a2a_kind", "a2a_base"]] = lab
    seeds: dict[str, set[int]] = {}
    for f in frames:
        for k in set(f["a2a_base"]):
            seeds.setdefault(k, set()).add(int(f["train_seed"].iloc[0]))
    for f in frames:
        several = f["a2a_base"].map(lambda k: len(seeds[k]) > 1)
        if several.any():
            if (f["train_seed"] < 0).any():
                raise ValueError(f"{f['scores_source'].iloc[0]}: records no training seed, but other scores files of "
                                 f"its A2A kind do; rescore it with attnimp score")
            f.loc[several, "a2a_kind"] = [seed_label(k, int(s)) for k, s in
                                          zip(f.loc[several, "a2a_base"], f.loc[several, "train_seed"], strict=True)]
    frames = scorer_names(frames, [Path(p) for p in paths])  # two checkpoints of one kind and seed: by name
    sc = pd.concat(frames, ignore_index=True)
    dup = sc.duplicated(["a2a_kind", "scene_id", "row_kind", "agent_id"])
    if dup.any():
        r = sc[dup].iloc[0]
        raise ValueError(f"{r['scores_source']}: scene {r['scene_id']!r} agent {r['agent_id']!r} "
                         f"({r['a2a_kind']}) is scored twice across the scores files")
    return sc


def checkpoint_name(scores: Path) -> str:
    """The stem of the checkpoint a scores file was made with (``score.checkpoint`` of the
    ``<stem>.config.toml`` that ``attnimp score`` writes beside it; "" when there is none)."""
    ck = read_toml_or_empty(scores.with_name(f"{scores.stem}.config.toml")).get("score", {}).get("checkpoint", "")
    return Path(str(ck)).stem if ck else ""


def scorer_names(frames: list[pd.DataFrame], paths: list[Path]) -> list[pd.DataFrame]:
    """Scorers are keyed by the A2A kind (column ``a2a_kind``) while that names one scores file; the files
    of two checkpoints of one kind (``lanegcn`` and ``lanegcn-cf``) are keyed by their checkpoint names
    instead, so the report shows ``rollout · lanegcn-cf`` beside ``rollout · lanegcn``. Files that still
    share a name are refused in one line naming both."""
    kinds = [sorted(set(f["a2a_kind"].astype(str))) for f in frames]
    count: dict[str, int] = {}
    for ks in kinds:
        for k in ks:
            count[k] = count.get(k, 0) + 1
    out, seen = [], {}
    for f, p, ks in zip(frames, paths, kinds, strict=True):
        if any(count[k] > 1 for k in ks):
            name = checkpoint_name(p)
            if not name:
                raise ValueError(f"{p}: another scores file holds the A2A kind {ks[0]!r} too, and this one names no "
                                 f"checkpoint ({p.stem}.config.toml beside it) to tell them apart")
            f = f.assign(a2a_kind=name)
            if "a2a_base" in f:  # another checkpoint, not another seed of the kind (analysis.seeds groups by base)
                f = f.assign(a2a_base=name)
            ks = [name]
        for k in ks:
            if k in seen:
                raise ValueError(f"{p}: scorer {k!r} is also the scorer of {seen[k]}; give scores files of "
                                 f"checkpoints with different names")
            seen[k] = p
        out.append(f)
    return out


def stack_futures(col: pd.Series, horizon: int, common: pd.Series | None = None) -> np.ndarray:
    """A column of per-row futures (lists of length F, or F + 1 starting at t0, or shorter when the ego
    arrived) as an (N, F) float64 array; steps beyond the list, beyond ``common`` steps, or of a null row
    are NaN (used only as a mask, never written)."""
    out = np.full((len(col), horizon), np.nan)
    cs = pd.to_numeric(common, errors="coerce").to_numpy(float) if common is not None else np.full(len(col), np.nan)
    for i, v in enumerate(col.to_numpy(dtype=object)):
        if v is None or np.ndim(v) == 0:
            continue
        v = np.asarray(v, dtype=np.float64)
        if v.size == horizon + 1:  # the t0 step is not a future step
            v = v[1:]
        n = min(v.size, horizon)
        if np.isfinite(cs[i]) and cs[i] >= 0:
            n = min(n, int(cs[i]))
        out[i, :n] = v[:n]
    return out


def ade(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """Row-wise mean pointwise L2 [m] over the steps where both (N, F) futures are defined; NaN where
    there is none."""
    d = np.hypot(ax - bx, ay - by)
    ok = np.isfinite(d)
    n = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(ok, d, 0.0).sum(1) / np.maximum(n, 1), np.nan)


def _horizon(sc: pd.DataFrame) -> int:
    lens = sc["pred_before_x"].map(lambda v: 0 if v is None or np.ndim(v) == 0 else len(v))
    return int(lens.max()) if len(lens) else 0


def _cf_errors(df: pd.DataFrame, ctrl: pd.DataFrame, horizon: int) -> pd.DataFrame:
    """cf_ade, cf_ade_before and cf_error_delta [m] of rows holding pred_* and their branch's cf_x/cf_y."""
    if df.empty or horizon == 0:
        return df.assign(cf_ade=np.nan, cf_ade_before=np.nan, cf_error_delta=np.nan)
    common = df.get("common_steps", None)
    fx, fy = stack_futures(df["cf_x"], horizon, common), stack_futures(df["cf_y"], horizon, common)
    after = ade(stack_futures(df["pred_after_x"], horizon), stack_futures(df["pred_after_y"], horizon), fx, fy)
    if len(ctrl):
        c = ctrl.reindex(df["scene_id"].to_numpy())
        cc = c.get("common_steps", None)
        cx, cy = stack_futures(c["ego_x"], horizon, cc), stack_futures(c["ego_y"], horizon, cc)
        before = ade(stack_futures(df["pred_before_x"], horizon), stack_futures(df["pred_before_y"], horizon), cx, cy)
    else:
        before = np.full(len(df), np.nan)
    return df.assign(cf_ade=after, cf_ade_before=before, cf_error_delta=after - before)


#: What defines a scene's agents and window: inputs that disagree on these do not join.
SCENE_KEYS = {"scene": ("radius", "max_agents"), "horizon": ("history_steps", "future_steps")}


def read_toml_or_empty(path: Path) -> dict:
    """A TOML file's content, ``{}`` when it is missing or unreadable (optional metadata of an input)."""
    import tomllib

    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError):
        return {}


def scene_definition(path: Path, kind: str) -> tuple[dict, str] | None:
    """The recorded ``[scene]``/``[horizon]`` values that define a scene, for a scores file (from its
    ``scores.config.toml``'s dataset, or the cosim folder it lies in) or a counterfactuals folder, with
    the file they come from; None when the input records none (e.g. synthetic data)."""
    candidates: list[Path] = []
    if kind == "scores":
        own = read_toml_or_empty(path.with_name(f"{path.stem}.config.toml"))
        ds = own.get("score", {}).get("dataset")
        if ds:
            candidates.append(Path(ds) / "config.toml")
        candidates.append(path.parent / "config.toml")  # a cosim folder's scores
    else:
        candidates.append(path / "config.toml")
    for c in candidates:
        data = read_toml_or_empty(c) if c.is_file() else {}
        if "scene" in data:
            return {f"[{sec}] {k}": data.get(sec, {}).get(k) for sec, keys in SCENE_KEYS.items() for k in keys}, str(c)
    return None


def check_scene_definitions(scores_paths: list[str | Path], cf_dirs: list[str | Path]) -> None:
    """Refuse, in one line with both values, inputs whose recorded configs disagree on what defines a scene
    (``SCENE_KEYS``): their agent sets or horizons differ, so joining them would compare unlike things."""
    seen = [(d, src, str(p)) for kind, paths in (("scores", scores_paths), ("counterfactuals", cf_dirs))
            for p in paths if (r := scene_definition(Path(p), kind)) is not None for d, src in [r]]
    for d, src, p in seen[1:]:
        d0, src0, p0 = seen[0]
        diff = [k for k in d0 if d0.get(k) is not None and d.get(k) is not None and d0[k] != d[k]]
        if diff:
            k = diff[0]
            raise ValueError(f"{p} and {p0} were made with different scenes: {k} = {d[k]} ({src}) vs {d0[k]} "
                             f"({src0}); rebuild one of them with the other's config")


def load_inputs(scores_paths: list[str | Path], cf_dirs: list[str | Path]) -> Inputs:
    """Read every input, check it, and join scores with the simulation (see :class:`Inputs`)."""
    if not scores_paths:
        raise ValueError("--scores: at least one scores file is needed")
    if not cf_dirs:
        raise ValueError("--counterfactuals: at least one counterfactuals folder is needed")
    check_scene_definitions(scores_paths, cf_dirs)
    cf = read_counterfactuals(cf_dirs)
    cf_desc = ", ".join(str(d) for d in cf_dirs)
    sc = read_scores(scores_paths, set(cf["scene_id"].astype(str)), cf_desc)
    notes: list[str] = []

    ctrl = cf[cf["branch"] == schemas.CONTROL].drop_duplicates("scene_id").set_index("scene_id")
    ego_of = ctrl["ego_id"] if len(ctrl) else cf.drop_duplicates("scene_id").set_index("scene_id")["ego_id"]
    loo = schemas.loo_rows(cf, ", ".join(str(d) for d in cf_dirs))
    sim_cols = [c for c in ("sim_traj_delta", "sim_final_disp", "sim_max_disp", "sim_angular_delta",
                            "sim_speed_mad", "lane_seq_changed", "common_steps", "ego_arrived",
                            *schemas.COUNTERFACTUAL_TIMING_COLUMNS) if c in cf.columns]
    keep = ["scene_id", "agent_id", *sim_cols, "ego_x", "ego_y"]

    agents = sc[sc["row_kind"] == "agent"].copy()
    agents["agent_id"] = agents["agent_id"].astype(str)
    agents["ego_id"] = agents["scene_id"].map(ego_of)
    n_ego = int((agents["agent_id"] == agents["ego_id"]).sum())
    agents = agents[agents["agent_id"] != agents["ego_id"]]
    if n_ego:
        notes.append(f"{n_ego} ego row(s) of the scores were left out (ranks exclude the ego).")
    in_cf = agents["scene_id"].isin(set(cf["scene_id"]))
    if (~in_cf).any():
        notes.append(f"{agents.loc[~in_cf, 'scene_id'].nunique()} scored scene(s) have no counterfactuals "
                     f"and are left out of the sim-side sections.")
    agents = agents.merge(loo[keep].rename(columns={"ego_x": "cf_x", "ego_y": "cf_y"}),
                          on=["scene_id", "agent_id"], how="left")
    missing = int(agents["sim_traj_delta"].isna().sum())
    if missing:
        notes.append(f"{missing} scored agent(s) have no leave-one-out branch (sim-side values n/a for them).")

    horizon = _horizon(sc)
    agents = _cf_errors(agents, ctrl, horizon)

    ra = sc[sc["row_kind"] == "remove_all"].copy()
    rall = cf[cf["branch"] == schemas.REMOVE_ALL].drop_duplicates("scene_id")
    ra = ra.merge(rall[["scene_id", *sim_cols, "ego_x", "ego_y"]].rename(columns={"ego_x": "cf_x", "ego_y": "cf_y"}),
                  on="scene_id", how="left")
    ra = _cf_errors(ra, ctrl, horizon)

    for df in (agents, ra):
        df["family"] = df["scenario"].map(family_of)
    # a derived baseline from docs/DESIGN.md's Performance section: the nearest vehicle ahead (x > 0) first,
    # then every vehicle behind, nearer first
    dist, ahead = agents["distance"].to_numpy(float), agents["x"].to_numpy(float) > 0
    agents["score_nearest_ahead"] = np.where(ahead, -dist, -1e6 - dist)
    if not len(ctrl):
        notes.append("no control branch in the counterfactuals: the model's counterfactual error is n/a.")
    placebo = cf.loc[cf["branch"] == schemas.PLACEBO, "sim_traj_delta"].to_numpy(np.float64)
    return Inputs(agents.reset_index(drop=True), ra.reset_index(drop=True), cf, placebo[np.isfinite(placebo)],
                  tuple(notes), tuple(str(p) for p in scores_paths), tuple(str(d) for d in cf_dirs))
