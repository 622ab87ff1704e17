"""Statistics with scene-level bootstrap intervals.

Every number of the report is a :class:`Stat`: a value, a 95% bootstrap interval and the number of
scenes it rests on, or ``n/a`` with the reason. Bootstraps resample *blocks of scenes* (not rows, not
single scenes): the agents of one scene share an ego, a moment and a model input, and the scenes of one
run a few seconds apart share traffic (several egos per branch time, horizons that overlap, the same
signal cycle), so none of them are independent draws. A :class:`Resampler` made with ``block_seconds``
groups the scenes of one run (scenario and seed, from the scene id) into windows of that many seconds of
t0 and resamples whole windows; without it (or for keys that are not scene ids) every scene is its own
block. Hierarchical (the default, ``[report] hierarchical``): each resample first draws the runs with
replacement (as many as there are), then, within each drawn copy of a run, that run's blocks with
replacement, so an interval also carries the variance between runs (another map, another seed), not only
the variance between 30 s windows of the runs at hand (:func:`hierarchical_counts`).

The resampling is vectorised: one ``(B, S)`` matrix of multinomial scene counts is drawn per call and
the statistic is computed from per-scene sufficient statistics (sums for Pearson, per-row weights for
the pooled AUROC), so a thousand resamples over a few thousand rows take milliseconds.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pandas as pd

from attnimp_sumo.scoring.ranking import avg_rank, kendall, ndcg_at_k, precision_at_1, spearman  # noqa: F401

MIN_SCENES = 3  # fewer scenes than this: no correlation is reported


@dataclasses.dataclass(frozen=True)
class Stat:
    """A statistic with its 95% bootstrap interval [lo, hi] over ``n`` scenes; ``reason`` when n/a."""

    value: float | None
    lo: float | None = None
    hi: float | None = None
    n: int = 0
    reason: str = ""

    @staticmethod
    def na(reason: str, n: int = 0) -> Stat:
        return Stat(None, None, None, n, reason)

    @property
    def ok(self) -> bool:
        return self.value is not None and math.isfinite(self.value)

    def fmt(self, digits: int = 2) -> str:
        """``0.50 [0.41, 0.58] (n=200)``, or ``n/a (reason)``."""
        if not self.ok:
            return f"n/a ({self.reason or 'undefined'})"
        v = f"{self.value:.{digits}f}"
        if self.lo is not None and self.hi is not None and math.isfinite(self.lo) and math.isfinite(self.hi):
            v += f" [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"
        elif self.reason:
            v += f" [interval n/a: {self.reason}]"
        return f"{v} (n={self.n})"


_SCENE_ID = re.compile(r"^(?P<run>.+/s-?\d+)/t(?P<t>\d+)/[^/]+$")


def run_key(scene_id: str) -> str:
    """The run of a scene (``<scenario>/s<seed>``); a key that is no scene id is its own run."""
    m = _SCENE_ID.match(str(scene_id))
    return f"scene:{scene_id}" if m is None else m["run"]


def hierarchical_counts(block_run: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(B, K) float64 counts of K blocks in B two-stage resamples: draw R runs with replacement among the R
    runs of ``block_run`` (K,) (the run code 0..R-1 of each block), then, for each drawn copy of run r, its
    K_r blocks with replacement. The blocks of run r drawn c_r times get Multinomial(c_r K_r, 1 / K_r)
    counts (the sum of c_r independent one-copy draws)."""
    block_run = np.asarray(block_run, dtype=np.int64)
    k = block_run.size
    if n_boot <= 0 or k == 0:
        return np.zeros((max(n_boot, 0), k))
    r_n = int(block_run.max()) + 1
    run_counts = scene_counts(r_n, n_boot, rng).astype(np.int64)  # (B, R)
    out = np.zeros((n_boot, k))
    for r in range(r_n):
        members = np.flatnonzero(block_run == r)
        kr = members.size
        if kr == 0:
            continue
        draws = run_counts[:, r] * kr  # (B,) blocks drawn from run r in each resample
        width = int(draws.max())
        if width == 0:
            continue
        pick = (rng.random((n_boot, width)) * kr).astype(np.int64)
        valid = np.arange(width)[None, :] < draws[:, None]
        flat = (pick + kr * np.arange(n_boot)[:, None])[valid]
        out[:, members] = np.bincount(flat, minlength=n_boot * kr).reshape(n_boot, kr)
    return out


def block_key(scene_id: str, block_seconds: float) -> str:
    """The bootstrap block of a scene: ``<scenario>/s<seed>/b<k>`` with k = floor(t0 / block_seconds)
    (t0 from the id's ``t<deciseconds>`` part); a key that is no scene id is its own block."""
    m = _SCENE_ID.match(str(scene_id))
    if m is None or block_seconds <= 0:
        return f"scene:{scene_id}"
    return f"{m['run']}/b{int(int(m['t']) / 10.0 // block_seconds)}"


class Resampler:
    """A seeded source of resamples: one (B, S) count matrix per unit count S, drawn once and reused by
    every statistic over S units (each statistic's own bootstrap is unchanged; the draws are simply not
    repeated). With ``block_seconds`` > 0 the units are blocks of scenes (:func:`block_key`): a scene's
    weight in a resample is the count of its block."""

    def __init__(self, seed: int, block_seconds: float = 0.0, hierarchical: bool = False) -> None:
        self.rng = np.random.default_rng(seed)
        self.block_seconds = float(block_seconds)
        self.hierarchical = bool(hierarchical)
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self._hcache: dict[tuple[bytes, int], np.ndarray] = {}
        self._keys: dict[str, tuple[str, str]] = {}

    @property
    def grouped(self) -> bool:
        """Whether resamples are of groups of scenes (blocks, or runs then blocks), not of single scenes."""
        return self.block_seconds > 0 or self.hierarchical

    def weights(self, scene_ids: np.ndarray, n_boot: int) -> np.ndarray:
        """(B, S) weight of each of these scenes in each resample: its block's count (hierarchical: runs, then
        blocks within the drawn runs; blocks of 0 s are single scenes)."""
        ids = np.asarray(scene_ids, dtype=object).astype(str)
        keys = [self._key(s) for s in ids]
        codes, uniq = pd.factorize(np.array([k[0] for k in keys], dtype=object), sort=True)
        if not self.hierarchical:
            return scene_counts(uniq.size, n_boot, self)[:, codes]
        scene_run = pd.factorize(np.array([k[1] for k in keys], dtype=object), sort=True)[0].astype(np.int64)
        runs = np.zeros(uniq.size, dtype=np.int64)
        runs[codes] = scene_run  # a block lies in one run
        key = (runs.tobytes(), n_boot)
        if key not in self._hcache:
            self._hcache[key] = hierarchical_counts(runs, n_boot, self.rng)
        return self._hcache[key][:, codes]

    def _key(self, scene_id: str) -> tuple[str, str]:
        """(block, run) of a scene id, memoised (the same scenes are resampled by every statistic)."""
        k = self._keys.get(scene_id)
        if k is None:
            k = self._keys[scene_id] = (block_key(scene_id, self.block_seconds) if self.block_seconds > 0
                                        else f"scene:{scene_id}", run_key(scene_id))
        return k

    def counts(self, n_scenes: int, n_boot: int) -> np.ndarray:
        key = (n_scenes, n_boot)
        if key not in self._cache:
            self._cache[key] = scene_counts(n_scenes, n_boot, self.rng)
        return self._cache[key]

    def blocks(self, scene_ids: np.ndarray) -> np.ndarray:
        """(S,) block codes of these scene ids (0..K-1)."""
        keys = [block_key(s, self.block_seconds) for s in np.asarray(scene_ids, dtype=object).astype(str)]
        return pd.factorize(pd.Index(keys), sort=True)[0].astype(np.int64)


def scene_weights(scene_ids: np.ndarray | None, n_scenes: int, n_boot: int,
                  rng: np.random.Generator | Resampler) -> np.ndarray:
    """(B, S) float64: each scene's weight in each resample, for the S scenes ``scene_ids`` (sorted unique
    keys, or None when the values carry no key): its block's count under a blocked :class:`Resampler`, else
    its own count."""
    if isinstance(rng, Resampler) and rng.grouped and scene_ids is not None and n_scenes:
        return rng.weights(scene_ids, n_boot)
    return scene_counts(n_scenes, n_boot, rng)


def n_blocks(scene_ids: np.ndarray, rng: np.random.Generator | Resampler) -> int:
    """How many bootstrap blocks these scenes fall in (the scene count when not blocked)."""
    ids = np.unique(np.asarray(scene_ids, dtype=object).astype(str))
    if isinstance(rng, Resampler) and rng.block_seconds > 0 and ids.size:
        return int(rng.blocks(ids).max()) + 1
    return int(ids.size)


def scene_counts(n_scenes: int, n_boot: int, rng: np.random.Generator | Resampler) -> np.ndarray:
    """(B, S) float64 multinomial counts: how often each scene appears in each resample."""
    if isinstance(rng, Resampler):
        return rng.counts(n_scenes, n_boot)
    if n_boot <= 0 or n_scenes == 0:
        return np.zeros((0, n_scenes))
    draws = rng.integers(0, n_scenes, size=(n_boot, n_scenes)) + (np.arange(n_boot) * n_scenes)[:, None]
    return np.bincount(draws.ravel(), minlength=n_boot * n_scenes).reshape(n_boot, n_scenes).astype(np.float64)


def _interval(samples: np.ndarray) -> tuple[float | None, float | None, str]:
    s = samples[np.isfinite(samples)]
    if s.size < max(10, 0.5 * samples.size):
        return None, None, "too few resamples are defined"
    lo, hi = np.percentile(s, [2.5, 97.5])
    return float(lo), float(hi), ""


def _pearson_from_sums(n, sx, sy, sxx, syy, sxy):
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sxy - sx * sy / n
        vx = sxx - sx * sx / n
        vy = syy - sy * sy / n
        r = cov / np.sqrt(vx * vy)
    # a resample that is constant in x or y has no correlation (relative tolerance against round-off)
    bad = (vx <= 1e-12 * np.maximum(sxx, 1e-300)) | (vy <= 1e-12 * np.maximum(syy, 1e-300))
    return np.where(bad, np.nan, np.clip(r, -1.0, 1.0))


def pearson(x: np.ndarray, y: np.ndarray, scene: np.ndarray, n_boot: int, rng: np.random.Generator | Resampler,
            squared: bool = False) -> Stat:
    """Pearson r (or r**2 = the R^2 of the least-squares line) of paired rows, bootstrapped by scene.

    ``x``, ``y`` (N,) float; ``scene`` (N,) scene keys (a scene may hold several rows).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y, scene = x[keep], y[keep], np.asarray(scene)[keep]
    codes, uniq = _codes(scene)
    s = int(codes.max()) + 1 if codes.size else 0
    if s < MIN_SCENES:
        return Stat.na(f"{s} scene(s); at least {MIN_SCENES} needed", s)
    if np.ptp(x) <= 1e-12 * max(1.0, np.abs(x).max()):
        return Stat.na("the score is constant", s)
    if np.ptp(y) <= 1e-12 * max(1.0, np.abs(y).max()):
        return Stat.na("the delta is constant", s)
    r = float(np.clip(np.corrcoef(x, y)[0, 1], -1.0, 1.0))
    per = np.stack([np.bincount(codes, w, minlength=s) for w in (np.ones_like(x), x, y, x * x, y * y, x * y)])
    c = scene_weights(uniq, s, n_boot, rng)
    if c.shape[0]:
        boot = _pearson_from_sums(*(c @ per.T).T)
        if squared:
            boot = boot**2
        lo, hi, why = _interval(boot)
    else:
        lo, hi, why = None, None, "no bootstrap"
    v = r * r if squared else r
    return Stat(v, lo, hi, s, why)


def _codes(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if len(keys) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object)
    uniq, codes = np.unique(np.asarray(keys, dtype=object).astype(str), return_inverse=True)
    return codes.astype(np.int64), uniq


def mean_over_scenes(values: np.ndarray, n_boot: int, rng: np.random.Generator | Resampler, what: str = "value",
                     scenes: np.ndarray | None = None) -> Stat:
    """Mean of one value per scene (NaN = undefined for that scene, left out), bootstrapped by scene, or
    by block when ``scenes`` (the scene id of each value, one value per scene) is given to a blocked
    :class:`Resampler`."""
    v = np.asarray(values, dtype=np.float64)
    fin = np.isfinite(v)
    ids = None if scenes is None else np.asarray(scenes, dtype=object)[fin]
    v = v[fin]
    s = v.size
    if s == 0:
        return Stat.na(f"no scene where the {what} is defined")
    m = float(v.mean())
    if s < 2:
        return Stat(m, None, None, s, "1 scene")
    c = scene_weights(ids, s, n_boot, rng)
    if not c.shape[0]:
        return Stat(m, None, None, s, "no bootstrap")
    with np.errstate(invalid="ignore", divide="ignore"):
        lo, hi, why = _interval((c @ v) / c.sum(axis=1))
    return Stat(m, lo, hi, s, why)


AUROC_WORK = 20_000_000  # resamples x rows of one AUROC bootstrap (its cost is O(resamples x rows))


def auroc_resamples(n_boot: int, n_rows: int) -> int:
    """Resamples of a pooled-AUROC bootstrap: ``n_boot``, capped so that resamples x rows stays within
    :data:`AUROC_WORK` (at least 100): a few thousand rows get all of them, 40,000 rows about 500."""
    return min(n_boot, max(100, AUROC_WORK // max(1, n_rows)))


def auroc(score: np.ndarray, label: np.ndarray, scene: np.ndarray, n_boot: int,
          rng: np.random.Generator | Resampler) -> Stat:
    """Pooled AUROC of ``score`` for the binary ``label`` (ties count one half), bootstrapped by scene
    with :func:`auroc_resamples` resamples."""
    score = np.asarray(score, dtype=np.float64)
    label = np.asarray(label, dtype=bool)
    keep = np.isfinite(score)
    score, label, scene = score[keep], label[keep], np.asarray(scene)[keep]
    codes, uniq = _codes(scene)
    s = int(codes.max()) + 1 if codes.size else 0
    if s == 0:
        return Stat.na("no scored agents")
    if label.all() or not label.any():
        return Stat.na("every agent is on one side of the noise floor", s)
    order = np.argsort(score, kind="mergesort")
    sc, cod = score[order], codes[order]
    lab = label[order].astype(np.float32)
    starts = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1]])  # groups of tied scores
    ties = starts.size < sc.size

    def auc(w: np.ndarray) -> np.ndarray:  # w (B, N) float32 row weights
        pos = w * lab
        neg = w - pos
        if ties:
            pos = np.add.reduceat(pos, starts, axis=1)
            neg = np.add.reduceat(neg, starts, axis=1)
        below = np.cumsum(neg, axis=1, dtype=np.float64) - neg
        with np.errstate(invalid="ignore", divide="ignore"):
            return (pos * (below + 0.5 * neg)).sum(1) / (pos.sum(1, dtype=np.float64) * neg.sum(1, dtype=np.float64))

    value = float(auc(np.ones((1, sc.size), np.float32))[0])
    c = scene_weights(uniq, s, auroc_resamples(n_boot, sc.size), rng).astype(np.float32)
    if s < 2 or not c.shape[0]:
        return Stat(value, None, None, s, "1 scene" if s < 2 else "no bootstrap")
    chunk = max(1, 300_000 // sc.size)  # (chunk, N) weight blocks of ~1 MB
    boot = np.concatenate([auc(c[i:i + chunk][:, cod]) for i in range(0, c.shape[0], chunk)])
    lo, hi, why = _interval(boot)
    return Stat(value, lo, hi, s, why)


def ap_f1(score: np.ndarray, label: np.ndarray, scene: np.ndarray, n_boot: int,
          rng: np.random.Generator | Resampler) -> tuple[Stat, Stat]:
    """Pooled average precision and best-threshold F1 of ``score`` for the binary ``label`` (HOIST's
    metrics, arXiv 2312.02467), bootstrapped by scene as :func:`auroc`.

    AP = sum over the positives of the precision at their score's threshold / #positives, a threshold
    taking every row with a score >= it (tied rows enter together, so a tie counts at the precision of the
    whole tied group); best F1 = max over those thresholds of 2 TP / (2 TP + FP + FN)."""
    score = np.asarray(score, dtype=np.float64)
    label = np.asarray(label, dtype=bool)
    keep = np.isfinite(score)
    score, label, scene = score[keep], label[keep], np.asarray(scene)[keep]
    codes, uniq = _codes(scene)
    s = int(codes.max()) + 1 if codes.size else 0
    if s == 0:
        return Stat.na("no scored agents"), Stat.na("no scored agents")
    if not label.any():
        why = "no deletion moved the ego above the noise floor"
        return Stat.na(why, s), Stat.na(why, s)
    order = np.argsort(-score, kind="mergesort")
    sc, cod = score[order], codes[order]
    lab = label[order].astype(np.float32)
    ends = np.r_[np.flatnonzero(sc[1:] != sc[:-1]), sc.size - 1]  # last row of each tied group
    starts = np.r_[0, ends[:-1] + 1]

    def both(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # w (B, N) row weights
        pos = np.add.reduceat(w * lab, starts, axis=1)
        alln = np.add.reduceat(w, starts, axis=1)
        tp = np.cumsum(pos, axis=1, dtype=np.float64)
        taken = np.cumsum(alln, axis=1, dtype=np.float64)
        p_total = tp[:, -1:]
        with np.errstate(invalid="ignore", divide="ignore"):
            prec = np.where(taken > 0, tp / np.where(taken > 0, taken, 1.0), 0.0)
            ap = (pos * prec).sum(1) / p_total[:, 0]
            f1 = np.nanmax(np.where(taken > 0, 2 * tp / (taken + p_total), np.nan), axis=1)
        return ap, f1

    ap0, f10 = (float(v[0]) for v in both(np.ones((1, sc.size), np.float32)))
    c = scene_weights(uniq, s, auroc_resamples(n_boot, sc.size), rng).astype(np.float32)
    if s < 2 or not c.shape[0]:
        why = "1 scene" if s < 2 else "no bootstrap"
        return Stat(ap0, None, None, s, why), Stat(f10, None, None, s, why)
    chunk = max(1, 300_000 // sc.size)
    parts = [both(c[i:i + chunk][:, cod]) for i in range(0, c.shape[0], chunk)]
    out = []
    for v0, boot in ((ap0, np.concatenate([p[0] for p in parts])), (f10, np.concatenate([p[1] for p in parts]))):
        lo, hi, why = _interval(boot)
        out.append(Stat(v0, lo, hi, s, why))
    return out[0], out[1]


# ------------------------------------------------------------------------------------- per-scene ranks


# The per-scene metrics (avg_rank, spearman, kendall, ndcg_at_k, precision_at_1) are defined once, in
# attnimp_sumo.scoring.ranking (training and the counterfactual evaluation use them too).


# ------------------------------------------------------------------------ all scenes at once (vectorised)


@dataclasses.dataclass(frozen=True)
class SceneGroups:
    """Rows grouped by scene for the vectorised per-scene metrics.

    codes (N,) int64 scene index of each row in [0, S); sizes (S,); pairs (P, 2) int64 row indices
    (i, j), i < j, of every pair of rows of one scene (for Kendall's tau); pair_scene (P,).
    """

    codes: np.ndarray
    sizes: np.ndarray
    pairs: np.ndarray
    pair_scene: np.ndarray

    @staticmethod
    def of(codes: np.ndarray) -> SceneGroups:
        codes = np.asarray(codes, dtype=np.int64)
        s = int(codes.max()) + 1 if codes.size else 0
        sizes = np.bincount(codes, minlength=s)
        order = np.argsort(codes, kind="stable")
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        chunks, owners = [], []
        for sc in np.flatnonzero(sizes >= 2):
            rows = order[starts[sc]:starts[sc] + sizes[sc]]
            i, j = np.triu_indices(rows.size, 1)
            chunks.append(np.stack([rows[i], rows[j]], 1))
            owners.append(np.full(i.size, sc))
        pairs = np.concatenate(chunks) if chunks else np.zeros((0, 2), dtype=np.int64)
        pair_scene = np.concatenate(owners) if owners else np.zeros(0, dtype=np.int64)
        return SceneGroups(codes, sizes, pairs, pair_scene)


def _group_avg_rank(codes: np.ndarray, v: np.ndarray) -> np.ndarray:
    return pd.Series(v).groupby(codes).rank(method="average").to_numpy(float)


def scene_rank_metrics(g: SceneGroups, score: np.ndarray, gain: np.ndarray, k: int = 3) -> dict[str, np.ndarray]:
    """Per scene (S,): spearman, kendall (tau-b), ndcg (at k), p_at_1, exactly as :func:`spearman`,
    :func:`kendall`, :func:`ndcg_at_k`, :func:`precision_at_1` of each scene's rows, NaN where those are;
    auroc: the scene's own AUROC of the score for "gain > 0" (ties one half), NaN unless the scene has
    agents on both sides.

    A scene with any non-finite score or gain is NaN throughout.
    """
    s_n = g.sizes.size
    c = g.codes
    score = np.asarray(score, dtype=np.float64)
    gain = np.clip(np.asarray(gain, dtype=np.float64), 0.0, None)
    bad = np.bincount(c, ~(np.isfinite(score) & np.isfinite(gain)), minlength=s_n) > 0
    sc = np.where(np.isfinite(score), score, 0.0)
    gn = np.where(np.isfinite(gain), gain, 0.0)
    n = g.sizes.astype(np.float64)

    def per(v: np.ndarray) -> np.ndarray:
        return np.bincount(c, v, minlength=s_n)

    smax = np.full(s_n, -np.inf)
    np.maximum.at(smax, c, sc)
    smin = np.full(s_n, np.inf)
    np.minimum.at(smin, c, sc)
    gmax = np.full(s_n, -np.inf)
    np.maximum.at(gmax, c, gn)
    gmin = np.full(s_n, np.inf)
    np.minimum.at(gmin, c, gn)
    const = (smax == smin) | (gmax == gmin)
    undefined = bad | (n < 3) | const
    with np.errstate(invalid="ignore", divide="ignore"):
        # Spearman: Pearson of within-scene average ranks
        ra, rb = _group_avg_rank(c, sc), _group_avg_rank(c, gn)
        ma, mb = per(ra) / n, per(rb) / n
        da, db = ra - ma[c], rb - mb[c]
        rho = per(da * db) / np.sqrt(per(da * da) * per(db * db))
        # Kendall tau-b over the pairs of each scene
        i, j = g.pairs[:, 0], g.pairs[:, 1]
        dx, dy = np.sign(sc[i] - sc[j]), np.sign(gn[i] - gn[j])
        ps = g.pair_scene
        n0 = np.bincount(ps, minlength=s_n).astype(float)
        n1 = np.bincount(ps, dx == 0, minlength=s_n)
        n2 = np.bincount(ps, dy == 0, minlength=s_n)
        tau = np.bincount(ps, dx * dy, minlength=s_n) / np.sqrt((n0 - n1) * (n0 - n2))
        # NDCG@k: order by score descending, ties pessimistic (lowest gain first)
        disc = 1.0 / np.log2(np.arange(2, k + 2))
        o = np.lexsort((gn, -sc, c))
        pos = np.arange(c.size) - np.r_[0, np.cumsum(g.sizes)[:-1]][c[o]]
        top = pos < k
        dcg = np.bincount(c[o][top], gn[o][top] * disc[pos[top]], minlength=s_n)
        o2 = np.lexsort((-gn, c))
        top2 = pos < k  # the same positions: both orders group scenes in index order
        idcg = np.bincount(c[o2][top2], gn[o2][top2] * disc[pos[top2]], minlength=s_n)
        ndcg = dcg / idcg
        # precision@1 with ties at the top sharing
        at_top = sc == smax[c]
        best = gn == gmax[c]
        p1 = per((at_top & best).astype(float)) / per(at_top.astype(float))
        # per-scene AUROC (Mann-Whitney): rank sum of the positives among the scene's average ranks
        posi = (gn > 0).astype(float)
        npos = per(posi)
        nneg = n - npos
        auc = (per(ra * posi) - npos * (npos + 1) / 2) / (npos * nneg)
    nothing = bad | (gmax <= 0)
    return {"spearman": np.where(undefined, np.nan, np.clip(rho, -1, 1)),
            "kendall": np.where(undefined, np.nan, np.clip(tau, -1, 1)),
            "ndcg3": np.where(nothing, np.nan, ndcg),
            "p_at_1": np.where(nothing, np.nan, p1),
            "auroc": np.where(bad | (npos == 0) | (nneg == 0), np.nan, auc)}


# ------------------------------------------------------------------------------- the random scorer


def random_scorer(codes: np.ndarray, gain: np.ndarray, n_draws: int, rng: np.random.Generator,
                  chunk: int = 100) -> dict[str, np.ndarray]:
    """The floor a scorer must beat: a random scorer (every order of a scene's agents equally likely)
    against ``gain`` (>= 0, e.g. the sim traj delta with the noise floor counted as 0).

    ``codes`` (N,) scene index of each row in [0, S). Returns, per scene (S,):
      p_at_1_expected: the expected precision@1 = (#agents tied at the highest gain) / #agents, i.e.
        1 / #agents without ties; NaN where every gain is 0 (as :func:`precision_at_1`);
      spearman_expected: 0 where Spearman is defined (3+ agents, gain not constant), else NaN (the
        ranks of a random order are exchangeable, so the expectation is exactly 0);
    and, per draw and scene (R, S), ``p_at_1`` and ``spearman`` of ``n_draws`` random scorers (uniform
    random scores drawn from ``rng``), NaN where undefined: their means over a population's scenes give
    the spread of a random scorer's result there.
    """
    codes = np.asarray(codes, dtype=np.int64)
    gain = np.clip(np.where(np.isfinite(gain), np.asarray(gain, dtype=np.float64), 0.0), 0.0, None)
    s_n = int(codes.max()) + 1 if codes.size else 0
    sizes = np.bincount(codes, minlength=s_n).astype(np.float64)
    gmax = np.full(s_n, -np.inf)
    np.maximum.at(gmax, codes, gain)
    gmin = np.full(s_n, np.inf)
    np.minimum.at(gmin, codes, gain)
    best = gain == gmax[codes]
    with np.errstate(invalid="ignore", divide="ignore"):
        p1_exp = np.where(gmax > 0, np.bincount(codes, best, minlength=s_n) / sizes, np.nan)
    rho_ok = (sizes >= 3) & (gmax > gmin)
    out = {"p_at_1_expected": p1_exp, "spearman_expected": np.where(rho_ok, 0.0, np.nan),
           "p_at_1": np.zeros((0, s_n)), "spearman": np.zeros((0, s_n))}
    if n_draws <= 0 or s_n == 0:
        return out
    rb = _group_avg_rank(codes, gain)
    db = rb - (np.bincount(codes, rb, minlength=s_n) / sizes)[codes]
    sbb = np.bincount(codes, db * db, minlength=s_n)
    start = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.int64)
    centre = (sizes + 1) / 2
    saa = sizes * (sizes * sizes - 1) / 12  # sum of squared centred ranks 1..n
    p1s, rhos = [], []
    for lo in range(0, n_draws, chunk):
        r = min(chunk, n_draws - lo)
        u = rng.random((r, codes.size))
        order = np.argsort(codes[None, :] + u, axis=1, kind="stable")  # by scene, then by the random score
        rank = np.empty((r, codes.size))
        rows = np.arange(r)[:, None]
        rank[rows, order] = (np.arange(codes.size)[None, :] - start[codes[order]] + 1).astype(np.float64)
        flat = (codes[None, :] + s_n * np.arange(r)[:, None]).ravel()
        da = (rank - centre[codes][None, :]).ravel()
        sab = np.bincount(flat, da * np.tile(db, r), minlength=r * s_n).reshape(r, s_n)
        top = (rank == sizes[codes][None, :]).ravel()  # the highest random score of its scene
        hit = np.bincount(flat, top & np.tile(best, r), minlength=r * s_n).reshape(r, s_n)
        with np.errstate(invalid="ignore", divide="ignore"):
            rhos.append(np.where(rho_ok, np.clip(sab / np.sqrt(saa * sbb), -1, 1), np.nan))
        p1s.append(np.where(gmax > 0, hit, np.nan))
    out["p_at_1"], out["spearman"] = np.concatenate(p1s), np.concatenate(rhos)
    return out


def pooled_auroc(score: np.ndarray, label: np.ndarray) -> float:
    """AUROC of ``score`` for the binary ``label`` over all rows (ties one half), no interval."""
    score = np.asarray(score, dtype=np.float64)
    label = np.asarray(label, dtype=bool)
    npos, nneg = int(label.sum()), int((~label).sum())
    if npos == 0 or nneg == 0:
        return math.nan
    r = avg_rank(score)
    return float((r[label].sum() - npos * (npos + 1) / 2) / (npos * nneg))


def random_floor(expected: np.ndarray, draws: np.ndarray, what: str = "value") -> Stat:
    """The random scorer's result over a set of scenes: its expectation (the mean of ``expected`` (S,)
    over the scenes where it is defined) with the 2.5-97.5 percentiles of the means of the random draws
    (R, S) over the same scenes as the interval (where a random scorer's result falls 95% of the time)."""
    e = np.asarray(expected, dtype=np.float64)
    ok = np.isfinite(e)
    s = int(ok.sum())
    if s == 0:
        return Stat.na(f"no scene where the {what} is defined")
    m = float(e[ok].mean())
    if draws.shape[0] == 0:
        return Stat(m, None, None, s, "no random draws")
    means = draws[:, ok].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return Stat(m, float(lo), float(hi), s, "")
