"""The scene scorer's checkpoint: the scene settings it was trained on (checked against a dataset), saving
and loading (``weights_only``), the scorer as ``attnimp score --supervised`` uses it, and
:func:`load_any_scorer` (a supervised or a scene scorer checkpoint)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from attnimp_sumo.common.config import ModelConfig, from_dict, to_dict
from attnimp_sumo.common.scene import Scene
from attnimp_sumo.model import supervised as sup
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import Predictor
from attnimp_sumo.model.scene_scorer.config import FORMAT, FORMAT_VERSION, NAME, SCENE_KEYS, SceneScorerConfig
from attnimp_sumo.model.scene_scorer.network import SceneScorerNet

# ------------------------------------------------------------------------------------- scene settings


def scene_settings(dataset: str | Path) -> dict[str, Any]:
    """What a scorer must see unchanged in the scenes it scores: the dataset's [horizon] and [scene] keys
    (:data:`SCENE_KEYS`) and its input features (from its config.toml; plain types)."""
    from attnimp_sumo.common.config import read_toml
    from attnimp_sumo.scenes.shards import dataset_features

    p = Path(dataset) / "config.toml"
    data = read_toml(p) if p.is_file() else {}
    out: dict[str, Any] = {}
    for sec, keys in SCENE_KEYS.items():
        got = data.get(sec, {})
        out[sec] = {k: got[k] for k in keys if k in got}
    out["features"] = list(dataset_features(dataset))
    return json.loads(json.dumps(out))


def check_scene_settings(trained: dict[str, Any], dataset: str | Path, who: str) -> None:
    """Refuse, in one line naming both, a dataset whose horizon, scene radius (or another [scene] key) or
    input features differ from those the scorer was trained on."""
    have = scene_settings(dataset)
    for sec, keys in SCENE_KEYS.items():
        for k in keys:
            a, b = trained.get(sec, {}).get(k), have.get(sec, {}).get(k)
            if a is not None and b is not None and a != b:
                raise ValueError(f"{who}: trained on scenes with [{sec}] {k} = {a!r}, but the dataset {dataset} has "
                                 f"{k} = {b!r}; rebuild the dataset with the scorer's settings or retrain the scorer")
    need = [f for f in trained.get("inputs", []) if f not in have["features"]]
    if need:
        raise ValueError(f"{who}: reads the scene features {list(trained.get('inputs', []))}, but the dataset "
                         f"{dataset} was built with {have['features'] or 'none'} (missing {need[0]!r}); rebuild it "
                         f"with `attnimp dataset build`")


# ------------------------------------------------------------------------------------------ checkpoint


def _plain(x: Any) -> Any:
    """Plain Python (json round trip: numpy scalars -> float / int), for a weights_only checkpoint."""
    return json.loads(json.dumps(x, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


def save_scene_scorer(path: str | Path, net: SceneScorerNet, meta: dict[str, Any]) -> None:
    """Write the checkpoint atomically: tensors and plain types only (loadable with weights_only=True)."""
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "config": _plain(to_dict(net.cfg)),
               "model_config": _plain(to_dict(net.model_cfg)),
               "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}, **_plain(meta)}
    sup._atomic_torch_save(payload, Path(path))


def read_torch_plain(p: Path, what: str) -> Any:
    """``torch.load(weights_only=True)`` of ``p``, or one ValueError line naming it."""
    if not p.is_file():
        raise ValueError(f"{p}: {what} not found")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"{p}: not a readable {what} (torch.load weights_only: {type(e).__name__})") from None


@dataclasses.dataclass
class SceneScorer:
    """A trained scene scorer (eval mode) with what it was trained on; the interface of ``attnimp score``'s
    scorers (``name``, ``check_predictor``, ``check_dataset``, ``score``)."""

    net: SceneScorerNet
    meta: dict[str, Any]
    path: str = ""
    name: str = NAME

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.net.model_cfg.inputs)

    def check_predictor(self, model: Predictor, checkpoint: str | Path) -> None:
        """Nothing to check: the scene scorer carries its own trunk and reads no predictor output."""

    def check_dataset(self, dataset: str | Path) -> None:
        check_scene_settings(self.meta["scene"], dataset, f"the scene scorer {self.path}".rstrip())

    def score_scenes(self, scenes: Sequence[Scene]) -> list[np.ndarray]:
        """(A-1,) float64 per scene, higher = more important (a predicted log10 sim traj delta [m])."""
        if not scenes:
            return []
        self.net.eval()
        with torch.no_grad():
            batch = collate(list(scenes))
            s = self.net(batch).double().numpy()
        off = batch.agent_offset.numpy()
        return [s[int(off[k]) + 1:int(off[k + 1])] for k in range(len(scenes))]

    def score(self, predictor: Any, scenes: Sequence[Scene], views: Any = None) -> list[np.ndarray]:
        return self.score_scenes(scenes)


def load_scene_scorer(path: str | Path) -> SceneScorer:
    """A scene scorer checkpoint, read strictly with weights_only=True: another format or version, a config
    that is not valid here, weights that do not fit or NaN weights are refused in one line."""
    p = Path(path)
    ck = read_torch_plain(p, "scene scorer checkpoint")
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        fmt = ck.get("format") if isinstance(ck, dict) else None
        raise ValueError(f"{p}: not a scene scorer checkpoint (format {fmt!r}; `attnimp train-scorer --kind scene` "
                         f"writes {FORMAT!r})")
    if ck.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{p}: scene scorer format_version {ck.get('format_version')!r}, this attnimp-sumo reads "
                         f"{FORMAT_VERSION}; retrain with `attnimp train-scorer --kind scene`")
    try:
        cfg = from_dict(SceneScorerConfig, ck.get("config") or {}, "config")
        model_cfg = from_dict(ModelConfig, ck.get("model_config") or {}, "model_config")
    except ValueError as e:
        raise ValueError(f"{p}: {e}") from None
    for key in ("scene", "training"):
        if key not in ck:
            raise ValueError(f"{p}: scene scorer checkpoint lacks {key!r}")
    state = ck.get("state_dict") or {}
    bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{p}: scene scorer holds NaN or infinite weights in {bad[0]}")
    net = SceneScorerNet(model_cfg, cfg)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"{p}: weights do not fit the scorer's config ({str(e).splitlines()[0]})") from None
    net.eval()
    meta = {k: v for k, v in ck.items() if k not in ("format", "format_version", "config", "model_config",
                                                      "state_dict")}
    return SceneScorer(net, meta, str(p))


def load_any_scorer(path: str | Path) -> Any:
    """A scorer checkpoint of either kind (``attnimp score --supervised``): a scene scorer (this module) or
    the MLP of ``model.supervised``, told apart by its format; a shipped name ("supervised") resolves to
    attnimp_sumo/checkpoints/<name>.pt."""
    p = Path(path)
    if not p.exists() and "/" not in str(path):
        shipped = Path(__file__).resolve().parents[2] / "checkpoints" / f"{str(path).removesuffix('.pt')}.pt"
        if shipped.is_file():
            p = shipped
    if p.is_file():
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
        except Exception:  # noqa: BLE001 - not a plain checkpoint: the supervised loader reports it
            ck = None
        if isinstance(ck, dict) and ck.get("format") == FORMAT:
            return load_scene_scorer(p)
    scorer = sup.load_scorer(p)
    scorer.name = "supervised"
    return scorer
