"""The hashed samples (the leave-one-out sample ``loo_sample`` and the pruning validation ``prune_validate``)
are the same in every process: checked in fresh interpreters with different ``PYTHONHASHSEED`` (Python's
salted ``hash()`` would pass a test of two calls in one process, and fail here)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import json
from attnimp_sumo.common.config import CounterfactualConfig
from attnimp_sumo.sim.counterfactual import loo_agents
from attnimp_sumo.sim.pruning import validated
cfg = CounterfactualConfig(loo_sample=0.5, loo_nearest=1)
ids = [f"veh{i}" for i in range(40)]
scenes = [f"grid-s{i}-t{10 * i}-ego{i}" for i in range(60)]
print(json.dumps({"loo": [list(loo_agents(ids, cfg, s)) for s in scenes],
                  "val": [validated(s, 0.3) for s in scenes]}))
"""


def _in_fresh_process(hashseed: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONHASHSEED": hashseed}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout)


def test_the_hashed_samples_are_the_same_in_fresh_processes_of_other_hash_seeds():
    a, b = _in_fresh_process("1"), _in_fresh_process("2")
    assert a == b
    # and they are samples: some agents and scenes in, some out
    sizes = {len(x) for x in a["loo"]}
    assert min(sizes) < 40 and max(sizes) > 1 and 0 < sum(a["val"]) < len(a["val"])
