"""The supervised scorer's labels: the leave-one-out deltas of counterfactuals folders (the one join,
``schemas.loo_rows``), the no-effect floor (the report's noise floor), the check that the counterfactuals
were made with the dataset's scenes, and the fit / validation split of the train scenarios."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from attnimp_sumo.model.supervised.config import SupervisedConfig

# ----------------------------------------------------------------------------------------------- labels


def read_counterfactuals(folders: Sequence[str | Path]) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """The leave-one-out labels of counterfactuals folders: (DataFrame scene_id, scenario, agent_id,
    delta [m] (NaN where undefined), folder), the placebo deltas, and each folder's recorded config.

    Refused in one line: a folder without counterfactuals.parquet, a file missing a needed column, a
    ``loo`` branch that removes other than one vehicle, a scene that two folders both hold.
    """
    import pandas as pd

    from attnimp_sumo.common import schemas
    from attnimp_sumo.common.config import read_toml

    need = ("scene_id", "scenario", "branch", "removed_ids", "sim_traj_delta")
    frames, placebos, configs, owner = [], [], {}, {}
    for folder in folders:
        f = Path(folder)
        path = f / "counterfactuals.parquet" if f.is_dir() else f
        if not path.is_file():
            raise ValueError(f"{f}: no counterfactuals.parquet (a folder of `attnimp counterfactual`, finished)")
        try:
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
        except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
            raise ValueError(f"{path}: not a readable Parquet file ({type(e).__name__})") from None
        schemas.require(names, need, path, "a counterfactuals table of `attnimp counterfactual`")
        df = pd.read_parquet(path, columns=list(need))
        for sid in df["scene_id"].unique():
            if sid in owner:
                raise ValueError(f"{path}: scene {sid} is also in {owner[sid]}; give each scene's counterfactuals once")
            owner[sid] = str(path)
        br = df["branch"].astype(str)
        placebos.append(df.loc[br == schemas.PLACEBO, "sim_traj_delta"].to_numpy(np.float64))
        loo = schemas.loo_rows(df, path)
        frames.append(pd.DataFrame({"scene_id": loo["scene_id"].astype(str).to_numpy(),
                                    "scenario": loo["scenario"].astype(str).to_numpy(),
                                    "agent_id": loo["agent_id"].to_numpy(),
                                    "delta": loo["sim_traj_delta"].to_numpy(np.float64), "folder": str(path)}))
        cfg_path = path.parent / "config.toml"
        configs[str(path)] = read_toml(cfg_path) if cfg_path.is_file() else {}
    labels = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["scene_id", "scenario", "agent_id", "delta", "folder"])
    if labels.empty:
        raise ValueError(f"{folders[0] if folders else 'counterfactuals'}: no leave-one-out (loo) branch to learn from")
    placebo = np.concatenate(placebos) if placebos else np.zeros(0)
    return labels, placebo, configs


def resolve_floor(cfg: SupervisedConfig, placebo: np.ndarray) -> float:
    """The no-effect floor [m]: a number as given, or "auto": the report's noise floor
    (``ReportConfig.noise_floor``: max(99th percentile of the placebos, ``min_floor``))."""
    if cfg.floor != "auto":
        return float(cfg.floor)
    from attnimp_sumo.common.config import ReportConfig

    return ReportConfig(min_floor=cfg.min_floor).noise_floor(placebo)


def check_same_scene_config(dataset: str | Path, cf_configs: dict[str, Any]) -> None:
    """Refuse counterfactuals whose recorded [scene] or [horizon] differ from the dataset's (their agent sets
    would not be the dataset's)."""
    from attnimp_sumo.common.config import read_toml

    p = Path(dataset) / "config.toml"
    ds = read_toml(p) if p.is_file() else {}
    for path, cf in cf_configs.items():
        for sec in ("scene", "horizon"):
            a, b = ds.get(sec), cf.get(sec)
            if a is None or b is None or a == b:
                continue
            key = next((k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)), "?")
            raise ValueError(f"{path}: made with [{sec}] {key} = {b.get(key)!r}, the dataset {dataset} with "
                             f"{a.get(key)!r}; their scenes do not agree")


def split_scenarios(scenarios: Sequence[str], share: float, seed: int) -> set[str]:
    """The validation scenarios: per family (the name up to its first '-'), round(share x n) of them (at
    least one of a family with two or more), drawn with ``seed``; at least one overall."""
    fam: dict[str, list[str]] = {}
    for s in sorted(set(scenarios)):
        fam.setdefault(s.split("-")[0], []).append(s)
    rng = np.random.default_rng(seed)
    val: set[str] = set()
    for _, names in sorted(fam.items()):
        k = round(share * len(names))
        if len(names) >= 2:
            k = min(max(k, 1), len(names) - 1)
        if k:
            val |= {names[i] for i in rng.permutation(len(names))[:k]}
    if not val:
        allnames = sorted(set(scenarios))
        val = {allnames[int(rng.integers(len(allnames)))]}
    return val
