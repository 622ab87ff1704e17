"""Checkpoints side by side from their `attnimp evaluate` folders: the counterfactual metrics (``attnimp evaluate
--counterfactuals``) and the factual ones, as Markdown tables (``python -m analysis.ablation``). Reads files only.

    python -m analysis.ablation --cf NAME=EVAL_DIR ... [--factual NAME=EVAL_DIR ...] [--pasubio NAME=EVAL_DIR ...]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from attnimp_sumo.common import schemas


def _read(path: str, name: str) -> dict[str, Any]:
    p = Path(path) / name
    if not p.is_file():
        raise ValueError(f"{path}: no {name} (a folder written by `attnimp evaluate`"
                         f"{' --counterfactuals' if name == 'counterfactuals.json' else ''})")
    return json.loads(p.read_text())


def _pairs(items: list[str]) -> list[tuple[str, str]]:
    out = []
    for it in items:
        name, sep, path = it.rpartition("=")  # the last "=": a name may hold one, a path rarely
        if not sep or not name or not path:
            raise ValueError(f"{it!r}: expected NAME=EVAL_DIR")
        out.append((name, path))
    return out


def _f(x: Any, d: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def cf_table(runs: list[tuple[str, str]], population: str = "all", delta: str = "matched") -> str:
    """One row per checkpoint: leave-one-out counterfactual ADE1 / factual, minADE6 / minFDE6, Pearson raw and
    log10, per-scene Spearman, precision@1, AUROC of the ``delta`` kind; remove-all ADE ratio."""
    head = ("| checkpoint | deletions | cf ADE1 / factual ADE1 [m] | ratio | cf minADE6 / minFDE6 [m] | Pearson raw | "
            "Pearson log10 | Spearman / scene | precision@1 | AUROC | remove-all ratio |")
    lines = [head, "|" + "---|" * 11]
    for name, path in runs:
        res = _read(path, "counterfactuals.json")
        if population not in res:
            lines.append(f"| {name} | no {population} scene |" + " |" * 9)
            continue
        b = res[population]["branches"]
        lo, ra = b.get(schemas.LOO, {}), b.get(schemas.REMOVE_ALL, {})
        d = lo.get(delta, {})
        lines.append(
            f"| {name} | {lo.get('count', 0)} | {_f(lo.get('cf_ade1'), 2)} / {_f(lo.get('factual_ade1'), 2)} | "
            f"{_f(lo.get('cf_ade1_ratio'))} | {_f(lo.get('cf_min_ade6'), 2)} / {_f(lo.get('cf_min_fde6'), 2)} | "
            f"{_f(d.get('pearson_raw'))} | {_f(d.get('pearson_log10'))} | {_f(d.get('spearman_per_scene'))} | "
            f"{_f(d.get('precision_at_1'))} ({d.get('ranked_scenes', 0)}) | {_f(d.get('auroc'))} | "
            f"{_f(ra.get('cf_ade1_ratio'))} |")
    return "\n".join(lines)


def factual_table(runs: list[tuple[str, str]]) -> str:
    """One row per checkpoint: the ego's minADE6 / minFDE6 / ADE1 at 8 s and their share of constant velocity."""
    lines = ["| checkpoint | scenes | minADE6@8s | minFDE6@8s | ADE1@8s | minFDE6 / CV | ADE1 / CV | miss@8s |",
             "|" + "---|" * 8]
    for name, path in runs:
        m = _read(path, "metrics.json")
        e, cv = m["predictors"]["model"]["ego"]["8s"], m["predictors"].get("cv", {}).get("ego", {}).get("8s", {})
        r = {k: e[k] / cv[k] if cv.get(k) else math.nan for k in ("minFDE", "ADE1")}
        lines.append(f"| {name} | {m['scenes']} | {_f(e['minADE'])} | {_f(e['minFDE'])} | {_f(e['ADE1'])} | "
                     f"{_f(r['minFDE'])} | {_f(r['ADE1'])} | {_f(e['miss'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--cf", nargs="*", default=[], metavar="NAME=EVAL_DIR",
                   help="folders of `attnimp evaluate --counterfactuals`")
    p.add_argument("--factual", nargs="*", default=[], metavar="NAME=EVAL_DIR", help="folders of `attnimp evaluate`")
    p.add_argument("--delta", default="matched", choices=("top", "matched", "weighted"),
                   help="the model-side delta of the correlation columns")
    args = p.parse_args(argv)
    try:
        out = []
        if args.cf:
            runs = _pairs(args.cf)
            pops = sorted({k for _, d in runs for k, v in _read(d, "counterfactuals.json").items()
                           if isinstance(v, dict) and "branches" in v})
            for pop in ["all", *[q for q in pops if q != "all"]]:
                out += [f"### Counterfactual metrics: {pop} ({args.delta} delta)", "", cf_table(runs, pop, args.delta), ""]
        if args.factual:
            out += ["### Factual metrics (ego)", "", factual_table(_pairs(args.factual)), ""]
    except ValueError as e:
        print(f"python -m analysis.ablation: error: {e}", file=sys.stderr)
        return 2
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
