"""The co-simulation's folder: its part files and their names (no torch).

``parts/`` is the batch runner's store (one file per scene and removal sets, ``runner.part_path``);
``score_parts/`` holds one scores table per scene; ``points/`` one file per finished branch point.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from attnimp_sumo.common.files import short_hash

SCORE_PARTS = "score_parts"
POINTS = "points"


def score_part(out: Path, scene_id: str) -> Path:
    """The scores of one scene: ``score_parts/<hash of the scene id>.parquet``."""
    return out / SCORE_PARTS / f"{short_hash(scene_id)}.parquet"


def point_file(out: Path, scenario: str, seed: int, k0: int) -> Path:
    """A finished branch point (its scenes), written once all their parts exist."""
    return out / POINTS / f"{scenario}-s{seed}-k{k0:07d}.json"


def table_bytes(table: pa.Table) -> bytes:
    """``table`` as parquet bytes (pyarrow's defaults)."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()
