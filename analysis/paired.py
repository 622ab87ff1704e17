"""Two scores files of the same scenes against one simulation truth, scorer by scorer, as paired differences:
does model B rank the vehicles that matter better than model A? (``python -m analysis.paired``)

For each scorer column both files hold (attention, rollout, the model's own deletion effect, ...), the
report's per-scene metrics (Spearman, NDCG@3, precision@1 against the sim traj delta, deltas at or below the
placebo noise floor counted as 0: ``analysis.tables.per_scene_metrics``) are computed for A and for B on the
scenes where both are defined, and the mean of B - A per scene is bootstrapped over the report's blocks of
scenes (``[report] block_seconds``), so the interval is that of the difference, not of two separate means.
Reads files only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis.load import load_inputs
from analysis.page import noise_floor
from analysis.tables import per_scene_metrics
from attnimp_sumo.common.config import ReportConfig

SCORERS = ("score_attention_last", "score_attention_mean", "score_rollout", "score_model_loo", "pred_traj_delta",
           "pred_traj_delta_matched", "pred_traj_delta_weighted")
METRICS = (("p_at_1", "precision@1"), ("spearman", "Spearman"), ("ndcg3", "NDCG@3"))


def compare(cf_dirs: list[str], scores_a: str, scores_b: str, scorers: tuple[str, ...] = SCORERS,
            cfg: ReportConfig | None = None) -> pd.DataFrame:
    """One row per (scorer, metric): A's and B's mean and B - A with its block-bootstrap interval, and the
    number of scenes compared (both defined)."""
    cfg = cfg or ReportConfig()
    a, b = load_inputs([scores_a], cf_dirs), load_inputs([scores_b], cf_dirs)
    floor, _ = noise_floor(a.placebo, cfg)
    rows = []
    for col in scorers:
        if col not in a.agents or col not in b.agents or not (np.isfinite(a.agents[col].to_numpy(float)).any()
                                                               and np.isfinite(b.agents[col].to_numpy(float)).any()):
            continue
        ma = per_scene_metrics(a.agents, [col], floor)[col]
        mb = per_scene_metrics(b.agents, [col], floor)[col]
        both = ma.index.intersection(mb.index)
        for key, name in METRICS:
            va, vb = ma.loc[both, key].to_numpy(float), mb.loc[both, key].to_numpy(float)
            ok = np.isfinite(va) & np.isfinite(vb)
            ids = both.to_numpy()[ok]
            rng = st.Resampler(cfg.seed, cfg.block_seconds, cfg.hierarchical)
            d = st.mean_over_scenes(vb[ok] - va[ok], cfg.bootstrap, rng, name, ids)
            rows.append({"scorer": col.removeprefix("score_"), "metric": name,
                         "A": float(va[ok].mean()) if ok.any() else np.nan,
                         "B": float(vb[ok].mean()) if ok.any() else np.nan, "B - A": d.fmt(3), "B - A low": d.lo, "B - A high": d.hi,
                         "scenes": int(ok.sum())})
    return pd.DataFrame(rows)


def markdown(df: pd.DataFrame) -> str:
    """A GitHub table of ``df`` (floats to 3 decimals)."""
    cells = [[f"{v:.3f}" if isinstance(v, float) else str(v) for v in row] for row in df.itertuples(index=False)]
    head = "| " + " | ".join(df.columns) + " |"
    return "\n".join([head, "|" + "---|" * len(df.columns), *("| " + " | ".join(c) + " |" for c in cells)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m analysis.paired", description=__doc__.split("\n\n")[0])
    p.add_argument("--counterfactuals", nargs="+", required=True, metavar="CF_DIR")
    p.add_argument("--a", required=True, metavar="SCORES", help="scores.parquet of model A (the reference)")
    p.add_argument("--b", required=True, metavar="SCORES", help="scores.parquet of model B, same scenes")
    p.add_argument("--label-a", default="A")
    p.add_argument("--label-b", default="B")
    p.add_argument("--out", metavar="FILE.csv", help="also write the table as CSV")
    args = p.parse_args(argv)
    try:
        df = compare(args.counterfactuals, args.a, args.b)
    except ValueError as e:
        print(f"python -m analysis.paired: error: {e}", file=sys.stderr)
        return 2
    if df.empty:
        print("python -m analysis.paired: error: the two scores files share no scorer column", file=sys.stderr)
        return 2
    show = df.rename(columns={"A": args.label_a, "B": args.label_b,
                              "B - A": f"{args.label_b} - {args.label_a} [95% CI]"})
    print(markdown(show.drop(columns=["B - A low", "B - A high"])))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        show.to_csv(args.out, index=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
