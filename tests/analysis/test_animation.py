"""Watch the counterfactual (analysis.animation): the gallery scenes are animated over the horizon, control
branch and deletion branch side by side, written to figures/ and embedded in index.html."""

from __future__ import annotations

import base64
import io
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image, ImageChops

from analysis import animation
from analysis.gallery import ANIMATION_BUDGET
from analysis.load import load_inputs
from analysis.report import build_report
from analysis.synthetic import make_synthetic, write_synthetic
from attnimp_sumo.common.config import ReportConfig


def _frames(data: bytes) -> list[Image.Image]:
    im = Image.open(io.BytesIO(data))
    out = []
    for k in range(getattr(im, "n_frames", 1)):
        im.seek(k)
        out.append(im.convert("RGB"))
    return out


def test_every_gallery_scene_is_animated_and_embedded_in_the_page(tmp_path):
    sp, cd, _ = write_synthetic(tmp_path / "in", n_scenes=16, seed=3)
    index = build_report([sp], [cd], tmp_path / "rep", ReportConfig(bootstrap=30, gallery=2))
    figs = tmp_path / "rep" / "figures"
    page = index.read_text(encoding="utf-8")
    md = (tmp_path / "rep" / "report.md").read_text()
    total = 0
    for i in range(2):
        f = figs / f"gallery_{i:02d}_animation.png"
        data = f.read_bytes()
        total += len(data)
        im = Image.open(io.BytesIO(data))
        assert im.format == "PNG" and im.is_animated  # an APNG
        assert im.n_frames == animation.FRAMES == 20
        assert im.size[0] > 400 and im.size[1] > 300
        assert "data:image/png;base64," + base64.b64encode(data).decode("ascii") in page
        assert f"figures/{f.name}" in md
        frames = _frames(data)
        assert ImageChops.difference(frames[0], frames[-1]).getbbox() is not None  # things move
    assert total < ANIMATION_BUDGET
    # the caption says what is drawn and where the other vehicles come from
    assert "left the control branch, right the branch with" in page
    assert "other vehicles at their t0 positions in both panels" in page
    assert "Each scene is also animated (2 animation(s)" in md


def _scene(tmp_path: Path, n_scenes: int = 3, seed: int = 1):
    scores, cfs, _ = make_synthetic(n_scenes=n_scenes, seed=seed)
    sp = tmp_path / "s.parquet"
    scores.to_parquet(sp, index=False)
    (tmp_path / "cf").mkdir()
    cfs.to_parquet(tmp_path / "cf" / "counterfactuals.parquet", index=False)
    inputs = load_inputs([sp], [tmp_path / "cf"])
    sid = inputs.agents["scene_id"].iloc[0]
    return inputs.agents[inputs.agents["scene_id"] == sid], inputs.cf[inputs.cf["scene_id"] == sid]


def test_a_gif_has_the_same_frames(tmp_path):
    agents, cf = _scene(tmp_path)
    res = animation.write_scene_animation(tmp_path / "a.gif", agents, cf, "attention_last", "scene")
    im = Image.open(res.path)
    assert im.format == "GIF" and im.n_frames == res.frames == animation.FRAMES
    assert res.size == res.path.stat().st_size < 400_000
    assert res.horizon == 8.0 and abs(res.interval - 0.4) < 1e-9
    d = agents["sim_traj_delta"].to_numpy(float)
    assert res.removed == agents["agent_id"].iloc[int(np.argmax(d))]  # the deletion that moved the ego most
    assert im.info["loop"] == 0


def test_recorded_agent_tracks_are_used_when_the_run_has_them(tmp_path):
    agents, cf = _scene(tmp_path)
    ids = list(agents["agent_id"])
    steps = 80

    def tracks(row):  # every agent drives along +x from its t0 position; a deleted one is absent
        xs, ys, vs = [], [], []
        for _, a in agents.iterrows():
            gone = a["agent_id"] in list(row["removed_ids"])
            xs.append((a["x"] + 0.8 * np.arange(1, steps + 1)).astype(np.float32) * (not gone))
            ys.append(np.full(steps, a["y"], np.float32) * (not gone))
            vs.append(np.full(steps, not gone))
        return pd.Series({"agent_ids": ids, "agent_x": xs, "agent_y": ys, "agent_valid": vs})

    cf = pd.concat([cf.reset_index(drop=True), cf.reset_index(drop=True).apply(tracks, axis=1)], axis=1)
    res = animation.write_scene_animation(tmp_path / "r.png", agents, cf, "attention_last", "scene")
    assert "recorded tracks (record_agents)" in res.agents_source
    assert Image.open(res.path).n_frames == animation.FRAMES


def test_without_branches_there_is_no_animation(tmp_path):
    agents, cf = _scene(tmp_path)
    assert animation.write_scene_animation(tmp_path / "x.png", agents, cf[cf["branch"] != "control"], "attention_last") is None
    no_sim = agents.assign(sim_traj_delta=np.nan)
    assert animation.write_scene_animation(tmp_path / "y.png", no_sim, cf, "attention_last") is None


def test_the_dataset_scene_moves_the_other_vehicles_of_the_control_panel(tmp_path):
    from attnimp_sumo.common.config import HorizonConfig, SceneConfig
    from attnimp_sumo.scenes.build import build_scene
    from attnimp_sumo.scenes.shards import shard_bytes
    from tests import scene_fixtures as fx

    scene = build_scene(fx.leader_ahead_of_ego(), fx.straight_two_lane_road_with_junction(), "ego", fx.T0,
                        scenario="synthetic", seed=1, horizon=HorizonConfig(),
                        scene_cfg=SceneConfig(lane_segment_length=10.0), step_length=fx.DT)
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "shard-00000.npz").write_bytes(shard_bytes([scene]))
    pd.DataFrame({"scene_id": [scene.scene_id], "scenario": ["synthetic"], "split": ["test"],
                  "shard": ["shard-00000.npz"], "num_agents": [scene.num_agents],
                  "num_nodes": [scene.num_nodes]}).to_parquet(ds / "index.parquet")
    scores, cfs, _ = make_synthetic(n_scenes=1, seed=0)
    scores["scene_id"], cfs["scene_id"] = scene.scene_id, scene.scene_id
    (tmp_path / "in").mkdir()
    scores.to_parquet(tmp_path / "in" / "s.parquet", index=False)
    cfs.to_parquet(tmp_path / "in" / "counterfactuals.parquet", index=False)
    build_report([tmp_path / "in" / "s.parquet"], [tmp_path / "in"], tmp_path / "rep",
                 ReportConfig(bootstrap=20, gallery=1), dataset=str(ds))
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "in the control panel their futures from the dataset's scene" in md
    assert Image.open(tmp_path / "rep" / "figures" / "gallery_00_animation.png").n_frames == animation.FRAMES
