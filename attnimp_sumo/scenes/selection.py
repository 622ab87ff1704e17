"""Which scenes of a dataset a stage processes: all of a split, a scenes file, or N spread evenly
(``attnimp score --scenes-file / --sample``). Bad input is one ValueError line naming the first missing id."""

from __future__ import annotations

from pathlib import Path

import pandas as pd


def read_scene_ids(path: str | Path) -> list[str]:
    """The ``scene_id`` column of a parquet or csv file (a scenes.parquet of `attnimp simulate`, a
    counterfactuals.parquet, a scores file, ...), in file order, each id once."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: file not found")
    try:
        df = pd.read_csv(p, usecols=["scene_id"]) if p.suffix == ".csv" else pd.read_parquet(p, columns=["scene_id"])
    except Exception as e:  # noqa: BLE001 - any reader error is the user's file
        first = str(e).splitlines()[0] if str(e) else ""
        raise ValueError(f"{p}: cannot read a scene_id column ({type(e).__name__}: {first})") from None
    return list(dict.fromkeys(df["scene_id"].astype(str)))


def select_scenes(index: pd.DataFrame, *, split: str | None = None, scenes_file: str | Path | None = None,
                  sample: int = 0, dataset: str | Path = "the dataset") -> pd.DataFrame:
    """The rows of a dataset ``index`` to process: of ``split`` (None = every split), only the ids of
    ``scenes_file`` (every one must be there), then ``sample`` of them spread evenly over the index order
    (every scenario represented; 0 = all; more than there are is refused)."""
    where = f"{dataset}" + (f" split {split!r}" if split else "")
    if split:
        index = index[index["split"] == split]
    if scenes_file is not None:
        ids = read_scene_ids(scenes_file)
        have = set(index["scene_id"].astype(str))
        missing = [s for s in ids if s not in have]
        if missing:
            raise ValueError(f"{scenes_file}: scene_id {missing[0]!r} is not in {where} "
                             f"({len(missing)} of its {len(ids)} scene(s) missing)")
        index = index[index["scene_id"].astype(str).isin(set(ids))]
    if sample < 0:
        raise ValueError(f"--sample: expected >= 0, got {sample}")
    if sample:
        if sample > len(index):
            raise ValueError(f"--sample {sample}: {where} has only {len(index)} scene(s) to sample from")
        index = index.iloc[[(i * len(index)) // sample for i in range(sample)]]
    return index
