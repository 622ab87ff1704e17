"""The supervised importance scorer ``supervised``: a small MLP trained on the simulated leave-one-out
effects of a dataset's *train split*, from what the predictor sees (torch, never libsumo).

Per (scene, non-ego agent j) the features (:func:`feature_names`, :func:`scene_features`) are:

* the frozen predictor's view (``importance.ModelView`` of ``run_removals``, as ``attnimp score`` computes
  it): per A2A layer gamma_hat(j), log10 gamma(j) and the ego's self share; the model's own leave-one-out
  reaction (log10 of its top-mode and mode-matched pred traj delta, and of its remove-all delta) and the
  attention rollout score. With ``embeddings`` also its agent feature (``ModelOutput.features``, the input
  of its head) of j and of the ego and the last A2A layer's attention vector g(ego, j) (3 x 64 columns, one
  more factual pass); off by default, because in 4-fold cross-validation by scenario on the default suite's
  train split they did not improve precision@1 or Spearman (0.83 / 0.65 with, 0.84 / 0.67 without, over
  five seeds and selection settings) and they are what shifts most between the sparse generated scenes and
  a real city's crowded ones;
* geometry at t0 in the ego frame: x, y, distance, relative heading, both speeds, the relative velocity,
  the closing speed, the constant-velocity closest approach and its time, the oriented-box TTC (and
  whether there is one within 8 s), both accelerations over the last second, j's size and the share of
  its history that is valid (:mod:`attnimp_sumo.scoring.baselines`);
* the lane-relation rule's level of j, one-hot (0..5; ``baselines.lane_relation_levels``);
* the traffic-light code of the ego's lane at t0 (one-hot), the time since it changed and the distance to
  the end of the ego's lane, and the code of j's lane (one-hot); this is what needs the ``tl_state``
  scene feature beyond the predictor's own inputs (:data:`SCORER_FEATURES`).

Every feature is computed from the scene's history and lane graph, as the predictor's input; the future
is never read. The features are standardised with the mean and standard deviation of the training rows,
and an MLP (two hidden layers of 64, ReLU, dropout; about 8 k parameters, 20 k with ``embeddings``) maps
them to one score, read as the predicted log10 of the simulated traj delta [m].

Labels: y = log10(max(sim_traj_delta, floor)) of agent j's ``loo`` branch (counterfactuals.parquet,
joined on scene_id and removed_ids == [j]). ``floor = "auto"`` is the report's noise floor of the training
counterfactuals: max(99th percentile of their placebo deltas, 1 mm). Loss per batch of scenes:
ListNet (the cross-entropy of softmax(score) over the scene's agents against the target softmax(y / tau)),
averaged over the scenes with an effect above the floor and at least two labelled agents (a scene with no
effect has a uniform target: no ranking signal), plus ``reg_weight`` x the mean squared error of score
against y over every labelled agent (it fixes the level that ListNet leaves free, so scores are comparable
across scenes, and lets the no-effect scenes teach "small").

Training (:func:`train_scorer`): only scenes of the dataset's train split; its scenarios are split into fit
and validation scenarios (per family, ``val_share``, seeded); AdamW over batches of scenes in an order fixed
by (seed, epoch); after every epoch the validation precision@1 and per-scene Spearman against the gains
(delta above the floor, else 0), as the report defines them; the best epoch by their sum (averaged over the
last ``select_window`` epochs) is kept, and training stops after ``patience`` epochs without improvement. The features of each dataset shard are cached
in OUT/cache/ and the training state in OUT/state.pt after every epoch, so a killed run rerun with the same
command skips the finished shards and continues from its last epoch, reaching the same weights.

The checkpoint (:func:`save_scorer`, :func:`load_scorer`) records the predictor it was trained with (a
sha256 of its config and weights, :func:`predictor_digest`) and the dataset features it needs; scoring with
another predictor, or a dataset without one of those features, is refused in one line.

The package, one concept a module: ``config`` (SupervisedConfig, the checkpoint format), ``features``
(what the scorer reads of a scene and its predictor), ``network`` (ScorerNet, the checkpoint I/O, the
scorer as used by ``attnimp score``), ``labels`` (the leave-one-out labels, the floor, the scenario split)
and ``training`` (the loss, the training loop and ``train_scorer``, the whole command). Everything is importable
from here."""

from __future__ import annotations

from attnimp_sumo.model.supervised.config import (  # noqa: F401
    DT,
    FEATURE_VERSION,
    FORMAT,
    FORMAT_VERSION,
    HORIZON,
    NUM_LEVELS,
    NUM_TL_CODES,
    SCORER_FEATURES,
    SupervisedConfig,
)
from attnimp_sumo.model.supervised.features import (  # noqa: F401
    check_dataset_features,
    compute_features,
    feature_names,
    needed_features,
    predictor_digest,
    scene_features,
)
from attnimp_sumo.model.supervised.labels import (  # noqa: F401
    check_same_scene_config,
    read_counterfactuals,
    resolve_floor,
    split_scenarios,
)
from attnimp_sumo.model.supervised.network import (  # noqa: F401
    ScorerNet,
    SupervisedScorer,
    _atomic_torch_save,
    load_scorer,
    num_parameters,
    save_scorer,
)
from attnimp_sumo.model.supervised.training import (  # noqa: F401
    Rows,
    _label_rows,
    fit,
    listnet_loss,
    plan,
    predict_rows,
    train_scorer,
)
from attnimp_sumo.scoring.ranking import ranking_summary, scene_metrics  # noqa: E402, F401 - the metrics
