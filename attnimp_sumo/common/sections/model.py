"""The model's config sections: ``[model]``, ``[train]``, ``[importance]``, ``[evaluate]``. No file I/O."""

from __future__ import annotations

import dataclasses

from attnimp_sumo.common.scene import SCENE_FEATURES

A2A_KINDS = ("lanegcn", "transformer")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of the predictor (``[model]`` of a train config).

    a2a_kind: ``lanegcn`` (the paper's summed edge messages) or ``transformer`` (multi-head softmax
        attention with relative positions in keys and values).
    hidden: feature width of every agent and lane node.
    actor_channels: ActorNet channels per FPN level (strides 1, 2, 2, ...).
    num_modes: K trajectories per agent.
    history_steps: H, steps of history *including* t0 (21 = 2.0 s at 0.1 s).
    future_steps: F, predicted steps after t0 (80 = 8.0 s).
    dilation_scales: successor / predecessor hop counts used by MapNet and M2M (scales a scene lacks
        contribute no edges).
    mapnet_blocks, m2m_blocks: lane-graph convolution blocks before and after A2M.
    a2m_layers, m2a_layers, a2a_layers: attention layers of A2M, M2A, A2A (the study uses 2 A2A layers).
    a2m_dist, m2a_dist, a2a_dist [m]: an edge exists when the two centres are at most this far apart.
    heads: attention heads of the transformer kind (must divide ``hidden``).
    cv_anchor: the head predicts offsets from constant velocity (t0 speed along the agent's own +x), so
        an untrained model starts at the constant-velocity baseline.
    step_length [s]: the time between steps (for the constant-velocity anchor).
    inputs: the scene features the model reads beyond positions, sizes, types and the static lane graph
        (names of ``common.scene.SCENE_FEATURES``: ``tl_state`` the lane nodes' signal state, ``signals``
        the agents' blinkers and brake light over the history, ``lanes`` the lane node each agent is on
        at each history step). Empty = the first shipped model's inputs. A dataset without one of them is
        refused (docs/DESIGN.md, "Model inputs").
    """

    a2a_kind: str = "lanegcn"
    hidden: int = 64
    actor_channels: tuple[int, ...] = (32, 64, 64)
    num_modes: int = 6
    history_steps: int = 21
    future_steps: int = 80
    dilation_scales: tuple[int, ...] = (1, 2, 4, 8, 16, 32)
    mapnet_blocks: int = 2
    m2m_blocks: int = 2
    a2m_layers: int = 1
    m2a_layers: int = 1
    a2a_layers: int = 2
    a2m_dist: float = 10.0
    m2a_dist: float = 10.0
    a2a_dist: float = 100.0
    heads: int = 4
    cv_anchor: bool = True
    step_length: float = 0.1
    inputs: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        bad = [x for x in self.inputs if x not in SCENE_FEATURES]
        if bad or len(set(self.inputs)) != len(self.inputs):
            raise ValueError(f"model.inputs: expected distinct names of {list(SCENE_FEATURES)}, got {list(self.inputs)}")
        if self.a2a_kind not in A2A_KINDS:
            raise ValueError(f"model.a2a_kind: expected one of {A2A_KINDS}, got {self.a2a_kind!r}")
        if self.hidden < 4 or self.num_modes < 1 or self.history_steps < 2 or self.future_steps < 1:
            raise ValueError("model: expected hidden >= 4, num_modes >= 1, history_steps >= 2, future_steps >= 1")
        if not self.actor_channels or min(self.actor_channels) < 1:
            raise ValueError(f"model.actor_channels: expected positive widths, got {self.actor_channels}")
        if not self.dilation_scales or min(self.dilation_scales) < 1:
            raise ValueError(f"model.dilation_scales: expected positive hop counts, got {self.dilation_scales}")
        if min(self.mapnet_blocks, self.m2m_blocks, self.a2m_layers, self.m2a_layers) < 0 or self.a2a_layers < 1:
            raise ValueError("model: block / layer counts must be >= 0 (a2a_layers >= 1)")
        if min(self.a2m_dist, self.m2a_dist, self.a2a_dist) <= 0:
            raise ValueError("model: a2m_dist, m2a_dist, a2a_dist must be > 0 m")
        if not (0 < self.step_length <= 1):
            raise ValueError(f"model.step_length: expected a step in (0, 1] s, got {self.step_length}")
        if self.heads < 1 or self.hidden % self.heads:
            raise ValueError(f"model.heads: expected a divisor of hidden={self.hidden}, got {self.heads}")


LR_SCHEDULES = ("cosine", "step", "constant")
CLS_LOSSES = ("max_margin", "cross_entropy")
PRECISIONS = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How the predictor is trained (``[train]`` of a train config).

    dataset: dataset folder (``attnimp dataset build``); ``--dataset`` overrides it.
    train_split, val_split: splits of its index.parquet used for fitting and for per-epoch validation.
    epochs, batch_size: passes over the training split; scenes per step.
    lr: Adam learning rate; lr_schedule: ``cosine`` (to lr * lr_final_factor), ``step`` (x 0.1 at
        ``lr_step_epochs``) or ``constant``; weight_decay: Adam's L2 term.
    grad_clip: max gradient norm (0 = none).
    cls_margin, cls_threshold [m], cls_ignore [m]: LaneGCN's max-margin mode classification.
    cls_weight, reg_weight: weights of the two loss terms.
    seed: fixes the initial weights and the order of the scenes in every epoch.
    max_train_scenes, max_val_scenes: use at most this many scenes of each split (0 = all), evenly spaced
        in index order so that every scenario is represented (for quick runs).
    time_limit [s]: stop after the epoch during which this much wall time has passed (0 = none); the
        checkpoint says so.
    patience: stop when the validation score has not improved by ``min_improvement`` [m] for this many
        epochs (a plateau; 0 = never).
    cls_loss: ``max_margin`` (LaneGCN's, only agents whose best mode ends within cls_threshold) or
        ``cross_entropy`` (softmax over the modes, target the best mode, every agent with a future).
    checkpoint_every [s]: also save ``last.pt`` inside an epoch this often (0 = at epoch ends only), so a
        killed run resumes from the last save, not the last epoch.
    precision: ``float32``, or ``bfloat16`` (the trunk under CPU autocast, the head in float32; about
        1.3x faster training on CPUs with AMX / AVX-512 bf16; evaluation is always float32).
    init_checkpoint: start from the weights of this predictor checkpoint (a path, or the name of a shipped
        one: ``lanegcn``, ``transformer``) instead of random ones: fine-tuning. Its [model] must be this one.

    Counterfactual training (docs/DESIGN.md, training on the simulator's counterfactuals):
    branch_datasets: branch datasets (``attnimp dataset branches``) whose ``train_split`` scenes are mixed in;
        each branch's factual scene is read from the factual dataset its config names.
    branch_groups, branches_per_group: every step draws ``branch_groups`` factual scenes of those datasets at
        random, each with ``branches_per_group`` of its branch scenes (the leave-one-out and remove-all ones);
        the other ``batch_size - branch_groups * (1 + branches_per_group)`` scenes of the step come from
        ``dataset`` in epoch order, so an epoch is the main split once. ``branches_per_group = 0`` mixes in the
        factual scenes only (the observational arm of the ablation at the same budget).
    pair_weight: weight of the paired difference term (0 = branch scenes are plain samples): smooth-L1 between
        the predicted and the simulated change of the ego's future, the expected trajectory of the branch
        scene minus the factual's, per step [m].
    pair_log_weight: weight of its scale term: |log10(pair_eps + predicted change) - log10(pair_eps + simulated
        change)|, the changes as mean displacements [m] (the model side's matched delta, the sim's traj delta).
    pair_eps [m]: the floor of that log (changes below it count as none).
    pair_rank_weight: weight of a ranking term (ListNet) over the branches of each factual scene in the batch,
        by those log changes: the within-scene order the per-scene precision@1 measures.
    """

    dataset: str = ""
    train_split: str = "train"
    val_split: str = "val"
    epochs: int = 20
    batch_size: int = 16
    lr: float = 1e-3
    lr_schedule: str = "cosine"
    lr_final_factor: float = 0.05
    lr_step_epochs: tuple[int, ...] = ()
    weight_decay: float = 0.0
    grad_clip: float = 5.0
    cls_margin: float = 1.0
    cls_threshold: float = 2.0
    cls_ignore: float = 0.2
    cls_weight: float = 1.0
    reg_weight: float = 1.0
    seed: int = 0
    max_train_scenes: int = 0
    max_val_scenes: int = 0
    time_limit: float = 0.0
    patience: int = 0
    min_improvement: float = 0.0
    cls_loss: str = "max_margin"
    precision: str = "float32"
    checkpoint_every: float = 0.0
    init_checkpoint: str = ""
    branch_datasets: tuple[str, ...] = ()
    branch_groups: int = 0
    branches_per_group: int = 0
    pair_weight: float = 0.0
    pair_log_weight: float = 0.0
    pair_eps: float = 1e-3
    pair_rank_weight: float = 0.0

    @property
    def main_per_step(self) -> int:
        """Scenes of ``dataset`` per step (the rest of the batch is drawn from the branch datasets)."""
        return self.batch_size - self.branch_groups * (1 + self.branches_per_group)

    def __post_init__(self) -> None:
        if min(self.branch_groups, self.branches_per_group) < 0 \
                or min(self.pair_weight, self.pair_log_weight, self.pair_rank_weight) < 0 \
                or not self.pair_eps > 0:
            raise ValueError("train: branch_groups, branches_per_group, pair_weight, pair_log_weight must be >= 0 "
                             "and pair_eps > 0")
        if self.branch_datasets and self.branch_groups == 0:
            raise ValueError("train.branch_datasets: set branch_groups >= 1 (factual scenes drawn per step)")
        if self.main_per_step < 1:
            raise ValueError(f"train: branch_groups * (1 + branches_per_group) = "
                             f"{self.branch_groups * (1 + self.branches_per_group)} leaves no scene of the dataset "
                             f"in a batch of {self.batch_size}")
        if (self.pair_weight or self.pair_log_weight or self.pair_rank_weight) and not self.branches_per_group:
            raise ValueError("train.pair_weight: the paired term needs branches_per_group >= 1")
        if self.cls_loss not in CLS_LOSSES:
            raise ValueError(f"train.cls_loss: expected one of {CLS_LOSSES}, got {self.cls_loss!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision: expected one of {PRECISIONS}, got {self.precision!r}")
        if self.patience < 0 or self.min_improvement < 0 or self.checkpoint_every < 0:
            raise ValueError("train: patience, min_improvement and checkpoint_every must be >= 0")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"train: expected epochs >= 1 and batch_size >= 1, got {self.epochs}, {self.batch_size}")
        if not (self.lr > 0):
            raise ValueError(f"train.lr: expected > 0, got {self.lr}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"train.lr_schedule: expected one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if min(self.grad_clip, self.weight_decay, self.cls_threshold, self.cls_ignore, self.time_limit) < 0:
            raise ValueError("train: grad_clip, weight_decay, cls_threshold, cls_ignore, time_limit must be >= 0")
        if min(self.max_train_scenes, self.max_val_scenes) < 0:
            raise ValueError("train: max_train_scenes and max_val_scenes must be >= 0")


@dataclasses.dataclass(frozen=True)
class ImportanceConfig:
    """Settings of ``attnimp score`` (section ``[importance]``).

    max_copies: masked scene copies per forward pass (the batched removal is chunked to this; memory).
    relevant_threshold: gamma_hat >= this counts as a relevant agent (Table 2; the paper's 0.1).
    min_angle_displacement [m]: below this predicted ego displacement the angular delta is null.
    horizon [s], dt [s]: constant-velocity extrapolation of the TTC / closest-approach baselines.
    lane_lookahead [m]: how far along the successor chain the lane-relation rule looks for the ego's path.
    saliency_probes: random output directions of the gradient saliency (Hutchinson estimate of ||J_j||_F).
    seed: of the saliency probes (a fixed seed gives the same scores).
    removal_method: ``shared`` (default: the factual pass once, only what a removal can change recomputed
        per copy) or ``masked`` (every copy through the whole network); the same numbers to round-off.
    """

    max_copies: int = 256
    relevant_threshold: float = 0.1
    min_angle_displacement: float = 0.5
    horizon: float = 8.0
    dt: float = 0.1
    lane_lookahead: float = 60.0
    saliency_probes: int = 8
    seed: int = 0
    removal_method: str = "shared"

    def __post_init__(self) -> None:
        if self.removal_method not in ("shared", "masked"):
            raise ValueError(f"importance.removal_method: expected shared or masked, got {self.removal_method!r}")
        if self.max_copies < 1:
            raise ValueError(f"importance.max_copies: expected >= 1, got {self.max_copies}")
        if not (0.0 < self.relevant_threshold <= 1.0):
            raise ValueError(f"importance.relevant_threshold: expected in (0, 1], got {self.relevant_threshold}")
        if self.horizon <= 0 or self.dt <= 0 or self.dt > self.horizon:
            raise ValueError("importance.horizon and importance.dt: expected 0 < dt <= horizon [s]")
        if self.min_angle_displacement < 0 or self.lane_lookahead < 0:
            raise ValueError("importance.min_angle_displacement and importance.lane_lookahead must be >= 0 m")
        if self.saliency_probes < 1:
            raise ValueError(f"importance.saliency_probes: expected >= 1, got {self.saliency_probes}")


#: The baselines ``attnimp evaluate`` knows (constant velocity, constant acceleration, CV along the lane).
EVAL_BASELINES = ("cv", "ca", "cv_lane")


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    """``[evaluate]`` settings. split: dataset split; max_scenes: first N scenes of it (0 = all);
    batch_size: scenes per forward pass; baselines: any of cv, ca, cv_lane."""

    split: str = "test"
    max_scenes: int = 0
    batch_size: int = 32
    baselines: tuple[str, ...] = ("cv", "ca", "cv_lane")

    def __post_init__(self) -> None:
        if self.max_scenes < 0 or self.batch_size < 1:
            raise ValueError("evaluate: max_scenes must be >= 0 and batch_size >= 1")
        bad = sorted(set(self.baselines) - set(EVAL_BASELINES))
        if bad:
            raise ValueError(f"evaluate.baselines: unknown {bad}; expected some of {list(EVAL_BASELINES)}")
