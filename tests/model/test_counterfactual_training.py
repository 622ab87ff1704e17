"""Training on the simulator's counterfactuals (issue 13): the leave-one-out sample of the harness, the pool of
(factual scene, branch scenes), the paired difference loss, `attnimp train --branches` end to end with resume,
and the counterfactual metrics of `attnimp evaluate --counterfactuals`, on the tiny real run of
test_branch_scenes."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from attnimp_sumo.cli import main
from attnimp_sumo.common.config import CounterfactualConfig, TrainConfig
from attnimp_sumo.model import cf_eval
from attnimp_sumo.model.batch import collate
from attnimp_sumo.model.network import build_model
from attnimp_sumo.model.pairs import load_pool, pair_loss
from attnimp_sumo.scenes import shards as sh
from attnimp_sumo.scoring.attention import drop_agents
from attnimp_sumo.sim.counterfactual import loo_agents, sample_draw
from tests.model.test_train import TINY
from tests.scenes.test_branch_scenes import Study

TINY_TOML = ("[model]\nhidden = 16\nactor_channels = [8, 16]\nmapnet_blocks = 1\nm2m_blocks = 1\nheads = 2\n"
             "dilation_scales = [1, 2]\ninputs = {inputs}\n[train]\nepochs = 2\nbatch_size = 6\nlr = 0.003\n"
             "train_split = \"{split}\"\nval_split = \"none\"\nbranch_groups = 1\nbranches_per_group = 2\n"
             "pair_weight = 1.0\npair_log_weight = 0.5\n")


# ------------------------------------------------------------------------------ the harness's sample


def test_loo_sample_keeps_the_nearest_and_a_stable_hashed_share_of_the_rest():
    ids = tuple(f"veh{i}" for i in range(400))
    assert loo_agents(ids, CounterfactualConfig()) == ids  # the default: every agent
    cfg = CounterfactualConfig(loo_nearest=3, loo_sample=0.25)
    a = loo_agents(ids, cfg, "scene-a")
    assert a[:3] == ids[:3]
    assert a == loo_agents(ids, cfg, "scene-a")  # the same on a rerun or another chunking
    assert a != loo_agents(ids, cfg, "scene-b")
    share = (len(a) - 3) / (len(ids) - 3)
    assert 0.18 < share < 0.32, share
    assert all(sample_draw("scene-a", v) < 0.25 for v in a[3:])
    assert loo_agents(ids, CounterfactualConfig(loo_nearest=5, loo_sample=0.0), "s") == ids[:5]
    with pytest.raises(ValueError, match="loo_nearest must be >= 0 and loo_sample in"):
        CounterfactualConfig(loo_sample=1.5)


# ------------------------------------------------------------------------------------ pool and loss


def _split(study: Study) -> str:  # noqa: F811
    return str(study.index["split"].iloc[0])


def test_pool_groups_every_branch_scene_with_its_factual_scene(study: Study) -> None:
    pool = load_pool([study.out], split=_split(study), quiet=True)
    idx = study.index[study.index["branch"].isin(["loo", "remove_all"])]
    assert pool.num_branches == len(idx) > 0
    for f, brs in zip(pool.factual, pool.branches, strict=True):
        assert f.scene_id in study.factual
        for b in brs:
            assert b.scene_id.startswith(f.scene_id + "#")
            np.testing.assert_array_equal(b.hist_xy[0], f.hist_xy[0])  # the ego's history is the factual's
    scenes, pairs = pool.draw(np.random.default_rng(0), 2, 2)
    assert pairs and all(scenes[i].scene_id + "#" in scenes[j].scene_id + "#" for i, j in pairs)


def test_pair_loss_is_zero_for_the_control_and_trains_the_predicted_change(study: Study) -> None:
    pool = load_pool([study.out], split=_split(study), quiet=True)
    g = max(range(len(pool)), key=lambda i: len(pool.branches[i]))
    f, brs = pool.factual[g], pool.branches[g]
    control = study.branches[f.scene_id + "#control"]
    cfg = TrainConfig(pair_weight=1.0, pair_log_weight=0.5, branches_per_group=1)
    torch.manual_seed(0)
    model = build_model(dataclass_inputs(study), seed=0)
    b = collate([f, control])
    loss, st = pair_loss(model(b), b, [(0, 1)], cfg)
    assert st["pair_vec"] == pytest.approx(0.0, abs=1e-6) and st["pair_log"] == pytest.approx(0.0, abs=1e-4)
    # a deletion that moved the ego in the simulation: the term is positive and falls when trained on
    moved = [x for x in brs if np.abs(x.fut_xy[0] - f.fut_xy[0]).max() > 0.05]
    if not moved:
        pytest.skip("no deletion moved the ego in this tiny run")
    batch = collate([f, *moved])
    pairs = [(0, j + 1) for j in range(len(moved))]
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss, st = pair_loss(model(batch), batch, pairs, cfg)
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first, (first, float(loss.detach()))


def dataclass_inputs(study: Study):  # noqa: F811
    import dataclasses

    feats = sh.dataset_features(study.dataset)
    return dataclasses.replace(TINY, inputs=tuple(x for x in ("tl_state", "signals", "lanes") if x in feats))


# ------------------------------------------------------------------------------------------ the CLI


def _tiny_config(study: Study, path: Path) -> Path:  # noqa: F811
    inputs = list(dataclass_inputs(study).inputs)
    path.write_text(TINY_TOML.format(inputs=json.dumps(inputs), split=_split(study)))
    return path


def test_train_with_branches_resumes_to_the_same_weights_and_refuses_bad_input(
        study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: F811
    cfg = _tiny_config(study, tmp_path / "tiny.toml")
    base = ["train", "--config", str(cfg), "--dataset", str(study.dataset), "--branches", str(study.out), "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    hist = json.loads((tmp_path / "a" / "metrics.json").read_text())["history"]
    assert hist[-1]["train_pair_vec"] > 0 and math.isfinite(hist[-1]["train_pair_log"])
    # killed after epoch 1: resume continues to the same weights
    one = cfg.read_text().replace("epochs = 2", "epochs = 2\ntime_limit = 1e-9")
    (tmp_path / "one.toml").write_text(one)
    b = ["train", "--config", str(tmp_path / "one.toml"), "--dataset", str(study.dataset), "--branches",
         str(study.out), "--quiet", "--out", str(tmp_path / "b")]
    assert main(b) == 0
    ck = torch.load(tmp_path / "b" / "last.pt", weights_only=True)
    assert ck["epoch"] == 1
    (tmp_path / "b" / "config.toml").unlink()  # the time limit differs; the rest of the run is the same
    ck["train_config"]["time_limit"] = 0.0
    ck["history"][-1]["stop_reason"] = ""
    torch.save(ck, tmp_path / "b" / "last.pt")
    assert main([*base, "--out", str(tmp_path / "b"), "--resume"]) == 0
    wa = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["state_dict"]
    wb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    capsys.readouterr()
    # branch_groups without a branch dataset, a factual dataset given as a branch dataset: one line each
    no = ["train", "--config", str(cfg), "--dataset", str(study.dataset), "--quiet"]
    assert main([*no, "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert "no branch dataset; give --branches" in err and len(err.splitlines()) == 1
    assert main([*no, "--branches", str(study.dataset), "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a branch dataset" in err and len(err.splitlines()) == 1


def test_pool_refuses_branches_whose_factual_scene_is_missing_by_id(study: Study, tmp_path: Path) -> None:
    fdir = tmp_path / "factual"
    shutil.copytree(study.dataset, fdir)
    idx = sh.read_index(fdir)
    gone = sorted(set(study.index.loc[study.index["branch"] == "loo", "factual_scene_id"]))[0]
    idx[idx["scene_id"] != gone].to_parquet(fdir / "index.parquet", index=False)
    bdir = tmp_path / "br"
    shutil.copytree(study.out, bdir)
    text = (bdir / "config.toml").read_text().replace(str(study.dataset.resolve()), str(fdir.resolve()))
    (bdir / "config.toml").write_text(text)
    with pytest.raises(ValueError, match="have no factual scene") as e:
        load_pool([bdir], split=_split(study), quiet=True)
    assert gone in str(e.value)


# --------------------------------------------------------------------------------- evaluate metrics


def test_rank_metrics_on_hand_made_deletions():
    df = pd.DataFrame({"scene_id": ["a"] * 3 + ["b"] * 3 + ["c"] * 2,
                       "sim_delta": [0.0, 2.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0],
                       "p": [0.1, 0.9, 0.3, 0.0, 0.5, 0.2, 0.3, 0.1]})
    rho, p1, n = cf_eval.per_scene(df, "p", floor=0.01)
    assert n == 2  # scene c never moved the ego
    assert p1 == pytest.approx(0.5)  # a: the top is right; b: the model's top moved nothing
    # a ranks perfectly (1); b: ranks [1, 3, 2] against [3, 1.5, 1.5]: -1.5 / sqrt(2 * 1.5)
    assert rho == pytest.approx((1.0 - 1.5 / math.sqrt(3.0)) / 2)
    assert cf_eval.auroc(np.array([0.1, 0.9, 0.3]), np.array([False, True, False])) == 1.0
    assert cf_eval.auroc(np.array([0.5, 0.5]), np.array([False, True])) == 0.5
    assert math.isnan(cf_eval.auroc(np.array([1.0]), np.array([True])))
    assert cf_eval.population("grid-s3") == "generated" and cf_eval.population("rand-s131-dense") == "generated"
    assert cf_eval.population("bologna-pasubio") == "bologna-pasubio"


def test_evaluate_counterfactuals_scores_the_deletion_scene_against_the_simulated_future(
        study: Study, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:  # noqa: F811
    torch.manual_seed(0)
    model = build_model(dataclass_inputs(study), seed=0)
    from attnimp_sumo.model.checkpoints import save_checkpoint

    save_checkpoint(tmp_path / "m.pt", model)
    split = _split(study)
    out = tmp_path / "ev"
    assert main(["evaluate", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(study.dataset), "--split",
                 split, "--counterfactuals", str(study.cf), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "counterfactuals (noise floor" in printed
    res = json.loads((out / "counterfactuals.json").read_text())
    rec = pd.read_parquet(out / "counterfactual_branches.parquet")
    import pyarrow.parquet as pq

    from attnimp_sumo.common import schemas

    assert pq.read_schema(out / "counterfactual_branches.parquet").remove_metadata() == schemas.COUNTERFACTUAL_BRANCHES
    assert not [q.name for q in out.iterdir() if q.name.endswith(".tmp")]  # written through a rename
    n_loo = int((study.table["branch"] == "loo").sum())
    assert res["all"]["branches"]["loo"]["count"] == n_loo == int((rec["branch"] == "loo").sum())
    # one branch by hand: the deletion scene's top mode against the ego's simulated branch future
    r = rec[rec["branch"] == "loo"].iloc[0]
    sc = study.factual[r["scene_id"]]
    row = study.table[(study.table["scene_id"] == r["scene_id"]) & (study.table["branch"] == "loo")
                      & study.table["removed_ids"].map(lambda x: list(x) == list(r["removed_ids"]))].iloc[0]
    keep = [i for i, a in enumerate(sc.agent_ids) if str(a) not in set(r["removed_ids"])]
    with torch.no_grad():
        b = collate([drop_agents(sc, keep)])
        o = model(b)
    e = int(b.ego_index[0])
    top = o.traj[e, int(o.mode_logits[e].argmax())].numpy().astype(np.float64)
    gt = np.column_stack([row["ego_x"], row["ego_y"]])[: sc.future_len]
    assert r["cf_ade1"] == pytest.approx(float(np.linalg.norm(top - gt, axis=-1).mean()), rel=1e-5)
    assert r["sim_delta"] == pytest.approx(float(row["sim_traj_delta"]))
    # the factual ADE1 of each scene: the top mode of the whole scene against the ego's recorded future
    fac = rec.drop_duplicates("scene_id")
    assert len(fac) >= 1
    for _, f in fac.iterrows():
        sc = study.factual[f["scene_id"]]
        with torch.no_grad():
            b = collate([sc])
            o = model(b)
        e = int(b.ego_index[0])
        top = o.traj[e, int(o.mode_logits[e].argmax())].numpy().astype(np.float64)
        want = float(np.linalg.norm(top - sc.fut_xy[0].astype(np.float64), axis=-1).mean())
        assert f["factual_ade1"] == pytest.approx(want, rel=1e-5), f["scene_id"]
    assert main(["evaluate", "--checkpoint", str(tmp_path / "m.pt"), "--dataset", str(study.dataset), "--split",
                 split, "--counterfactuals", str(tmp_path), "--out", str(tmp_path / "ev2"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no counterfactuals.parquet" in err and len(err.splitlines()) == 1


def test_rank_term_is_zero_for_the_simulated_order_and_positive_when_reversed():
    from attnimp_sumo.model.pairs import _rank_term

    ls = torch.tensor([-3.0, -1.0, 0.5, -2.0, -2.0])
    group = [0, 0, 0, 5, 5]  # the second group's sim changes are equal: nothing to rank
    assert float(_rank_term(ls.clone(), ls, group)) == pytest.approx(0.0, abs=1e-6)
    rev = torch.tensor([0.5, -1.0, -3.0, 9.0, -9.0])
    assert float(_rank_term(rev, ls, group)) > 1.0
    assert float(_rank_term(rev, torch.zeros(5), group)) == 0.0


def test_poll_centres_gives_polls_numbers_and_marks_absent_vehicles(tmp_path: Path) -> None:
    from attnimp_sumo.common.config import SimConfig
    from attnimp_sumo.sim import session as simmod
    from tests.sim.test_counterfactual import make_grid

    grid = make_grid(tmp_path)
    with simmod.SumoSession(grid / "scenario.sumocfg", seed=2, sim=SimConfig()) as s:
        s.step_until(60.0)
        ids = [*sorted(s.vehicle_ids())[:12], "not-a-vehicle"]
        st = s.poll(ids)
        got, valid = s.poll_centres(ids)
    assert valid.tolist() == st["valid"].tolist() and valid.sum() >= 5 and not valid[-1]
    for k, i in (("x", 0), ("y", 1), ("yaw", 2), ("speed", 3)):
        np.testing.assert_allclose(got[valid, i], st[k][valid], rtol=0, atol=1e-9)
    assert np.isnan(got[~valid]).all()
