"""The Ray backend of the batch runner: the local table, and ``runner.task_timeout`` / ``task_retries``
enforced as on the local pool (a task past its timeout has its actor killed and replaced, a dead actor
is replaced, and the batch loop retries the scene the worker was on). One Ray start for the module."""

from __future__ import annotations

import dataclasses
import json
import operator
import os
import time
from pathlib import Path

import pandas as pd
import pytest

from attnimp_sumo.common.config import RunnerConfig
from attnimp_sumo.sim import runner
from tests.sim import test_runner as local
from tests.sim.test_runner import SETTINGS, comparable

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[distributed]'; CI installs it)")
pytestmark = pytest.mark.ray

TASK_TIMEOUT = 15.0  # [s] a task of two scenes of the grid takes about 1 s

reference = local.reference  # the uninterrupted local table of 6 scenes (the grid fixture: tests/sim/conftest.py)


@pytest.fixture(scope="module", autouse=True)
def ray_cluster():
    from attnimp_sumo.sim.runner.ray_backend import start_local_ray

    start_local_ray(2)  # on loopback, as the backend starts it
    yield
    ray.shutdown()


def on_ray(**runner_kw: object) -> runner.Settings:
    return dataclasses.replace(SETTINGS, runner=RunnerConfig(backend="ray", workers=2, **runner_kw))


def test_ray_backend_gives_the_local_table(grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    s = runner.run_batch([grid], tmp_path / "out", on_ray(), scenes_n=6, progress=False)
    assert s["scenes_done"] == 6
    got = pd.read_parquet(tmp_path / "out" / "counterfactuals.parquet")
    pd.testing.assert_frame_equal(comparable(got), comparable(reference))


def test_ray_executor_times_out_a_task_from_its_start_and_replaces_killed_and_dead_actors() -> None:
    ex = runner.make_executor(RunnerConfig(backend="ray", workers=1, task_timeout=2.0))
    try:
        # two tasks of 1.5 s on one actor: 3 s in all, but each within its 2 s from when it started
        assert [f.result(timeout=60) for f in [ex.submit(time.sleep, 1.5), ex.submit(time.sleep, 1.5)]] == [None, None]
        t = time.monotonic()
        hung = ex.submit(time.sleep, 600)
        with pytest.raises(TimeoutError) as e:
            hung.result(timeout=60)
        assert 2.0 <= time.monotonic() - t < 30
        assert runner.describe_failure(e.value, 2.0) == "worker timed out after 2 s"
        assert ex.submit(operator.add, 1, 2).result(timeout=60) == 3  # a new actor took the killed one's place
        with pytest.raises(ray.exceptions.RayActorError) as e:
            ex.submit(os._exit, 7).result(timeout=60)
        assert runner.describe_failure(e.value, 2.0).startswith("worker died (")
        with pytest.raises(ValueError):  # the task's own exception; its actor stays
            ex.submit(int, "x").result(timeout=60)
        assert ex.submit(operator.mul, 6, 7).result(timeout=60) == 42
    finally:
        ex.close()


def test_ray_task_that_hangs_is_killed_at_task_timeout_and_its_scenes_retried(
        grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    victim = sorted(reference.scene_id.unique())[2]  # t0 = 70 s: the first scene of the second task
    out = tmp_path / "out"
    t = time.monotonic()
    s = runner.run_batch([grid], out, on_ray(chunk_scenes=2, task_timeout=TASK_TIMEOUT, task_retries=1),
                         scenes_n=6, progress=False, fault={"scene_id": victim, "mode": "worker_hang", "times": 1})
    assert time.monotonic() - t >= TASK_TIMEOUT  # it did hang, once, until it was killed
    (counter,) = (out / "progress").glob("fault-*.json")
    assert json.loads(counter.read_text()) == 1
    assert s["scenes_done"] == 6 and s["scenes_failed"] == 0
    got = pd.read_parquet(out / "counterfactuals.parquet")
    pd.testing.assert_frame_equal(comparable(got), comparable(reference))


def test_ray_worker_that_dies_is_retried_then_its_scene_recorded_failed_while_the_rest_complete(
        grid: Path, tmp_path: Path, reference: pd.DataFrame) -> None:
    victim = sorted(reference.scene_id.unique())[2]
    s = runner.run_batch([grid], tmp_path / "out", on_ray(task_retries=1), scenes_n=6, progress=False,
                         fault={"scene_id": victim, "mode": "worker_exit"})
    assert s["scenes_done"] == 5 and s["scenes_failed"] == 1
    (f,) = s["failed"]
    assert f["scene_id"] == victim and "worker died (ActorDiedError)" in f["error"] and "2 attempt" in f["error"]
    got = pd.read_parquet(tmp_path / "out" / "counterfactuals.parquet")
    pd.testing.assert_frame_equal(comparable(got), comparable(reference[reference.scene_id != victim]))
