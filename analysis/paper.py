"""The paper's own numbers, for the report's "paper" columns.

C. Hazard, A. Bhagat, B. R. Buddharaju, Z. Liu, Y. Shao, L. Lu, S. Omari, H. Cui (Motional), "Importance
is in your attention: agent importance prediction for autonomous driving", CVPR 2022 workshop (arXiv
2204.09121): Tables 1-3, read from the paper's LaTeX source. Their
setting is not ours: 2,000 nuPlan validation samples of logged traffic, their LaneGCN with two A2A layers,
an 8 s horizon, importance from the last A2A layer unless said otherwise. The numbers are printed beside
ours to be compared by eye, never pooled with them.

R² definitions. Our R² columns are the R² of the least-squares line of the delta on the attention, which
for one predictor is the square of the Pearson r. The paper's Table 3 R² is that too (.524² = .275), but
its Table 1 R² is not (.477² = .228, it prints .128) and the paper does not say how it was computed: the
report shows the paper's Table 1 R² as printed and says so.
"""

from __future__ import annotations

CITATION = ("Hazard et al., \"Importance is in your attention: agent importance prediction for autonomous "
            "driving\", CVPR 2022 workshop (arXiv 2204.09121)")
SETTING = "2,000 nuPlan validation samples of logged traffic, LaneGCN with two A2A layers, 8 s horizon"

#: Table 1 by row (0, 1, 2 = remove the 1st, 2nd, 3rd most attended agent; 3 = remove all others):
#: Pearson and R² of the normalised attention with the pred traj delta and the pred error delta, as printed.
TABLE1: dict[int, dict[str, str]] = {
    0: {"traj_r": ".477", "traj_r2": ".128", "err_r": ".228", "err_r2": ".016"},
    1: {"traj_r": ".341", "traj_r2": ".073", "err_r": ".116", "err_r2": ".005"},
    2: {"traj_r": ".211", "traj_r2": ".028", "err_r": ".044", "err_r2": ".0008"},
    3: {"traj_r": ".200", "traj_r2": ".117", "err_r": ".040", "err_r2": ".014"},
}
R2_NOTE = ("ours is r², the R² of the least-squares line, and so is the paper's Table 3 R² (.524² = .275); the "
           "paper's Table 1 R² is shown as printed: it is not the square of its Pearson (.477² = .228, printed .128) "
           "and the paper does not define it")

#: Table 2: quantiles 0, 30, 50, 80, 90, 100 % over the samples, keyed by the report's Table 2 quantity
#: (see :data:`TABLE2_OF`).
TABLE2: dict[str, tuple[float, ...]] = {
    "highest attention": (0.003, 0.117, 0.165, 0.245, 0.307, 0.748),
    "relevant agents": (0, 1, 2, 3, 3, 7),
    "max attention shift": (0.003, 0.306, 0.371, 0.485, 0.553, 0.812),
    "angular delta": (0.0, 0.001, 0.002, 0.01, 0.044, 0.283),
}

#: Table 3: Pearson (R²) of the most attended agent's attention, by layer aggregation, with the pred traj delta.
TABLE3: dict[str, tuple[float, float]] = {"max": (0.524, 0.275), "mean": (0.498, 0.248), "last": (0.512, 0.262)}

def table1_cell(row: int, key: str) -> str:
    """A Table 1 value as printed (``.477``)."""
    return TABLE1[row][key]


def table2_cells(quantity: str) -> dict[str, str] | None:
    """The paper's quantiles of a report Table 2 quantity (by :data:`TABLE2_OF`), or None if it has none."""
    key = next((k for prefix, k in TABLE2_OF if quantity.startswith(prefix)), None)
    if key is None:
        return None
    return {f"q{q}": _fmt(v) for q, v in zip((0, 30, 50, 80, 90, 100), TABLE2[key], strict=True)}


def table3_cell(aggregation: str) -> str:
    r, r2 = TABLE3[aggregation]
    return f"{_fmt(r)} ({_fmt(r2)})"


#: (prefix of the report's Table 2 quantity, the paper's quantity); the model-side angular delta is the
#: paper's (it removed the agent in the model, not in a simulator).
TABLE2_OF = (("highest attention", "highest attention"), ("relevant agents", "relevant agents"),
             ("max attention shift", "max attention shift"),
             ("traj angular delta [rad], model-side", "angular delta"))


def _fmt(v: float) -> str:
    if float(v).is_integer():
        return str(int(v))
    return f"{v:g}".replace("0.", ".", 1)
