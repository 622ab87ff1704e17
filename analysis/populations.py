"""The answer split where the lane rule is trivial, and the comparisons the answer makes as paired differences.

Two populations of judged scenes (some deletion moved the ego above the noise floor), from the relation
classes of the map (the ``relation`` column that ``attnimp score`` writes, :mod:`attnimp_sumo.scoring.mechanisms`;
not from a scorer's output):

- ``the leader``: the vehicle whose deletion moved the ego most is the ego's leader (with a tie at the largest
  effect, one of the tied vehicles is);
- ``beyond the leader``: every other judged scene whose largest effect has a known relation.

On the leader the lane-relation rule scores precision@1 = 1 by construction (it ranks the leader first), so an
average over both populations says mostly how many leader scenes the inputs hold; the report leads with
"beyond the leader".

Paired differences (:func:`paired_rows`): for two scorers on the same scenes, the per-scene metric of B minus
that of A (precision@1, Spearman; ``analysis.tables.per_scene_metrics``), on the scenes where both are
defined, its mean with the report's bootstrap interval (hierarchical: runs, then blocks of scenes), so the
interval is that of the difference itself, not two intervals that may overlap.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis.stats import Stat

LEADER = "the leader"
BEYOND = "beyond the leader"
RULE = "lane_relation"
METRICS = (("p_at_1", "precision@1"), ("spearman", "Spearman"))
PAIRED_COLUMNS = ["population", "A2A", "comparison", "metric", "scenes", "A", "B", "B − A"]


def leader_split(agents: pd.DataFrame, floor: float) -> tuple[list[tuple[str, set]], str]:
    """([(BEYOND, scene ids), (LEADER, scene ids)], a sentence saying how they were made and what is left
    out): the judged scenes split by the relation of their largest effect (module docstring). A judged
    scene whose largest effect has no relation label (``unknown``: a scores file written before the labels)
    is in neither."""
    if agents.empty or "sim_traj_delta" not in agents:
        return [(BEYOND, set()), (LEADER, set())], "no scene has a simulated deletion"
    d_all = agents["sim_traj_delta"].to_numpy(float)
    dels = agents[np.isfinite(d_all)].drop_duplicates(["scene_id", "agent_id"])
    d = dels["sim_traj_delta"].to_numpy(float)
    rel = dels["relation"].fillna("unknown").astype(str).to_numpy() if "relation" in dels else np.full(len(dels), "unknown")
    top = pd.DataFrame({"scene_id": dels["scene_id"].to_numpy(), "d": d, "rel": rel})
    top = top[top["d"] > floor]
    top = top[top["d"] == top.groupby("scene_id")["d"].transform("max")]
    per = top.groupby("scene_id")["rel"].agg(lambda v: set(v))
    leader = {s for s, r in per.items() if "leader" in r}
    unknown = {s for s, r in per.items() if s not in leader and r <= {"unknown", ""}}
    beyond = set(per.index) - leader - unknown
    text = (f"of the {len(per)} judged scenes, the vehicle whose deletion moved the ego most is its leader in "
            f"{len(leader)} and another vehicle in {len(beyond)} (relation classes from the map: the scores "
            f"file's relation column)")
    if unknown:
        text += f"; {len(unknown)} judged scene(s) have no relation label and are in neither"
    return [(BEYOND, beyond), (LEADER, leader)], text


def column_of(metrics: dict[str, pd.DataFrame], name: str) -> str | None:
    """The per-scene metrics key of a scorer name (``score_<name>``, else the raw column), None if absent."""
    for c in (f"score_{name}", name):
        if c in metrics:
            return c
    return None


def comparisons(attention: str) -> list[tuple[str, str]]:
    """The pairs (A, B) the answer compares, B - A: each model scorer against the lane rule, then
    attention against the supervised scorer and against the model's own leave-one-out, then the scene
    scorer (``supervised_scene``) against the rule and the MLP scorer (pairs a scores file lacks are
    left out)."""
    return [(RULE, attention), (RULE, "supervised"), (RULE, "model_loo"), ("supervised", attention),
            ("model_loo", attention), (RULE, "supervised_scene"), ("supervised", "supervised_scene")]


def paired_rows(metrics_by_kind: dict[str, dict[str, pd.DataFrame]], pops: list[tuple[str, set]],
                attention: str, n_boot: int, rng, pairs: list[tuple[str, str]] | None = None) -> list[dict]:
    """One row per (population, A2A kind, comparison, metric) with B - A (module docstring); pairs whose
    scorers the inputs lack are left out. ``pairs``: (A, B) scorer names, default :func:`comparisons`."""
    rows = []
    for kind, metrics in metrics_by_kind.items():
        for a_name, b_name in pairs or comparisons(attention):
            ca, cb = column_of(metrics, a_name), column_of(metrics, b_name)
            if ca is None or cb is None:
                continue
            ma, mb = metrics[ca], metrics[cb]
            both = ma.index.intersection(mb.index)
            for pop, scenes in pops:
                idx = both[both.isin(scenes)]
                for key, label in METRICS:
                    va, vb = ma.loc[idx, key].to_numpy(float), mb.loc[idx, key].to_numpy(float)
                    ok = np.isfinite(va) & np.isfinite(vb)
                    ids = idx.to_numpy()[ok]
                    diff = (st.mean_over_scenes(vb[ok] - va[ok], n_boot, rng, f"{label} of both", ids) if ok.any()
                            else Stat.na(f"no scene of this population where both {label}s are defined"))
                    rows.append({"population": pop, "A2A": kind, "comparison": f"{b_name} − {a_name}",
                                 "a": a_name, "b": b_name, "metric": label, "scenes": int(ok.sum()),
                                 "A": float(va[ok].mean()) if ok.any() else None,
                                 "B": float(vb[ok].mean()) if ok.any() else None, "B − A": diff})
    return rows


def _d(s: Stat) -> str:
    if not s.ok:
        return "n/a"
    if s.lo is None or s.hi is None:
        return f"{s.value:+.2f}"
    sign = " (the interval excludes 0)" if s.lo > 0 or s.hi < 0 else ""
    return f"{s.value:+.2f} [{s.lo:+.2f}, {s.hi:+.2f}]{sign}"


def _v(s: Stat | None) -> str:
    if s is None or not s.ok:
        return "n/a"
    return f"{s.value:.2f}" + (f" [{s.lo:.2f}, {s.hi:.2f}]" if s.lo is not None and s.hi is not None else "")


def _diffs(paired: list[dict], pop: str, only: tuple[str, str] | None = None, kinds: list[str] | None = None) -> str:
    diffs = [r for r in paired if r["population"] == pop and r["metric"] == "precision@1" and r["B − A"].ok
             and (only is None or (r["a"], r["b"]) == only) and (kinds is None or r["A2A"] in kinds)]
    kinds = len({r["A2A"] for r in diffs}) > 1
    return "; ".join(f"{r['b']} − {r['a']}{' (' + r['A2A'] + ')' if kinds else ''} = {_d(r['B − A'])} over "
                     f"{r['scenes']} scenes" for r in diffs)


#: The benchmark issue's target for later work, stated in every report: a scorer that finds the vehicle that
#: mattered most beyond the leader in at least this share of the judged scenes.
TARGET_BEYOND = 0.6


def lead_sentences(h, paired: list[dict], attention: str, split_text: str, secondary: list[str],
                   only: list[str] | None = None) -> list[str]:
    """The first sentences of the answer, beyond the leader first: the best scorer there against its random
    floor and each comparison as a paired difference with its interval; then the leader population, where the
    lane rule is right by construction. Every number comes from ``h`` (:class:`analysis.tables.Headline`) and
    ``paired`` (:func:`paired_rows`). ``only``: the A2A kinds the model scorers are quoted for (the means over
    seeds, when a kind comes with several seeds); None = every kind."""
    n = {p: c for p, c in h.populations}

    def pick(pop: str):
        rows = [r for r in h.rows if r["population"] == pop and r["role"] != "random" and r["precision@1"].ok]
        att = [r for r in rows if r["scorer"].split(" · ")[0] == attention and (only is None or r["A2A"] in only)]
        rule = next((r for r in rows if r["scorer"].split(" · ")[0] == RULE), None)
        return rows, att, rule

    def att_text(att: list[dict]) -> str:
        return ", ".join(f"{_v(r['precision@1'])}" + (f" ({r['A2A']})" if " · " in r["scorer"] else "") for r in att)

    rows, att, rule = pick(BEYOND)
    rnd = h.get(BEYOND, "random")
    if not rows:
        out = [f"Beyond the leader: no judged scene to judge any scorer on ({split_text})."]
    else:
        best = max(rows, key=lambda r: r["precision@1"].value)
        s = (f"Beyond the leader ({n.get(BEYOND, 0)} judged scenes: {split_text}), {best['scorer']} puts the vehicle "
             f"that mattered most first most often, precision@1 {_v(best['precision@1'])}, against a random floor of "
             f"{_v(rnd['precision@1'] if rnd else None)}")
        if att:
            s += f"; attention ({attention}, the variant chosen on the val tier) reaches {att_text(att)}"
        if rule is not None:
            s += f"; the lane rule {_v(rule['precision@1'])}"
        s += "."
        d = _diffs(paired, BEYOND, kinds=only)
        if d:
            s += " Paired on the same scenes, the differences of precision@1 are " + d + "."
        gap = best["precision@1"].value - TARGET_BEYOND
        s += (f" The target for later work (the benchmark issue), precision@1 ≥ {TARGET_BEYOND:.1f} beyond the leader, is "
              + (f"met by {best['scorer']} (by {gap:+.2f})." if gap >= 0 else f"missed: the best, {best['scorer']}, "
                 f"is {-gap:.2f} short."))
        out = [s]
    rows, att, rule = pick(LEADER)
    if rows:
        s = f"On the leader ({n.get(LEADER, 0)} judged scenes), where the lane rule ranks the leader first by construction"
        s += f", it reaches {_v(rule['precision@1'])}" if rule is not None else ""
        if att:
            s += f" and attention reaches {att_text(att)}"
        d = _diffs(paired, LEADER, (RULE, attention), kinds=only)
        s += (f" (paired: {d})" if d else "") + "."
        out.append(s)
    if secondary:
        out.append("The other attention variants are secondary (not chosen on the val tier; in the tables and the "
                   "figure): " + ", ".join(secondary) + ".")
    return out


AP_COLUMNS = ["population", "A2A", "scorer", "deletions", "pooled AUROC (delta > floor)", "average precision",
              "best-threshold F1"]
RANDOM_AP_DRAWS = 40


def detection_rows(agents: pd.DataFrame, cols: list[str], pops: list[tuple[str, set]], floor: float, n_boot: int,
                   rng, seed: int = 0) -> list[dict]:
    """Per population and scorer: pooled AUROC, average precision and best-threshold F1 of the score for "this
    deletion moves the ego above the floor" over every deletion of the population's scenes (one A2A kind's
    agent rows with a sim delta), and a random scorer's row (``RANDOM_AP_DRAWS`` uniform scorers: their mean,
    and where 95% of them land; its AP is about the share of deletions above the floor)."""
    sim = agents[np.isfinite(agents["sim_traj_delta"].to_numpy(float))]
    rows = []
    gen = np.random.default_rng([seed, 2312_02467])
    for pop, scenes in pops:
        d = sim[sim["scene_id"].isin(scenes)]
        lab = d["sim_traj_delta"].to_numpy(float) > floor
        sid = d["scene_id"].to_numpy()
        for col in cols:
            if col not in d:
                continue
            ok = np.isfinite(d[col].to_numpy(float))
            sc = d[col].to_numpy(float)
            ap, f1 = st.ap_f1(sc, lab, sid, n_boot, rng)
            rows.append({"population": pop, "scorer": col.removeprefix("score_"), "deletions": int(ok.sum()),
                         "pooled AUROC (delta > floor)": st.auroc(sc, lab, sid, n_boot, rng),
                         "average precision": ap, "best-threshold F1": f1})
        if len(d):
            draws = np.array([[v.value if v.ok else np.nan for v in st.ap_f1(gen.random(len(d)), lab, sid, 0, rng)]
                              + [st.pooled_auroc(gen.random(len(d)), lab)] for _ in range(RANDOM_AP_DRAWS)])
            cells = []
            for j in range(3):
                v = draws[:, j][np.isfinite(draws[:, j])]
                cells.append(Stat(float(v.mean()), *np.percentile(v, [2.5, 97.5]).tolist(), d["scene_id"].nunique())
                             if v.size else Stat.na("no deletion above the floor"))
            rows.append({"population": pop, "scorer": "random", "deletions": len(d),
                         "pooled AUROC (delta > floor)": cells[2], "average precision": cells[0],
                         "best-threshold F1": cells[1]})
    return rows
