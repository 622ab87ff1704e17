"""The process pool's own temporary folder (multiprocessing's ``pymp-*``, where the fork server's socket
lives) is inside a folder the counterfactual's stale-folder sweep removes: a kill -9 of ``attnimp
counterfactual`` leaves nothing in the temp folder that the next run does not remove."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from attnimp_sumo.common.files import process_temp_dir

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import multiprocessing.util, os, time
from attnimp_sumo.sim.runner.local import LocalExecutor
ex = LocalExecutor(1, 60.0)
assert ex.submit(os.getpid).result() != os.getpid()  # a worker ran: the fork server is up
print(multiprocessing.util.get_temp_dir(), flush=True)
time.sleep(60)
"""


def _pool_temp_of_a_killed_run(temp: Path) -> tuple[Path, int]:
    """multiprocessing's temp folder of a process (TMPDIR = ``temp``) that started a pool and got kill -9."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(temp)}
    p = subprocess.Popen([sys.executable, "-c", PROBE], env=env, stdout=subprocess.PIPE, text=True)
    try:
        pool_tmp = Path(p.stdout.readline().strip())
    finally:
        p.kill()
        p.wait()
    assert pool_tmp.is_dir() and pool_tmp.name.startswith("pymp-"), pool_tmp
    return pool_tmp, p.pid


@pytest.fixture()
def short_temp(monkeypatch: pytest.MonkeyPatch):
    """A temp folder of a short path (a Unix socket's path is at most 107 bytes; pytest's are long)."""
    d = Path(tempfile.mkdtemp(prefix="pt-", dir="/tmp"))
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_the_pools_temp_folder_is_removed_by_the_sweep_after_kill_9(short_temp: Path) -> None:
    pool_tmp, pid = _pool_temp_of_a_killed_run(short_temp)
    top = pool_tmp.relative_to(short_temp).parts[0]  # what the kill left in the system's temp folder
    assert top.startswith(f"attnimp-cf-{pid}-"), top
    with process_temp_dir("attnimp-cf-"):  # what the next counterfactual run does first
        assert not (short_temp / top).exists()


def test_a_temp_folder_too_long_for_the_sockets_path_keeps_pymp_where_it_was(short_temp: Path) -> None:
    long = short_temp / ("x" * 50)
    long.mkdir()
    pool_tmp, _ = _pool_temp_of_a_killed_run(long)  # the pool works
    assert pool_tmp.parent == long
