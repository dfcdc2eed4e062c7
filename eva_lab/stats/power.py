"""Power of the paired comparison: what a table of n starts can detect (docs/architecture.md, "Statistics").

Power (:func:`paired_power`, :func:`paired_mde`, :func:`required_starts`): the power of the exact
McNemar test, computed exactly under one model: the discordance rate stays at the measured one and
the difference moves the split of the discordant pairs (the number of discordant pairs is
Binomial(n, discordance), the split Binomial(m, (1 + difference / discordance) / 2)).
SciPy gives the binomial distributions; the power, the minimum detectable difference and the
starts needed are computed from them here.
"""

from __future__ import annotations

from statistics import NormalDist

import numpy as np
from scipy import stats as scipy_stats

from eva_lab.stats.interval import ALPHA
from eva_lab.validate import is_number, positive_int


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
