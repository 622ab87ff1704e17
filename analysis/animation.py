"""Watch the counterfactual: an animation of one gallery scene over the horizon (matplotlib, Agg).

Two panels side by side, in the ego frame with the ego's t0 heading up (plot x = -y_ego, plot y = x_ego,
as :mod:`analysis.figures`): left the control branch (the factual run), right the branch where the
vehicle whose deletion moved the ego most is deleted (that vehicle marked in both). The ego moves along
its simulated track of each branch (its trail drawn), and the model's predicted ego trajectory is
overlaid (blue: before the deletion on the left, after it on the right; a hollow blue marker where the
prediction puts the ego at that moment). Other vehicles come from what the files hold:

- the counterfactual rows' agent tracks (``agent_ids``/``agent_x``/``agent_y``/``agent_valid``, written
  when the run used ``counterfactual.record_agents``): both panels move;
- else the dataset's scene (``--dataset``): its futures are the control branch's (the factual run), so
  the left panel moves and the right one holds the vehicles at their t0 positions;
- else the scores' t0 positions in both panels.

Written with matplotlib's ``PillowWriter`` (Pillow is a matplotlib dependency) as an animated PNG (APNG,
the default: the report embeds every figure as a ``data:image/png`` URI) or a GIF, frames quantised to
one shared palette so that the files stay small (a few hundred kB).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.animation import PillowWriter  # noqa: E402
from PIL import Image  # noqa: E402

from attnimp_sumo.common import schemas

FRAMES = 20  # frames over the horizon: 0.4 s apart for 8 s
DPI = 72
COLOURS = 255  # palette size of the quantised frames (fewer merge the small vehicle markers into grey)
LAST_FRAME_MS = 1600  # the end state is held a little longer before the loop restarts
FORMATS = ("png", "gif")  # png = APNG


@dataclasses.dataclass(frozen=True)
class Result:
    """An animation written to ``path``: its frames, size [bytes], and where the other vehicles come from."""

    path: Path
    frames: int
    size: int
    agents_source: str
    removed: str  # the deleted vehicle
    delta: float  # [m] its sim traj delta
    horizon: float  # [s]
    interval: float  # [s] between frames


@dataclasses.dataclass
class _Tracks:
    """Per vehicle id: (x (F,), y (F,), valid (F,)) in the ego frame, F future steps; or t0 positions only."""

    moving: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    static: dict[str, tuple[float, float]]


class _PaletteWriter(PillowWriter):
    """PillowWriter whose frames are quantised to one shared palette (small, flat-coloured frames), the
    last one held for ``LAST_FRAME_MS``; the format follows the file name (.png: APNG, .gif: GIF)."""

    def grab_frame(self, **savefig_kwargs):
        # the canvas as drawn (blitted) by the caller: no redraw of the whole figure per frame
        im = Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())).convert("RGB")
        if not self._frames:
            self._palette = im.quantize(COLOURS, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        self._frames.append(im.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def finish(self):
        step = int(round(1000 / self.fps))
        durations = [step] * (len(self._frames) - 1) + [max(step, LAST_FRAME_MS)]
        self._frames[0].save(self.outfile, save_all=True, append_images=self._frames[1:], duration=durations,
                             loop=0, optimize=False)


def _future(v, steps: int) -> np.ndarray:
    """A list-valued future (F steps, or F + 1 starting at t0) as (steps,) float64, NaN beyond its end."""
    out = np.full(steps, np.nan)
    if v is None or np.ndim(v) == 0:
        return out
    a = np.asarray(v, dtype=np.float64)
    if a.size == steps + 1:
        a = a[1:]
    n = min(a.size, steps)
    out[:n] = a[:n]
    return out


def _recorded(row: pd.Series | None, steps: int) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
    """The agent tracks of one counterfactual row (record_agents), or None when the row holds none."""
    if row is None or "agent_ids" not in row or row["agent_ids"] is None or np.ndim(row["agent_ids"]) == 0:
        return None
    out = {}
    for i, a in enumerate(row["agent_ids"]):
        x, y = _future(row["agent_x"][i], steps), _future(row["agent_y"][i], steps)
        valid = _future(np.asarray(row["agent_valid"][i], dtype=np.float64), steps) > 0.5
        out[str(a)] = (x, y, valid & np.isfinite(x) & np.isfinite(y))
    return out


def _hold(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """A track with its missing tail (the ego arrived) held at its last point; and its valid length."""
    ok = np.isfinite(x) & np.isfinite(y)
    n = int(np.flatnonzero(ok)[-1]) + 1 if ok.any() else 0
    if n == 0:
        return np.zeros_like(x), np.zeros_like(y), 0
    x, y = x.copy(), y.copy()
    x[n:], y[n:] = x[n - 1], y[n - 1]
    return x, y, n


def agent_tracks(scene_agents: pd.DataFrame, control: pd.Series, deletion: pd.Series | None, steps: int,
                 dataset_scene=None) -> tuple[_Tracks, _Tracks, str]:
    """The other vehicles of the control and the deletion panel, and a sentence saying where they come from."""
    t0 = {str(r.agent_id): (float(r.x), float(r.y)) for r in scene_agents.itertuples()}
    rc, rd = _recorded(control, steps), _recorded(deletion, steps)
    if rc is not None and rd is not None:
        return _Tracks(rc, {}), _Tracks(rd, {}), "other vehicles from the branches' recorded tracks (record_agents)"
    if dataset_scene is not None:
        s = dataset_scene
        moving, static = {}, {}
        for i in range(1, s.num_agents):  # agent 0 is the ego
            aid = str(s.agent_ids[i])
            fx, fy = _future(s.fut_xy[i, :, 0], steps), _future(s.fut_xy[i, :, 1], steps)
            fv = _future(np.asarray(s.fut_valid[i], dtype=np.float64), steps) > 0.5
            moving[aid] = (fx, fy, fv)
            if bool(s.hist_valid[i, -1]):
                static[aid] = (float(s.hist_xy[i, -1, 0]), float(s.hist_xy[i, -1, 1]))
        return (_Tracks(moving, {}), _Tracks({}, static),
                "other vehicles: in the control panel their futures from the dataset's scene (the factual run, which the "
                "control branch repeats), in the deletion panel at their t0 positions (the counterfactuals hold no agent "
                "tracks: the run did not use record_agents)")
    return (_Tracks({}, t0), _Tracks({}, t0),
            "other vehicles at their t0 positions in both panels (the counterfactuals hold no agent tracks, no "
            "record_agents, and no --dataset was given)")


def write_scene_animation(path: str | Path, scene_agents: pd.DataFrame, cf_scene: pd.DataFrame, attention: str,
                          title: str = "", lanes: list[np.ndarray] | None = None, dataset_scene=None,
                          step_length: float = 0.1, frames: int = FRAMES, dpi: int = DPI) -> Result | None:
    """Animate one scene (``scene_agents``: its agent rows of one A2A kind, joined with the sim deltas by
    :func:`analysis.load.load_inputs`; ``cf_scene``: its counterfactual rows) into ``path`` (.png = APNG,
    .gif = GIF). None when the scene has no control branch or no leave-one-out branch to show."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise ValueError(f"{path}: an animation is .png (APNG) or .gif")
    ctrl = cf_scene[cf_scene["branch"] == schemas.CONTROL]
    d = scene_agents["sim_traj_delta"].to_numpy(float) if len(scene_agents) else np.zeros(0)
    if ctrl.empty or not np.isfinite(d).any():
        return None
    removed = scene_agents.iloc[int(np.nanargmax(d))]
    rid = str(removed["agent_id"])
    loo = cf_scene[(cf_scene["branch"] == schemas.LOO) & cf_scene["removed_ids"].map(lambda v: list(v) == [rid])]
    control = ctrl.iloc[0]
    deletion = loo.iloc[0] if len(loo) else None
    pb = scene_agents.iloc[0]["pred_before_x"]
    steps = len(pb) if pb is not None and np.ndim(pb) else len(control["ego_x"])
    cx, cy, cn = _hold(_future(control["ego_x"], steps), _future(control["ego_y"], steps))
    if deletion is not None:
        dx, dy, dn = _hold(_future(deletion["ego_x"], steps), _future(deletion["ego_y"], steps))
    else:
        dx, dy, dn = _hold(_future(removed["cf_x"], steps), _future(removed["cf_y"], steps))
    preds = [(_future(scene_agents.iloc[0]["pred_before_x"], steps), _future(scene_agents.iloc[0]["pred_before_y"], steps)),
             (_future(removed["pred_after_x"], steps), _future(removed["pred_after_y"], steps))]
    tr_c, tr_d, source = agent_tracks(scene_agents, control, deletion, steps, dataset_scene)
    att = dict(zip(scene_agents["agent_id"].astype(str), scene_agents[attention].to_numpy(float), strict=True))
    vmax = max(float(np.nanmax(list(att.values()))) if np.isfinite(list(att.values())).any() else 1.0, 1e-6)
    cmap = plt.get_cmap("viridis")

    # one view for both panels: the ego's tracks, the predictions and the deleted vehicle, padded
    px = np.concatenate([-cy, -dy, *(-p[1] for p in preds), [-removed["y"]]])
    py = np.concatenate([cx, dx, *(p[0] for p in preds), [removed["x"]]])
    ok = np.isfinite(px) & np.isfinite(py)
    xlo, xhi, ylo, yhi = px[ok].min(), px[ok].max(), py[ok].min(), py[ok].max()
    half = max(20.0, (xhi - xlo) / 2 + 8, (yhi - ylo) / 2 * 0.75 + 8)
    xm, ym = (xlo + xhi) / 2, (ylo + yhi) / 2
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 5.6), sharex=True, sharey=True, dpi=dpi)
    fig.subplots_adjust(left=0.07, right=0.99, top=0.86, bottom=0.13, wspace=0.06)
    panels, dynamic = [], []
    for ax, tracks, (ex, ey), pred, label in (
            (axes[0], tr_c, (cx, cy), preds[0], "control branch (factual)"),
            (axes[1], tr_d, (dx, dy), preds[1], f"{rid} deleted (sim Δ {float(removed['sim_traj_delta']):.2g} m)")):
        for ln in lanes or []:
            ax.plot(-ln[:, 1], ln[:, 0], color="0.87", lw=1, zorder=0)
        ax.plot(-pred[1], pred[0], "-", color="tab:blue", lw=1.2, alpha=0.7, zorder=2)
        ghost = None
        if ax is axes[1]:  # the control ego's path and position, for comparison
            ax.plot(-cy[:cn], cx[:cn], "-", color="0.6", lw=1, zorder=1)
            ghost = ax.scatter([0], [0], marker="s", s=45, c="0.78", edgecolors="0.35", zorder=5, animated=True)
        ids = sorted(set(tracks.moving) | set(tracks.static))
        cols = [cmap(att[a] / vmax) if np.isfinite(att.get(a, np.nan)) else (0.6, 0.6, 0.6, 1.0) for a in ids]
        moving = bool(tracks.moving)
        xy0 = np.array([(-tracks.static[a][1], tracks.static[a][0]) if a in tracks.static else (np.nan, np.nan)
                        for a in ids], dtype=float).reshape(-1, 2)
        others = ax.scatter(xy0[:, 0], xy0[:, 1], s=28, c=cols if cols else None, edgecolors="k", linewidths=0.4,
                            zorder=3, animated=moving)
        trail, = ax.plot([], [], "k-", lw=2, zorder=4, animated=True)
        guess = ax.scatter([0], [0], marker="o", s=60, facecolors="none", edgecolors="tab:blue", lw=1.6, zorder=5,
                           animated=True)
        ego = ax.scatter([0], [0], marker="s", s=55, c="red", edgecolors="k", zorder=6, animated=True)
        if ax is axes[0]:  # the vehicle that will be deleted, circled
            mark = ax.scatter([-removed["y"]], [removed["x"]], s=170, facecolors="none", edgecolors="red", lw=2,
                              zorder=5, animated=rid in tracks.moving)
        else:  # not in this branch: a red cross where it was at t0
            mark = ax.scatter([-removed["y"]], [removed["x"]], marker="x", s=90, c="red", lw=2.2, zorder=5)
        ax.set_title(label, fontsize=9)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlim(xm - half, xm + half)
        ax.set_ylim(ym - half * 4 / 3, ym + half * 4 / 3)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("lateral [m]", fontsize=8)
        panels.append((tracks, ex, ey, pred, trail, ego, guess, ghost, ids, others if moving else None,
                       mark if ax is axes[0] and rid in tracks.moving else None))
        dynamic += [a for a in (others if moving else None, trail, panels[-1][10], ghost, guess, ego) if a is not None]
    axes[0].set_ylabel("longitudinal [m] (ego heading at t0 up)", fontsize=8)
    clock = fig.suptitle("", fontsize=9, animated=True)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], ls="none", marker="s", mfc="red", mec="k", label="ego (sim)"),
               Line2D([], [], color="k", lw=2, label="ego's simulated path so far"),
               Line2D([], [], color="tab:blue", marker="o", mfc="none", label="model's prediction of the ego"),
               Line2D([], [], ls="none", marker="o", mfc=cmap(0.6), mec="k", label="other vehicle (colour: attention)"),
               Line2D([], [], ls="none", marker="x", mec="red", mew=2, label=f"deleted vehicle ({rid})"),
               Line2D([], [], color="0.6", marker="s", mfc="0.78", mec="0.35", label="control ego, for comparison")]
    fig.legend(handles=handles, loc="lower center", ncols=3, fontsize=7, frameon=False)
    idx = [max(0, min(steps - 1, int(round((k + 1) * steps / frames)) - 1)) for k in range(frames)]

    def update(i: int) -> None:
        clock.set_text(f"{title}\nt = {(i + 1) * step_length:.1f} s of {steps * step_length:.0f} s")
        for tracks, ex, ey, pred, trail, ego, guess, ghost, ids, others, mark in panels:
            trail.set_data(np.r_[0.0, -ey[: i + 1]], np.r_[0.0, ex[: i + 1]])
            ego.set_offsets([[-ey[i], ex[i]]])
            guess.set_offsets([[-pred[1][i], pred[0][i]]] if np.isfinite(pred[0][i]) else np.zeros((0, 2)))
            if ghost is not None:
                ghost.set_offsets([[-cy[i], cx[i]]])
            if others is not None:
                pos = []
                for a in ids:
                    if a in tracks.moving:
                        x, y, v = tracks.moving[a]
                        pos.append((-y[i], x[i]) if v[i] else (np.nan, np.nan))
                    else:
                        pos.append((-tracks.static[a][1], tracks.static[a][0]))
                others.set_offsets(np.array(pos, dtype=float))
            if mark is not None:
                x, y, v = tracks.moving[rid]
                mark.set_offsets([[-y[i], x[i]]] if v[i] else np.zeros((0, 2)))

    # blitting: the static parts are drawn once, every frame redraws only the moving artists over them
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    writer = _PaletteWriter(fps=frames / (steps * step_length))
    with writer.saving(fig, path, dpi):
        for i in idx:
            fig.canvas.restore_region(background)
            update(i)
            for art in [*dynamic, clock]:
                fig.draw_artist(art)
            writer.grab_frame()
    plt.close(fig)
    return Result(path, len(idx), path.stat().st_size, source, rid, float(removed["sim_traj_delta"]),
                  steps * step_length, steps * step_length / frames)
