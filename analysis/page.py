"""The report's building blocks that its sections share: :class:`Section` (one section of the page), the
page's parts, and the noise floor with the sentence that defines it (:func:`noise_floor`). Apart from
:mod:`analysis.report` so that a section made elsewhere (:mod:`analysis.robustness`, :mod:`analysis.paired`)
imports them without importing the report that imports it."""

from __future__ import annotations

import dataclasses

import numpy as np

from analysis import tables as T
from attnimp_sumo.common.config import ReportConfig


def noise_floor(placebo: np.ndarray, cfg: ReportConfig) -> tuple[float, str]:
    """The run's placebo noise floor [m] and a sentence that defines it."""
    p = placebo[np.isfinite(placebo)]
    if p.size == 0:
        return cfg.min_floor, f"no placebo branch in the counterfactuals: the floor is {cfg.min_floor * 1000:g} mm"
    q = float(np.percentile(p, cfg.placebo_quantile))
    floor = cfg.noise_floor(p)
    return floor, (f"the noise floor is max({cfg.placebo_quantile:g}th percentile of the {p.size} placebo branches' "
                   f"sim traj delta = {q:.3g} m, {cfg.min_floor * 1000:g} mm) = {floor:.3g} m; "
                   f"{int((p > 0).sum())} of the placebos moved the ego at all")


@dataclasses.dataclass
class Section:
    """One section of the report: ``lead`` is the one sentence saying what it shows (first under the
    title), ``text`` the definitions; ``part`` groups the sections ("answer", "paper", "details");
    ``answer`` the generated sentences of the first screen (the answer section only)."""

    title: str
    text: str = ""
    tables: list[T.Table] = dataclasses.field(default_factory=list)
    figures: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (file name, caption)
    lead: str = ""
    part: str = "details"
    answer: list[str] = dataclasses.field(default_factory=list)
    layout: str = "figs"  # "figs" (one under the other) | "gallery" (side by side)


PARTS = {"truths": "Two ground truths",
         "paper": "The paper's tables and figures, reproduced and set against the simulation",
         "details": "Details"}
