"""Success rates with confidence intervals and paired comparisons (docs/architecture.md, "Measurement rules").

A success rate is never a single unqualified number: :class:`SuccessRate` carries n, the count,
the rate and a 95% Wilson score interval. The Stage 2 -> Stage 3 change is measured on the same
seeded starts, so it is a *paired* difference: :func:`paired_comparison` counts the starts
solved by both, by only one, or by neither, and tests the discordant pairs with an exact
McNemar test (:func:`mcnemar_exact`) and a paired bootstrap interval (:func:`paired_bootstrap`).

Every function refuses an empty sample (n = 0) with a ``ValueError``: a rate of no episodes is
undefined, not 0 and not the interval (0, 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from fractions import Fraction
from statistics import NormalDist

import numpy as np

from eva_lab.validate import is_int, positive_int


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")


def _binary(name: str, values: Sequence[int] | np.ndarray) -> np.ndarray:
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of 0/1 outcomes, got shape {array.shape}")
    if array.size and not np.isin(array, (0, 1)).all():
        raise ValueError(f"{name} must hold only 0/1 (or bool) outcomes, got values {sorted(set(array.tolist()))}")
    return array.astype(np.int64)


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
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for ``b`` and ``c`` discordant pairs.

    Under the null hypothesis each discordant pair is equally likely to go either way, so
    min(b, c) is Binomial(b + c, 1/2); the p-value doubles its lower tail (capped at 1).
    No discordant pairs (b = c = 0) gives p = 1. b=1, c=6 gives 0.125.
    """
    for name, value in (("b", b), ("c", c)):
        if not (is_int(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative count of discordant pairs, got {value!r}")
    n = int(b) + int(c)
    if n == 0:
        return 1.0
    tail = sum(Fraction(math.comb(n, k), 2**n) for k in range(min(b, c) + 1))
    return float(min(Fraction(1), 2 * tail))


def paired_bootstrap(
    a: Sequence[int] | np.ndarray,
    b: Sequence[int] | np.ndarray,
    n_boot: int = 10_000,
    seed: int = 0,
    confidence: float = 0.95,
) -> tuple[float, float, float]:
    """``(mean(b - a), low, high)``: a percentile bootstrap interval of the paired difference.

    ``a[i]`` and ``b[i]`` are the 0/1 outcomes of the same start under two policies; the pairs
    are resampled together, so the interval reflects the pairing. Positive means B solves more.
    """
    _check_confidence(confidence)
    x, y = _binary("a", a), _binary("b", b)
    if x.shape != y.shape:
        raise ValueError(f"paired outcomes must have the same length, got {x.size} and {y.size}")
    if x.size == 0:
        raise ValueError("paired_bootstrap needs at least one pair of outcomes, got none")
    positive_int("n_boot", n_boot)
    diff = (y - x).astype(np.float64)
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, diff.size, size=(n_boot, diff.size))].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(diff.mean()), float(low), float(high)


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


@dataclass(frozen=True)
class PairedComparison:
    """Policy A against policy B on the same n starts (A = Stage 2 proposal, B = Stage 3 refined).

    ``only_a`` / ``only_b`` are the discordant pairs; ``difference`` = rate B - rate A with its
    paired bootstrap interval [low, high]; ``mcnemar_p`` tests only_a against only_b.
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

    def to_dict(self) -> dict:
        return asdict(self)


def paired_comparison(
    a_results: Sequence[int] | np.ndarray,
    b_results: Sequence[int] | np.ndarray,
    n_boot: int = 10_000,
    seed: int = 0,
) -> PairedComparison:
    """Both-solved / only-A / only-B / neither counts, McNemar p and the bootstrap interval.

    ``a_results[i]`` and ``b_results[i]`` must be outcomes of the same seeded start.
    """
    x, y = _binary("a_results", a_results), _binary("b_results", b_results)
    if x.shape != y.shape:
        raise ValueError(f"paired results must have the same length, got {x.size} and {y.size}")
    if x.size == 0:
        raise ValueError("paired_comparison needs at least one paired start, got none")
    only_a, only_b = int(((x == 1) & (y == 0)).sum()), int(((x == 0) & (y == 1)).sum())
    difference, low, high = paired_bootstrap(x, y, n_boot=n_boot, seed=seed)
    return PairedComparison(
        n=int(x.size),
        both=int(((x == 1) & (y == 1)).sum()),
        only_a=only_a,
        only_b=only_b,
        neither=int(((x == 0) & (y == 0)).sum()),
        a=SuccessRate.of(x),
        b=SuccessRate.of(y),
        difference=difference,
        low=low,
        high=high,
        mcnemar_p=mcnemar_exact(only_a, only_b),
    )
