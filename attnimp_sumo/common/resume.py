"""The one rule of a resumable ``--out``: a folder resumes only the run whose config it recorded.

Every stage that resumes (``attnimp counterfactual`` and ``cosim`` through ``sim.runner.out_folder``,
``attnimp train-scorer``, a suite's runs) records what makes its results in the folder (``config.toml``,
``run.toml``) and, when the folder exists, compares that record with this run's: equal resumes, different
is refused in one line naming the file, the first section that differs and its keys
(:func:`check_same_config`). A study (``attnimp demo`` / ``experiment``) goes further, per stage: a change
that reaches only stages not run yet, or the report, resumes (``pipeline._resumable_change``). What counts (which sections, defaults
of keys a later version added) is the caller's normalisation of both sides. No torch, no libsumo.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any


def differences(old: Mapping[str, Any], new: Mapping[str, Any], sections: Iterable[str] | None = None
                ) -> tuple[str, list[str]] | None:
    """The first section (of ``sections``, else of both records in order) whose values differ, and the sorted
    keys that differ in it; None when the records agree."""
    for sec in (sections if sections is not None else list(dict.fromkeys([*new, *old]))):
        a, b = old.get(sec), new.get(sec)
        if a == b:
            continue
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            return sec, sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        return sec, []
    return None


def check_same_config(record: str | Path, old: Mapping[str, Any], new: Mapping[str, Any], what: str,
                      sections: Iterable[str] | None = None, hint: str = "use another --out") -> None:
    """Refuse (one ValueError line) to resume into the folder of ``record`` when its recorded config ``old``
    differs from this run's ``new``: "RECORD: holds WHAT of another config ([section] differs: keys); HINT"."""
    diff = differences(old, new, sections)
    if diff is not None:
        sec, keys = diff
        raise ValueError(f"{record}: holds {what} of another config ([{sec}] differs{': ' + ', '.join(keys) if keys else ''}); "
                         f"{hint}")
