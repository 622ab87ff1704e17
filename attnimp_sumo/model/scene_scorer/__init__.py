"""The scene scorer ``supervised_scene``: a learned importance scorer that reads the same scene tensors as
the predictor (``model.batch.collate``: every agent's history, the lane graph, the lights and the signals
its ``[model] inputs`` name), never a hand-made feature row (torch, never libsumo).

Network (:class:`SceneScorerNet`):

* a **trunk**: the predictor's encoder (ActorNet -> MapNet -> A2M -> M2M -> M2A -> A2A,
  ``network.Predictor.encode``) without its trajectory head. ``trunk = "predictor"`` starts from the
  weights of a trained predictor (``freeze_trunk`` keeps them fixed, else they are fine-tuned at
  ``trunk_lr``); ``trunk = "own"`` is a freshly initialised network of the ``[model]`` config given;
* a **head** of its own (always trained): ``head_layers`` x (attention of every agent over the lane
  nodes near it, LaneGCN's ``Att`` as M2A; then multi-head attention over the agents, ``TransformerA2A``),
  then per (ego, j) an MLP on [h_j, h_ego, h_j * h_ego, g(ego, j) of the last head layer (0 without an
  edge), its mean softmax weight, the pair's geometry in the ego frame from the batch tensors (offset,
  distance, relative heading, both speeds, relative velocity, closing speed, history validity, size) and,
  with the ``lanes`` input, the lane-membership flags the predictor's A2A edges carry (same lane, j's lane a
  successor of the ego's, the ego's of j's)] -> one score, read as the predicted log10 of the simulated traj
  delta [m] of deleting j.

Labels, loss and selection are the supervised scorer's (``model.supervised``, reused, not copied): the loo
branches of counterfactuals folders joined on (scene_id, removed_ids == [j]) (``read_counterfactuals``,
``_label_rows``), y = log10(max(delta, floor)) with the placebo floor (``resolve_floor``); per batch of
scenes ListNet (``listnet_loss``) over the scenes with an effect plus ``reg_weight`` x the squared error of
the score against y; validation scenarios split per family (``split_scenarios``); after every epoch
precision@1 + per-scene Spearman (``ranking_summary``) on them, the best epoch (averaged over
``select_window`` epochs) kept, early stop after ``patience`` epochs.

Training (:func:`train_scene_scorer`) resumes after a kill: the state (weights, optimiser, history, the
step reached inside the epoch) is saved to OUT/state.pt every ``save_every_steps`` steps and at the end of
every epoch; the batch order is fixed by (seed, epoch) and dropout reseeded by (seed, epoch, step), so a
resumed run reaches the same weights. Every line of progress also goes to OUT/train.log.

The checkpoint (:func:`save_scene_scorer`) holds tensors and plain types only (``torch.load(...,
weights_only=True)`` reads it): the scorer config, the trunk's model config, the weights, the scene
settings of the data it was trained on (``[horizon]``, ``[scene]``, the input features) and what it was
trained on. Applied to a dataset whose horizon, scene settings or input features differ, it is refused in
one line naming both (:meth:`SceneScorer.check_dataset`). It carries its own trunk, so it scores beside
any ``--checkpoint`` of ``attnimp score``.

The package, one concept a module: ``config`` (SceneScorerConfig, the format), ``network`` (the trunk and
head, the pair features), ``checkpoint`` (the scene settings it was trained on, its checkpoint I/O, the
scorer as ``attnimp score`` uses it), ``labels`` (placebo rates, the labelled scenes) and ``training`` (the loss,
the training loop and ``train_scene_scorer``). Everything is importable from here."""

from __future__ import annotations

from attnimp_sumo.model.scene_scorer.checkpoint import (  # noqa: F401
    SceneScorer,
    check_scene_settings,
    load_any_scorer,
    load_scene_scorer,
    read_torch_plain,
    save_scene_scorer,
    scene_settings,
)
from attnimp_sumo.model.scene_scorer.config import (  # noqa: F401
    FORMAT,
    FORMAT_VERSION,
    LANE_PAIR_DIM,
    NAME,
    PAIR_DIM,
    SCENE_KEYS,
    TRUNKS,
    SceneScorerConfig,
)
from attnimp_sumo.model.scene_scorer.labels import (  # noqa: F401
    Labelled,
    load_labelled,
    placebo_rates,
    placebo_warning,
)
from attnimp_sumo.model.scene_scorer.network import (  # noqa: F401
    SceneScorerNet,
    build_net,
    num_parameters,
    pair_features,
)
from attnimp_sumo.model.scene_scorer.training import (  # noqa: F401
    Log,
    _batch,
    batch_loss,
    fit,
    predict,
    train_scene_scorer,
)
