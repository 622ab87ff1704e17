"""Checkpoints of the predictor: a ``torch.save`` dict with a format name and version, the model config
and the training config as plain dicts, and the weights; read strictly (another format, version or
config, or NaN weights, is refused in one line).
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
                    history: list[dict[str, Any]] | None = None, partial: dict[str, Any] | None = None) -> None:
    """Write a checkpoint atomically (temporary name, then rename). ``partial``: the progress of an epoch
    saved before its end (steps done, running loss sums, elapsed time), for a mid-epoch resume."""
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
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, p)


def read_torch_file(p: Path, what: str) -> Any:
    """The object saved in ``p`` (CPU), or one ValueError line: ``<p>: <what> not found`` or not readable."""
    if not p.is_file():
        raise ValueError(f"{p}: {what} not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=False)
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
