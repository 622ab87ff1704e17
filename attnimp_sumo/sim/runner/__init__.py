"""Batches of counterfactual tasks on a local process pool or a Ray cluster, with a resumable store.

One concept a module:

- ``inputs``: scenario and run folders as sources, scenes files, removal sets (and top-k ones from scores);
- ``out_folder``: which ``--out`` a run may write into (the same config's results only) and its set-up;
- ``store``: scene keys, one part file per scene, failure records, the merge into
  ``counterfactuals.parquet`` + ``summary.json``;
- ``tasks``: :class:`Settings`, :class:`Task` and the worker bodies (``run_task``, ``sample_task``);
- ``progress``: the per-task progress files and the driver's progress bar;
- ``executors``: the :class:`Executor` interface and what a failure means; one module per backend:
  ``local`` (pebble) and ``ray_backend`` (Ray actors), both enforcing ``runner.task_timeout`` and
  replacing dead workers; ``backends``: :func:`check_backend` (the one Ray check) and
  :func:`make_executor`, the factory (apart from the interface, which the backends import);
- ``batch``: :func:`run_batch`: planning, chunking, the retry loop (``runner.task_retries``), the merge.

The names used elsewhere (the CLI, the benchmarks, ``sim/cosim`` through its ``runner_api.NAMES``, the
tests) are importable from here.
"""

from attnimp_sumo.sim.runner.backends import check_backend, make_executor
from attnimp_sumo.sim.runner.batch import chunk_scenes, run_batch
from attnimp_sumo.sim.runner.executors import Executor, describe_failure
from attnimp_sumo.sim.runner.inputs import (
    Source,
    read_removal_sets,
    read_scenes_file,
    resolve_source,
    topk_removal_sets,
)
from attnimp_sumo.sim.runner.out_folder import check_out, claim_out, prepare_out
from attnimp_sumo.sim.runner.store import failed_path, merge, part_path, scene_key, write_outcome
from attnimp_sumo.sim.runner.tasks import Settings, Task, run_task, sample_task

__all__ = [
    "Executor", "Settings", "Source", "Task", "check_backend", "check_out", "chunk_scenes", "describe_failure", "failed_path",
    "make_executor", "merge", "part_path", "claim_out", "prepare_out", "read_removal_sets", "read_scenes_file",
    "resolve_source", "run_batch", "run_task", "sample_task", "scene_key", "topk_removal_sets", "write_outcome",
]
