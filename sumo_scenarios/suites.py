"""Suites: many generated scenarios with train / val / test splits, listed in ``suite.toml``.

Presets:
- ``default``: every family x seeds 1-6; per family seeds 1-4 are train, 5 val, 6 test (so every family
  is in every split, and test scenarios are unseen seeds), at the default end.
- ``demo``: one scenario per family, short end; split by family: grid and rand train (seed 1), spider
  val (seed 1), arterial test (seed 7: arterial-s1 is a training map of the fine-tuned checkpoints and
  the supervised scorer, so it cannot be a held-out run; a small end-to-end run still has all three splits).
- ``large``: the training suite. Every family x the densities medium, heavy and dense (:data:`LARGE_DENSITIES`),
  end 600 s; per family and density 15 train, 2 val and 2 test seeds (228 scenarios: 180 train, about
  38,900 train scenes at the default sampling of 216 per run). Every (family, density) has seeds of its
  own, so a family's seeds never repeat across densities or splits: train seeds 101-145, val 201-206,
  test 301-306 per family, in blocks of the densities' order (medium 101-115, heavy 116-130, dense
  131-145; val medium 201-202, heavy 203-204, dense 205-206; test likewise 301-306). None of these is a
  seed of ``default`` (1-6). Imported scenarios (Bologna Pasubio) are in no generated suite.
- ``benchmark``: the three tiers of the benchmark (docs/DESIGN.md, "The benchmark protocol"). Train and
  val exactly as ``large`` (the same 180 train and 24 val scenarios); test: per family and density 3 seeds
  of their own (401-409 per family: 9 runs per family, 36 in all) that no choice ever saw (``large``'s
  test seeds 301-306 were read for choices, so they are spent). Every family's network depends on the
  seed, and ``sumo_scenarios/networks.json`` records every entry's network hash: the tiers share none.

An entry's ``density`` (None: the preset's) is its own; the folder of such an entry is named like the
scenario (``grid-s131-dense``), the others ``<family>-s<seed>`` as before.

``suite.toml``::

    [suite]      preset, density (the preset's; "mixed" when entries carry their own), end [s], sumo_version
    [[scenario]] name, family, seed, split, dir (relative to the suite folder); density when the entry has its own
    [measure], [[measured]]  written later by ``attnimp scenarios measure`` (attnimp_sumo.sim.suite_runs)
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import tomli_w

from . import _sumo
from .demand import DENSITIES
from .families import FAMILIES
from .folder import SPLITS, StagingDir, read_manifest
from .generate import generate, scenario_name

SUITE_FILE = "suite.toml"


@dataclasses.dataclass(frozen=True)
class SuiteEntry:
    """One scenario of a preset; ``density`` None means the preset's (or the ``--density`` override)."""

    family: str
    seed: int
    split: str
    density: str | None = None


@dataclasses.dataclass(frozen=True)
class Preset:
    """A suite recipe: entries, simulation end [s] of every scenario, density level."""

    entries: tuple[SuiteEntry, ...]
    end: float
    density: str = "medium"


def _default_entries(families: Sequence[str], seeds: Sequence[int]) -> tuple[SuiteEntry, ...]:
    """Per family: the last seed is test, the one before val, the rest train."""
    seeds = sorted(seeds)
    out = []
    for fam in families:
        for i, s in enumerate(seeds):
            split = "test" if i == len(seeds) - 1 else "val" if i == len(seeds) - 2 else "train"
            out.append(SuiteEntry(fam, s, split if len(seeds) >= 3 else "train"))
    return tuple(out)


#: The densities of the ``large`` preset, in the order of their seed blocks.
LARGE_DENSITIES = ("medium", "heavy", "dense")


def _mixed_entries(families: Sequence[str], densities: Sequence[str], per_split: dict[str, int],
                   first_seed: dict[str, int]) -> tuple[SuiteEntry, ...]:
    """Per family, split and density, ``per_split[split]`` consecutive seeds; a split's seeds start at
    ``first_seed[split]`` and run through the densities in order, so no (family, seed) pair repeats."""
    out = []
    for fam in families:
        for split, n in per_split.items():
            seed = first_seed[split]
            for dens in densities:
                for _ in range(n):
                    out.append(SuiteEntry(fam, seed, split, dens))
                    seed += 1
    return tuple(out)


PRESETS: dict[str, Preset] = {
    "default": Preset(_default_entries(tuple(FAMILIES), range(1, 7)), end=600.0),
    "demo": Preset((SuiteEntry("grid", 1, "train"), SuiteEntry("rand", 1, "train"),
                    SuiteEntry("spider", 1, "val"), SuiteEntry("arterial", 7, "test")), end=300.0),
    "large": Preset(_mixed_entries(tuple(FAMILIES), LARGE_DENSITIES, {"train": 15, "val": 2, "test": 2},
                                   {"train": 101, "val": 201, "test": 301}), end=600.0),
    "benchmark": Preset(_mixed_entries(tuple(FAMILIES), LARGE_DENSITIES, {"train": 15, "val": 2, "test": 3},
                                       {"train": 101, "val": 201, "test": 401}), end=600.0),
}


def _folder_name(e: SuiteEntry) -> str:
    if e.density is None:
        return f"{e.family}-s{e.seed}"
    return scenario_name(e.family, e.seed, e.density, FAMILIES[e.family].defaults(e.density))


def suite(out_dir: str | Path, preset: str = "default", *, end: float | None = None,
          density: str | None = None, splits: Sequence[str] | None = None, workers: int = 1,
          progress: bool = False) -> Path:
    """Generate the scenarios of ``preset`` into ``out_dir/<name>/`` and write ``out_dir/suite.toml``.

    end [s] / density override the preset's (a density override is refused for a preset whose entries
    carry their own densities, such as ``large``). splits: only the entries of these splits (None: all;
    a study of the test tier needs no training map). workers: scenarios generated at a time (SUMO's
    tools run as subprocesses, so threads suffice). The folder appears only when complete.
    """
    if preset not in PRESETS:
        raise ValueError(f"--preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    pre = PRESETS[preset]
    entries = pre.entries
    if splits is not None:
        unknown = sorted(set(splits) - set(SPLITS))
        if unknown or not splits:
            raise ValueError(f"--splits: expected some of train, val, test, got {', '.join(splits) or 'none'}")
        entries = tuple(e for e in entries if e.split in set(splits))
        if not entries:
            raise ValueError(f"--splits: preset {preset!r} has no scenario in {', '.join(splits)}")
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise ValueError(f"--workers: expected an integer >= 1, got {workers!r}")
    end = float(pre.end if end is None else end)
    own = sorted({e.density for e in pre.entries if e.density is not None})
    if density is not None and own:
        raise ValueError(f"--density: preset {preset!r} mixes its own densities ({', '.join(own)}); "
                         f"it cannot be overridden")
    density = pre.density if density is None else density
    for d in [density, *own]:
        if d not in DENSITIES:
            raise ValueError(f"--density: expected one of {list(DENSITIES)}, got {d!r}")
    rows = []
    out = Path(out_dir).absolute()
    # Each scenario is generated (atomically) into a parts folder beside the suite first, so a killed run
    # resumes with the scenarios it finished; the suite folder itself appears only when complete.
    parts = out.parent / f".{out.name}.parts"
    with StagingDir(out_dir) as tmp:
        parts.mkdir(parents=True, exist_ok=True)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(entries), desc="scenarios", unit="scn", file=sys.stderr)

        def make(e: SuiteEntry) -> SuiteEntry:
            d = parts / _folder_name(e)
            if not _complete_part(d, e, end, e.density or density):
                shutil.rmtree(d, ignore_errors=True)
                generate(e.family, e.seed, d, e.density or density, end=end, split=e.split)
            return e

        with ThreadPoolExecutor(max_workers=workers) as pool:
            # in the preset's order whatever finishes first: suite.toml lists the entries as the preset does
            for e in pool.map(make, entries):
                folder_name = _folder_name(e)
                name = read_manifest(parts / folder_name)["scenario"]["name"]
                row = {"name": name, "family": e.family, "seed": e.seed, "split": e.split, "dir": folder_name}
                if e.density is not None:
                    row["density"] = e.density
                rows.append(row)
                if bar is not None:
                    bar.set_postfix_str(name)
                    bar.update(1)
        if bar is not None:
            bar.close()
        for r in rows:
            os.replace(parts / r["dir"], tmp / r["dir"])
        head: dict = {"suite": {"preset": preset, "density": "mixed" if own else density, "end": end,
                                "sumo_version": _sumo.sumo_version()}}
        if splits is not None:
            head["suite"]["splits"] = [s for s in SPLITS if s in set(splits)]
        text = tomli_w.dumps(head) + "".join(f"\n[[scenario]]\n{tomli_w.dumps(r)}" for r in rows)
        (tmp / SUITE_FILE).write_text(text, encoding="utf-8")
    shutil.rmtree(parts, ignore_errors=True)
    return Path(out_dir)


def _complete_part(d: Path, e: SuiteEntry, end: float, density: str) -> bool:
    """Whether ``d`` is a finished scenario folder of entry ``e`` (from a killed earlier run)."""
    try:
        data = read_manifest(d)
    except (OSError, ValueError):
        return False
    sc, params = data["scenario"], data.get("params", {})
    return (sc.get("family"), sc.get("seed"), sc.get("split"), sc.get("end"), params.get("density")) == (
        e.family, e.seed, e.split, end, density)


def read_suite(folder: str | Path) -> list[dict]:
    """The ``[[scenario]]`` rows of a suite folder, each with ``path`` (absolute scenario folder) added."""
    import tomllib

    p = Path(folder) / SUITE_FILE
    if not p.is_file():
        raise ValueError(f"{p}: not a suite folder (no {SUITE_FILE})")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    rows = data.get("scenario", [])
    for r in rows:
        r["path"] = str((Path(folder) / r["dir"]).absolute())
    return rows
