"""``--branching load`` through the runner is exact however the tasks fall on workers: SUMO 1.28 counts
random draws across the libsumo sessions of one process and saves that count in a state, so each load-mode
task must run in a fresh worker (``make_executor(fresh_workers=True)``)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

from attnimp_sumo.common.config import (
    CounterfactualConfig,
    HorizonConfig,
    RunnerConfig,
    SamplingConfig,
    SceneConfig,
    SimConfig,
)
from attnimp_sumo.sim import runner

CROSS = Path(__file__).resolve().parents[2] / "sumo_scenarios" / "tiny" / "cross"


def test_load_mode_tasks_on_one_worker_equal_fork_mode(tmp_path) -> None:
    def st(branching: str) -> runner.Settings:
        return runner.Settings(SimConfig(), HorizonConfig(), SceneConfig(), SamplingConfig(),
                               CounterfactualConfig(branching=branching), RunnerConfig(workers=1, chunk_scenes=1))

    fork = runner.run_batch([CROSS], tmp_path / "fork", st("fork"), scenes_n=8, end=95.0, progress=False)
    load = runner.run_batch([CROSS], tmp_path / "load", st("load"), scenes_n=8, end=95.0, progress=False)
    assert fork["scenes_done"] == load["scenes_done"] == 8
    a = pq.read_table(tmp_path / "fork" / "counterfactuals.parquet").to_pandas()
    b = pq.read_table(tmp_path / "load" / "counterfactuals.parquet").to_pandas()
    assert list(a.branch) == list(b.branch)
    same = [bool((x == y).all()) if len(x) == len(y) else False for x, y in zip(a.ego_x, b.ego_x, strict=True)]
    assert all(same), f"{same.count(False)} of {len(same)} load-mode branches differ from fork mode"


_BURN = '''
import resource, sys, time
from attnimp_sumo.sim.runner.local import LocalExecutor

def burn(seconds):
    t = time.process_time()
    while time.process_time() - t < seconds:
        pass
    return time.process_time()

if __name__ == "__main__":
    ex = LocalExecutor(1, timeout=60.0)
    used = ex.submit(burn, 0.5).result()
    ex.close()
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(used, r.ru_utime + r.ru_stime)
'''


def test_the_local_pools_worker_cpu_counts_among_this_processs_children_after_close(tmp_path) -> None:
    # the workers are children of the forkserver: unless the forkserver is waited for, their CPU time is lost
    # to the study's stage-times.json (os.wait4 of the counterfactual stage counted the parent only)
    import subprocess
    import sys

    script = tmp_path / "burn.py"
    script.write_text(_BURN)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=True)
    worker_cpu, children_cpu = map(float, out.stdout.split())
    assert worker_cpu >= 0.5 and children_cpu >= 0.9 * worker_cpu, out.stdout
