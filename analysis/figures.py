"""The report's figures, each returned as PNG bytes (matplotlib, Agg backend, no display).

Maps are drawn in the ego frame with the ego's heading up: plot x = -y_ego (left of the ego is left on
the page), plot y = x_ego.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from attnimp_sumo.common import schemas

DPI = 80


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    plt.close(fig)
    return buf.getvalue()


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _log_hist(ax, values: dict[str, np.ndarray], xlabel: str, floor: float | None = None) -> None:
    vals = {k: v[np.isfinite(v)] for k, v in values.items()}
    pos = np.concatenate([v[v > 0] for v in vals.values()] or [np.zeros(0)])
    if pos.size == 0:
        _empty(ax, "n/a: every delta is 0")
        return
    lo, hi = max(pos.min(), 1e-5), max(pos.max(), pos.min() * 10)
    bins = np.geomspace(lo / 1.01, hi * 1.01, 40)
    for name, v in vals.items():
        zeros = int((v <= 0).sum())
        ax.hist(np.clip(v[v > 0], lo, hi), bins=bins, alpha=0.55, label=f"{name} (n={v.size}, {zeros} exactly 0)")
    ax.set_xscale("log")
    if floor:
        ax.axvline(floor, color="k", ls=":", lw=1, label=f"placebo noise floor {floor:.3g} m")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("scenes")
    ax.legend(fontsize=7, loc="upper left")


def delta_distribution(top: pd.DataFrame, remove_all: pd.DataFrame, floor: float, attention: str) -> bytes:
    """Figure 1: the ego's L2 delta after removing the most attended agent (model- and sim-side), and
    the attention removed (that agent's, and all others' = 1 - self share)."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.14, top=0.9, wspace=0.25)
    _log_hist(a1, {"model-side pred traj delta": top["pred_traj_delta"].to_numpy(float),
                   "sim-side sim traj delta": top["sim_traj_delta"].to_numpy(float)},
              "ego L2 delta after removing the most attended agent [m]", floor)
    a1.set_title("delta after removing the most attended agent", fontsize=10)
    att = top[attention].to_numpy(float)
    rem = remove_all[attention].to_numpy(float) if len(remove_all) else np.zeros(0)
    if np.isfinite(att).any() or np.isfinite(rem).any():
        bins = np.linspace(0, 1, 41)
        a2.hist(att[np.isfinite(att)], bins=bins, alpha=0.6, label=f"most attended agent (n={np.isfinite(att).sum()})")
        a2.hist(rem[np.isfinite(rem)], bins=bins, alpha=0.6, label=f"all others, 1 - self share (n={np.isfinite(rem).sum()})")
        a2.set_xlabel("normalised attention removed")
        a2.set_ylabel("scenes")
        a2.legend(fontsize=7, loc="upper right")
    else:
        _empty(a2, "n/a: no attention values")
    a2.set_title("attention removed", fontsize=10)
    return _png(fig)


def cell_maps(agents: pd.DataFrame, attention: str, cell: float, extent: float) -> bytes:
    """Figure 2: mean normalised attention and mean sim traj delta per ``cell`` x ``cell`` m cell of the
    ego frame within +-``extent`` m, ego marked at the origin, heading up."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=0.93, wspace=0.2)
    edges = np.arange(-extent, extent + cell / 2, cell)
    px, py = -agents["y"].to_numpy(float), agents["x"].to_numpy(float)
    for ax, col, title in ((axes[0], attention, "mean normalised attention"),
                           (axes[1], "sim_traj_delta", "mean sim traj delta [m]")):
        v = agents[col].to_numpy(float) if col in agents else np.full(len(agents), np.nan)
        ok = np.isfinite(v) & np.isfinite(px) & np.isfinite(py)
        if not ok.any():
            _empty(ax, f"n/a: no {col} values")
            ax.set_title(title, fontsize=10)
            continue
        s, _, _ = np.histogram2d(px[ok], py[ok], bins=[edges, edges], weights=v[ok])
        n, _, _ = np.histogram2d(px[ok], py[ok], bins=[edges, edges])
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(n > 0, s / n, np.nan)
        pos = mean[np.isfinite(mean) & (mean > 0)]
        norm = LogNorm(vmin=max(pos.min(), 1e-4), vmax=max(pos.max(), pos.min() * 1.01)) if pos.size and col != attention else None
        shown = np.where(mean > 0, mean, np.nan) if norm else mean
        im = ax.pcolormesh(edges, edges, shown.T, cmap="viridis", norm=norm, shading="flat")
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.plot([0], [0], marker="^", ms=11, color="red", mec="k", ls="none", label="ego (heading up)")
        ax.set_aspect("equal")
        ax.set_xlabel("lateral [m] (left of the ego is left)")
        ax.set_ylabel("longitudinal [m] (ego heading up)")
        ax.set_title(f"{title}, {cell:g} x {cell:g} m cells", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    return _png(fig)


def scorer_bars(rows: list[dict], metric: str) -> bytes:
    """Every scorer's ``metric`` with its interval (a horizontal bar chart)."""
    h = 0.35 * max(3, len(rows)) + 1
    fig, ax = plt.subplots(figsize=(7, h))
    fig.subplots_adjust(left=0.25, right=0.97, bottom=0.6 / h, top=1 - 0.2 / h)
    names, vals, los, his = [], [], [], []
    for r in rows:
        s = r[metric]
        names.append(r["scorer"])
        vals.append(s.value if s.ok else np.nan)
        los.append(s.lo if s.ok and s.lo is not None else np.nan)
        his.append(s.hi if s.ok and s.hi is not None else np.nan)
    v, lo, hi = (np.array(a, dtype=float) for a in (vals, los, his))
    if not np.isfinite(v).any():
        _empty(ax, f"n/a: {metric} is undefined for every scorer")
        return _png(fig)
    y = np.arange(len(names))
    err = np.vstack([np.nan_to_num(v - lo), np.nan_to_num(hi - v)])
    colors = ["tab:orange" if n.startswith("attention") else "tab:blue" for n in names]
    ax.barh(y, np.nan_to_num(v), xerr=err, color=colors, capsize=3)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel(f"{metric} against the sim ground truth (95% bootstrap interval)")
    return _png(fig)


def model_vs_sim_scatter(agents: pd.DataFrame, floor: float) -> bytes:
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    fig.subplots_adjust(left=0.15, right=0.97, bottom=0.12, top=0.96)
    p = agents["pred_traj_delta"].to_numpy(float)
    s = agents["sim_traj_delta"].to_numpy(float)
    ok = np.isfinite(p) & np.isfinite(s)
    if not ok.any():
        _empty(ax, "n/a: no leave-one-out rows with both deltas")
        return _png(fig)
    clip = 1e-4
    ax.scatter(np.maximum(p[ok], clip), np.maximum(s[ok], clip), s=6, alpha=0.4)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axhline(max(floor, clip), color="k", ls=":", lw=1, label=f"noise floor {floor:.3g} m")
    ax.set_xlabel("model-side pred traj delta [m] (clipped at 0.1 mm)")
    ax.set_ylabel("sim traj delta [m] (clipped at 0.1 mm)")
    ax.legend(fontsize=7, loc="upper left")
    return _png(fig)


def gallery_scene(agents: pd.DataFrame, cf_scene: pd.DataFrame, attention: str, title: str,
                  lanes: list[np.ndarray] | None = None) -> bytes:
    """One scene: lanes (if given, (P, 2) polylines in the ego frame), agents coloured by attention, the
    ego's factual (control) and counterfactual simulated futures for the agent whose deletion moved it
    most, and the model's predictions before and after that deletion."""
    # constrained layout with the legend below the map: nothing overlaps the agents or is clipped
    fig, ax = plt.subplots(figsize=(6.4, 7.2), layout="constrained")
    for ln in lanes or []:
        ax.plot(-ln[:, 1], ln[:, 0], color="0.85", lw=1, zorder=0)
    a = agents[attention].to_numpy(float)
    sc = ax.scatter(-agents["y"], agents["x"], c=a, cmap="viridis", s=45, edgecolors="k", linewidths=0.4, zorder=3,
                    vmin=0, vmax=max(float(np.nanmax(a)) if np.isfinite(a).any() else 1.0, 1e-6))
    fig.colorbar(sc, ax=ax, shrink=0.6, label="normalised attention")
    ax.plot([0], [0], marker="^", ms=12, color="red", mec="k", ls="none", zorder=4, label="ego")
    d = agents["sim_traj_delta"].to_numpy(float)
    removed = agents.iloc[int(np.nanargmax(d))] if np.isfinite(d).any() else None
    ctrl = cf_scene[cf_scene["branch"] == schemas.CONTROL]
    if len(ctrl):
        c = ctrl.iloc[0]
        ax.plot(-np.asarray(c["ego_y"]), np.asarray(c["ego_x"]), "k-", lw=2, label="ego, factual (sim)")
    if removed is not None and removed["cf_x"] is not None and np.ndim(removed["cf_x"]) > 0:
        ax.plot(-np.asarray(removed["cf_y"]), np.asarray(removed["cf_x"]), "r--", lw=2,
                label=f"ego, sim without {removed['agent_id']} (Δ {removed['sim_traj_delta']:.2g} m)")
        ax.scatter([-removed["y"]], [removed["x"]], s=180, facecolors="none", edgecolors="r", lw=2, zorder=5)
    r0 = agents.iloc[0]
    if r0["pred_before_x"] is not None:
        ax.plot(-np.asarray(r0["pred_before_y"]), np.asarray(r0["pred_before_x"]), "b-", lw=1.2, label="model, factual")
    if removed is not None and removed["pred_after_x"] is not None:
        ax.plot(-np.asarray(removed["pred_after_y"]), np.asarray(removed["pred_after_x"]), "b:", lw=1.5,
                label="model, after the same deletion")
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    ax.set_xlabel("lateral [m]")
    ax.set_ylabel("longitudinal [m] (ego heading up)")
    ax.set_title(title, fontsize=9)
    fig.legend(loc="outside lower center", ncols=2, fontsize=7, frameon=False)
    return _png(fig)


HEADLINE_WIDTH = 14.5  # [in]: 1160 px at DPI, the width of the report's page


def population_colours(names: list[str]) -> dict[str, str]:
    """All scenes black, every other population a tab10 colour in order."""
    cyc = plt.get_cmap("tab10").colors
    out, i = {}, 0
    for n in names:
        if n == "all scenes":
            out[n] = "black"
        else:
            out[n] = matplotlib.colors.to_hex(cyc[i % len(cyc)])
            i += 1
    return out


def _stat_xy(s) -> tuple[float, float, float]:
    if not s.ok:
        return np.nan, np.nan, np.nan
    lo = s.lo if s.lo is not None else s.value
    hi = s.hi if s.hi is not None else s.value
    return s.value, lo, hi


def _dot(ax, v: float, lo: float, hi: float, y: float, colour, lw: float, **marker) -> None:
    """A marker at v with its interval [lo, hi] as a line (drawn as it is: a bootstrap percentile interval
    need not hold the estimate)."""
    ax.plot([lo, hi], [y, y], "-", color=colour, lw=lw, zorder=2, solid_capstyle="butt")
    ax.plot([v], [y], ls="none", zorder=3, **{"color": colour, **marker})


def headline(h) -> bytes:
    """The report's first figure (``h``: :class:`analysis.tables.Headline`): every scorer's precision@1 and
    per-scene Spearman against the sim truth, one marker per population with its 95% interval, the random
    scorer's floor as the last row (and a dotted line at its all-scenes expectation), and, beside them, the
    paper's protocol (Pearson of the most attended agent's attention with the model's own pred traj delta,
    hollow) next to the same attention against the sim traj delta (filled)."""
    names = [p for p, _ in h.populations]
    colours = population_colours(names)
    shown = [p for p, n in h.populations if n > 0 and h.judged.get(p, 0) > 0]
    n_rows = len(h.scorers)
    height = max(3.4, 0.25 * n_rows + 1.5)
    fig = plt.figure(figsize=(HEADLINE_WIDTH, height))
    top = 1 - (0.55 + 0.2 * -(-len(h.populations) // 5)) / height  # room for the population legend
    bottom = (0.5 if len({r["A2A"] for r in h.protocol}) < 2 else 0.68) / height  # room for the protocol legend
    gs = fig.add_gridspec(1, 3, width_ratios=[1, 1, 0.75], left=0.14, right=0.89, top=top, bottom=bottom, wspace=0.12)
    axes = [fig.add_subplot(gs[0, i]) for i in range(3)]
    offsets = dict(zip(shown, np.linspace(-0.3, 0.3, len(shown)) if len(shown) > 1 else [0.0] * len(shown), strict=True))
    y_of = {s: i for i, s in enumerate(h.scorers)}
    def span(metric: str, lo: float, hi: float) -> tuple[float, float]:
        """The metric's range over the shown markers, 0 included, padded, within [lo, hi]."""
        v = [x for r in h.rows if r["population"] in offsets for x in _stat_xy(r[metric]) if np.isfinite(x)]
        a, b = min([0.0, *v]), max([0.0, *v])
        pad = 0.05 * max(b - a, 0.2)
        return max(lo, a - pad), min(hi, b + pad)

    for ax, metric, lim, title in ((axes[0], "precision@1", (0.0, 1.0), "precision@1: the top-scored vehicle is the one that matters"),
                                   (axes[1], "Spearman", span("Spearman", -1.0, 1.0), "Spearman per scene with the sim traj delta")):
        ax.axhspan(n_rows - 1.5, n_rows - 0.5, color="0.92", zorder=0)
        for r in h.rows:
            if r["population"] not in offsets or r["scorer"] not in y_of:
                continue
            v, lo, hi = _stat_xy(r[metric])
            if not np.isfinite(v):
                continue
            y = y_of[r["scorer"]] + offsets[r["population"]]
            big = r["population"] == getattr(h, "lead", "all scenes")
            _dot(ax, v, lo, hi, y, colours[r["population"]], 1.6 if big else 0.9, marker="D" if big else "o",
                 ms=5 if big else 3.5)
        floor = h.get(getattr(h, "lead", "all scenes"), "random")
        if floor and floor[metric].ok:
            ax.axvline(floor[metric].value, color="0.4", ls=":", lw=1, zorder=1)
        ax.set_yticks(range(n_rows), [s + (" (floor)" if s == "random" else "") for s in h.scorers], fontsize=8)
        ax.set_ylim(n_rows - 0.5, -0.5)
        ax.set_xlim(lim[0] - 0.02 * (lim[1] - lim[0]), lim[1] + 0.02 * (lim[1] - lim[0]))
        ax.grid(axis="x", color="0.85", lw=0.6)
        ax.set_title(title, fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
        if not shown:
            _empty(ax, "n/a: no scene where a deletion\nmoved the ego above the noise floor")
    axes[1].set_yticklabels([])
    # the paper's protocol
    ax = axes[2]
    kinds = list(dict.fromkeys(r["A2A"] for r in h.protocol))
    # one marker per kind, repeating past the list (nine seeds of three arms are nine kinds)
    marks = {k: "os^vPXD*<>ph"[i % 12] for i, k in enumerate(kinds)}
    pops = [p for p, n in h.populations if n > 0]
    step = 0.35 / max(1, len(kinds))
    any_ok = False
    for r in h.protocol:
        if r["population"] not in pops:
            continue
        base = pops.index(r["population"]) + (kinds.index(r["A2A"]) - (len(kinds) - 1) / 2) * step
        for key, dy, filled in (("Pearson vs pred traj delta (the paper's protocol)", -0.09, False),
                                ("Pearson vs sim traj delta", 0.09, True)):
            v, lo, hi = _stat_xy(r[key])
            if not np.isfinite(v):
                continue
            any_ok = True
            c = colours[r["population"]]
            _dot(ax, v, lo, hi, base + dy, c, 0.9, marker=marks.get(r["A2A"], "o"), ms=4.5,
                 mfc=c if filled else "white", mec=c)
    ax.axvline(0, color="0.4", ls=":", lw=1)
    ax.set_yticks(range(len(pops)), pops, fontsize=8)
    ax.yaxis.tick_right()
    for lbl in ax.get_yticklabels():
        lbl.set_color(colours.get(lbl.get_text(), "black"))
    ax.set_ylim(max(len(pops), 1) - 0.5, -0.5)
    ax.set_xlim(-1.02, 1.02)
    ax.grid(axis="x", color="0.85", lw=0.6)
    ax.tick_params(axis="x", labelsize=8)
    ax.set_title("the paper's protocol: Pearson of the top attention", fontsize=9)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="none", marker="o", mfc="white", mec="k", label="vs the model's pred traj delta (paper)"),
               Line2D([], [], ls="none", marker="o", mfc="k", mec="k", label="vs the sim traj delta")]
    if len(kinds) > 1:
        handles += [Line2D([], [], ls="none", marker=marks[k], mfc="0.6", mec="0.6", label=k) for k in kinds]
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.045), ncols=2,
              frameon=False, handletextpad=0.2, columnspacing=0.8)
    if not any_ok:
        _empty(ax, "n/a: no population with 3+ scenes")
    for a in axes[:2]:
        a.set_xlabel("mean over scenes, 95% interval", fontsize=8)
    pop_handles = []
    for p, n in h.populations:
        j = h.judged.get(p, 0)
        lab = f"{p} ({j} of {n} scenes)" if n else f"{p} (no scenes)"
        pop_handles.append(Line2D([], [], ls="none", marker="D" if p == getattr(h, "lead", "all scenes") else "o",
                                  color=colours[p] if n and j else "0.75", label=lab))
    fig.legend(handles=pop_handles, loc="upper center", ncols=min(len(pop_handles), 5), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1.0), title="population (scenes with a deletion above the noise floor, of scored)",
               title_fontsize=8)
    return _png(fig)
