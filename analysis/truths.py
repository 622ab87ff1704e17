"""Two ground truths side by side: the report's own and a second report's (files only).

The paper-scale study has two simulated truths (docs/DESIGN.md, "Two truths"): the headline with
deterministic drivers (sigma = 0: every simulated delta is caused by car following, lane changes or right
of way) and a second one with SUMO's default driver noise (closer to how SUMO is usually run, but a
deletion re-deals the noise draws of every vehicle on its lane). They are two simulations of the same
scenarios, so their scenes differ; what is compared is the study's *result*: each scorer's precision@1 and
Spearman per population, which scorer comes first, how sparse each truth is and how often the placebo
deletion (a vehicle too far away to matter) moved the ego.

The second truth is read from another report's folder (its ``tables/*.csv`` and ``config.toml``), so the
comparison needs no second pass over the raw tables.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import pandas as pd

from analysis import tables as T
from analysis.stats import Stat

HEADLINE_CSV = "headline.csv"


def truth_label(cf_dirs: list[str] | tuple[str, ...]) -> str:
    """"deterministic drivers" / "driver noise (SUMO's default sigma)" from the counterfactual folders'
    config.toml ([sim] deterministic_drivers), "mixed" when they disagree, "unknown" when none says."""
    seen = set()
    for d in cf_dirs:
        cfg = Path(d) / "config.toml"
        if cfg.is_file():
            sim = tomllib.loads(cfg.read_text()).get("sim", {})
            seen.add(bool(sim.get("deterministic_drivers", False)))
    if not seen:
        return "unknown"
    if len(seen) > 1:
        return "mixed"
    return "deterministic drivers" if seen.pop() else "driver noise (SUMO's default sigma)"


def pinned_note(cf_dirs: list[str] | tuple[str, ...]) -> str:
    """One sentence listing the randomness sources the counterfactual folders pinned (their summary.json
    ``randomness.pinned``), per distinct list; "" when no folder records one."""
    lists: dict[tuple[str, ...], list[str]] = {}
    for d in cf_dirs:
        f = Path(d) / "summary.json"
        try:
            pinned = json.loads(f.read_text())["randomness"]["pinned"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if isinstance(pinned, list) and pinned:
            lists.setdefault(tuple(str(p) for p in pinned), []).append(Path(d).name)
    if not lists:
        return ""
    if len(lists) == 1:
        return "Randomness pinned in every branch (counterfactuals' summary.json): " + "; ".join(next(iter(lists))) + "."
    return " ".join(f"Randomness pinned in {', '.join(names)}: " + "; ".join(p) + "." for p, names in lists.items())


def read_second_truth(report_dir: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, str]:
    """(headline rows, sparsity rows, truth label) of a report folder; one ValueError line when it is no
    report folder."""
    d = Path(report_dir)
    head, spars = d / "tables" / HEADLINE_CSV, d / "tables" / "sim_sparsity.csv"
    if not head.is_file() or not spars.is_file():
        raise ValueError(f"{d}: no report folder (tables/{HEADLINE_CSV} and tables/sim_sparsity.csv missing); "
                         "give the folder `attnimp report --out` wrote")
    cfg = d / "config.toml"
    cf_dirs = tomllib.loads(cfg.read_text()).get("inputs", {}).get("counterfactuals", []) if cfg.is_file() else []
    return pd.read_csv(head), pd.read_csv(spars), truth_label(cf_dirs)


def _stat(row: pd.Series | dict, col: str) -> Stat:
    v = row.get(col)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return Stat.na(str(row.get(f"{col} note") or "undefined"))
    lo, hi = row.get(f"{col} lo"), row.get(f"{col} hi")
    n = row.get(f"{col} n_scenes")
    return Stat(float(v), _num(lo), _num(hi), int(n) if n is not None and not pd.isna(n) else 0)


def _num(x: object) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)  # type: ignore[arg-type]


def _frame(rows: list[dict]) -> pd.DataFrame:
    return T.Table("x", "", list(rows[0].keys()) if rows else [], rows).to_frame() if rows else pd.DataFrame()


def compare(headline_rows: list[dict], sparsity_rows: list[dict], label: str, other: tuple[pd.DataFrame, pd.DataFrame, str]
            ) -> tuple[list[dict], list[dict], list[str]]:
    """(per population and scorer: both truths' precision@1 and Spearman; the sparsity rows of both; the
    sentences saying how the conclusions differ)."""
    mine = _frame(headline_rows)
    theirs, their_sparsity, their_label = other
    if their_label == label:  # two reports of the same kind of truth: tell them apart by where they come from
        label, their_label = f"{label}, this report", f"{their_label}, second report"
    rows = []
    key = ["population", "scorer"]
    merged = mine.merge(theirs, on=key, how="outer", suffixes=("", " [2]"))
    for _, r in merged.iterrows():
        a = {c.removesuffix(""): r[c] for c in merged.columns if not c.endswith(" [2]")}
        b = {c.removesuffix(" [2]"): r[c] for c in merged.columns if c.endswith(" [2]")}
        rows.append({"population": r["population"], "scorer": r["scorer"],
                     f"precision@1 ({label})": _stat(a, "precision@1"),
                     f"precision@1 ({their_label})": _stat(b, "precision@1"),
                     f"Spearman ({label})": _stat(a, "Spearman"),
                     f"Spearman ({their_label})": _stat(b, "Spearman")})
    spars = []
    other_sp = dict(zip(map(_quantity_key, their_sparsity["quantity"]),
                        zip(their_sparsity["value"], their_sparsity["count"], strict=True), strict=True))
    for s in sparsity_rows:
        v2, c2 = other_sp.get(_quantity_key(s["quantity"]), (None, ""))
        spars.append({"quantity": s["quantity"], label: s["value"], f"{label}: count": s["count"],
                      their_label: None if v2 is None or pd.isna(v2) else float(v2), f"{their_label}: count": c2})
    return rows, spars, _sentences(rows, label, their_label)


def _quantity_key(q: str) -> str:
    """A sparsity quantity without its numbers in brackets (each truth has its own noise floor)."""
    return re.sub(r" \([0-9.e+-]+ m\)", "", str(q))


def _best(rows: list[dict], pop: str, col: str) -> tuple[str, Stat] | None:
    cands = [(r["scorer"], r[col]) for r in rows if r["population"] == pop and r["scorer"] != T.RANDOM and r[col].ok]
    return max(cands, key=lambda x: x[1].value) if cands else None


def _sentences(rows: list[dict], label: str, their_label: str) -> list[str]:
    out = []
    ca, cb = f"precision@1 ({label})", f"precision@1 ({their_label})"
    for pop in dict.fromkeys(r["population"] for r in rows):
        a = _best(rows, pop, ca)
        b = _best(rows, pop, cb)
        if a is None or b is None:
            continue
        there = next((r[cb] for r in rows if r["population"] == pop and r["scorer"] == a[0]), None)
        tail = (f"; {a[0]} gets {there.value:.2f} there" if a[0] != b[0] and there is not None and there.ok else "")
        out.append(f"{pop}: the best precision@1 is {a[0]}'s ({a[1].value:.2f}) under {label}, {b[0]}'s "
                   f"({b[1].value:.2f}) under {their_label}{tail}.")
    return out
