"""A synthetic ``scores.parquet`` + ``counterfactuals/`` pair with known relationships.

For tests of the report and for a demo fixture: the files follow the contracts of ``attnimp score`` and
``attnimp counterfactual`` (README and ``attnimp_sumo.common.schemas``), and the relationships the report must recover are built in:

- per scene, the most attended agent T (``attention_last``) has normalised attention
  ``a = 0.35 + 0.06 z1`` and sim traj delta ``d = 2.0 + 0.5 z2`` [m], with corr(z1, z2) = ``rho_sim``
  (default 0.5): the Pearson of Table 1 against the simulation, k = 1, is ``rho_sim``;
- its model-side pred traj delta is ``0.5 + 0.15 z3`` [m], corr(z1, z3) = ``rho_pred`` (default 0.7),
  and its pred error delta ``0.2 + 0.1 z4`` [m], corr(z1, z4) = ``rho_err`` (default 0.3);
- one agent per scene is the ego's leader (ahead, same lane, 8-30 m): it is T with probability
  ``p_attention_leader`` (0.6) and has the highest ``score_lane_relation`` with probability
  ``p_lane_leader`` (0.85); its deletion moves the ego most, so precision@1 is about 0.6 for attention
  and 0.85 for the lane-relation baseline (the baseline is better, as docs/DESIGN.md says it is on Pasubio);
- the other deletions are sparse and heavy-tailed: 80% exactly 0, the rest log-normal (median 1 cm);
- placebo branches carry noise: 30% of them a half-normal delta of sd 3 mm, the rest 0;
- a ``set:top2_attention_last`` branch removes the two most attended agents together;
- relation classes: agent 0 is ``leader``, the others a uniform draw of the other classes, except in a share
  ``p_beyond_leader`` (0.3) of the scenes, where agent 0 (whose deletion moves the ego most) is a junction
  foe, an adjacent or a queued vehicle and another agent is the leader; ego state ``free``.

All coordinates are in the scene's ego frame (+x = ego heading at t0); futures have F steps of 0.1 s.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd

from attnimp_sumo.common import schemas
from attnimp_sumo.common.scene import make_scene_id

RELATIONS = ("leader", "queued_ahead", "junction_foe", "adjacent", "follower", "other")
SCENARIOS = ("grid-s1", "grid-s2", "spider-s1", "rand-s1", "arterial-s1", "bologna-pasubio")
SCORERS = ("attention_last", "attention_max", "attention_mean", "distance", "ttc", "closest_approach",
           "lane_relation", "rollout", "saliency", "model_loo")


@dataclasses.dataclass(frozen=True)
class SyntheticTruth:
    """The relationships built into a synthetic pair (what the report should find)."""

    rho_sim: float
    rho_pred: float
    rho_err: float
    p_attention_leader: float
    p_lane_leader: float
    n_scenes: int


def _ego_future(speed: float, steps: int, dt: float, curve: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(1, steps + 1) * dt
    x = speed * t
    y = curve * x**2
    return x, y


def _push_back(x: np.ndarray, y: np.ndarray, mean_disp: float) -> tuple[np.ndarray, np.ndarray]:
    """Move a future back along -x with a displacement growing linearly in time, mean = ``mean_disp``."""
    n = x.size
    prof = 2.0 * mean_disp * np.arange(1, n + 1) / (n + 1)  # mean over steps = mean_disp
    return x - prof, y


def make_synthetic(n_scenes: int = 200, seed: int = 0, a2a_kinds: tuple[str, ...] = ("lanegcn",),
                   rho_sim: float = 0.5, rho_pred: float = 0.7, rho_err: float = 0.3,
                   p_attention_leader: float = 0.6, p_lane_leader: float = 0.85,
                   agents: tuple[int, int] = (5, 16), future_steps: int = 80, p_beyond_leader: float = 0.3,
                   scenarios: tuple[str, ...] = SCENARIOS) -> tuple[pd.DataFrame, pd.DataFrame, SyntheticTruth]:
    """Build (scores, counterfactuals, truth); ``scores`` holds one block per A2A kind.

    ``agents`` = (min, max) other agents per scene (max exclusive). Deterministic in ``seed``.
    """
    if not (0.0 <= rho_sim <= 1 and 0.0 <= rho_pred <= 1 and 0.0 <= rho_err <= 1):
        raise ValueError("synthetic: correlations must be in [0, 1]")
    rng = np.random.default_rng(seed)
    # the latent factors of the built-in correlations have their own stream, so that a change elsewhere
    # in the generator does not redraw them
    latent = np.random.default_rng([seed, 7919])
    labels = np.random.default_rng([seed, 104729])
    dt, F = 0.1, future_steps
    lam = np.array([1.0, rho_sim, rho_pred, rho_err])  # one-factor model: corr(z1, zi) = lam_i
    score_rows: list[dict] = []
    cf_rows: list[dict] = []
    for s in range(n_scenes):
        scenario = scenarios[s % len(scenarios)]
        t0 = 60.0 + 10.0 * (s // len(scenarios))
        ego_id = f"veh{s}"
        sid = make_scene_id(scenario, 0, t0, ego_id)
        n = int(rng.integers(*agents))
        ids = [f"a{s}_{j}" for j in range(n)]
        # positions in the ego frame [m]; agent 0 of this list is the leader
        r = rng.uniform(5.0, 60.0, n)
        th = rng.uniform(-np.pi, np.pi, n)
        x, y = r * np.cos(th), r * np.sin(th)
        x[0], y[0] = rng.uniform(8.0, 30.0), rng.normal(0.0, 0.3)
        dist = np.hypot(x, y)
        # latent factors of the most attended agent
        f = latent.normal()
        eps = latent.normal(size=4)
        z = lam * f + np.sqrt(1.0 - lam**2) * eps
        z[0] = f
        top = 0 if rng.random() < p_attention_leader else int(rng.integers(1, n))
        a_top = float(np.clip(0.35 + 0.06 * z[0], 0.12, 0.58))
        budget = (0.95 - a_top) * rng.uniform(0.3, 0.9)
        w = np.exp(rng.normal(size=n))
        w[top] = 0.0
        others = np.minimum(w / w.sum() * budget, 0.95 * a_top)
        g2 = others.copy()
        g2[top] = a_top
        g1 = np.clip(g2 + rng.normal(0.0, 0.03, n), 0.0, None)
        g1 *= min(1.0, 0.97 / max(g1.sum(), 1e-9))
        self2, self1 = 1.0 - g2.sum(), 1.0 - g1.sum()
        # simulation deltas [m]
        d_top = max(0.05, 2.0 + 0.5 * z[1])
        sim = np.where(rng.random(n) < 0.2, np.exp(rng.normal(np.log(0.01), 1.5, n)), 0.0)
        sim = np.minimum(sim, 0.8 * d_top)
        sim[top] = d_top
        if top != 0:
            sim[0] = d_top * (1.3 + rng.exponential(1.0))
        # model-side deltas [m]
        p_top = max(0.01, 0.5 + 0.15 * z[2])
        pred = np.minimum(g2 / a_top * p_top * np.exp(rng.normal(0.0, 0.5, n)), 0.9 * p_top)
        pred[top] = p_top
        err = rng.normal(0.0, 0.05, n)
        err[top] = 0.2 + 0.1 * z[3]
        # baselines
        lane = rng.integers(0, 3, n).astype(float) + rng.uniform(0, 0.5, n)
        if rng.random() < p_lane_leader:
            lane[0] = 3.0
        else:
            lane[int(rng.integers(1, n))] = 3.5
        ttc = -np.where(x > 0, dist / rng.uniform(1.0, 10.0, n), 99.0)
        # relation classes (as attnimp_sumo.scoring.mechanisms writes them): agent 0 leads, the others by a
        # stream of their own (so that adding them redrew nothing else)
        relation = labels.choice(np.array(RELATIONS[1:]), size=n)
        relation[0] = "leader"
        if labels.random() < p_beyond_leader:  # the vehicle that matters most is not the leader
            relation[0] = labels.choice(np.array(("junction_foe", "adjacent", "queued_ahead")))
            relation[int(labels.integers(1, n))] = "leader"
        # futures in the ego frame
        speed, curve = rng.uniform(5.0, 13.0), rng.normal(0.0, 0.002)
        ex, ey = _ego_future(speed, F, dt, curve)
        px, py = ex + rng.normal(0, 0.3), ey + rng.normal(0, 0.3)  # the model's factual prediction
        arrived = rng.random() < 0.05
        steps = F - 20 if arrived else F
        base = dict(scene_id=sid, scenario=scenario, seed=0, t0=t0, ego_id=ego_id, sim_angular_delta=0.0,
                    sim_speed_mad=0.0, lane_seq_changed=False, common_steps=steps, ego_arrived=arrived)

        def cf_row(branch: str, removed: list[str], delta: float, *, base=base, ex=ex, ey=ey, steps=steps,
                   speed=speed) -> dict:
            bx, by = _push_back(ex[:steps], ey[:steps], delta)
            return dict(base, branch=branch, removed_ids=removed, sim_traj_delta=delta,
                        sim_final_disp=2 * delta * steps / (steps + 1), sim_max_disp=2 * delta * steps / (steps + 1),
                        sim_angular_delta=float(min(np.pi, delta * 0.01)),
                        sim_speed_mad=float(delta / (steps * dt) * 2),
                        lane_seq_changed=bool(delta > 1.0 and rng.random() < 0.3),
                        ego_x=bx.astype(np.float32).tolist(), ego_y=by.astype(np.float32).tolist(),
                        ego_yaw=np.zeros(steps, np.float32).tolist(),
                        ego_speed=np.full(steps, speed, np.float32).tolist(),
                        ego_lanes=["e0_0"])

        cf_rows.append(cf_row(schemas.CONTROL, [], 0.0))
        cf_rows.append(cf_row(schemas.CONTROL2, [], 0.0))
        placebo = abs(rng.normal(0.0, 0.003)) if rng.random() < 0.3 else 0.0
        cf_rows.append(cf_row(schemas.PLACEBO, [f"far{s}"], placebo))
        for j in range(n):
            cf_rows.append(cf_row(schemas.LOO, [ids[j]], float(sim[j])))
        all_delta = float(1.2 * sim.max() + abs(rng.normal(0, 0.5)))
        cf_rows.append(cf_row(schemas.REMOVE_ALL, list(ids), all_delta))
        if n >= 2:  # the two most attended removed together (as runner.topk_removal_sets asks for)
            first, second = np.argsort(-g2, kind="stable")[:2]
            cf_rows.append(cf_row("set:top2_attention_last", [ids[first], ids[second]],
                                  float(sim[first] + 0.5 * sim[second])))

        for kind in a2a_kinds:
            noise = 0.0 if kind == a2a_kinds[0] else 0.02
            kg2 = np.clip(g2 + rng.normal(0, noise, n), 0.0, None) if noise else g2
            kg1 = np.clip(g1 + rng.normal(0, noise, n), 0.0, None) if noise else g1
            scores = {
                "attention_last": kg2, "attention_max": np.maximum(kg1, kg2), "attention_mean": (kg1 + kg2) / 2,
                "distance": -dist, "ttc": ttc, "closest_approach": -np.abs(y) - 0.1 * np.abs(x),
                "lane_relation": lane, "rollout": kg2 + rng.normal(0, 0.02, n),
                "saliency": kg2 * np.exp(rng.normal(0, 0.8, n)), "model_loo": pred,
            }
            if kind == "transformer":
                scores["softmax"] = kg2 + rng.normal(0, 0.01, n)
            ranks = {k: _ranks(v) for k, v in scores.items()}
            shared = dict(scene_id=sid, scenario=scenario, a2a_kind=kind, self_share_l1=self1, self_share_l2=self2,
                          pred_before_x=px.astype(np.float32).tolist(), pred_before_y=py.astype(np.float32).tolist())
            for j in range(n):
                ax, ay = _push_back(px, py, float(pred[j]))
                row = dict(shared, row_kind="agent", agent_id=ids[j], x=float(x[j]), y=float(y[j]),
                           distance=float(dist[j]), gamma_l1=float(kg1[j]), gamma_l2=float(kg2[j]),
                           attention_last=float(kg2[j]), attention_max=float(max(kg1[j], kg2[j])),
                           attention_mean=float((kg1[j] + kg2[j]) / 2),
                           pred_traj_delta=float(pred[j]), pred_error_delta=float(err[j]),
                           pred_angular_delta=float(min(np.pi, pred[j] * 0.02)),
                           pred_after_x=ax.astype(np.float32).tolist(), pred_after_y=ay.astype(np.float32).tolist(),
                           relation=str(relation[j]), ego_state="free")
                for k, v in scores.items():
                    row[f"score_{k}"] = float(v[j])
                    row[f"rank_{k}"] = int(ranks[k][j])
                score_rows.append(row)
            ax, ay = _push_back(px, py, 1.5 * float(pred.max()))
            row = dict(shared, row_kind="remove_all", agent_id="", x=0.0, y=0.0, distance=0.0,
                       gamma_l1=1.0 - self1, gamma_l2=1.0 - self2, attention_last=1.0 - self2,
                       attention_max=max(1.0 - self1, 1.0 - self2), attention_mean=1.0 - (self1 + self2) / 2,
                       pred_traj_delta=1.5 * float(pred.max()), pred_error_delta=0.3 + 0.1 * float(rng.normal()),
                       pred_angular_delta=0.02,
                       pred_after_x=ax.astype(np.float32).tolist(), pred_after_y=ay.astype(np.float32).tolist())
            for k in scores:
                row[f"score_{k}"] = None
                row[f"rank_{k}"] = None
            score_rows.append(row)
    truth = SyntheticTruth(rho_sim, rho_pred, rho_err, p_attention_leader, p_lane_leader, n_scenes)
    sc = pd.DataFrame(score_rows)
    for c in sc.columns:
        if c.startswith("rank_"):
            sc[c] = sc[c].astype("Int64")
    return sc, pd.DataFrame(cf_rows), truth


def _ranks(v: np.ndarray) -> np.ndarray:
    """1 = highest score; ties broken by index."""
    order = np.lexsort((np.arange(v.size), -v))
    r = np.empty(v.size, dtype=np.int64)
    r[order] = np.arange(1, v.size + 1)
    return r


def write_synthetic(out_dir: str | Path, **kwargs) -> tuple[Path, Path, SyntheticTruth]:
    """Write ``out_dir/scores.parquet`` and ``out_dir/counterfactuals/`` (parquet + summary.json +
    config.toml); returns (scores path, counterfactuals folder, truth)."""
    out = Path(out_dir)
    scores, cfs, truth = make_synthetic(**kwargs)
    out.mkdir(parents=True, exist_ok=True)
    sp = out / "scores.parquet"
    scores.to_parquet(sp, index=False)
    cdir = out / "counterfactuals"
    cdir.mkdir(exist_ok=True)
    cfs.to_parquet(cdir / "counterfactuals.parquet", index=False)
    (cdir / "summary.json").write_text(json.dumps({"synthetic": True, "scenes": truth.n_scenes}))
    (cdir / "config.toml").write_text(f"[synthetic]\nseed = {kwargs.get('seed', 0)}\n")
    return sp, cdir, truth


def write_synthetic_seeds(out_dir: str | Path, seeds: tuple[int, ...] = (0, 1, 2), noise: float = 0.03,
                          **kwargs) -> tuple[list[Path], Path]:
    """One synthetic counterfactuals folder and one scores file per training seed of the same scenes: seed k's
    model scores are the base ones plus half-normal noise of sd ``noise`` (seeded by k; the rules unchanged),
    each with a scores.config.toml recording ``[score] train_seed`` as ``attnimp score`` does. Returns (scores
    paths, counterfactuals folder)."""
    out = Path(out_dir)
    base, cdir, _ = write_synthetic(out, **kwargs)
    sc = pd.read_parquet(base)
    model_cols = [c for c in sc.columns if c.startswith("score_") and c.removeprefix("score_") not in
                  ("distance", "ttc", "closest_approach", "lane_relation")]
    paths = []
    for k in seeds:
        g = np.random.default_rng([k, 4242])
        df = sc.copy()
        agent = df["row_kind"] == "agent"
        for c in [*model_cols, "attention_last", "attention_max", "attention_mean", "gamma_l1", "gamma_l2"]:
            v = df.loc[agent, c].to_numpy(float)
            df.loc[agent, c] = v + np.abs(g.normal(0.0, noise, v.size)) * (k > 0)
        for c in model_cols:  # ranks follow the scores
            r = df.loc[agent].groupby("scene_id")[c].rank(method="first", ascending=False)
            df.loc[agent, "rank_" + c.removeprefix("score_")] = r.astype("Int64")
        p = out / f"scores-seed{k}.parquet"
        df.to_parquet(p, index=False)
        p.with_name(f"{p.stem}.config.toml").write_text(f'[score]\ntrain_seed = {k}\na2a_kind = "transformer"\n')
        paths.append(p)
    base.unlink()
    return paths, cdir


if __name__ == "__main__":  # python -m analysis.synthetic OUT_DIR [--scenes N] [--seed S] [--both-kinds]
    import argparse

    ap = argparse.ArgumentParser(description="Write a synthetic scores.parquet + counterfactuals/ pair.")
    ap.add_argument("out")
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--both-kinds", action="store_true", help="score as lanegcn and transformer")
    a = ap.parse_args()
    kinds = ("lanegcn", "transformer") if a.both_kinds else ("lanegcn",)
    s, c, t = write_synthetic(a.out, n_scenes=a.scenes, seed=a.seed, a2a_kinds=kinds)
    print(f"{s}\n{c}\n{t}")
