"""Table 1 explained: how far each difference of protocol moves our pooled Pearson towards the paper's.

The paper's Table 1, k = 1: the Pearson, pooled over scenes, of the normalised attention of each scene's most
attended agent with the model's own pred traj delta when that agent is deleted (its top-mode prediction
before vs after). Ours comes out several times weaker. Each row of :func:`explain` changes *one* thing
against "ours" and measures the Pearson again, with the report's (hierarchical) bootstrap interval:

- ``per-scene normalisation``: both sides divided by their scene's mean over its agents (the top agent's
  attention by the mean attention of the scene's agents, its delta by the mean delta of every single
  deletion of the scene), which removes the scale differences between scenes;
- ``log scale``: log10 of both sides (deltas clipped at 0.1 mm), against the heavy tails;
- ``without the self-edge``: the attention renormalised over the other agents only (γ̂ / (1 − self share),
  per layer, then aggregated as the report's attention), so that an ego that attends to itself does not
  shrink every other agent's share;
- ``relevant scenes``: only scenes whose top agent's attention share is above ``[report] relevant_attention``
  (0.1: the paper's "relevant agents");
- ``density``: per band of scene density (other agents within 50 m of the ego at t0);
- ``relation``: per relation class of the removed agent (``relation``, from the map);
- ``effect above the floor``: only scenes where the removed agent's own simulated deletion moved the ego
  above the noise floor;
- ``all that moved it up``: the transforms and the relevant-scenes restriction that raised the Pearson,
  together (the effect-above-the-floor restriction is a sim-side one, measured alone only).

:func:`conclusion` writes the paragraph from these numbers: which factors close at least half the gap to
the paper's .477, which move it by less, and which move it away.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis import paper
from analysis import stats as st
from analysis.stats import Stat

COLUMNS = ["A2A", "factor", "scenes", "Pearson vs pred traj delta (top mode)", "change vs ours",
           "share of the gap to the paper closed"]
DENSITY_BANDS = ((0, 5), (6, 10), (11, 20), (21, 10_000))  # other agents within DENSITY_RADIUS
DENSITY_RADIUS = 50.0  # [m]
MIN_DELTA = 1e-4  # [m] log-scale clip
TRANSFORMS = ("per-scene normalisation of both sides", "log scale", "without the self-edge in the normaliser")
RESTRICTIONS = ("relevant scenes", "effect above the floor")
MIN_NAMED = 20  # scenes: a row on fewer is in the table but not named in the conclusion


def paper_value() -> float:
    return float(paper.table1_cell(0, "traj_r"))


def _no_self(agents: pd.DataFrame, attention: str) -> np.ndarray | None:
    """The attention renormalised without the self-edge, per layer, aggregated as ``attention``; None when the
    scores files hold no self share."""
    layers = sorted(int(c.removeprefix("gamma_l")) for c in agents.columns if c.startswith("gamma_l"))
    if not layers or any(f"self_share_l{k}" not in agents for k in layers):
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.stack([agents[f"gamma_l{k}"].to_numpy(float) / (1.0 - agents[f"self_share_l{k}"].to_numpy(float))
                        for k in layers])
    how = attention.removeprefix("attention_")
    return {"last": per[-1], "max": per.max(axis=0), "mean": per.mean(axis=0)}.get(how, per[-1])


def _top(agents: pd.DataFrame, attention: str) -> pd.DataFrame:
    """Per scene the most attended agent (ties: the first row), with the scene's mean attention and mean
    pred traj delta and the count of other agents within DENSITY_RADIUS."""
    a = agents[np.isfinite(agents[attention].to_numpy(float)) & np.isfinite(agents["pred_traj_delta"].to_numpy(float))]
    if a.empty:
        return a.assign(att_mean=[], pred_mean=[], density=[], att_noself=[], noself_mean=[])
    a = a.assign(att_noself=_no_self(a, attention) if _no_self(a, attention) is not None else np.nan)
    g = a.groupby("scene_id", sort=False)
    a = a.assign(att_mean=g[attention].transform("mean"), pred_mean=g["pred_traj_delta"].transform("mean"),
                 noself_mean=g["att_noself"].transform("mean"),
                 density=g["distance"].transform(lambda d: float((d.to_numpy(float) <= DENSITY_RADIUS).sum())))
    r = a.groupby("scene_id", sort=False)[attention].rank(method="first", ascending=False)
    return a[r.to_numpy() == 1]


def explain(agents: pd.DataFrame, attention: str, floor: float, relevant: float, n_boot: int, rng,
            kind: str = "") -> list[dict]:
    """The rows of the table (module docstring) for one A2A kind's agent rows."""
    top = _top(agents, attention)
    x0, y0 = top[attention].to_numpy(float), top["pred_traj_delta"].to_numpy(float)
    sid = top["scene_id"].to_numpy()
    ours = st.pearson(x0, y0, sid, n_boot, rng)
    target = paper_value()
    rows: list[dict] = []

    def add(factor: str, x: np.ndarray, y: np.ndarray, keep: np.ndarray | None = None) -> Stat:
        keep = np.ones(x.size, bool) if keep is None else keep
        s = st.pearson(x[keep], y[keep], sid[keep], n_boot, rng)
        change = s.value - ours.value if s.ok and ours.ok else None
        gap = target - ours.value if ours.ok else None
        rows.append({"A2A": kind, "factor": factor, "scenes": s.n, "Pearson vs pred traj delta (top mode)": s,
                     "change vs ours": change,
                     "share of the gap to the paper closed": (change / gap if change is not None and gap else None)})
        return s

    add("ours (the report's Table 1, k = 1)", x0, y0)
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = x0 / top["att_mean"].to_numpy(float), y0 / top["pred_mean"].to_numpy(float)
    xl, yl = np.log10(np.maximum(x0, MIN_DELTA)), np.log10(np.maximum(y0, MIN_DELTA))
    xs = top["att_noself"].to_numpy(float)
    rel_keep = x0 > relevant
    sim = top["sim_traj_delta"].to_numpy(float) if "sim_traj_delta" in top else np.full(x0.size, np.nan)
    floor_keep = sim > floor
    moved = {}
    moved[TRANSFORMS[0]] = add(TRANSFORMS[0], xn, yn)
    moved[TRANSFORMS[1]] = add(TRANSFORMS[1], xl, yl)
    if np.isfinite(xs).any():
        moved[TRANSFORMS[2]] = add(TRANSFORMS[2], xs, y0)
    moved[RESTRICTIONS[0]] = add(f"relevant scenes (top attention share > {relevant:g})", x0, y0, rel_keep)
    dens = top["density"].to_numpy(float)
    for lo, hi in DENSITY_BANDS:
        label = f"{lo}+" if hi >= 10_000 else f"{lo}-{hi}"
        add(f"density: {label} other agents within {DENSITY_RADIUS:g} m", x0, y0, (dens >= lo) & (dens <= hi))
    rel = top["relation"].fillna("unknown").astype(str).to_numpy() if "relation" in top else np.full(x0.size, "unknown")
    for r in dict.fromkeys(rel):
        add(f"relation of the removed agent: {r}", x0, y0, rel == r)
    moved[RESTRICTIONS[1]] = add(f"effect above the floor (the removed agent's sim traj delta > {floor:.3g} m)",
                                 x0, y0, floor_keep)
    up = [k for k, s in moved.items() if s.ok and ours.ok and s.value > ours.value]
    if up:
        keep = np.ones(x0.size, bool)
        x, y = (xs, y0) if TRANSFORMS[2] in up else (x0, y0)
        if TRANSFORMS[0] in up:
            with np.errstate(invalid="ignore", divide="ignore"):
                x = x / top["noself_mean" if TRANSFORMS[2] in up else "att_mean"].to_numpy(float)
            y = yn
        if TRANSFORMS[1] in up:
            x, y = np.log10(np.maximum(x, MIN_DELTA)), np.log10(np.maximum(y, MIN_DELTA))
        if RESTRICTIONS[0] in up:
            keep &= rel_keep
        up = [k for k in up if k != RESTRICTIONS[1]]  # a sim-side restriction, not a difference of the paper's protocol
        if up:
            add("all that moved it up, together: " + ", ".join(up), x, y, keep)
    return rows


def conclusion(rows: list[dict]) -> str:
    """One paragraph from the rows of :func:`explain` (every kind): the gap, then the factors by how much of it
    they close (at least half / some / none or away), then what all of them together reach."""
    target = paper_value()
    out = []
    for kind in dict.fromkeys(r["A2A"] for r in rows):
        rs = [r for r in rows if r["A2A"] == kind]
        ours = rs[0]["Pearson vs pred traj delta (top mode)"]
        if not ours.ok:
            out.append(f"{kind}: our Pearson is n/a ({ours.reason}), so nothing can be explained.")
            continue
        name = f"{kind}: " if kind else ""
        single = [r for r in rs[1:] if not r["factor"].startswith("all that") and r["share of the gap to the paper closed"]
                  is not None and r["scenes"] >= MIN_NAMED]
        half = [r for r in single if r["share of the gap to the paper closed"] >= 0.5]
        some = [r for r in single if 0.1 <= r["share of the gap to the paper closed"] < 0.5]

        def fmt(r: dict) -> str:
            return f"{r['factor']} ({r['Pearson vs pred traj delta (top mode)'].fmt()})"

        if ours.value >= target:
            out.append(f"{name}our pooled Pearson ({ours.fmt()}) is at or above the paper's {target:.3f}: there is no "
                       "gap to explain.")
            continue
        s = (f"{name}our pooled Pearson is {ours.value:.2f}, the paper's {target:.3f}: a gap of {target - ours.value:.2f}. ")
        if half:
            s += "Closing at least half of it, each alone: " + "; ".join(fmt(r) for r in half) + ". "
        if some:
            s += "Closing a tenth to a half: " + "; ".join(fmt(r) for r in some) + ". "
        if not half and not some:
            s += "No single factor closes a tenth of the gap. "
        small = [r["factor"] for r in rs[1:] if r["scenes"] < MIN_NAMED]
        if small:
            s += f"({len(small)} row(s) rest on fewer than {MIN_NAMED} scenes and are not named here.) "
        together = [r for r in rs if r["factor"].startswith("all that")]
        if together and together[0]["Pearson vs pred traj delta (top mode)"].ok:
            t = together[0]
            v = t["Pearson vs pred traj delta (top mode)"]
            what = t["factor"].split(": ", 1)[1]
            if v.n < MIN_NAMED:
                s += f"Together, the factors that raised it ({what}) leave {v.n} scenes, too few to say."
            elif v.value >= target:
                s += f"Together, the factors that raised it ({what}) give {v.fmt()}, the paper's value or more: they account for the gap."
            elif v.hi is not None and v.hi >= target:
                s += (f"Together, the factors that raised it ({what}) give {v.fmt()}: below the paper's value, though "
                      "its interval reaches it, so they may account for the gap; this many scenes cannot tell.")
            else:
                s += (f"Together, the factors that raised it ({what}) give {v.fmt()}, below the paper's value and its "
                      f"interval: they account for {max(0.0, (v.value - ours.value) / (target - ours.value)):.0%} of the gap, "
                      "not all of it.")
        else:
            s += "No factor raised it, so none of these accounts for the gap."
        out.append(s)
    return " ".join(out)
