"""The reproduction subset of the shipped checkpoints: ``test_subset.npz`` + ``subset_metrics.json``.

``python -m attnimp_sumo.model.shipped_subset --dataset DATASET_DIR [--folder attnimp_sumo/checkpoints]``
takes 3 evenly spaced test-split scenes per scenario family (12 on the four generated families), writes
them as one shard and records every metric of each shipped checkpoint (``lanegcn.pt``, ``transformer.pt`` and the counterfactually
trained ``lanegcn-cf.pt``, ``transformer-cf.pt``, those in the folder) and of constant velocity on them. ``tests/model/test_train.py`` loads each checkpoint strictly and
checks it reproduces these numbers to 1e-3 m. Run it after replacing a checkpoint.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PER_FAMILY = 3
KINDS = ("lanegcn", "transformer", "lanegcn-cf", "transformer-cf")  # those present in the folder


def pick_scenes(index, per_family: int = PER_FAMILY) -> list[str]:
    """Scene ids: per family (the scenario name before ``-s<seed>``), ``per_family`` evenly spaced
    test-split scenes in index order."""
    test = index[index["split"] == "test"]
    fam = test["scenario"].str.split("-s").str[0]
    out: list[str] = []
    for f in sorted(set(fam)):
        ids = test["scene_id"][fam == f].tolist()
        at = np.linspace(0, len(ids) - 1, min(per_family, len(ids))).round().astype(int)
        out += [ids[i] for i in at]
    return out


def main(argv: list[str] | None = None) -> int:
    from attnimp_sumo.common.files import atomic_write_bytes
    from attnimp_sumo.model.checkpoints import check_inputs, load_checkpoint
    from attnimp_sumo.model.evaluate import evaluate_scenes
    from attnimp_sumo.scenes.shards import load_dataset, read_index, shard_bytes

    p = argparse.ArgumentParser(prog="python -m attnimp_sumo.model.shipped_subset", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="the dataset the checkpoints were evaluated on (test split)")
    p.add_argument("--folder", default=str(Path(__file__).resolve().parents[1] / "checkpoints"),
                   help="folder of lanegcn.pt / transformer.pt (default: the package's checkpoints/)")
    a = p.parse_args(argv)
    folder = Path(a.folder)
    wanted = pick_scenes(read_index(a.dataset))
    by_id = {s.scene_id: s for s in load_dataset(a.dataset, split="test") if s.scene_id in set(wanted)}
    scenes = [by_id[i] for i in wanted]
    metrics = {}
    for kind in KINDS:
        if not (folder / f"{kind}.pt").is_file():
            continue
        model = load_checkpoint(folder / f"{kind}.pt")
        check_inputs(model.cfg, a.dataset)
        metrics[kind] = evaluate_scenes(model, scenes, baselines=("cv",))["predictors"]
    atomic_write_bytes(folder / "test_subset.npz", shard_bytes(scenes))
    record = {"dataset": str(Path(a.dataset).resolve()), "split": "test", "scenes": wanted, "metrics": metrics}
    atomic_write_bytes(folder / "subset_metrics.json", json.dumps(record, indent=1).encode())
    print(f"wrote {folder / 'test_subset.npz'} ({len(scenes)} scenes) and {folder / 'subset_metrics.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
