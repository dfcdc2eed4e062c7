"""Success-rate statistics against hand-computed values (docs/architecture.md, "Measurement rules")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eva_lab.eval.stats import SuccessRate, mcnemar_exact, paired_bootstrap, paired_comparison, wilson_interval


@pytest.mark.parametrize(
    "successes, n, confidence, expected",
    [
        (8, 10, 0.95, (0.4902, 0.9433)),  # p=0.8, z=1.96: centre 0.7168 +- 0.2266
        (0, 10, 0.95, (0.0, 0.2775)),  # informative at 0/n, unlike the Wald interval
        (10, 10, 0.95, (0.7225, 1.0)),
        (8, 10, 0.90, (0.5408, 0.9314)),  # z=1.6449
        (1, 1, 0.95, (0.2065, 1.0)),
    ],
)
def test_wilson_interval_matches_hand_computation(successes, n, confidence, expected):
    low, high = wilson_interval(successes, n, confidence)
    assert low == pytest.approx(expected[0], abs=5e-4)
    assert high == pytest.approx(expected[1], abs=5e-4)


def test_wilson_interval_refuses_empty_and_impossible_counts():
    with pytest.raises(ValueError, match="n must be a positive"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes must be an integer in"):
        wilson_interval(11, 10)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.0)


@pytest.mark.parametrize(
    "b, c, expected",
    [
        (1, 6, 0.125),  # 2 * (C(7,0) + C(7,1)) / 2^7
        (6, 1, 0.125),  # symmetric
        (0, 5, 0.0625),  # 2 / 2^5
        (2, 10, 2 * (1 + 12 + 66) / 4096),
        (3, 3, 1.0),  # doubled tail exceeds 1 -> capped
        (0, 0, 1.0),  # no discordant pairs: no evidence either way
    ],
)
def test_mcnemar_exact_matches_binomial_tail(b, c, expected):
    assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-12)


def test_mcnemar_refuses_negative_counts():
    with pytest.raises(ValueError, match="b must be a non-negative"):
        mcnemar_exact(-1, 3)


def test_paired_bootstrap_uses_the_pairing():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 2, size=40)
    # identical outcomes: every resampled paired difference is exactly 0 (an unpaired
    # bootstrap of two rates near 0.5 would give an interval of width ~0.4)
    assert paired_bootstrap(a, a, n_boot=2000, seed=1) == (0.0, 0.0, 0.0)
    assert paired_bootstrap(np.zeros(5), np.ones(5), n_boot=500) == (1.0, 1.0, 1.0)


def test_paired_bootstrap_interval_brackets_the_difference_and_is_seeded():
    a = [1, 0, 0, 0, 1, 0, 1, 0, 0, 0]
    b = [1, 1, 1, 0, 1, 1, 1, 0, 1, 0]
    mean, low, high = paired_bootstrap(a, b, n_boot=4000, seed=7)
    assert mean == pytest.approx(0.4)
    assert 0.0 <= low < mean < high <= 1.0
    assert paired_bootstrap(a, b, n_boot=4000, seed=7) == (mean, low, high)
    with pytest.raises(ValueError, match="same length"):
        paired_bootstrap(a, b[:-1])
    with pytest.raises(ValueError, match="0/1"):
        paired_bootstrap([0, 2], [1, 1])
    with pytest.raises(ValueError, match="at least one pair"):
        paired_bootstrap([], [])


def test_success_rate_of_outcomes():
    rate = SuccessRate.of([True] * 8 + [False] * 2)
    assert (rate.n, rate.successes, rate.rate) == (10, 8, 0.8)
    assert (rate.low, rate.high) == pytest.approx((0.4902, 0.9433), abs=5e-4)
    assert set(rate.to_dict()) == {"n", "successes", "rate", "low", "high"}
    with pytest.raises(ValueError, match="undefined"):
        SuccessRate.of([])


def test_paired_comparison_counts_and_tests_discordant_pairs():
    # 7 starts: 2 solved by both, 1 only by A, 6 only by B, 1 by neither
    a = [1, 1, 1, 0, 0, 0, 0, 0, 0, 0]
    b = [1, 1, 0, 1, 1, 1, 1, 1, 1, 0]
    cmp = paired_comparison(a, b, n_boot=2000, seed=0)
    assert (cmp.n, cmp.both, cmp.only_a, cmp.only_b, cmp.neither) == (10, 2, 1, 6, 1)
    assert cmp.mcnemar_p == pytest.approx(0.125)
    assert cmp.difference == pytest.approx(0.5)
    assert (cmp.a.rate, cmp.b.rate) == (0.3, 0.8)
    assert cmp.low <= 0.5 <= cmp.high
    assert math.isclose(cmp.to_dict()["b"]["rate"], 0.8)
    with pytest.raises(ValueError, match="same length"):
        paired_comparison(a, b[:3])
