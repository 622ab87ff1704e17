"""The supervised scorer's network (:class:`ScorerNet`: standardisation + MLP), the scorer as ``attnimp
score --supervised`` uses it (:class:`SupervisedScorer`) and its checkpoint I/O (:func:`save_scorer`,
:func:`load_scorer`, atomic; loaded with ``weights_only=True``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.supervised.config import FEATURE_VERSION, FORMAT, FORMAT_VERSION, SupervisedConfig
from attnimp_sumo.model.supervised.features import check_dataset_features, predictor_digest, scene_features

# ------------------------------------------------------------------------------------------------ model


class ScorerNet(nn.Module):
    """Standardisation (buffers ``mean``, ``std``) then an MLP: (R, D) features -> (R,) scores."""

    def __init__(self, dim: int, hidden: Sequence[int] = (64, 64), dropout: float = 0.1) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        layers: list[nn.Module] = []
        n_in = dim
        for h in hidden:
            layers += [nn.Linear(n_in, int(h)), nn.ReLU(), nn.Dropout(dropout)]
            n_in = int(h)
        layers.append(nn.Linear(n_in, 1))
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp((x - self.mean) / self.std).squeeze(-1)


def num_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


@dataclasses.dataclass
class SupervisedScorer:
    """A trained scorer: its net (eval mode), settings and what it was trained with (the checkpoint dict)."""

    net: ScorerNet
    cfg: SupervisedConfig
    meta: dict[str, Any]
    path: str = ""

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.meta["features"])

    def check_predictor(self, model: Predictor, checkpoint: str | Path) -> None:
        """Refuse, in one line naming both, a predictor other than the one the scorer was trained with."""
        want = self.meta["predictor"]
        got = predictor_digest(model)
        if got != want["digest"]:
            raise ValueError(f"{self.path or 'supervised scorer'}: trained with the predictor {want['path']} (weights "
                             f"sha256 {want['digest'][:12]}...), not with --checkpoint {checkpoint} (weights sha256 "
                             f"{got[:12]}...); score with that predictor or retrain with `attnimp train-scorer "
                             f"--predictor {checkpoint}`")

    def check_dataset(self, dataset: str | Path) -> None:
        check_dataset_features(self.features, dataset, f"the supervised scorer {self.path}".rstrip())

    def score_features(self, xs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Scores (A-1,) float64 of each scene's feature rows (:func:`scene_features`)."""
        if not xs:
            return []
        x = torch.from_numpy(np.concatenate(xs).astype(np.float32))
        self.net.eval()
        with torch.no_grad():
            s = self.net(x).double().numpy() if x.shape[0] else np.zeros(0)
        cut = np.cumsum([len(a) for a in xs])[:-1]
        return list(np.split(s, cut))

    def score(self, predictor: Predictor, scenes: Sequence[Scene], views: Sequence[Any]) -> list[np.ndarray]:
        """``score_supervised`` of each scene: (A-1,) float64, higher = more important (a predicted log10
        sim traj delta [m])."""
        xs = scene_features(predictor, scenes, views, self.cfg.lane_lookahead, self.cfg.embeddings)
        return self.score_features(xs)


def save_scorer(path: str | Path, net: ScorerNet, cfg: SupervisedConfig, meta: dict[str, Any]) -> None:
    """Write a scorer checkpoint atomically (temporary name, then rename)."""
    from attnimp_sumo.common.config import to_dict

    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "feature_version": FEATURE_VERSION,
               "config": to_dict(cfg), "dim": int(net.mean.numel()), "state_dict": net.state_dict(), **meta}
    _atomic_torch_save(payload, Path(path))


def _atomic_torch_save(obj: Any, p: Path) -> None:
    from attnimp_sumo.model.checkpoints import save_plain

    save_plain(obj, p)


def load_scorer(path: str | Path) -> SupervisedScorer:
    """A scorer checkpoint, read strictly: another format, version or feature version, weights that do not
    fit, or NaN weights are refused in one line."""
    from attnimp_sumo.common.config import from_dict
    from attnimp_sumo.model.checkpoints import read_torch_file

    p = Path(path)
    ck = read_torch_file(p, "supervised scorer checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else None
        raise ValueError(f"{p}: not a supervised scorer checkpoint (format {fmt!r}; `attnimp train-scorer` writes "
                         f"{FORMAT!r})")
    if ck.get("format_version") != FORMAT_VERSION or ck.get("feature_version") != FEATURE_VERSION:
        raise ValueError(f"{p}: scorer format/feature version {ck.get('format_version')!r}/"
                         f"{ck.get('feature_version')!r}, this attnimp-sumo reads {FORMAT_VERSION}/{FEATURE_VERSION}; "
                         f"retrain with `attnimp train-scorer`")
    try:
        cfg = from_dict(SupervisedConfig, ck.get("config") or {}, "config")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    state = ck.get("state_dict") or {}
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{p}: scorer holds NaN or infinite weights in {bad[0]}")
    net = ScorerNet(int(ck.get("dim", 0)), cfg.hidden, cfg.dropout)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{p}: weights do not fit the scorer's config ({str(e).splitlines()[0]})") from None
    for key in ("predictor", "features", "feature_names"):
        if key not in ck:
            raise ValueError(f"{p}: scorer checkpoint lacks {key!r}")
    net.eval()
    meta = {k: v for k, v in ck.items() if k not in ("format", "format_version", "feature_version", "config", "dim",
                                                      "state_dict")}
    return SupervisedScorer(net, cfg, meta, str(p))
