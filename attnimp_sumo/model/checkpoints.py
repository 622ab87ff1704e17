"""Checkpoints of the predictor: a ``torch.save`` dict with a format name and version, the model config
and the training config as plain dicts, and the weights; read strictly (another format, version or
config, or NaN weights, is refused in one line).

Every checkpoint holds tensors and plain types only (dict, list, tuple, str, int, float, bool, None) and
is read with ``torch.load(..., weights_only=True)``: a file whose pickle names anything else (a crafted
``.pt`` calling ``os.system``) is refused before any of it runs. Extra plain-type fields are kept.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any

import torch

from attnimp_sumo.common import config as cfgmod
from attnimp_sumo.common.config import ModelConfig, TrainConfig
from attnimp_sumo.model.network import Predictor

FORMAT = "attnimp-predictor"


FORMAT_VERSION = 1


def check_inputs(model_cfg: ModelConfig, dataset: str | Path) -> None:
    """Refuse, in one line naming the first missing one, a dataset built without a scene feature the
    model reads (``[model] inputs`` against the dataset's ``[dataset] features``)."""
    from attnimp_sumo.common.scene import SCENE_FEATURES
    from attnimp_sumo.scenes.shards import dataset_features

    have = dataset_features(dataset)
    missing = [x for x in model_cfg.inputs if x not in have]
    if missing:
        raise ValueError(f"{dataset}: the model reads the scene feature {missing[0]!r} ([model] inputs "
                         f"{list(model_cfg.inputs)}) but the dataset was built with {list(have) or 'none of them'}; "
                         f"rebuild it with `attnimp dataset build` (this version writes {list(SCENE_FEATURES)})")


def config_dict(cfg: Any) -> dict[str, Any]:
    return cfgmod.to_dict(cfg)


def save_checkpoint(path: str | Path, model: Predictor, train_cfg: TrainConfig | None = None,
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any = None, epoch: int = 0,
                    metrics: dict[str, Any] | None = None, best: float = math.inf,
                    history: list[dict[str, Any]] | None = None, partial: dict[str, Any] | None = None,
                    networks: dict[str, list[str]] | None = None) -> None:
    """Write a checkpoint atomically (temporary name, then rename). ``partial``: the progress of an epoch
    saved before its end (steps done, running loss sums, elapsed time), for a mid-epoch resume.
    ``networks``: {"training": [...], "validation": [...]} network hashes of the maps it was trained and
    validated on (:func:`dataset_networks`; the benchmark protocol, docs/DESIGN.md 4.12a)."""
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "model_config": config_dict(model.cfg),
        "train_config": None if train_cfg is None else config_dict(train_cfg),
        "state_dict": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "epoch": epoch, "metrics": metrics or {}, "best": best, "history": history or [],
        "partial": partial,
    }
    if networks is not None:
        payload["networks"] = {k: sorted(v) for k, v in networks.items()}
    save_plain(payload, Path(path))


def dataset_networks(dataset: str | Path, train_split: str = "train", val_split: str = "val") -> dict[str, list[str]]:
    """The network hashes of a dataset's runs by role, from its ``build_report.json`` (each run's
    ``net_sha256``; runs without one, e.g. of a gzipped net or of an older build, are left out)."""
    import json

    p = Path(dataset) / "build_report.json"
    try:
        runs = json.loads(p.read_text(encoding="utf-8")).get("runs", [])
    except (OSError, ValueError):
        return {"training": [], "validation": []}
    pick = {"training": train_split, "validation": val_split}
    return {role: sorted({str(r["net_sha256"]) for r in runs if r.get("split") == split and r.get("net_sha256")})
            for role, split in pick.items()}


def plain(obj: Any, where: str = "checkpoint") -> Any:
    """``obj`` with numpy scalars made Python numbers; a TypeError naming the field for anything that is
    not a tensor or a plain type (what ``torch.load(weights_only=True)`` reads back)."""
    import numpy as np

    if isinstance(obj, np.generic):  # before float: np.float64 is a float subclass the safe loader refuses
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)) or torch.is_tensor(obj):
        return obj
    if isinstance(obj, dict):
        return {k: plain(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        out = [plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return out if isinstance(obj, list) else tuple(out)
    raise TypeError(f"{where}: a {type(obj).__name__} cannot be stored in a checkpoint (tensors and plain types only)")


def save_plain(obj: dict[str, Any], p: Path) -> None:
    """Write ``obj`` (tensors and plain types, see :func:`plain`) atomically: a temporary of this process
    beside ``p``, then a rename; the temporary is removed when the write fails (a full disk)."""
    from attnimp_sumo.common.files import tmp_prefix

    obj = plain(obj, p.name)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f"{tmp_prefix(p.name)}part.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_torch_file(p: Path, what: str) -> Any:
    """The object saved in ``p`` (CPU), read with ``weights_only=True`` (tensors and plain types; a pickle
    that names any other callable is refused without running it), or one ValueError line: ``<p>: <what>
    not found``, not readable, or holding more than tensors and plain types."""
    import pickle

    if not p.is_file():
        raise ValueError(f"{p}: {what} not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        import re

        name = re.search(r"GLOBAL ([\w.]+)", str(e))
        if name is None:
            raise ValueError(f"{p}: not a readable torch checkpoint (UnpicklingError)") from None
        raise ValueError(f"{p}: refused: the {what} holds more than tensors and plain types (it names "
                         f"{name.group(1)}), so it was not loaded and nothing in it ran; attnimp-sumo writes tensors "
                         f"and plain types only: retrain, or load the file where you trust it and torch.save its "
                         f"tensors and plain fields again") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"{p}: not a readable torch checkpoint ({type(e).__name__})") from None


def read_checkpoint(path: str | Path, expected: ModelConfig | None = None) -> tuple[Predictor, dict[str, Any]]:
    """Load a checkpoint strictly: (model in eval mode, the raw checkpoint dict).

    Refused with one ValueError line: a missing or unreadable file, another format or format version,
    a model config that is not valid here or differs from ``expected``, weights that do not match the
    architecture exactly, and NaN or infinite weights.
    """
    p = Path(path)
    ck = read_torch_file(p, "checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise ValueError(f"{p}: not an attnimp predictor checkpoint (format {ck.get('format') if isinstance(ck, dict) else None!r})")
    if ck.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{p}: checkpoint format_version {ck.get('format_version')!r}, this attnimp-sumo reads version "
            f"{FORMAT_VERSION}; retrain with `attnimp train`"
        )
    try:
        cfg = cfgmod.from_dict(ModelConfig, ck.get("model_config") or {}, "model_config")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    if expected is not None and cfg != expected:
        diff = {f.name: (getattr(cfg, f.name), getattr(expected, f.name)) for f in dataclasses.fields(ModelConfig)
                if getattr(cfg, f.name) != getattr(expected, f.name)}
        raise ValueError(f"{p}: checkpoint model config differs from the expected one (checkpoint, expected): {diff}")
    state = ck.get("state_dict") or {}
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{p}: checkpoint holds NaN or infinite weights in {bad[0]} (and {len(bad) - 1} more tensors)")
    model = Predictor(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0] if len(str(e).splitlines()) < 2 else str(e).splitlines()[1].strip()
        raise ValueError(f"{p}: weights do not match its model config ({first})") from None
    model.eval()
    return model, ck


def load_checkpoint(path: str | Path, expected: ModelConfig | None = None) -> Predictor:
    """The model of a checkpoint, loaded strictly (see :func:`read_checkpoint`), in eval mode."""
    return read_checkpoint(path, expected)[0]
