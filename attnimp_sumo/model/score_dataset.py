"""The ``attnimp score`` stage: a checkpoint's scores of every scene of a dataset -> scores.parquet (torch).

Scenes are scored in groups of ``batch_size`` (``model.importance.score_scenes``) and their rows
(``scoring.table.scores_table``) streamed into a Parquet file under a temporary name, renamed when
complete, beside its resolved config (:func:`config_path`).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from attnimp_sumo.common import schemas
from attnimp_sumo.common.files import clean_stale, tmp_prefix
from attnimp_sumo.scoring.table import scores_table


def config_path(out: Path) -> Path:
    """scores.parquet -> scores.config.toml beside it."""
    return out.with_name(f"{out.stem}.config.toml")


def _scene_groups(dataset: str | Path, split: str | None, size: int) -> Iterator[list[Any]]:
    from attnimp_sumo.scenes.shards import iter_shards, read_index

    index = read_index(dataset)
    wanted = set(index["scene_id"][index["split"] == split]) if split else None
    group: list[Any] = []
    for shard in iter_shards(dataset, split):
        for sc in shard:
            if wanted is not None and sc.scene_id not in wanted:
                continue
            group.append(sc)
            if len(group) == size:
                yield group
                group = []
    if group:
        yield group


def write_scores(model: Any, dataset: str | Path, out: Path, cfg: Any, split: str | None, batch_size: int,
                 total: int | None = None, progress: bool = True, supervised: Any = None) -> dict[str, int]:
    """Score the dataset into ``out`` (written to a temporary name, renamed when complete). ``supervised``: a
    learned scorer or a list of them (``model.supervised.SupervisedScorer`` trained with ``model``,
    ``model.scene_scorer.SceneScorer``); each adds its scorer (``.name``, default "supervised") as the last
    score columns."""
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from attnimp_sumo.model.checkpoints import check_inputs
    from attnimp_sumo.model.importance import score_scenes, scorers

    check_inputs(model.cfg, dataset)
    kind = model.cfg.a2a_kind
    names = list(scorers(kind, cfg))
    learned = [] if supervised is None else list(supervised) if isinstance(supervised, list | tuple) else [supervised]
    for scorer in learned:  # model/supervised.py (refused for another predictor), model/scene_scorer.py
        scorer.check_dataset(dataset)
        names.append(getattr(scorer, "name", "supervised"))
    schema = schemas.scores(names, model.cfg.a2a_layers)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out.parent, out.name)  # what a killed earlier run left
    tmp = out.with_name(f"{tmp_prefix(out.name)}part.tmp")
    counts = {"scenes": 0, "agent_rows": 0}
    try:
        with open(tmp, "wb") as fh, pq.ParquetWriter(fh, schema) as writer, tqdm(total=total, unit="scene", desc="score",
                                                           disable=not progress, file=sys.stderr) as bar:
            for group in _scene_groups(dataset, split, batch_size):
                results = score_scenes(model, group, cfg)
                for scorer in learned:
                    extra = scorer.score(model, group, [view for view, _ in results])
                    for (_, by_name), sc_sup in zip(results, extra, strict=True):
                        by_name[getattr(scorer, "name", "supervised")] = sc_sup
                table = scores_table(group, results, kind, names, model.cfg.a2a_layers)
                writer.write_table(table)
                counts["scenes"] += len(group)
                counts["agent_rows"] += sum(sc.num_agents - 1 for sc in group)
                bar.update(len(group))
            if counts["scenes"] == 0:
                writer.write_table(schema.empty_table())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return counts
