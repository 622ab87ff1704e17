"""The simulation's config sections: ``[sim]``, ``[horizon]``, ``[sampling]``, ``[scene]``, ``[record]``,
``[counterfactual]``, ``[runner]``, ``[cosim]``. No file I/O."""

from __future__ import annotations

import dataclasses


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
