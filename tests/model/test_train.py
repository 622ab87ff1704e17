"""Training, checkpoints, evaluation and the train / evaluate commands, on synthetic constant-velocity roads."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pandas as pd
import pytest
import torch

from attnimp_sumo.bench.model import synthetic_scene
from attnimp_sumo.cli import main
from attnimp_sumo.common.config import ModelConfig, TrainConfig
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.checkpoints import FORMAT_VERSION, load_checkpoint, read_checkpoint, save_checkpoint
from attnimp_sumo.model.evaluate import (
    constant_acceleration,
    constant_velocity,
    constant_velocity_along_lane,
    evaluate_scenes,
)
from attnimp_sumo.model.network import build_model
from attnimp_sumo.model.train import fit, prediction_loss
from attnimp_sumo.scenes.shards import shard_bytes

torch.set_num_threads(1)

TINY = ModelConfig(hidden=16, actor_channels=(8, 16), mapnet_blocks=1, m2m_blocks=1, heads=2,
                   dilation_scales=(1, 2, 4))


def tiny_train_config(**kw) -> TrainConfig:
    return TrainConfig(**{"epochs": 2, "batch_size": 2, "lr": 3e-3, "seed": 5, **kw})


def write_synthetic_dataset(path: Path, counts: dict[str, int]) -> Path:
    """A dataset folder of the scenes-module layout: one shard per split, index.parquet."""
    path.mkdir(parents=True)
    rows, seed = [], 0
    for split, n in counts.items():
        scenes = [synthetic_scene(seed + i, num_agents=4 + i % 3) for i in range(n)]
        seed += n
        name = f"shard-{split}.npz"
        (path / name).write_bytes(shard_bytes(scenes))
        rows += [dict(scene_id=s.scene_id, scenario=s.scenario, split=split, shard=name,
                      num_agents=s.num_agents, num_nodes=s.num_nodes) for s in scenes]
    pd.DataFrame(rows).to_parquet(path / "index.parquet")
    return path


def test_a_few_adam_steps_on_four_scenes_drive_the_loss_down():
    scenes = [synthetic_scene(i, num_agents=4, road_half_length=60.0) for i in range(4)]
    batch = collate(scenes)
    model = build_model(TINY, seed=0)
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    cfg = TrainConfig()
    losses = []
    for _ in range(25):
        loss, _ = prediction_loss(model(batch), batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.3 * losses[0], losses[::5]


def test_loss_ignores_invalid_future_steps():
    scene = synthetic_scene(2, num_agents=4)  # the last agent leaves half way
    batch = collate([scene])
    model = build_model(TINY, seed=0)
    out = model(batch)
    base = prediction_loss(out, batch, TrainConfig())[1]
    # garbage where the future is invalid must not change the loss
    batch.fut_xy[~batch.fut_valid] = 1e4
    assert prediction_loss(out, batch, TrainConfig())[1] == base


def test_the_same_seed_gives_the_same_weights_and_resume_continues_the_same_run(tmp_path):
    train = [synthetic_scene(i, num_agents=4) for i in range(4)]
    val = [synthetic_scene(10 + i, num_agents=4) for i in range(2)]
    cfg = tiny_train_config()
    fit(TINY, cfg, train, val, tmp_path / "a", progress=False)
    fit(TINY, cfg, train, val, tmp_path / "b", progress=False)
    # interrupted after epoch 1 (time limit), then resumed with the same config
    cut = dataclasses.replace(cfg, time_limit=1e-9)
    first = fit(TINY, cut, train, val, tmp_path / "c", progress=False)
    assert first["stopped_early"] and first["epochs_done"] == 1
    fit(TINY, cut, train, val, tmp_path / "c", resume=True, progress=False)
    wa = load_checkpoint(tmp_path / "a" / "last.pt").state_dict()
    for other in ("b", "c"):
        wo = load_checkpoint(tmp_path / other / "last.pt").state_dict()
        for k in wa:
            assert torch.equal(wa[k], wo[k]), (other, k)
    ck = read_checkpoint(tmp_path / "a" / "best.pt")[1]
    assert ck["format_version"] == FORMAT_VERSION and "val_ego_minFDE6" in ck["metrics"]


def test_resume_accepts_a_run_saved_before_a_config_field_existed_but_not_another_config(tmp_path):
    train = [synthetic_scene(i, num_agents=4) for i in range(4)]
    cfg = tiny_train_config(time_limit=1e-9)
    fit(TINY, cfg, train, [], tmp_path / "a", progress=False)
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    del ck["train_config"]["pair_rank_weight"]  # as written before the field was added (default: off)
    torch.save(ck, tmp_path / "a" / "last.pt")
    assert fit(TINY, cfg, train, [], tmp_path / "a", resume=True, progress=False)["epochs_done"] == 2
    with pytest.raises(ValueError, match="another \\[train\\] config"):
        fit(TINY, dataclasses.replace(cfg, lr=1e-4), train, [], tmp_path / "a", resume=True, progress=False)


def _saved(tmp_path: Path) -> tuple[Path, dict]:
    p = tmp_path / "m.pt"
    save_checkpoint(p, build_model(TINY, seed=0))
    return p, torch.load(p, weights_only=True)


def test_checkpoint_of_another_format_version_is_refused_in_one_line(tmp_path):
    p, ck = _saved(tmp_path)
    ck["format_version"] = FORMAT_VERSION + 1
    torch.save(ck, p)
    with pytest.raises(ValueError, match="format_version") as e:
        load_checkpoint(p)
    assert "\n" not in str(e.value)


def test_checkpoint_of_another_config_is_refused_in_one_line(tmp_path):
    p, ck = _saved(tmp_path)
    with pytest.raises(ValueError, match="hidden") as e:
        load_checkpoint(p, expected=dataclasses.replace(TINY, hidden=32))
    assert "\n" not in str(e.value)
    # weights that do not fit the config they claim
    ck["model_config"]["hidden"] = 32
    torch.save(ck, p)
    with pytest.raises(ValueError, match="do not match") as e:
        load_checkpoint(p)
    assert "\n" not in str(e.value)
    ck["model_config"]["a2a_kind"] = "gat"
    torch.save(ck, p)
    with pytest.raises(ValueError, match="a2a_kind") as e:
        load_checkpoint(p)
    assert "\n" not in str(e.value)


def test_checkpoint_with_nan_weights_is_refused_in_one_line(tmp_path):
    p, ck = _saved(tmp_path)
    k = next(iter(ck["state_dict"]))
    ck["state_dict"][k] = ck["state_dict"][k].clone().fill_(math.nan)
    torch.save(ck, p)
    with pytest.raises(ValueError, match="NaN") as e:
        load_checkpoint(p)
    assert "\n" not in str(e.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable") as e:
        load_checkpoint(tmp_path / "junk.pt")


def test_baselines_are_exact_on_constant_velocity_traffic_on_straight_lanes():
    scenes = [synthetic_scene(i, num_agents=6) for i in range(3)]
    batch = collate(scenes)
    valid = batch.fut_valid
    for fn in (constant_velocity, constant_acceleration, constant_velocity_along_lane):
        pred = fn(batch)
        err = (pred - batch.fut_xy).norm(dim=-1)[valid]
        assert float(err.max()) < 1e-3, fn.__name__
    res = evaluate_scenes(None, scenes)
    assert res["predictors"]["cv"]["ego"]["8s"]["minFDE"] < 1e-3
    assert res["predictors"]["cv"]["all"]["8s"]["count"] < res["predictors"]["cv"]["all"]["3s"]["count"]


def test_lane_baseline_follows_a_lane_that_turns_where_constant_velocity_goes_straight():
    scene = synthetic_scene(1, num_agents=2)
    batch = collate([scene])
    # bend the ego's lane 90 degrees left at x = 20 m: nodes beyond it go up along +y
    ctr, vec = batch.node_ctr, batch.node_vec
    ego_lane = (ctr[:, 1].abs() < 0.1) & (vec[:, 0] > 0)
    beyond = ego_lane & (ctr[:, 0] > 20)
    ctr[beyond] = torch.stack([torch.full_like(ctr[beyond, 0], 20.0), ctr[beyond, 0] - 20.0], 1)
    vec[beyond] = torch.tensor([0.0, 2.0])
    lane = constant_velocity_along_lane(batch)[0]
    cv = constant_velocity(batch)[0]
    speed = float(batch.hist_speed[0, -1])
    assert speed * 8 > 40  # the ego gets well past the bend
    assert abs(float(lane[-1, 0]) - 20.0) < 1.5 and float(lane[-1, 1]) > 10
    assert abs(float(cv[-1, 1])) < 1e-4


def test_train_and_evaluate_commands_write_checkpoints_metrics_and_refuse_a_used_folder(tmp_path, capsys):
    ds = write_synthetic_dataset(tmp_path / "ds", {"train": 4, "val": 2, "test": 2})
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        "[model]\nhidden = 16\nactor_channels = [8, 16]\nmapnet_blocks = 1\nm2m_blocks = 1\nheads = 2\n"
        "dilation_scales = [1, 2]\n[train]\nepochs = 2\nbatch_size = 2\ntime_limit = 1e-9\n"
    )
    out = tmp_path / "run"
    train = ["train", "--config", str(cfg), "--dataset", str(ds), "--out", str(out), "--quiet"]
    assert main(train) == 0  # stops after epoch 1 (time limit)
    assert {p.name for p in out.iterdir()} >= {"last.pt", "best.pt", "metrics.json", "config.toml"}
    assert json.loads((out / "metrics.json").read_text())["epochs_done"] == 1
    assert main(train) == 2
    assert "--resume" in capsys.readouterr().err
    assert main([*train, "--resume"]) == 0
    assert json.loads((out / "metrics.json").read_text())["epochs_done"] == 2
    capsys.readouterr()
    ev = tmp_path / "eval"
    assert main(["evaluate", "--checkpoint", str(out / "best.pt"), "--dataset", str(ds), "--out", str(ev),
                 "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "cv_lane" in printed and "minFDE" in printed
    m = json.loads((ev / "metrics.json").read_text())
    assert m["scenes"] == 2 and set(m["predictors"]) == {"model", "cv", "ca", "cv_lane"}
    assert m["predictors"]["model"]["ego"]["8s"]["count"] == 2
    assert main(["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), "--dataset", str(ds),
                 "--out", str(tmp_path / "e2")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


SHIPPED = Path(__file__).resolve().parents[2] / "attnimp_sumo" / "checkpoints"


@pytest.mark.parametrize("kind", ["lanegcn", "transformer", "lanegcn-cf", "transformer-cf"])
def test_shipped_checkpoint_loads_strictly_and_reproduces_its_recorded_metrics(kind):
    """The committed checkpoint, with the model config of the committed train config, on the committed
    test-split subset: the metrics recorded beside it to 1e-3 m (CPU float round-off only)."""
    from attnimp_sumo.common import config as cfgmod
    from attnimp_sumo.scenes.shards import load_shard

    expected = cfgmod.load_section(ModelConfig, cfgmod.read_toml(SHIPPED.parent / "configs" / f"{kind}.toml"), "model")
    model = load_checkpoint(SHIPPED / f"{kind}.pt", expected=expected)
    assert (SHIPPED / f"{kind}.pt").stat().st_size < 20e6
    recorded = json.loads((SHIPPED / "subset_metrics.json").read_text())
    scenes = load_shard(SHIPPED / "test_subset.npz")
    assert [s.scene_id for s in scenes] == recorded["scenes"]
    got = evaluate_scenes(model, scenes, baselines=("cv",))["predictors"]
    want = recorded["metrics"][kind]
    for name in ("model", "cv"):
        for group in ("ego", "all"):
            for h in ("3s", "8s"):
                for m in ("minADE", "minFDE", "ADE1", "FDE1", "miss"):
                    assert abs(got[name][group][h][m] - want[name][group][h][m]) <= 1e-3, (name, group, h, m)


def test_a_trained_checkpoint_records_the_networks_of_its_training_and_validation_runs(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", {"train": 4, "val": 2, "test": 2})
    runs = [{"run": "r1", "split": "train", "net_sha256": "a" * 64}, {"run": "r2", "split": "train", "net_sha256": "b" * 64},
            {"run": "r3", "split": "val", "net_sha256": "c" * 64}, {"run": "r4", "split": "test", "net_sha256": "d" * 64},
            {"run": "r5", "split": "train", "net_sha256": ""}]
    (ds / "build_report.json").write_text(json.dumps({"runs": runs}))
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        "[model]\nhidden = 16\nactor_channels = [8, 16]\nmapnet_blocks = 1\nm2m_blocks = 1\nheads = 2\n"
        "dilation_scales = [1, 2]\n[train]\nepochs = 1\nbatch_size = 2\n"
    )
    assert main(["train", "--config", str(cfg), "--dataset", str(ds), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    for name in ("best.pt", "last.pt"):
        nets = read_checkpoint(tmp_path / "run" / name)[1]["networks"]
        assert nets == {"training": ["a" * 64, "b" * 64], "validation": ["c" * 64]}, name


def test_native_bfloat16_reads_the_cpu_flags(tmp_path) -> None:
    from attnimp_sumo.cli.train import native_bfloat16

    avx2 = tmp_path / "avx2"
    avx2.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n\nprocessor\t: 1\nflags\t\t: fpu avx2\n")
    bf16 = tmp_path / "bf16"
    bf16.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16\n")
    amx = tmp_path / "amx"
    amx.write_text("flags\t: avx2 amx_tile amx_bf16\n")
    assert not native_bfloat16(str(avx2))
    assert native_bfloat16(str(bf16)) and native_bfloat16(str(amx))
    assert native_bfloat16(str(tmp_path / "missing"))  # no evidence, no warning
