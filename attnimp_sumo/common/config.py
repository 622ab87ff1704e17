"""Configuration: every config of the project, as frozen dataclasses, one per concern, read from and
written to TOML. Neither torch nor libsumo: any process can check any config before it starts work.

Every stage writes its resolved config beside its outputs (``config.toml``), with every default
visible, so that a result folder says exactly how it was made. Checks raise ``ValueError`` (never
``assert``, which ``python -O`` strips).

Sections of a config file map to dataclasses by name (``[sim]`` -> :class:`SimConfig`, ``[model]`` ->
:class:`ModelConfig`, ...). A stage reads the sections it needs with :func:`load_section`; which sections
a stage accepts, and that it refuses the others, is :func:`check_sections`.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, TypeVar

import tomli_w

from attnimp_sumo.common.files import atomic_write_bytes
from attnimp_sumo.common.scene import SCENE_FEATURES

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """How SUMO is run.

    step_length [s]: simulation step; the project's time grid (history and future are counted in steps).
    thread_rngs: SUMO's ``--thread-rngs``; 0 = automatic, at least the number of lanes of the net
        (internal junction lanes included), so that every lane draws from its own random stream and
        deleting a far vehicle does not shift the driving noise of unrelated vehicles.
    time_to_teleport [s]: SUMO's ``--time-to-teleport`` (a stuck vehicle jumps ahead; the steps around a
        jump are recorded as invalid).
    deterministic_drivers: force every vehicle type's ``sigma`` (driver imperfection) to 0, so that
        every difference between branches is causal, none is driver noise.
    pin_randomness: also switch off the other ways a deletion can re-deal traffic it cannot reach
        (``session.PIN_OPTIONS``, docs/DESIGN.md section 5): the rerouting devices' edge weights stop
        adapting to the live speeds of every vehicle (routes on the net's static travel times), no random
        edge-weight disturbance, no random departure offset. It changes the traffic of scenarios that use
        these features (so the run and its counterfactuals must share it, like every [sim] field).
    extra_args: further SUMO command-line options, passed unchanged (before the pinning options).
    """

    step_length: float = 0.1
    thread_rngs: int = 0
    time_to_teleport: float = 300.0
    deterministic_drivers: bool = False
    pin_randomness: bool = False
    extra_args: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (0.0 < self.step_length <= 1.0):
            raise ValueError(f"sim.step_length: expected a step in (0, 1] s, got {self.step_length}")
        if self.thread_rngs < 0:
            raise ValueError(f"sim.thread_rngs: expected 0 (auto) or a positive count, got {self.thread_rngs}")


@dataclasses.dataclass(frozen=True)
class HorizonConfig:
    """The time window of a scene, in simulation steps of ``SimConfig.step_length``.

    history_steps: past steps before t0 (the history is these plus the current step: 20 -> 2.0 s).
    future_steps: steps after t0 (80 -> 8.0 s, the paper's horizon).
    """

    history_steps: int = 20
    future_steps: int = 80

    def __post_init__(self) -> None:
        if self.history_steps < 1 or self.future_steps < 1:
            raise ValueError(
                f"horizon: expected history_steps >= 1 and future_steps >= 1, got "
                f"{self.history_steps}, {self.future_steps}"
            )


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """Which (t0, ego) branch points ``attnimp simulate`` records.

    Rule: every ``spacing`` seconds from ``warmup`` on, among the vehicles present (and valid) for the
    whole window [t0 - history, t0 + future], egos are picked greedily in a seeded random order, each at
    least ``min_ego_separation`` metres from the egos already picked at that t0, up to ``egos_per_t0``.
    Passenger cars only unless ``ego_vclasses`` says otherwise.

    warmup [s]: no branch point before this time (the network fills up first).
    spacing [s]: time between branch points.
    egos_per_t0: at most this many egos per branch point.
    min_ego_separation [m]: egos of one t0 are at least this far apart (spread over the network).
    ego_vclasses: SUMO vehicle classes allowed as ego.
    """

    warmup: float = 60.0
    spacing: float = 10.0
    egos_per_t0: int = 4
    min_ego_separation: float = 150.0
    ego_vclasses: tuple[str, ...] = ("passenger",)

    def __post_init__(self) -> None:
        if self.spacing <= 0:
            raise ValueError(f"sampling.spacing: expected > 0 s, got {self.spacing}")
        if self.egos_per_t0 < 1:
            raise ValueError(f"sampling.egos_per_t0: expected >= 1, got {self.egos_per_t0}")
        if self.warmup < 0 or self.min_ego_separation < 0:
            raise ValueError("sampling.warmup and sampling.min_ego_separation must be >= 0")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """How a scene is cut out of the recording (see docs/DESIGN.md, Scene).

    radius [m]: agents present at t0 within this distance of the ego; lanes within it.
    lane_segment_length [m]: lane centrelines are resampled into segments of about this length (the
        map nodes of the LaneGCN encoder). 6 m keeps a dense urban scene small enough to train on a
        CPU: Bologna Pasubio at 100 m radius has about 250 nodes (at most ~440).
    dilation_scales: successor / predecessor hops for the dilated lane-graph convolution.
    max_agents: a scene keeps at most this many agents (the nearest), the ego included.
    """

    radius: float = 100.0
    lane_segment_length: float = 6.0
    dilation_scales: tuple[int, ...] = (1, 2, 4, 8, 16, 32)
    max_agents: int = 128

    def __post_init__(self) -> None:
        if self.radius <= 0 or self.lane_segment_length <= 0:
            raise ValueError("scene.radius and scene.lane_segment_length must be > 0 m")
        if not self.dilation_scales or min(self.dilation_scales) < 1:
            raise ValueError(f"scene.dilation_scales: expected positive hop counts, got {self.dilation_scales}")


# --------------------------------------------------------------------------------------------- TOML I/O


def to_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass as a TOML-ready dict (tuples become lists, None values are dropped)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v) if getattr(v, f.name) is not None}
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items() if x is not None}
        if isinstance(v, tuple | list):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, refusing unknown keys with one clear line."""
    if not isinstance(data, dict):
        raise ValueError(f"{where or cls.__name__}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where or cls.__name__}: unknown key(s) {unknown}; expected some of {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = from_dict(type(default), value, f"{where}.{name}" if where else name)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ValueError(f"{where or cls.__name__}: {e}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is one clear ValueError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: config file not found")
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    except RecursionError:
        raise ValueError(f"{p}: nested too deeply to be a config") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def load_section(cls: type[T], data: dict[str, Any], section: str) -> T:
    """The dataclass for ``[section]`` of a parsed config (defaults where the section is absent)."""
    return from_dict(cls, data.get(section, {}), section)




def write_config(path: str | Path, sections: dict[str, Any]) -> None:
    """Write the resolved config: ``{"sim": SimConfig(...), ...}`` -> TOML, atomically."""
    data = {name: (to_dict(v) if dataclasses.is_dataclass(v) else v) for name, v in sections.items()}
    atomic_write_bytes(path, tomli_w.dumps(data).encode())


@dataclasses.dataclass(frozen=True)
class CounterfactualConfig:
    """Which branches the counterfactual harness runs per scene and how (docs/DESIGN.md, Simulation-side
    removal; Exactness of branches). Every field changes the results, so a results folder is refused
    when these differ.

    branching: ``fork`` (``os.fork`` of the live simulation: bit-exact, ~5 ms) or ``load``
        (``simulation.load`` of a state saved with full precision and the generators: exact, slower,
        for machines without fork).
    control2: run a second control branch (its deltas against the first must be exactly 0).
    placebo: run a branch that deletes one vehicle farther than radius + T * network speed limit.
    placebo_off_route: the placebo must also be on none of the edges still ahead on the routes of the ego
        and the scene's agents (a deletion there reaches the ego faster than any vehicle drives: through a
        queue, one vehicle per step, and through the strategic lane choice; docs/DESIGN.md section 5).
    leave_one_out: one branch per agent of the scene (or a sample of them: loo_nearest, loo_sample).
    loo_nearest, loo_sample: which agents get a leave-one-out branch. 0 / 1.0 (the default) = every agent;
        otherwise the ``loo_nearest`` nearest agents (0 = none by distance) and each other agent with
        probability ``loo_sample``, drawn by a hash of (scene id, vehicle id) so the choice is the same in
        every chunking and on a resume (docs/DESIGN.md, counterfactual training data: why this sampling).
    remove_all: one branch deleting every agent of the scene.
    record_agents: children also record the scene's agents (not only the ego).
    branch_timeout [s]: a branch child still running after this is killed (fork mode).
    branch_retries: a branch whose child died or hung is run again this many times, then the scene
        is recorded as failed with the error.
    prune: pruned branches (opt-in, ``sim.counterfactual`` docstring): at t0 every vehicle farther than
        the reach bound R = scene.radius + prune_reach * T * v_max [m] from the ego is removed too, so a
        branch steps only the ego's neighbourhood. Checked per scene: the pruned control must equal the
        full control bit for bit, else R is doubled up to ``prune_widen`` times, else the scene runs full.
    prune_reach: the factor of T * v_max in the reach bound (T the horizon [s], v_max the network's top
        speed limit [m/s]).
    prune_widen: how many times R may be doubled when the pruned control differs from the full one.
    prune_validate: the share of scenes (chosen by a hash of the scene id, so the same in every chunking
        and on a resume) whose every branch also runs full, to compare the deltas of the two (summary.json,
        ``pruning_validation``).
    """

    branching: str = "fork"
    control2: bool = True
    placebo: bool = True
    placebo_off_route: bool = False
    leave_one_out: bool = True
    loo_nearest: int = 0
    loo_sample: float = 1.0
    remove_all: bool = True
    record_agents: bool = False
    branch_timeout: float = 120.0
    branch_retries: int = 1
    prune: bool = False
    prune_reach: float = 1.0
    prune_widen: int = 2
    prune_validate: float = 0.0

    def __post_init__(self) -> None:
        if self.branching not in ("fork", "load"):
            raise ValueError(f"counterfactual.branching: expected 'fork' or 'load', got {self.branching!r}")
        if self.branch_timeout <= 0:
            raise ValueError(f"counterfactual.branch_timeout: expected > 0 s, got {self.branch_timeout}")
        if self.branch_retries < 0:
            raise ValueError(f"counterfactual.branch_retries: expected >= 0, got {self.branch_retries}")
        if self.prune_reach <= 0 or self.prune_widen < 0 or not 0.0 <= self.prune_validate <= 1.0:
            raise ValueError("counterfactual.prune_reach must be > 0, prune_widen >= 0, prune_validate in [0, 1]")
        if self.prune and self.branching != "fork":
            raise ValueError("counterfactual.prune needs counterfactual.branching = 'fork'")
        if self.prune_validate > 0 and not self.prune:
            raise ValueError(f"counterfactual.prune_validate = {self.prune_validate:g} validates pruned scenes, but "
                             f"counterfactual.prune is off (give --prune too)")
        if self.loo_nearest < 0 or not 0.0 <= self.loo_sample <= 1.0:
            raise ValueError(f"counterfactual.loo_nearest must be >= 0 and loo_sample in [0, 1], got "
                             f"{self.loo_nearest} and {self.loo_sample}")

    @property
    def loo_sampled(self) -> bool:
        """Whether only a sample of the agents gets a leave-one-out branch."""
        return self.loo_sample < 1.0


@dataclasses.dataclass(frozen=True)
class RunnerConfig:
    """How batches of counterfactual tasks are executed (does not change results).

    backend: ``local`` (a pebble process pool) or ``ray``.
    workers: worker processes (0 = the number of cores); with fewer tasks than workers a task forks
        several branches at once instead.
    chunk_scenes: at most this many scenes per task (0 = one task per scenario). A scenario's scenes are
        split in time order into tasks that each simulate from the start to their first scene, so one
        long scenario spreads over all workers instead of holding one while the others idle.
    task_timeout [s]: a task (up to ``chunk_scenes`` scenes of one scenario) running longer is killed and retried.
    task_retries: a task whose worker died or timed out is resubmitted for the scenes not yet written; the
        scene the worker was on counts an attempt, and after this many retries that scene is recorded as
        failed while the others go on (both backends).
    address: Ray cluster address (``auto``, ``ray://host:port``); empty = start a local Ray.
    """

    backend: str = "local"
    workers: int = 0
    chunk_scenes: int = 40
    task_timeout: float = 3600.0
    task_retries: int = 1
    address: str = ""

    def __post_init__(self) -> None:
        if self.backend not in ("local", "ray"):
            raise ValueError(f"runner.backend: expected 'local' or 'ray', got {self.backend!r}")
        if self.workers < 0 or self.task_retries < 0 or self.task_timeout <= 0 or self.chunk_scenes < 0:
            raise ValueError("runner.workers, runner.chunk_scenes and runner.task_retries must be >= 0, "
                             "runner.task_timeout > 0 s")


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """How ``attnimp simulate`` records the traffic (``vehicles.parquet``).

    method: "fcd" (SUMO writes its own floating-car data to Parquet while it runs, converted after the
        run: the fastest faithful option, its values equal libsumo's polled ones to float32 precision) or
        "poll" (libsumo polls seven values of every vehicle every step; slower, kept as the reference).
    teleport_margin [s]: around a teleport (a stuck vehicle jumping ahead), the vehicle's rows from this
        long before the jump starts to this long after it ends get ``valid = False``.
    compression: Parquet compression of vehicles.parquet (and of SUMO's intermediate FCD file).
    """

    method: str = "fcd"
    teleport_margin: float = 1.0
    compression: str = "zstd"

    def __post_init__(self) -> None:
        if self.method not in ("fcd", "poll"):
            raise ValueError(f"record.method: expected 'fcd' or 'poll', got {self.method!r}")
        if self.teleport_margin < 0:
            raise ValueError(f"record.teleport_margin: expected >= 0 s, got {self.teleport_margin}")
        if self.compression not in ("zstd", "snappy", "lz4", "gzip", "uncompressed"):
            raise ValueError(f"record.compression: expected zstd, snappy, lz4, gzip or uncompressed, got {self.compression!r}")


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


@dataclasses.dataclass(frozen=True)
class CosimConfig:
    """Settings of ``attnimp cosim`` (section ``[cosim]``).

    scorer: the scores column whose ranks choose the deletions (``rank_<scorer>`` of scores.parquet).
    top_k: the k most important agents are deleted each alone and together.
    bottom_k: also delete the k lowest ranked together (a contrast).
    threads: torch CPU threads of the scorer process.
    reply_timeout [s]: the simulation, done stepping, waits at most this long for a reply of the scorer
        or a holder before the run is stopped.
    branch_workers: holders branching at the same time (0 = the number of cores); the others wait,
        paused, so branches do not crowd out the stepping simulation.
    save_scenes: also write the live scenes of each branch point as a dataset shard
        (``scene_shards/<scenario>-s<seed>-k<step>.npz``, ``shards.load_shard`` reads it).
    """

    scorer: str = "attention_last"
    top_k: int = 3
    bottom_k: bool = True
    threads: int = 1
    reply_timeout: float = 900.0
    branch_workers: int = 0
    save_scenes: bool = False

    def __post_init__(self) -> None:
        if self.top_k < 1:
            raise ValueError(f"cosim.top_k: expected >= 1, got {self.top_k}")
        if self.threads < 0 or self.branch_workers < 0 or self.reply_timeout <= 0:
            raise ValueError("cosim.threads and cosim.branch_workers must be >= 0, cosim.reply_timeout > 0 s")
        if not self.scorer or not self.scorer.replace("_", "").isalnum():
            raise ValueError(f"cosim.scorer: expected a scorer name such as attention_last, got {self.scorer!r}")


@dataclasses.dataclass(frozen=True)
class ScenarioEntry:
    """One scenario of a study: a ``[[study.scenario]]`` table of a study TOML (beside or instead of the
    generated suite). Checked here for its own values; the files it names are checked by
    ``attnimp_sumo.pipeline.check_scenarios`` before any stage runs.

    name: the scenario's name in the study: its folder ``scenarios/<name>``, its run folders
        ``runs/<name>`` (``runs/<name>-s<seed>`` with several seeds), the ``scenario`` of its scenes, and
        its population in the report and in ``analysis.study.open_study``. Letters, digits, ``.``, ``_``,
        ``-``, starting with a letter or digit; not ``suite``, and not starting with a generated family's
        name (``grid``, ``spider``, ``rand``, ``arterial``: the report would file it under that family).
    path: a SUMO config (a ``.sumocfg``: imported with ``attnimp scenarios import``), a scenario folder
        (``scenario.toml`` + ``scenario.sumocfg``, of ``attnimp scenarios generate`` or ``import``: copied
        as it is), or ``builtin:<name>`` (a scenario shipped in ``sumo_scenarios/data``, e.g.
        ``builtin:bologna-pasubio``). A relative path is relative to the study TOML's folder.
    begin, end [s]: the stretch simulated (default: the config's own, or the scenario folder's).
    seeds: one run per seed (``seed = N`` is short for ``seeds = [N]``; default ``[study] seed``).
    split: train | val | test, recorded in the scenario folder and so in every scene's ``split``: with
        ``--train`` the model is fitted on the train split and validated on val; scores, counterfactuals
        and the report cover every entry.
    """

    name: str = ""
    path: str = ""
    begin: float | None = None
    end: float | None = None
    seeds: tuple[int, ...] = ()
    seed: int | None = None
    split: str = "test"

    def __post_init__(self) -> None:
        import re

        where = f"study.scenario {self.name!r}"
        if self.name == "" or self.name is None:
            raise ValueError(f"study.scenario (path {self.path!r}): name: required (the scenario's name in the study)")
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", self.name):
            raise ValueError(f"study.scenario {self.name!r}: name: expected letters, digits, '.', '_' or '-' "
                             f"(starting with a letter or digit)")
        from sumo_scenarios.families import FAMILIES

        head = re.split(r"[-_]", self.name, maxsplit=1)[0]
        if head in FAMILIES or self.name == "suite":
            raise ValueError(f"{where}: name: {self.name!r} is taken by the generated scenarios (names starting "
                             f"with {sorted(FAMILIES)} or 'suite'); choose another")
        if not isinstance(self.path, str) or not self.path.strip():
            raise ValueError(f"{where}: path: expected a .sumocfg, a scenario folder or builtin:<name>")
        if self.split not in ("train", "val", "test"):
            raise ValueError(f"{where}: split: expected train, val or test, got {self.split!r}")
        for key in ("begin", "end"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0):
                raise ValueError(f"{where}: {key}: expected a time >= 0 s, got {v!r}")
        if self.begin is not None and self.end is not None and not self.end > self.begin:
            raise ValueError(f"{where}: end: expected a time after begin ({self.begin} s), got {self.end}")
        if self.seed is not None:
            if self.seeds:
                raise ValueError(f"{where}: give seed or seeds, not both")
            object.__setattr__(self, "seeds", (self.seed,))
            object.__setattr__(self, "seed", None)
        if not isinstance(self.seeds, tuple):
            raise ValueError(f"{where}: seeds: expected a list of integers, got {self.seeds!r}")
        for s in self.seeds:
            if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= 2**31 - 1:
                raise ValueError(f"{where}: seeds: expected integers in 0..{2**31 - 1} (SUMO's range), got {s!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"{where}: seeds: {list(self.seeds)} lists a seed twice")

    def runs(self) -> tuple[tuple[int, str], ...]:
        """(seed, run folder name) of every run: ``<name>`` with one seed, ``<name>-s<seed>`` with several."""
        if len(self.seeds) == 1:
            return ((self.seeds[0], self.name),)
        return tuple((s, f"{self.name}-s{s}") for s in self.seeds)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """What one study runs.

    suite_preset: the generated scenarios (``attnimp scenarios suite --preset``): "demo", "default" or "large"
        (the training suite of the shipped checkpoints; its test split is the held-out generated data);
        "" = no generated suite (a study of ``scenario`` entries only).
    splits: which splits of the suite are simulated and studied (the held-out ones by default); the
        ``scenario`` entries are always simulated, their own ``split`` goes into their scenes.
    pasubio: also import the embedded Bologna Pasubio scenario; pasubio_begin / pasubio_end [s] the
        stretch simulated (its demand starts at 0 s and the network fills over the first minutes). A
        shorthand for the entry ``{name = "bologna-pasubio", path = "builtin:bologna-pasubio", begin =
        pasubio_begin, end = pasubio_end, split = "test"}`` placed before ``scenario`` (see :meth:`entries`).
    seed: simulation seed of every run (of the suite, of Pasubio, and of entries without seeds).
    scenes_per_run: counterfactual scenes per run (the first N of its scenes.parquet; 0 = all).
    checkpoints: shipped checkpoint names (``attnimp_sumo/checkpoints/<name>.pt``) or paths; one scores
        table each.
    train_config: with ``--train``, the ``attnimp train`` config trained first instead of the checkpoints.
    workers: counterfactual worker processes, and how many independent single-core stages run at once
        (0 = the number of cores).
    bootstrap: bootstrap resamples of the report.
    readouts: what the score stages compute on the scenes the counterfactual stage does not judge (``attnimp
        score --readouts``; the judged ones get every read-out): "report" (default: attention, baselines and
        every single model-side removal, all the report reads of them), "paper" (attention, baselines and the
        paper's top-k removals only: Table 1's pooled row and Table 1 as ranks then cover the judged scenes),
        "all" (saliency and the supervised scorer on every scene too, as before the option existed).
    supervised: a supervised importance scorer (``attnimp train-scorer``: a shipped name such as
        "supervised", or a path; "" = none), added to the scores of the *first* checkpoint, the predictor it
        was trained with (``attnimp score --supervised``; another predictor is refused).
    shared_maps: allow held-out (val / test) runs on a map the study's own train runs or one of its
        checkpoints was trained on (default false: such a study is refused before anything runs, naming both
        runs, ``pipeline.check_networks``; true for a user who trains and tests on other seeds or hours of
        one city, whose report then measures unseen traffic on a seen map).
    external: external scorers / predictors (``attnimp_sumo.api``) named ``module:attribute`` or
        ``path/to/file.py:attribute`` (relative to the study TOML): the study then also exports itself
        (``attnimp export-av2`` into ``export/``), runs the shipped checkpoints (``attnimp predict-av2``) and each
        of these (``attnimp run-external``) on the export into ``external/``, and reports them all with
        ``--external`` (docs/av2.md). Needs ``[counterfactual] record_agents = true``.
    scenario: scenario entries (``[[study.scenario]]`` tables, :class:`ScenarioEntry`): a user's own
        ``.sumocfg`` or scenario folders, each imported into the study and simulated per seed. Entry
        names are unique (the Pasubio shorthand's ``bologna-pasubio`` included), and so are their run
        folder names.
    """

    suite_preset: str = "demo"
    splits: tuple[str, ...] = ("train", "val", "test")
    pasubio: bool = True
    pasubio_begin: float = 0.0
    pasubio_end: float = 420.0
    seed: int = 1
    scenes_per_run: int = 20
    checkpoints: tuple[str, ...] = ("lanegcn", "transformer")
    train_config: str = "demo"
    workers: int = 0
    bootstrap: int = 1000
    supervised: str = ""
    readouts: str = "report"
    external: tuple[str, ...] = ()
    shared_maps: bool = False
    scenario: tuple[ScenarioEntry, ...] = ()

    def __post_init__(self) -> None:
        bad_ext = [x for x in self.external if not isinstance(x, str) or ":" not in x.strip(":")]
        if bad_ext:
            raise ValueError(f"study.external: expected module:attribute or path/to/file.py:attribute, got {bad_ext[0]!r}")
        if self.pasubio_end <= self.pasubio_begin:
            raise ValueError("study.pasubio_end: expected a time after study.pasubio_begin")
        if self.scenes_per_run < 0 or self.workers < 0 or self.bootstrap < 10:
            raise ValueError("study: scenes_per_run and workers must be >= 0, bootstrap >= 10")
        if not self.checkpoints:
            raise ValueError("study.checkpoints: expected at least one checkpoint")
        if self.readouts not in ("paper", "report", "all"):
            raise ValueError(f"study.readouts: expected \"paper\", \"report\" or \"all\", got {self.readouts!r}")
        from sumo_scenarios.suites import PRESETS as SUITE_PRESETS

        if self.suite_preset and self.suite_preset not in SUITE_PRESETS:
            raise ValueError(f"study.suite_preset: expected one of {sorted(SUITE_PRESETS)} or \"\" (no suite), "
                             f"got {self.suite_preset!r}")
        bad = sorted(set(self.splits) - {"train", "val", "test"})
        if not self.splits or bad:
            raise ValueError(f"study.splits: expected some of ['test', 'train', 'val'], got {list(self.splits)}")
        object.__setattr__(self, "scenario", self._entries_of(self.scenario))
        if not self.suite_preset and not self.pasubio and not self.scenario:
            raise ValueError("study: nothing to simulate: give a suite_preset, pasubio = true or "
                             "[[study.scenario]] entries")
        seen: dict[str, str] = {}
        for e in self.entries():
            if e.name in seen:
                raise ValueError(f"study.scenario {e.name!r}: two entries have this name"
                                 + (" (pasubio = true already adds bologna-pasubio)" if e.name == "bologna-pasubio"
                                    and self.pasubio else ""))
            seen[e.name] = e.name
        runs: dict[str, str] = {}
        for e in self.entries():
            for _, run in e.runs():
                if run in runs and runs[run] != e.name:
                    raise ValueError(f"study.scenario {e.name!r}: its run folder runs/{run} is also the run "
                                     f"folder of entry {runs[run]!r}; rename one of them")
                runs[run] = e.name

    def _entries_of(self, value: Any) -> tuple[ScenarioEntry, ...]:
        if not isinstance(value, tuple | list):
            raise ValueError(f"study.scenario: expected [[study.scenario]] tables, got {type(value).__name__}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, dict):
                label = v.get("name") if isinstance(v.get("name"), str) and v.get("name") else f"#{i + 1}"
                v = from_dict(ScenarioEntry, v, f"study.scenario {label!r}")
            if not isinstance(v, ScenarioEntry):
                raise ValueError(f"study.scenario #{i + 1}: expected a table, got {type(v).__name__}")
            out.append(v if v.seeds else dataclasses.replace(v, seeds=(self.seed,)))
        return tuple(out)

    def entries(self) -> tuple[ScenarioEntry, ...]:
        """Every scenario entry of the study: the Pasubio shorthand's (when ``pasubio``) first, then
        ``scenario`` in order."""
        pasubio = (ScenarioEntry(name="bologna-pasubio", path="builtin:bologna-pasubio", begin=self.pasubio_begin,
                                 end=self.pasubio_end, seeds=(self.seed,), split="test"),) if self.pasubio else ()
        return pasubio + self.scenario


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


@dataclasses.dataclass(frozen=True)
class ReportConfig:
    """Settings of ``attnimp report`` (section ``[report]`` of a config file).

    bootstrap: resamples for every 95% interval (0 = no intervals).
    seed: seed of the bootstrap.
    block_seconds [s]: the bootstrap resamples blocks of scenes: the scenes of one run (scenario and seed)
        whose t0 falls in the same window of this many seconds (several egos per branch time and horizons
        that overlap make them dependent); 0 = every scene its own block.
    hierarchical: every resample first draws the runs (scenario and seed) with replacement, then the blocks
        within each drawn run (so the intervals carry the variance between runs); false = blocks only.
    attention: the layer aggregation used outside Table 3 ("attention_last" | "attention_max" |
        "attention_mean").
    headline_attention: the attention scorer the answer names (a scorer of the scores files: "rollout",
        "attention_mean", "attention_paper", ...), the one chosen on the val tier; "" = ``attention``. The
        others are reported as secondary.
    relevant_attention: normalised attention at or above which an agent counts as relevant (Table 2).
    placebo_quantile [%]: the noise floor is this percentile of the placebo branches' sim traj delta...
    min_floor [m]: ...but never below this (used alone when every placebo is 0 or there is none).
    cell [m]: side of the cells of the ego-frame maps; map_extent [m]: the maps cover +-this.
    gallery: number of scenes drawn in the gallery (half large effects, half small).
    """

    bootstrap: int = 1000
    seed: int = 0
    block_seconds: float = 30.0
    hierarchical: bool = True
    attention: str = "attention_last"
    headline_attention: str = ""
    relevant_attention: float = 0.1
    placebo_quantile: float = 99.0
    min_floor: float = 0.001
    cell: float = 4.0
    map_extent: float = 60.0
    gallery: int = 4

    def __post_init__(self) -> None:
        if self.bootstrap < 0:
            raise ValueError(f"report.bootstrap: expected >= 0 resamples, got {self.bootstrap}")
        if not self.block_seconds >= 0:
            raise ValueError(f"report.block_seconds: expected >= 0 s, got {self.block_seconds}")
        if self.attention not in ("attention_last", "attention_max", "attention_mean"):
            raise ValueError(f"report.attention: expected attention_last|attention_max|attention_mean, got {self.attention!r}")
        if self.headline_attention and not self.headline_attention.replace("_", "").isalnum():
            raise ValueError(f"report.headline_attention: expected a scorer name such as rollout, got "
                             f"{self.headline_attention!r}")
        if not (0 < self.placebo_quantile <= 100):
            raise ValueError(f"report.placebo_quantile: expected a percentile in (0, 100], got {self.placebo_quantile}")
        if self.min_floor <= 0 or self.cell <= 0 or self.map_extent <= 0:
            raise ValueError("report.min_floor, report.cell and report.map_extent must be > 0 m")
        if self.gallery < 0:
            raise ValueError(f"report.gallery: expected >= 0 scenes, got {self.gallery}")

    def noise_floor(self, placebo: Any) -> float:
        """The noise floor [m] of a run: max(``placebo_quantile`` of its placebo branches' finite sim traj deltas,
        ``min_floor``), or ``min_floor`` when there is none (the report's and ``attnimp evaluate``'s)."""
        import numpy as np

        p = np.asarray(placebo, dtype=np.float64)
        p = p[np.isfinite(p)]
        return max(float(np.percentile(p, self.placebo_quantile)), self.min_floor) if p.size else self.min_floor


# ------------------------------------------------------------------------------------- config sections

#: Every section name a config file of this project can hold: the dataclass sections, and the sections
#: that resolved config.toml files write for the record (``inputs``, the run's own inputs; ``dataset`` of
#: ``dataset build``; ``score`` of ``attnimp score``).
SECTIONS: dict[str, type | None] = {
    "sim": SimConfig, "horizon": HorizonConfig, "sampling": SamplingConfig, "scene": SceneConfig,
    "record": RecordConfig, "counterfactual": CounterfactualConfig, "runner": RunnerConfig,
    "model": ModelConfig, "train": TrainConfig, "importance": ImportanceConfig, "cosim": CosimConfig,
    "study": StudyConfig, "evaluate": EvaluateConfig, "report": ReportConfig,
    "inputs": None, "dataset": None, "score": None,
    # `attnimp train-scorer`: [supervised] (the MLP), [scene_scorer] (--kind scene; model.scene_scorer), and
    # the [train_scorer] record of its inputs in OUT/config.toml
    "supervised": None, "scene_scorer": None, "train_scorer": None,
}


def check_sections(data: dict[str, Any], path: str | Path | None, uses: tuple[str, ...] | list[str],
                   warn: Any = None) -> None:
    """The one rule for the sections of a ``--config`` file, the same in every subcommand.

    A section name the project does not know (a typo) is refused in one line naming the known ones. A
    known section the stage does not use (``uses``) is ignored, so the resolved ``config.toml`` of any
    stage can be passed to any other; ``warn`` (e.g. ``print`` to stderr) is told which were ignored.
    """
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown section(s) {unknown}; this stage reads {sorted(uses)} "
                         f"(known sections: {sorted(SECTIONS)})")
    ignored = sorted(set(data) - set(uses))
    if ignored and warn is not None:
        warn(f"{path}: section(s) {ignored} are not used by this stage and were ignored")
    for name in uses:  # a section that is not a table is refused here, not deep inside a stage
        if name in data and not isinstance(data[name], dict):
            raise ValueError(f"{path}: [{name}] must be a table, got {type(data[name]).__name__}")


def _stderr(line: str) -> None:
    import sys

    print(f"note: {line}", file=sys.stderr)


def read_config(path: str | Path | None, uses: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """A subcommand's ``--config`` (``{}`` without one), its sections checked by :func:`check_sections`."""
    data = read_toml(path) if path else {}
    check_sections(data, path, uses, _stderr)
    return data


# ------------------------------------------------------------------------ the one check of every value

def _value_error(where: str, want: str, value: Any) -> ValueError:
    return ValueError(f"{where}: expected {want}, got {value!r}")


def check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` checked against the field type ``hint`` (float, int, bool, str, tuple[X, ...], X | None,
    a config dataclass); a float must be finite (NaN and infinity are refused), an int must be an integer
    (3.5 is refused), a bool a bool. Returns the value, an int made float for a float field and a list
    made a tuple. One ValueError line naming ``where``."""
    import numbers
    import types
    import typing

    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_value(value, a, where)
            except ValueError as e:
                errors.append(e)
        raise errors[0]
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise _value_error(where, "a number", value)
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise _value_error(where, "a finite number", value)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise _value_error(where, "an integer", value)
        return int(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise _value_error(where, "true or false", value)
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _value_error(where, "a string", value)
        return value
    if origin is tuple:
        if not isinstance(value, tuple | list):
            raise _value_error(where, "a list", value)
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(check_value(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(value)
    return value  # a config dataclass (checked by its own __post_init__) or a type not checked here


_HINTS: dict[type, dict[str, Any]] = {}


def check_fields(cfg: Any, section: str) -> None:
    """Every field of config dataclass ``cfg`` through :func:`check_value` (values normalised in place)."""
    import typing

    cls = type(cfg)
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        new = check_value(v, _HINTS[cls].get(f.name, Any), f"{section}.{f.name}")
        if new is not v:
            object.__setattr__(cfg, f.name, new)


def checked(section: str) -> Any:
    """Class decorator (below ``@dataclasses.dataclass``): :func:`check_fields` runs before the class's own
    ``__post_init__`` range checks, so every value of every config is checked for type and finiteness in
    this one place, however the config is made (a TOML file, a command-line option, code)."""

    def wrap(cls: type[T]) -> type[T]:
        own = cls.__dict__.get("__post_init__")

        def __post_init__(self: Any) -> None:
            check_fields(self, section)
            if own is not None:
                own(self)

        cls.__post_init__ = __post_init__  # type: ignore[attr-defined]
        return cls

    return wrap


for _name, _cls in SECTIONS.items():
    if _cls is not None:
        checked(_name)(_cls)
checked("study.scenario")(ScenarioEntry)
