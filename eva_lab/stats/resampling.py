"""Resampling: bootstraps over episodes, and over training seeds then starts (docs/architecture.md, "Statistics").

Resampling (:func:`cluster_bootstrap`, :func:`paired_mean_difference`, :func:`two_sample_bootstrap`):
the unit is the episode, never the frame or decision inside it; frames of one episode are
correlated, so resampling frames gives intervals that are too narrow. A cluster bootstrap resamples
whole episodes with replacement and pools their values (percentile interval). Training seeds are a
level above (:func:`hierarchical_bootstrap`: seeds, then starts within each chosen seed; its p-value
:func:`hierarchical_p`), and
:func:`variance_decomposition` splits the spread into seed and episode parts (one-way random
effects, method of moments). ``scipy.stats.bootstrap`` resamples observations, not clusters, and
has no nested form, so these are written here in NumPy.

:func:`episode_means_interval` returns None when no episode recorded a value; every other function
refuses an empty sample with a ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from eva_lab.stats.interval import Interval, check_confidence
from eva_lab.validate import non_negative_int, positive_int

CLUSTER = "percentile bootstrap over episodes"
HIERARCHICAL = "hierarchical percentile bootstrap (training seeds, then starts)"


def _percentile(point: float, boot: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - check_confidence(confidence)) / 2.0
    low, high = np.quantile(np.asarray(boot, dtype=np.float64), [alpha, 1.0 - alpha])
    return float(low), float(high)


def _cluster_ids(clusters: Sequence | np.ndarray) -> np.ndarray:
    """Each value's cluster as 0..k-1 in order of first appearance (keys of any hashable kind, tuples included)."""
    keys = clusters.tolist() if isinstance(clusters, np.ndarray) else list(clusters)
    index: dict = {}
    return np.array([index.setdefault(tuple(k) if isinstance(k, list) else k, len(index)) for k in keys], dtype=int)


def _values(name: str, values: Sequence[float] | np.ndarray) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array of numbers, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must be finite, got {int((~np.isfinite(array)).sum())} non-finite value(s)")
    return array


def _resampled_means(
    values: np.ndarray, clusters: Sequence | np.ndarray | None, n_boot: int, seed: int
) -> tuple[np.ndarray, int]:
    """``(means, k)``: the pooled mean of each of ``n_boot`` resamples of the k clusters (with replacement)."""
    positive_int("n_boot", n_boot)
    non_negative_int("seed", seed)
    if clusters is not None and len(clusters) != values.size:
        raise ValueError(f"clusters must name one episode per value, got {len(clusters)} for {values.size} values")
    ids = np.arange(values.size) if clusters is None else _cluster_ids(clusters)
    k = int(ids.max()) + 1
    sums, sizes = np.bincount(ids, weights=values, minlength=k), np.bincount(ids, minlength=k).astype(np.float64)
    counts = cluster_counts(k, n_boot, seed)
    return counts @ sums / (counts @ sizes), k


def cluster_counts(k: int, n_boot: int, seed: int) -> np.ndarray:
    """``(n_boot, k)``: how many times each of k clusters is drawn in each resample (k draws with replacement);
    the weights of a cluster bootstrap of any statistic that is a weighted sum over clusters."""
    positive_int("k", k)
    picks = np.random.default_rng(non_negative_int("seed", seed)).integers(
        0, k, size=(positive_int("n_boot", n_boot), k)
    )
    return np.bincount((picks + k * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * k).reshape(n_boot, k)


def cluster_bootstrap(
    values: Sequence[float] | np.ndarray,
    clusters: Sequence | np.ndarray | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> Interval:
    """The mean of ``values`` with a percentile interval resampling whole clusters (episodes).

    ``clusters[i]`` names the episode of ``values[i]`` (None: every value its own cluster). A resample
    draws as many clusters as there are, with replacement, and pools their values.
    """
    x = _values("values", values)
    means, k = _resampled_means(x, clusters, n_boot, seed)
    point = float(x.mean())
    low, high = _percentile(point, means, confidence)
    return Interval(point, low, high, int(x.size), CLUSTER, k, confidence)


def episode_means_interval(
    per_episode: Sequence[Sequence[float]], n_boot: int = 10_000, seed: int = 0, confidence: float = 0.95
) -> Interval | None:
    """Values grouped by episode (one list per episode; empty ones skipped): :func:`cluster_bootstrap`
    of the pooled values; None when no episode recorded a value."""
    groups = [np.asarray(v, dtype=np.float64).reshape(-1) for v in per_episode]
    groups = [g for g in groups if g.size]
    if not groups:
        return None
    keys = np.concatenate([np.full(g.size, i) for i, g in enumerate(groups)])
    return cluster_bootstrap(np.concatenate(groups), keys, n_boot, seed, confidence)


def paired_mean_difference(
    a: Sequence[float] | np.ndarray,
    b: Sequence[float] | np.ndarray,
    clusters: Sequence | np.ndarray | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> Interval:
    """``mean(b - a)`` of paired values, resampling the pairs by cluster (episode) together."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.ndim != 1 or x.shape != y.shape or x.size == 0:
        raise ValueError(
            f"paired values must be two non-empty 1-D arrays of one length, got shapes {x.shape} and {y.shape}"
        )
    return cluster_bootstrap(y - x, clusters, n_boot, seed, confidence)


def two_sample_bootstrap(
    a: Sequence[float] | np.ndarray,
    a_clusters: Sequence | np.ndarray,
    b: Sequence[float] | np.ndarray,
    b_clusters: Sequence | np.ndarray,
    n_boot: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> Interval:
    """``mean(b) - mean(a)`` of two independent samples, each resampled by its own clusters."""
    x, y = _values("a", a), _values("b", b)
    means_a, k_a = _resampled_means(x, a_clusters, n_boot, seed)
    means_b, k_b = _resampled_means(y, b_clusters, n_boot, seed + 1)
    boot = means_b - means_a
    point = float(y.mean() - x.mean())
    low, high = _percentile(point, boot, confidence)
    return Interval(point, low, high, int(x.size + y.size), CLUSTER, k_a + k_b, confidence)


def cluster_indices(clusters: Sequence | np.ndarray, n_boot: int, seed: int = 0) -> list[np.ndarray]:
    """For statistics that are not means (a rank correlation, a Frechet distance): per resample, the
    indices of the values of the clusters drawn with replacement (a drawn cluster's values in order)."""
    positive_int("n_boot", n_boot)
    ids = _cluster_ids(clusters)
    members = [np.flatnonzero(ids == k) for k in range(int(ids.max()) + 1)]
    picks = np.random.default_rng(non_negative_int("seed", seed)).integers(0, len(members), size=(n_boot, len(members)))
    return [np.concatenate([members[j] for j in row]) for row in picks]


def resampled_interval(
    point: float, boot: Sequence[float], n: int, clusters: int, confidence: float = 0.95, basic: bool = False
) -> Interval:
    """The interval of ``point`` from its resampled values ``boot`` (:func:`cluster_indices`): the percentile
    interval, or with ``basic`` the basic (reflected) one [2 point - q_high, 2 point - q_low], for a statistic
    whose resamples are biased (a Frechet distance grows when decisions repeat)."""
    low, high = _percentile(point, np.asarray(boot), confidence)
    if basic:
        low, high = 2.0 * point - high, 2.0 * point - low
    method = "basic bootstrap over episodes" if basic else CLUSTER
    return Interval(float(point), low, high, int(n), method, int(clusters), confidence)


def _hierarchical_means(diffs_by_seed: Sequence[np.ndarray], n_boot: int, seed: int) -> tuple[list, np.ndarray]:
    """The seeds' values and ``n_boot`` resampled statistics: seeds drawn with replacement, then each drawn seed's
    starts, the statistic the mean of the drawn seeds' means."""
    groups = [_values(f"diffs_by_seed[{i}]", v) for i, v in enumerate(diffs_by_seed)]
    if not groups:
        raise ValueError("hierarchical_bootstrap needs at least one training seed, got none")
    positive_int("n_boot", n_boot)
    rng = np.random.default_rng(non_negative_int("seed", seed))
    picks = rng.integers(0, len(groups), size=(n_boot, len(groups)))
    means = np.empty(picks.shape)
    for i, g in enumerate(groups):
        chosen = picks == i
        draws = g[rng.integers(0, g.size, size=(int(chosen.sum()), g.size))]
        means[chosen] = draws.mean(axis=1)
    return groups, means.mean(axis=1)


def hierarchical_bootstrap(
    diffs_by_seed: Sequence[np.ndarray], n_boot: int = 10_000, seed: int = 0, confidence: float = 0.95
) -> Interval:
    """The mean of per-seed means, with a two-level percentile interval.

    ``diffs_by_seed[i]`` holds one value per start for training seed i (e.g. paired success
    differences in {-1, 0, 1}). A resample draws as many seeds as there are, with replacement, then
    for each drawn seed as many of its starts, with replacement; its statistic is the mean of the
    drawn seeds' means. So the interval holds training noise as well as episode noise.
    """
    groups, boot = _hierarchical_means(diffs_by_seed, n_boot, seed)
    point = float(np.mean([g.mean() for g in groups]))
    low, high = _percentile(point, boot, confidence)
    return Interval(point, low, high, int(sum(g.size for g in groups)), HIERARCHICAL, len(groups), confidence)


def hierarchical_p(diffs_by_seed: Sequence[np.ndarray], n_boot: int = 10_000, seed: int = 0) -> float:
    """Two-sided bootstrap p-value of a zero mean difference across seeds: twice the smaller share of the resampled
    statistics of :func:`hierarchical_bootstrap` (the same draws for the same ``seed``) at or beyond 0 on either
    side, at most 1. It is below 0.05 where that 95% interval excludes 0 (up to the quantile's interpolation), and
    is what a family of such comparisons is Holm-adjusted by. Written here: SciPy has no nested bootstrap."""
    _, boot = _hierarchical_means(diffs_by_seed, n_boot, seed)
    return float(min(1.0, 2.0 * min(np.mean(boot <= 0.0), np.mean(boot >= 0.0))))


@dataclass(frozen=True)
class VarianceShare:
    """How much of the spread of per-start values is the training seed and how much the episodes.

    ``seed_variance``: between-seed variance component; ``episode_variance``: within-seed;
    ``seed_share`` = seed / (seed + episode), 0 when both are 0.
    """

    seed_variance: float
    episode_variance: float
    seed_share: float

    def to_dict(self) -> dict:
        return asdict(self)


def variance_decomposition(values_by_seed: Sequence[np.ndarray]) -> VarianceShare:
    """One-way random-effects variance components by the method of moments (unbalanced ANOVA).

    MSB = sum n_i (m_i - m)^2 / (k - 1), MSW = sum (x - m_i)^2 / (N - k),
    n0 = (N - sum n_i^2 / N) / (k - 1); seed variance = max(0, (MSB - MSW) / n0), episode variance = MSW.
    """
    groups = [_values(f"values_by_seed[{i}]", v) for i, v in enumerate(values_by_seed)]
    k, total = len(groups), sum(g.size for g in groups)
    if k < 2 or total <= k:
        raise ValueError(
            f"variance_decomposition needs >= 2 seeds and more values than seeds, got {k} seeds, {total} values"
        )
    sizes = np.array([g.size for g in groups], dtype=np.float64)
    means = np.array([g.mean() for g in groups])
    grand = float(np.concatenate(groups).mean())
    msb = float(np.sum(sizes * (means - grand) ** 2) / (k - 1))
    msw = float(sum(np.sum((g - g.mean()) ** 2) for g in groups) / (total - k))
    n0 = (total - np.sum(sizes**2) / total) / (k - 1)
    seed_var = max(0.0, (msb - msw) / n0)
    whole = seed_var + msw
    return VarianceShare(seed_var, msw, seed_var / whole if whole > 0 else 0.0)
