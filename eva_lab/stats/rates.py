"""Success rates and their binary intervals (docs/architecture.md, "Statistics").

A success rate carries n, the count and a 95% Wilson score interval (:class:`SuccessRate`);
the Wilson bounds are vectorised NumPy (:func:`wilson_bounds`, equal to
``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``, which is scalar only).
:func:`binary_outcomes` checks the 0/1 outcomes a rate or a paired comparison is computed from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from eva_lab.stats.interval import check_confidence, z_value
from eva_lab.validate import is_int


def binary_outcomes(name: str, values: Sequence[int] | np.ndarray) -> np.ndarray:
    """``values`` as a 1-D int64 array of 0/1 outcomes; ``ValueError`` naming ``name`` otherwise."""
    array = np.asarray(values)
    if array.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of 0/1 outcomes, got shape {array.shape}")
    if array.size and not np.isin(array, (0, 1)).all():
        raise ValueError(f"{name} must hold only 0/1 (or bool) outcomes, got values {sorted(set(array.tolist()))}")
    return array.astype(np.int64)


def wilson_bounds(successes: np.ndarray, n: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised Wilson score bounds of ``successes`` out of ``n`` (arrays of one shape, n > 0)."""
    z = z_value(confidence)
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
    check_confidence(confidence)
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
        values = binary_outcomes("outcomes", outcomes)
        return cls.from_counts(int(values.sum()), int(values.size), confidence)

    @classmethod
    def from_counts(cls, successes: int, n: int, confidence: float = 0.95) -> SuccessRate:
        low, high = wilson_interval(successes, n, confidence)
        return cls(n=n, successes=successes, rate=successes / n, low=low, high=high)

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        return f"{self.rate:.1%} ({self.successes}/{self.n}, 95% CI {self.low:.1%}-{self.high:.1%})"
