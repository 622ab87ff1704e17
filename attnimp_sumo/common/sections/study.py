"""A study's config: ``[study]`` (:class:`StudyConfig`) and its ``[[study.scenario]]`` entries
(:class:`ScenarioEntry`: the rules a user's scenario entry must follow). No file I/O."""

from __future__ import annotations

import dataclasses
from typing import Any

from attnimp_sumo.common.sections.base import from_dict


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
    score_scenes: which scenes the score stages read: "all" (default: the model-side tables, Tables 1-3,
        cover every scene of the study) or "judged" (only the scenes the counterfactual stage re-simulates,
        ``attnimp score --scenes-file``: a study with many runs and a few judged scenes each scores a few
        percent of its scenes; the model-side tables then cover the judged scenes).
    supervised: a learned importance scorer (``attnimp train-scorer``: a shipped name such as "supervised"
        or "scene_scorer", or a path; "" = none), or a list of them, added to the scores of the *first*
        checkpoint (``attnimp score --supervised``, once per scorer): the MLP scorer reads that predictor's
        features, so it must be the predictor it was trained with (another is refused); the scene scorer
        carries its own trunk and goes with any.
    shared_maps: allow held-out (val / test) runs on a map the study's own train runs or one of its
        checkpoints was trained on (default false: such a study is refused before anything runs, naming both
        runs, ``pipeline.check_networks``; true for a user who trains and tests on other seeds or hours of
        one city, whose report then measures unseen traffic on a seen map).
    external: external scorers / predictors (``attnimp_sumo.api``) named ``module:attribute`` or
        ``path/to/file.py:attribute`` (relative to the study TOML): the study then also exports itself
        (``attnimp export-av2`` into ``export/``), runs the shipped checkpoints (``attnimp predict-av2``) and each
        of these (``attnimp run-external``) on the export into ``external/``, and reports them all with
        ``--external`` (docs/av2.md). Needs ``[counterfactual] record_agents = true``.
    robustness: export the study and predict its perturbation sets with the shipped checkpoints (``attnimp
        export-av2``, ``attnimp predict-av2 --kinds robustness``) even with no external model, so the report
        holds the robustness table (CausalAgents, exact) of the shipped predictors (default false; implied by
        ``external``). Needs ``[counterfactual] record_agents = true``.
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
    supervised: str | tuple[str, ...] = ""
    readouts: str = "report"
    score_scenes: str = "all"
    external: tuple[str, ...] = ()
    robustness: bool = False
    shared_maps: bool = False
    scenario: tuple[ScenarioEntry, ...] = ()

    @property
    def supervised_scorers(self) -> tuple[str, ...]:
        """``supervised`` as a tuple (one name, a list, or none for "")."""
        if isinstance(self.supervised, str):
            return (self.supervised,) if self.supervised else ()
        return tuple(self.supervised)

    @property
    def exports(self) -> bool:
        """Whether the study exports itself as Argoverse 2 and predicts it (``external`` or ``robustness``)."""
        return bool(self.external) or self.robustness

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
        names = self.supervised_scorers
        if any(not n for n in names) or len(set(names)) != len(names):
            raise ValueError(f"study.supervised: expected distinct non-empty names, got {list(names)}")
        if self.score_scenes not in ("all", "judged"):
            raise ValueError(f"study.score_scenes: expected \"all\" or \"judged\", got {self.score_scenes!r}")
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
