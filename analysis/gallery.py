"""The report's gallery: the scenes with the largest and the smallest simulated effect, drawn with the
lanes of the dataset when given and animated within :data:`ANIMATION_BUDGET` (:func:`_gallery`, a step of
``report.compute``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from analysis import animation, figures
from analysis.load import Inputs


def _scenes_for(dataset: str | None, scene_ids: list[str]) -> tuple[dict, dict[str, list[np.ndarray]], str]:
    """The gallery scenes of the dataset (``attnimp_sumo.common.scene.Scene``) and their lanes as (2, 2)
    segments in the ego frame, with a sentence for the caption; empty when there is no dataset."""
    if not dataset:
        return {}, {}, "Lanes are not in the scores or counterfactuals files; pass --dataset DIR to draw them."
    try:
        from attnimp_sumo.scenes.shards import load_shard, read_index
    except ImportError as e:
        return {}, {}, f"Lanes not drawn: attnimp_sumo.scenes.build is not available ({e})."
    try:  # only the shards that hold gallery scenes are read
        idx = read_index(dataset)
        shards = list(dict.fromkeys(idx.loc[idx["scene_id"].isin(scene_ids), "shard"]))
        scenes = {s.scene_id: s for sh in shards for s in load_shard(Path(dataset) / sh)}
    except Exception as e:  # a broken optional input must not stop the report
        return {}, {}, f"Lanes not drawn: {dataset} could not be read ({str(e).splitlines()[0] if str(e) else type(e).__name__})."
    out, found = {}, {}
    for sid in scene_ids:
        s = scenes.get(sid)
        if s is not None:
            found[sid] = s
            a, b = s.node_ctr - s.node_vec / 2, s.node_ctr + s.node_vec / 2
            out[sid] = [np.stack([a[i], b[i]]) for i in range(s.num_nodes)]
    return found, out, f"Lanes from {dataset} ({len(out)} of {len(scene_ids)} gallery scenes found there)."


def _step_length(cf_dirs: tuple[str, ...]) -> float:
    """[s] per simulated step, from the first counterfactuals folder's config.toml (0.1 when not recorded)."""
    import tomllib

    for d in cf_dirs:
        try:
            with (Path(d) / "config.toml").open("rb") as fh:
                v = tomllib.load(fh).get("sim", {}).get("step_length")
            if isinstance(v, int | float) and v > 0:
                return float(v)
        except (OSError, tomllib.TOMLDecodeError):
            continue
    return 0.1

ANIMATION_BUDGET = 2_000_000  # [bytes] all the animations of one report together


def _animations(a0: pd.DataFrame, inputs: Inputs, chosen: list[str], cf_by: dict, ds_scenes: dict, lanes: dict,
                attention: str, out_figs: Path) -> tuple[list[tuple[str, tuple[str, str]]], str]:
    """One animation per gallery scene (figures/gallery_NN_animation.png, APNG), within ANIMATION_BUDGET
    (an animation that would pass it is drawn again at a lower resolution, else left out and said so);
    returns [(scene id, (file name, caption))] and a sentence for the gallery's text."""
    step = _step_length(inputs.cf_dirs)
    total, out, left_out = 0, [], []
    for i, sid in enumerate(chosen):
        name = f"gallery_{i:02d}_animation.png"
        g, cf = a0[a0["scene_id"] == sid], cf_by.get(sid, inputs.cf.iloc[:0])
        res = None
        for dpi in (animation.DPI, animation.DPI * 2 // 3):
            res = animation.write_scene_animation(out_figs / name, g, cf, attention, sid, lanes.get(sid),
                                                  ds_scenes.get(sid), step, dpi=dpi)
            if res is None or total + res.size <= ANIMATION_BUDGET:
                break
        if res is None:
            left_out.append(f"{sid} (no control or leave-one-out branch)")
            continue
        if total + res.size > ANIMATION_BUDGET:
            (out_figs / name).unlink()
            left_out.append(f"{sid} (the animations of a report are capped at {ANIMATION_BUDGET / 1e6:g} MB)")
            continue
        total += res.size
        out.append((sid, (name, (
            f"{sid}, {res.horizon:g} s in {res.frames} frames {res.interval:.2g} s apart: left the control branch, right "
            f"the branch with {res.removed} deleted (the deletion that moved the ego most, sim traj delta {res.delta:.3g} m; "
            f"red circle: that vehicle, red cross: where it was at t0). Red square: the ego on its simulated track (grey on "
            f"the right: the control ego); blue: the model's predicted ego trajectory ({a0['a2a_kind'].iloc[0]}), before "
            f"the deletion on the left and after it on the right, the hollow marker where it puts the ego at that time; "
            f"{res.agents_source}."))))
    text = (f" Each scene is also animated ({len(out)} animation(s), {total / 1e3:.0f} kB)." if out else "")
    if left_out:
        text += " No animation for " + "; ".join(left_out) + "."
    return out, text


def _gallery(agents, cfg, dataset, figs, inputs, kinds, out_figs):  # noqa: ANN001, ANN202 - a step of compute
    """The gallery (first A2A kind): the scenes with the largest and the smallest largest-sim-delta, drawn
    and animated; every figure so far is written into ``out_figs``."""
    # gallery (first A2A kind): the scenes with the largest and the smallest largest-sim-delta
    a0 = agents[agents["a2a_kind"] == kinds[0]]
    per = a0.groupby("scene_id")["sim_traj_delta"].max().dropna().sort_values()
    n_big = (cfg.gallery + 1) // 2
    chosen = list(per.index[::-1][:n_big]) + [s for s in per.index[: cfg.gallery - n_big] if s not in per.index[::-1][:n_big]]
    ds_scenes, lanes, lanes_text = _scenes_for(dataset, chosen) if chosen else ({}, {}, "")
    gallery = []
    cf_by = dict(tuple(inputs.cf[inputs.cf["scene_id"].isin(chosen)].groupby("scene_id")))
    for i, sid in enumerate(chosen):
        g = a0[a0["scene_id"] == sid]
        kind = "large" if i < n_big else "small"
        name = f"gallery_{i:02d}.png"
        figs[name] = figures.gallery_scene(g, cf_by.get(sid, inputs.cf.iloc[:0]), cfg.attention,
                                           f"{sid}\n{kind} effect: largest sim delta {per[sid]:.3g} m", lanes.get(sid))
        gallery.append((name, f"{sid}: {kind} effect, the largest sim traj delta of its deletions is {per[sid]:.3g} m"))
    for name, png in figs.items():
        (out_figs / name).write_bytes(png)
    anims, anim_text = _animations(a0, inputs, chosen, cf_by, ds_scenes, lanes, cfg.attention, out_figs)
    by_scene = {sid: [] for sid in chosen}
    for sid, item in anims:
        by_scene[sid].append(item)
    gallery = [x for (name, cap), sid in zip(gallery, chosen, strict=True) for x in [(name, cap), *by_scene[sid]]]
    return a0, anim_text, gallery, lanes_text
