"""Every statistic eva-lab reports, in one module (docs/architecture.md, "Statistics").

Rates. A success rate carries n, the count and a 95% Wilson score interval (:class:`SuccessRate`);
the Wilson bounds are vectorised NumPy (:func:`wilson_bounds`, equal to
``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``, which is scalar only).

Paired binary comparisons (two policies on the same seeded starts, :func:`paired_comparison`).
The test is the exact McNemar test: under the null the discordant pairs are Binomial(b + c, 1/2)
(:func:`mcnemar_pvalues`, equal to ``scipy.stats.binomtest``). The interval of the difference in
rates (:func:`paired_difference_bounds`) is Bonett and Price's adjusted Wald interval for paired
data (2012; one pseudo-pair added to each discordant cell), joined with 0 wherever the exact test
does not reject. The join makes the interval and the test agree by construction in one direction
(p >= 0.05 -> the interval covers 0); the other (p < 0.05 -> the interval leaves out 0) holds for
every table with n <= 320 (checked; the test covers n <= 80), so a reading never shows an interval
and a test that disagree.
Its coverage is checked by simulation in ``tests/test_stats.py`` (n = 80, success rates 0.5 / 0.75 /
0.9, discordance 0.05 / 0.15 / 0.3, equal rates and 2:1 splits: >= 0.93 in every cell, <= 0.98 on
average). Newcombe's hybrid score interval (1998, method 10), the usual recommendation, was tried and
dropped: it collapses to [0, 0] when no pair is discordant and covered 0.918 at rate 0.5, discordance
0.05 and a 2:1 split. The percentile bootstrap of 0/1 pairs was dropped too: four discordant pairs
all one way excluded 0 at n = 80 although the exact p is 0.125. No library ships either paired
interval (statsmodels is not a dependency), so it is written here from the published formula.
A verdict (:func:`distinguishable`, :func:`verdict_text`) follows the exact p, Holm-adjusted in a family.

Resampling (:func:`cluster_bootstrap`, :func:`paired_mean_difference`, :func:`two_sample_bootstrap`):
the unit is the episode, never the frame or decision inside it; frames of one episode are
correlated, so resampling frames gives intervals that are too narrow. A cluster bootstrap resamples
whole episodes with replacement and pools their values (percentile interval). Training seeds are a
level above (:func:`hierarchical_bootstrap`: seeds, then starts within each chosen seed), and
:func:`variance_decomposition` splits the spread into seed and episode parts (one-way random
effects, method of moments). ``scipy.stats.bootstrap`` resamples observations, not clusters, and
has no nested form, so these are written here in NumPy.

Multiplicity (:func:`holm`): every table of two or more comparisons against one reference is a
family; its p-values are Holm-adjusted (step-down, strong family-wise error control). SciPy has only
the Benjamini-Hochberg rate (``scipy.stats.false_discovery_control``), so Holm is written by hand.

Power (:func:`paired_power`, :func:`paired_mde`, :func:`required_starts`): the power of the exact
McNemar test, computed exactly under one model: the discordance rate stays at the measured one and
the difference moves the split of the discordant pairs (the number of discordant pairs is
Binomial(n, discordance), the split Binomial(m, (1 + difference / discordance) / 2)).

Every function refuses an empty sample with a ``ValueError`` (a rate of no episodes is undefined),
except :func:`episode_means_interval`, which returns None when no episode recorded a value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from statistics import NormalDist

import numpy as np
from scipy import stats as scipy_stats

from eva_lab.validate import is_int, is_number, non_negative_int, positive_int

ALPHA = 0.05
"""The level every verdict uses (family-wise, after Holm adjustment)."""

PAIRED = "Bonett-Price adjusted Wald, joined with 0 where the exact McNemar test does not reject"
CLUSTER = "percentile bootstrap over episodes"
HIERARCHICAL = "hierarchical percentile bootstrap (training seeds, then starts)"


def _check_confidence(confidence: float) -> float:
    if not (is_number(confidence) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    return float(confidence)


def _z(confidence: float) -> float:
    return NormalDist().inv_cdf(0.5 + _check_confidence(confidence) / 2.0)


def _binary(name: str, values: Sequence[int] | np.ndarray) -> np.ndarray:
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of 0/1 outcomes, got shape {array.shape}")
    if array.size and not np.isin(array, (0, 1)).all():
        raise ValueError(f"{name} must hold only 0/1 (or bool) outcomes, got values {sorted(set(array.tolist()))}")
    return array.astype(np.int64)


@dataclass(frozen=True)
class Interval:
    """A point estimate with its interval [low, high]: ``n`` values, ``clusters`` resampled units
    (episodes or training seeds; None for a closed-form interval), the ``method`` and ``confidence``.

    :meth:`to_dict` stores the point as ``mean`` (the key every result file reads).
    """

    point: float
    low: float
    high: float
    n: int
    method: str
    clusters: int | None = None
    confidence: float = 0.95

    def to_dict(self) -> dict:
        out = asdict(self)
        return {"mean": out.pop("point"), **out}


# --- rates ---------------------------------------------------------------------------------------


def wilson_bounds(successes: np.ndarray, n: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised Wilson score bounds of ``successes`` out of ``n`` (arrays of one shape, n > 0)."""
    z = _z(confidence)
    k, m = np.asarray(successes, dtype=np.float64), np.asarray(n, dtype=np.float64)
    p = k / m
    denom = 1.0 + z * z / m
    centre = (p + z * z / (2.0 * m)) / denom
    half = z * np.sqrt(p * (1.0 - p) / m + z * z / (4.0 * m * m)) / denom
    return np.maximum(0.0, centre - half), np.minimum(1.0, centre + half)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval for ``successes`` out of ``n`` Bernoulli trials.

    Unlike the normal (Wald) interval it stays inside [0, 1] and is informative at 0/n and n/n,
    which small closed-loop evaluations hit often. 8/10 at 95% gives (0.490, 0.943).
    """
    _check_confidence(confidence)
    if not (is_int(n) and n > 0):
        raise ValueError(
            f"n must be a positive number of trials, got {n!r}; a success rate of no episodes is undefined"
        )
    if not (is_int(successes) and 0 <= successes <= n):
        raise ValueError(f"successes must be an integer in [0, n={n}], got {successes!r}")
    low, high = wilson_bounds(np.array(successes), np.array(n), confidence)
    return float(low), float(high)


@dataclass(frozen=True)
class SuccessRate:
    """n episodes, how many succeeded, the rate and its Wilson interval [low, high]."""

    n: int
    successes: int
    rate: float
    low: float
    high: float

    @classmethod
    def of(cls, outcomes: Sequence[int] | np.ndarray, confidence: float = 0.95) -> SuccessRate:
        """The rate of a sequence of 0/1 (or bool) episode outcomes."""
        values = _binary("outcomes", outcomes)
        return cls.from_counts(int(values.sum()), int(values.size), confidence)

    @classmethod
    def from_counts(cls, successes: int, n: int, confidence: float = 0.95) -> SuccessRate:
        low, high = wilson_interval(successes, n, confidence)
        return cls(n=n, successes=successes, rate=successes / n, low=low, high=high)

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        return f"{self.rate:.1%} ({self.successes}/{self.n}, 95% CI {self.low:.1%}-{self.high:.1%})"


# --- paired binary comparisons -------------------------------------------------------------------


def mcnemar_pvalues(b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Two-sided exact McNemar p-values of ``b`` against ``c`` discordant pairs, vectorised.

    Under the null each discordant pair goes either way with probability 1/2, so the p-value is
    min(1, 2 P(Bin(b + c, 1/2) <= min(b, c))), equal to ``scipy.stats.binomtest(b, b + c).pvalue``;
    b = c = 0 gives 1.
    """
    b, c = np.asarray(b), np.asarray(c)
    return np.minimum(1.0, 2.0 * scipy_stats.binom.cdf(np.minimum(b, c), b + c, 0.5))


def mcnemar_exact(b: int, c: int) -> float:
    """The exact McNemar p-value of one table (:func:`mcnemar_pvalues`). b=1, c=6 gives 0.125."""
    for name, value in (("b", b), ("c", c)):
        if not (is_int(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative count of discordant pairs, got {value!r}")
    return float(mcnemar_pvalues(np.array(b), np.array(c)))


def paired_difference_bounds(
    only_a: np.ndarray, only_b: np.ndarray, n: np.ndarray, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """The interval of rate B - rate A on n paired starts, vectorised over tables (module docstring).

    Bonett and Price's adjusted Wald interval (2012): with p_a = (only_a + 1) / (n + 2) and
    p_b = (only_b + 1) / (n + 2), d = p_b - p_a +- z sqrt((p_a + p_b - d^2) / (n + 2)); then joined
    with 0 wherever the exact McNemar test at level 1 - confidence does not reject.
    """
    z = _z(confidence)
    b, c, m = (np.asarray(x, dtype=np.float64) for x in (only_a, only_b, n))
    p_a, p_b = (b + 1.0) / (m + 2.0), (c + 1.0) / (m + 2.0)
    d = p_b - p_a
    half = z * np.sqrt(np.maximum(p_a + p_b - d * d, 0.0) / (m + 2.0))
    low, high = np.maximum(-1.0, d - half), np.minimum(1.0, d + half)
    kept = mcnemar_pvalues(np.asarray(only_a), np.asarray(only_b)) >= 1.0 - confidence
    return np.where(kept, np.minimum(low, 0.0), low), np.where(kept, np.maximum(high, 0.0), high)


@dataclass(frozen=True)
class PairedComparison:
    """Policy A against policy B on the same n starts (A = Stage 2 proposal, B = Stage 3 refined).

    ``only_a`` / ``only_b`` are the discordant pairs; ``difference`` = rate B - rate A with its
    interval [low, high] (:func:`paired_difference_bounds`); ``mcnemar_p`` is the exact test of only_a
    against only_b.
    """

    n: int
    both: int
    only_a: int
    only_b: int
    neither: int
    a: SuccessRate
    b: SuccessRate
    difference: float
    low: float
    high: float
    mcnemar_p: float
    method: str = PAIRED

    def to_dict(self) -> dict:
        return asdict(self)


def paired_comparison(
    a_results: Sequence[int] | np.ndarray, b_results: Sequence[int] | np.ndarray, confidence: float = 0.95
) -> PairedComparison:
    """Both-solved / only-A / only-B / neither counts, the exact McNemar p and the interval of B - A.

    ``a_results[i]`` and ``b_results[i]`` must be outcomes of the same seeded start.
    """
    x, y = _binary("a_results", a_results), _binary("b_results", b_results)
    if x.shape != y.shape:
        raise ValueError(f"paired results must have the same length, got {x.size} and {y.size}")
    if x.size == 0:
        raise ValueError("paired_comparison needs at least one paired start, got none")
    counts = [int(((x == i) & (y == j)).sum()) for i, j in ((1, 1), (1, 0), (0, 1), (0, 0))]
    low, high = paired_difference_bounds(np.array(counts[1]), np.array(counts[2]), np.array(x.size), confidence)
    return PairedComparison(
        n=int(x.size),
        both=counts[0],
        only_a=counts[1],
        only_b=counts[2],
        neither=counts[3],
        a=SuccessRate.of(x, confidence),
        b=SuccessRate.of(y, confidence),
        difference=float(y.mean() - x.mean()),
        low=float(low),
        high=float(high),
        mcnemar_p=mcnemar_exact(counts[1], counts[2]),
    )


def distinguishable(paired: dict, p_adjusted: float | None = None) -> bool:
    """A paired comparison (``PairedComparison.to_dict()``) is a finding only when the exact test,
    Holm-adjusted where it is one of a family (``p_adjusted``), gives p < 0.05 *and* its interval excludes 0."""
    p = paired["mcnemar_p"] if p_adjusted is None else p_adjusted
    return p < ALPHA and (paired["low"] > 0.0 or paired["high"] < 0.0)


def verdict_text(paired: dict, p_adjusted: float | None = None, family: int = 1) -> str:
    """``distinguishable (exact McNemar p = 0.003)``, ``not distinguishable at n = 80 (Holm-adjusted p = 0.21
    over 5 comparisons)``: the verdict of :func:`distinguishable` and the p it follows."""
    p = paired["mcnemar_p"] if p_adjusted is None else p_adjusted
    which = (
        f"Holm-adjusted p = {p_text(p)} over {family} comparisons" if family > 1 else f"exact McNemar p = {p_text(p)}"
    )
    if distinguishable(paired, p_adjusted):
        return f"distinguishable ({which})"
    covers = ", but the interval covers 0" if p < ALPHA else ""
    return f"not distinguishable at n = {paired['n']} ({which}{covers})"


# --- multiplicity --------------------------------------------------------------------------------


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order (strong family-wise error control).

    Sorted ascending, the i-th smallest (i from 0) becomes max over j <= i of min(1, (m - j) p_(j)).
    [0.01, 0.04, 0.03] gives [0.03, 0.06, 0.06].
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"holm needs a non-empty 1-D list of p-values, got shape {p.shape}")
    if not np.all((p >= 0.0) & (p <= 1.0)):
        raise ValueError(f"p-values must lie in [0, 1], got {p.tolist()}")
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (p.size - np.arange(p.size)) * p[order])
    adjusted = np.empty_like(p)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted.tolist()


def holm_family(pairs: Sequence[dict]) -> list[float | None]:
    """Holm-adjusted exact p of each paired comparison (``PairedComparison.to_dict()``) of a family;
    None for a family of one (nothing to adjust)."""
    return holm([p["mcnemar_p"] for p in pairs]) if len(pairs) > 1 else [None] * len(pairs)


# --- power ---------------------------------------------------------------------------------------


def _discordance(discordance: float) -> float:
    if not (is_number(discordance) and 0.0 < discordance <= 1.0):
        raise ValueError(f"discordance must be a rate in (0, 1] (discordant pairs / starts), got {discordance!r}")
    return float(discordance)


def _level(name: str, value: float) -> float:
    if not (is_number(value) and 0.0 < value < 1.0):
        raise ValueError(f"{name} must be a number in (0, 1), got {value!r}")
    return float(value)


def paired_power(n: int, discordance: float, difference: float, alpha: float = ALPHA) -> float:
    """The power of the two-sided exact McNemar test at level ``alpha`` on ``n`` starts (model: module docstring).

    Given m discordant pairs the test rejects when the smaller side has at most k_m pairs, k_m the
    largest k with 2 P(Bin(m, 1/2) <= k) <= alpha.
    """
    positive_int("n", n)
    rate = _discordance(discordance)
    if not (is_number(difference) and abs(difference) <= rate):
        raise ValueError(f"difference must be at most the discordance {rate} in size, got {difference!r}")
    m = np.arange(n + 1)
    first = scipy_stats.binom.ppf(_level("alpha", alpha) / 2.0, m, 0.5)  # smallest k with P(<= k) >= alpha / 2
    critical = np.where(2.0 * scipy_stats.binom.cdf(first, m, 0.5) <= alpha, first, first - 1)
    theta = (1.0 + abs(difference) / rate) / 2.0
    reject = scipy_stats.binom.cdf(critical, m, theta) + scipy_stats.binom.sf(m - critical - 1, m, theta)
    reject = np.where(critical >= 0, reject, 0.0)
    return float(np.sum(scipy_stats.binom.pmf(m, n, rate) * reject))


def paired_mde(n: int, discordance: float, alpha: float = ALPHA, power: float = 0.8) -> float:
    """The smallest difference in success rate the exact McNemar test detects with ``power`` at this
    ``n`` and ``discordance`` (bisection on :func:`paired_power`); ``inf`` when even all discordant
    pairs one way would not be detected."""
    target, rate = _level("power", power), _discordance(discordance)
    if paired_power(n, rate, rate, alpha) < target:
        return float("inf")
    low, high = 0.0, rate
    for _ in range(40):
        mid = (low + high) / 2.0
        low, high = (low, mid) if paired_power(n, rate, mid, alpha) >= target else (mid, high)
    return high


def required_starts(mde: float, discordance: float, alpha: float = ALPHA, power: float = 0.8) -> int:
    """The paired starts at which the exact McNemar test detects ``mde`` with ``power``.

    Bisection on n for :func:`paired_power` >= ``power``, bracketed by twice Connor's normal
    approximation (1987): an n that reaches the target while n - 1 does not. The exact test's power
    saw-tooths in n, so an n a little smaller can reach it too; the answer is within that tooth.
    """
    rate, target = _discordance(discordance), _level("power", power)
    if not (is_number(mde) and 0.0 < mde <= rate):
        raise ValueError(f"mde must be a difference in (0, discordance = {rate}], got {mde!r}")
    z_a, z_b = NormalDist().inv_cdf(1.0 - _level("alpha", alpha) / 2.0), NormalDist().inv_cdf(target)
    approx = (z_a * np.sqrt(rate) + z_b * np.sqrt(rate - mde * mde)) ** 2 / (mde * mde)
    low, high = 0, max(2, int(2 * approx) + 10)
    while paired_power(high, rate, mde, alpha) < target:
        low, high = high, 2 * high
    while high - low > 1:  # power(low) < target <= power(high), low = 0 meaning no start
        mid = (low + high) // 2
        low, high = (low, mid) if paired_power(mid, rate, mde, alpha) >= target else (mid, high)
    return high


# --- resampling ----------------------------------------------------------------------------------


def _percentile(point: float, boot: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - _check_confidence(confidence)) / 2.0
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


def hierarchical_bootstrap(
    diffs_by_seed: Sequence[np.ndarray], n_boot: int = 10_000, seed: int = 0, confidence: float = 0.95
) -> Interval:
    """The mean of per-seed means, with a two-level percentile interval.

    ``diffs_by_seed[i]`` holds one value per start for training seed i (e.g. paired success
    differences in {-1, 0, 1}). A resample draws as many seeds as there are, with replacement, then
    for each drawn seed as many of its starts, with replacement; its statistic is the mean of the
    drawn seeds' means. So the interval holds training noise as well as episode noise.
    """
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
    point = float(np.mean([g.mean() for g in groups]))
    low, high = _percentile(point, means.mean(axis=1), confidence)
    return Interval(point, low, high, int(sum(g.size for g in groups)), HIERARCHICAL, len(groups), confidence)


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


# --- formatting ----------------------------------------------------------------------------------


def p_text(p: float) -> str:
    """``0.0074``, ``0.049``, ``< 0.0001``: a p-value to two significant digits."""
    return "< 0.0001" if p < 1e-4 else f"{p:.2g}"


def significant_text(stats: dict) -> str:
    """``-0.650 [-0.700, -0.600]``: a signed mean and its interval, to 3 significant digits of the largest."""
    values = [stats[key] for key in ("mean", "low", "high")]
    largest = max(abs(v) for v in values)
    decimals = 2 if largest == 0 else max(0, 2 - math.floor(math.log10(largest)))
    mean, low, high = (f"{v:+.{decimals}f}" for v in values)
    return f"{mean} [{low}, {high}]"


def error_bars(intervals: Sequence[dict]) -> np.ndarray:
    """Matplotlib's ``yerr`` for interval dicts (``mean``, ``low``, ``high``): shape (2, n), the distances
    below and above each mean, clipped at 0 (with one episode every resample equals the mean up to rounding)."""
    below = [i["mean"] - i["low"] for i in intervals]
    above = [i["high"] - i["mean"] for i in intervals]
    return np.clip(np.array([below, above], dtype=np.float64).reshape(2, -1), 0.0, None)


def interval_text(stats: dict | None, digits: int = 3, sign: bool = False, missing: str = "—") -> str:
    """``0.123 [0.100, 0.150]`` from a dict with ``mean``, ``low``, ``high``; ``missing`` for None or no mean."""
    if not stats or stats.get("mean") is None:
        return missing
    spec = f"{'+' if sign else ''}.{digits}f"
    return f"{stats['mean']:{spec}} [{stats['low']:{spec}}, {stats['high']:{spec}}]"
