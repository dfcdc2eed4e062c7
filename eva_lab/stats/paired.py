"""Paired binary comparisons: two policies on the same seeded starts (docs/architecture.md, "Statistics").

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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats as scipy_stats

from eva_lab.stats.formatting import p_text
from eva_lab.stats.interval import ALPHA, z_value
from eva_lab.stats.rates import SuccessRate, binary_outcomes
from eva_lab.validate import is_int

PAIRED = "Bonett-Price adjusted Wald, joined with 0 where the exact McNemar test does not reject"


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
    z = z_value(confidence)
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
    x, y = binary_outcomes("a_results", a_results), binary_outcomes("b_results", b_results)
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
