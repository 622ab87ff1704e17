"""A crafted checkpoint is refused without running it: every reader of a ``.pt`` loads with
``torch.load(..., weights_only=True)`` (issue 24, item 4). The malicious files are real pickles whose
unpickling calls ``os.system`` to create a marker file; the marker must never appear."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
import torch

from attnimp_sumo.cli import main
from attnimp_sumo.model.checkpoints import read_checkpoint, save_checkpoint
from attnimp_sumo.model.network import build_model

from .test_train import TINY, tiny_train_config, write_synthetic_dataset

CKPTS = Path(__file__).resolve().parents[2] / "attnimp_sumo" / "checkpoints"


class _Evil:
    """Unpickled, it runs ``touch MARKER`` (what a crafted .pt would do with a worse command)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _evil_file(tmp_path: Path, name: str, payload: dict) -> tuple[Path, Path]:
    marker = tmp_path / f"{name}.ran"
    p = tmp_path / name
    torch.save({**payload, "extra": _Evil(marker)}, p)
    # the file really is malicious: the unsafe loader runs it
    probe = tmp_path / f"{name}.probe"
    torch.save({"x": _Evil(probe)}, tmp_path / "probe.pt")
    torch.load(tmp_path / "probe.pt", weights_only=False)
    assert probe.exists()
    return p, marker


def _predictor_payload(tmp_path: Path) -> dict:
    save_checkpoint(tmp_path / "good.pt", build_model(TINY, seed=0))
    return torch.load(tmp_path / "good.pt", weights_only=True)


def test_a_crafted_predictor_checkpoint_is_refused_without_running(tmp_path):
    p, marker = _evil_file(tmp_path, "evil.pt", _predictor_payload(tmp_path))
    with pytest.raises(ValueError, match="refused") as e:
        read_checkpoint(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)
    assert not marker.exists()


def test_a_crafted_supervised_scorer_is_refused_without_running(tmp_path):
    from attnimp_sumo.model.supervised import load_scorer

    p, marker = _evil_file(tmp_path, "scorer.pt", torch.load(CKPTS / "supervised.pt", weights_only=True))
    with pytest.raises(ValueError, match="refused"):
        load_scorer(p)
    assert not marker.exists()


def test_a_crafted_scorer_training_state_is_refused_without_running(tmp_path):
    import numpy as np

    from attnimp_sumo.model import supervised as sv

    p, marker = _evil_file(tmp_path, "state.pt", {"net": {}, "epoch": 1})
    rows = sv.Rows(x=np.zeros((1, 3), np.float32), y=np.zeros(1), delta=np.ones(1), rule=np.zeros(1),
                   distance=np.ones(1), starts=np.array([0, 1]), scene_ids=["a"], scenarios=["s"])
    with pytest.raises(ValueError, match="refused"):
        sv.fit(rows, rows, 1e-3, sv.SupervisedConfig(epochs=1), state_path=p)
    assert not marker.exists()


def test_the_commands_refuse_a_crafted_checkpoint_without_running_it(tmp_path, capsys):
    ds = write_synthetic_dataset(tmp_path / "ds", {"train": 2, "val": 1, "test": 1})
    p, marker = _evil_file(tmp_path, "evil.pt", _predictor_payload(tmp_path))
    cfg = tmp_path / "train.toml"
    cfg.write_text("[model]\nhidden = 16\nactor_channels = [8, 16]\nmapnet_blocks = 1\nm2m_blocks = 1\n"
                   "heads = 2\ndilation_scales = [1, 2, 4]\n[train]\nepochs = 1\nbatch_size = 2\n")
    runs = {
        "evaluate": ["evaluate", "--checkpoint", str(p), "--dataset", str(ds), "--out", str(tmp_path / "ev")],
        "train --init": ["train", "--dataset", str(ds), "--out", str(tmp_path / "tr"), "--config", str(cfg),
                         "--init", str(p)],
    }
    for what, argv in runs.items():
        assert main(argv) != 0, what
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith("attnimp ") and "refused" in err and "posix.system" in err, (what, err)
        assert not marker.exists(), what
    # train --resume: a crafted last.pt in the folder of a run
    (tmp_path / "res").mkdir()
    os.replace(p, tmp_path / "res" / "last.pt")
    from attnimp_sumo.bench.model import synthetic_scene
    from attnimp_sumo.model.train import fit

    with pytest.raises(ValueError, match="refused"):
        fit(TINY, tiny_train_config(), [synthetic_scene(0, num_agents=4)], [], tmp_path / "res", resume=True,
            progress=False)
    assert not marker.exists()


@pytest.mark.parametrize("name", ["lanegcn", "transformer", "lanegcn-cf", "transformer-cf", "supervised"])
def test_shipped_checkpoints_hold_tensors_and_plain_types_only(name):
    ck = torch.load(CKPTS / f"{name}.pt", map_location="cpu", weights_only=True)
    assert isinstance(ck, dict) and ck["format"]


def test_extra_plain_metadata_fields_are_kept(tmp_path):
    from attnimp_sumo.model.supervised import load_scorer

    nets = [hashlib.sha256(b"a").hexdigest(), hashlib.sha256(b"b").hexdigest()]
    p = tmp_path / "m.pt"
    save_checkpoint(p, build_model(TINY, seed=0))
    ck = torch.load(p, weights_only=True)
    ck["training_networks"] = nets
    torch.save(ck, p)
    assert read_checkpoint(p)[1]["training_networks"] == nets
    sc = torch.load(CKPTS / "supervised.pt", weights_only=True)
    sc["training_networks"] = nets
    torch.save(sc, tmp_path / "s.pt")
    assert load_scorer(tmp_path / "s.pt").meta["training_networks"] == nets


def test_save_refuses_what_the_safe_loader_could_not_read_back(tmp_path):
    import numpy as np

    model = build_model(TINY, seed=0)
    save_checkpoint(tmp_path / "np.pt", model, metrics={"x": np.float64(1.5), "n": np.int64(3)})
    ck = read_checkpoint(tmp_path / "np.pt")[1]
    assert ck["metrics"] == {"x": 1.5, "n": 3} and type(ck["metrics"]["x"]) is float
    with pytest.raises(TypeError, match="metrics"):
        save_checkpoint(tmp_path / "obj.pt", model, metrics={"x": object()})
    assert not (tmp_path / "obj.pt").exists() and not list(tmp_path.glob(".obj.pt*"))


def test_no_reader_of_the_package_unpickles_a_torch_file():
    root = Path(__file__).resolve().parents[2]
    files = [f for d in ("attnimp_sumo", "analysis") for f in (root / d).rglob("*.py")]
    assert [f.name for f in files if "weights_only=False" in f.read_text()] == []
    loads = [(str(f.relative_to(root)), ln.strip()) for f in files for ln in f.read_text().splitlines()
             if "torch.load(" in ln and "``" not in ln]
    assert loads and all("weights_only=True" in ln for _, ln in loads), loads
