"""A finished study folder (``attnimp demo`` / ``attnimp experiment --out DIR``) as pandas tables, for a
notebook. The one entry point is :func:`open_study`; it reads the study folder's files only (neither torch
nor libsumo) and joins them with :func:`analysis.load.load_inputs`, the join the report is built from, so
its rows are the report's rows.

Notebook example::

    from analysis.study import open_study

    t = open_study("attnimp-demo")                  # the --out folder of the study
    t.agents.groupby("population").size()            # scored (scene, agent) rows per population
    a = t.agents[t.agents["a2a_kind"] == "lanegcn"]
    a.groupby("population")[["attention_last", "sim_traj_delta"]].corr(method="spearman")
    t.remove_all[["scene_id", "population", "sim_traj_delta"]]
    t.placebo["sim_traj_delta"].quantile(0.99)       # the noise floor of the simulated deltas [m]

``population``: the generated family (``grid``, ``spider``, ``rand``, ``arterial``) for the suite's
scenarios, the scenario's own name for every other one, i.e. the entry name of a ``[[study.scenario]]``
(or ``bologna-pasubio`` of ``pasubio = true``): the groups of the report's per-population table. Entry
names never start with a family's name (the study config refuses them), so an entry is never filed under a
family.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.headline import population_of
from analysis.load import load_inputs, read_toml_or_empty
from attnimp_sumo.common import schemas


@dataclasses.dataclass(frozen=True)
class StudyTables:
    """The joined tables of a study folder (see :class:`analysis.load.Inputs` for every column).

    agents: one row per (a2a_kind, scene, non-ego agent): the scores plus ``sim_*`` of the agent's
        leave-one-out branch (NaN where it has none), ``ego_id``, ``family``, ``cf_ade``, ``cf_ade_before``,
        ``cf_error_delta`` [m], ``score_nearest_ahead``; here also ``population`` and ``split``.
    remove_all: one row per (a2a_kind, scene): the remove_all score row plus its branch's sim deltas,
        ``population``, ``split``.
    counterfactuals: every branch of every scene (control, control2, loo, remove_all, placebo, sets),
        with ``population`` and ``split``.
    placebo: the placebo branches (rows of ``counterfactuals``) whose ``sim_traj_delta`` [m] is finite:
        the report's noise floor is a percentile of that column.
    notes: what did not join (the report prints the same lines).
    scores_paths, counterfactuals_dir: the files joined.

    ``split`` (train / val / test) is the scene's split in the study's ``dataset/index.parquet`` (NaN
    when the folder has no dataset or the scene is not in it).
    """

    agents: pd.DataFrame
    remove_all: pd.DataFrame
    counterfactuals: pd.DataFrame
    placebo: pd.DataFrame
    notes: tuple[str, ...]
    scores_paths: tuple[str, ...]
    counterfactuals_dir: str


def study_scores(study_dir: str | Path, scores: list[str | Path] | None = None) -> list[Path]:
    """The scores files of a study folder: ``scores`` if given (names such as ``"lanegcn"`` for
    ``scores-lanegcn.parquet``, or paths); else those the report was built from (``report/config.toml``),
    when they are all in the folder; else every ``scores-*.parquet``, in the order of the study's
    ``checkpoints``."""
    d = Path(study_dir)
    if scores:
        out = []
        for s in scores:
            p = Path(s)
            out.append(p if p.suffix == ".parquet" else d / f"scores-{s}.parquet")
        return out
    reported = read_toml_or_empty(d / "report" / "config.toml").get("inputs", {}).get("scores", [])
    in_folder = [d / Path(p).name for p in reported]
    if in_folder and all(p.is_file() for p in in_folder):
        return in_folder
    found = sorted(d.glob("scores-*.parquet"))
    order = [Path(c).stem for c in read_toml_or_empty(d / "study.toml").get("study", {}).get("checkpoints", [])] + ["trained"]
    rank = {f"scores-{n}.parquet": i for i, n in enumerate(order)}
    return sorted(found, key=lambda p: (rank.get(p.name, len(rank)), p.name))


def open_study(study_dir: str | Path, scores: list[str | Path] | None = None) -> StudyTables:
    """Open a finished (or partly finished) study folder and return its joined tables.

    Reads ``scores-*.parquet`` (which ones: :func:`study_scores`; ``scores`` picks them) and
    ``counterfactuals/`` of ``study_dir`` and joins them with :func:`analysis.load.load_inputs`; adds
    ``population`` (:func:`population_of`) and ``split`` (from ``dataset/index.parquet``). A folder that is
    not a study folder, or whose stages have not written these yet, is one ValueError line naming it.
    """
    d = Path(study_dir)
    if not d.is_dir():
        raise ValueError(f"{d}: study folder not found")
    cf_dir = d / "counterfactuals"
    if not (cf_dir / "counterfactuals.parquet").is_file():
        raise ValueError(f"{d}: no counterfactuals/counterfactuals.parquet (not a study folder of `attnimp demo` / "
                         f"`attnimp experiment`, or its counterfactual stage has not finished)")
    paths = study_scores(d, scores)
    if not paths:
        raise ValueError(f"{d}: no scores-*.parquet (its score stage has not finished)")
    inputs = load_inputs(list(paths), [cf_dir])
    split = _splits(d)

    def tag(df: pd.DataFrame) -> pd.DataFrame:
        df = df.copy()
        df["population"] = df["scenario"].astype(str).map(population_of)
        df["split"] = df["scene_id"].astype(str).map(split)
        return df

    cf = tag(inputs.cf)
    placebo = cf[(cf["branch"] == schemas.PLACEBO) & np.isfinite(pd.to_numeric(cf["sim_traj_delta"], errors="coerce"))]
    return StudyTables(tag(inputs.agents), tag(inputs.remove_all), cf, placebo.reset_index(drop=True),
                       inputs.notes, inputs.scores_paths, str(cf_dir))


def _splits(d: Path) -> dict[str, str]:
    idx = d / "dataset" / "index.parquet"
    if not idx.is_file():
        return {}
    df = pd.read_parquet(idx, columns=["scene_id", "split"])
    return dict(zip(df["scene_id"].astype(str), df["split"].astype(str), strict=True))
