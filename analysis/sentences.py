"""The report's answer in words: the headline's numbers as sentences (:func:`headline_sentences`), with
intervals and the comparisons they support (overlapping intervals are no difference)."""

from __future__ import annotations

from analysis import headline as H
from analysis import stats
from analysis import tables as T


def _short(s: stats.Stat) -> str:
    """``0.28 [0.15, 0.44]`` (no scene count: the sentences give it), or ``n/a``."""
    if not s.ok:
        return "n/a"
    if s.lo is not None and s.hi is not None:
        return f"{s.value:.2f} [{s.lo:.2f}, {s.hi:.2f}]"
    return f"{s.value:.2f}"


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _versus(a: stats.Stat, b: stats.Stat) -> str:
    """'above' / 'below' when the 95% intervals of a and b do not overlap, else 'level with'."""
    if a.ok and b.ok and a.lo is not None and b.hi is not None and a.lo > b.hi:
        return "above"
    if a.ok and b.ok and a.hi is not None and b.lo is not None and a.hi < b.lo:
        return "below"
    return "level with"


def _paired_versus(d: stats.Stat) -> str:
    """'above' / 'below' when the paired difference's 95% interval excludes 0, else 'level with'."""
    if d.ok and d.lo is not None and d.lo > 0:
        return "above"
    if d.ok and d.hi is not None and d.hi < 0:
        return "below"
    return "level with"


def _signed(d: stats.Stat) -> str:
    if not d.ok:
        return "n/a"
    return f"{d.value:+.2f}" + (f" [{d.lo:+.2f}, {d.hi:+.2f}]" if d.lo is not None and d.hi is not None else "")


def headline_sentences(h: H.Headline, attention: str, floor: float, diff=None) -> list[str]:
    """The three sentences of the first screen, from the numbers of ``h``: which scorer finds the vehicle
    that matters best; how attention compares with the best rule and the random floor; how the populations
    differ. No result is written in here: every name and number comes from ``h``. ``diff(a, b)``: the paired
    difference b − a of precision@1 over all scenes of two scorer labels (a Stat); given, every comparison
    between two scorers is that paired difference instead of whether two intervals overlap."""
    ALL = H.ALL_SCENES
    rows = [r for r in h.rows if r["population"] == ALL and r["role"] != "random"]
    ok = sorted((r for r in rows if r["precision@1"].ok), key=lambda r: -r["precision@1"].value)
    n_all = dict(h.populations)[ALL]
    judged = h.judged.get(ALL, 0)
    rnd = h.get(ALL, T.RANDOM)
    pops = [(p, n) for p, n in h.populations if p != ALL]
    empty = [p for p, n in pops if n == 0]
    unjudged = [p for p, n in pops if n > 0 and h.judged.get(p, 0) == 0]
    tail = []
    if empty:
        tail.append(f"{_and(empty)} {'has' if len(empty) == 1 else 'have'} no scenes in these inputs")
    if unjudged:
        tail.append(f"{_and(unjudged)} {'has' if len(unjudged) == 1 else 'have'} no scene where a deletion moved the "
                    "ego above the noise floor")
    if not ok:
        why = (f"none of the {n_all} scenes has a deletion that moved the ego by more than the noise floor ({floor:.3g} m)"
               if n_all else "the inputs hold no scene with scored agents")
        return [f"No scorer can be judged against the simulation yet: {why}.",
                f"So attention ({attention}), the rules and the random floor have no precision@1 here.",
                ("Per population: " + "; ".join(tail) + ".") if tail else "No population has a scene to judge."]

    best = ok[0]
    s1 = (f"Over the {judged} scenes (of {n_all}) where some deletion moved the ego by more than the noise floor "
          f"({floor:.3g} m), {best['scorer']} is best at finding the vehicle that matters, the one whose deletion moved "
          f"the ego most: precision@1 {_short(best['precision@1'])}")
    tied = [r["scorer"] for r in ok[1:] if r["precision@1"].value == best["precision@1"].value]
    if tied:
        s1 += f", tied with {_and(tied)}"
    elif len(ok) > 1:
        nxt = ok[1]
        if diff is not None:
            d = diff(nxt["scorer"], best["scorer"])
            s1 += (f", ahead of {nxt['scorer']} ({_short(nxt['precision@1'])}) by a paired difference of {_signed(d)}"
                   + ("" if _paired_versus(d) == "above" else ", an interval that includes 0"))
        else:
            clear = _versus(best["precision@1"], nxt["precision@1"]) == "above"
            s1 += (f", ahead of {nxt['scorer']} ({_short(nxt['precision@1'])})"
                   + ("; the intervals do not overlap" if clear else " though their intervals overlap"))
    sp = sorted((r for r in rows if r["Spearman"].ok), key=lambda r: -r["Spearman"].value)
    if sp:
        who = "it also ranks" if sp[0]["scorer"] == best["scorer"] else f"{sp[0]['scorer']} ranks"
        s1 += f"; {who} all the vehicles best (Spearman {_short(sp[0]['Spearman'])})"
    s1 += "."

    att = [r for r in rows if r["scorer"].split(" · ")[0] == attention]
    rules = [r for r in ok if r["role"] == "rule"]
    rule = rules[0] if rules else None
    clauses = []
    for r in att:
        who = r["scorer"].split(" · ")[1] if " · " in r["scorer"] else ""
        if not r["precision@1"].ok:
            clauses.append(f"n/a{' with ' + who if who else ''} ({r['precision@1'].reason})")
            continue
        if rule and diff is not None:
            d = diff(rule["scorer"], r["scorer"])
            v = [f"{_paired_versus(d)} the best rule (paired difference {_signed(d)})"]
        else:
            v = [f"{_versus(r['precision@1'], rule['precision@1'])} the best rule"] if rule else []
        fv = _versus(r["precision@1"], rnd["precision@1"])
        v.append({"above": "above the random floor", "below": "below the random floor"}.get(
            fv, "not distinguishable from the random floor"))
        clauses.append(f"{_short(r['precision@1'])}{' with ' + who if who else ''}, {_and(v)}")
    s2 = f"Attention ({attention}) reaches precision@1 " + ("; and ".join(clauses) if clauses else "n/a (no attention scorer)")
    if rule:
        s2 += f"; the best rule is {rule['scorer']} at {_short(rule['precision@1'])}"
    s2 += f", and a random scorer gets {_short(rnd['precision@1'])} (Spearman 0 by construction)."

    judged_pops = [p for p, n in pops if h.judged.get(p, 0) > 0]
    parts = []
    if judged_pops:
        wins = []  # (population, its best scorer: the overall best where it ties for first)
        for p in judged_pops:
            c = [r for r in h.rows if r["population"] == p and r["role"] != "random" and r["precision@1"].ok]
            if c:
                top = max(r["precision@1"].value for r in c)
                first = [r["scorer"] for r in c if r["precision@1"].value == top]
                wins.append((p, best["scorer"] if best["scorer"] in first else first[0]))
        same = [p for p, w in wins if w == best["scorer"]]
        others = {}
        for p, w in wins:
            if w != best["scorer"]:
                others.setdefault(w, []).append(p)
        other = [f"{w} in {_and(ps)}" for w, ps in others.items()]
        parts.append(f"{best['scorer']} is also best in {len(same)} of {len(wins)} populations"
                     + (f" ({_and(other)} otherwise)" if other else ""))
        if att:
            a0 = att[0]["scorer"]
            vals = [(h.get(p, a0)["precision@1"], p) for p in judged_pops if h.get(p, a0)["precision@1"].ok]
            if len(vals) > 1 and len({v.value for v, _ in vals}) == 1:
                parts.append(f"{a0}'s precision@1 is {vals[0][0].value:.2f} in each of them")
            elif len(vals) > 1:
                lo, hi = min(vals, key=lambda t: t[0].value), max(vals, key=lambda t: t[0].value)
                parts.append(f"{a0}'s precision@1 runs from {lo[0].value:.2f} in {lo[1]} ({lo[0].n} scenes) to "
                             f"{hi[0].value:.2f} in {hi[1]} ({hi[0].n} scenes)")
        ns = [h.judged[p] for p in judged_pops]
        rests = f"{min(ns)}" + (f" to {max(ns)}" if max(ns) != min(ns) else "")
        parts.append(f"each population rests on {rests} judged scenes" + (", so its intervals are wide" if min(ns) < 30 else ""))
    if parts:
        s3 = "Across populations, " + "; ".join(parts + tail) + "."
    else:
        s3 = ("Per population: " + "; ".join(tail) + ".") if tail else "No single population has a scene to judge."
    return [s1, s2, s3]
