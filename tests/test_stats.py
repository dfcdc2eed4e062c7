"""The statistics module against hand computation, SciPy, brute force and simulation (docs/architecture.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import binom, binomtest

from eva_lab.stats.formatting import error_bars
from eva_lab.stats.multiplicity import holm
from eva_lab.stats.paired import (
    distinguishable,
    mcnemar_exact,
    mcnemar_pvalues,
    paired_comparison,
    paired_difference_bounds,
    verdict_text,
)
from eva_lab.stats.power import paired_mde, paired_power, required_starts
from eva_lab.stats.rates import SuccessRate, wilson_interval
from eva_lab.stats.resampling import (
    cluster_bootstrap,
    cluster_indices,
    episode_means_interval,
    hierarchical_bootstrap,
    hierarchical_p,
    paired_mean_difference,
    resampled_interval,
    two_sample_bootstrap,
    variance_decomposition,
)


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
    cmp = paired_comparison(a, b)
    assert (cmp.n, cmp.both, cmp.only_a, cmp.only_b, cmp.neither) == (10, 2, 1, 6, 1)
    assert cmp.mcnemar_p == pytest.approx(0.125)
    assert cmp.difference == pytest.approx(0.5)
    assert (cmp.a.rate, cmp.b.rate) == (0.3, 0.8)
    assert cmp.low <= 0.5 <= cmp.high
    assert math.isclose(cmp.to_dict()["b"]["rate"], 0.8)
    with pytest.raises(ValueError, match="same length"):
        paired_comparison(a, b[:3])


def test_mcnemar_pvalues_equal_scipy_binomtest():
    b, c = np.meshgrid(np.arange(25), np.arange(25), indexing="ij")
    expected = [[binomtest(int(i), int(i + j), 0.5).pvalue if i + j else 1.0 for j in range(25)] for i in range(25)]
    np.testing.assert_allclose(mcnemar_pvalues(b, c), expected, rtol=1e-12)


def test_wilson_bounds_equal_scipy():
    for k, n in [(0, 5), (3, 7), (40, 80), (80, 80)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def _tables(n: int) -> tuple[np.ndarray, np.ndarray]:
    b, c = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = b + c <= n
    return b[keep], c[keep]


def test_interval_and_exact_test_never_disagree_up_to_80_starts():
    # the interval depends on (only_a, only_b, n) alone: every table with n <= 80 is checked
    for n in range(1, 81):
        b, c = _tables(n)
        low, high = paired_difference_bounds(b, c, np.full(b.shape, n))
        rejects = mcnemar_pvalues(b, c) < 0.05
        excludes = (low > 0) | (high < 0)
        assert np.array_equal(rejects, excludes), n


def test_four_discordant_pairs_one_way_are_not_distinguishable():
    a, b = np.ones(80, dtype=int), np.ones(80, dtype=int)
    a[:4] = 0  # B = 80/80, A = 76/80: p = 0.125
    cmp = paired_comparison(a, b).to_dict()
    assert cmp["mcnemar_p"] == pytest.approx(0.125)
    assert cmp["low"] <= 0.0 < cmp["high"]
    assert not distinguishable(cmp)
    assert verdict_text(cmp) == "not distinguishable at n = 80 (exact McNemar p = 0.12)"
    a[:8] = 0  # 8 one way: p = 0.0078, and the interval leaves out 0
    cmp = paired_comparison(a, b).to_dict()
    assert distinguishable(cmp) and cmp["low"] > 0
    assert not distinguishable(cmp, holm([cmp["mcnemar_p"]] + [0.5] * 9)[0])  # 0.078 among ten
    assert verdict_text(cmp, 0.07, family=10).endswith("(Holm-adjusted p = 0.07 over 10 comparisons)")


def _simulated_coverage(rate_a: float, discordance: float, share_b: float, rng: np.random.Generator) -> float:
    only_b, only_a = discordance * share_b, discordance * (1.0 - share_b)
    cells = [rate_a - only_a, only_a, only_b, 1.0 - rate_a - only_b]
    tables = rng.multinomial(80, np.clip(cells, 0.0, None), size=4000)
    low, high = paired_difference_bounds(tables[:, 1], tables[:, 2], np.full(4000, 80))
    truth = only_b - only_a
    return float(np.mean((low <= truth + 1e-12) & (truth - 1e-12 <= high)))


@pytest.mark.parametrize("split", ["equal rates", "2:1"])
def test_paired_interval_coverage_at_80_starts(split):
    # equal rates where the cell allows it (at rate 0.9 and discordance 0.3 B must lose 0.1), or the
    # discordant pairs split 2:1 for B (1:2 where B cannot gain that much)
    rng = np.random.default_rng(2026)
    coverage = []
    for rate in (0.5, 0.75, 0.9):
        for discordance in (0.05, 0.15, 0.3):
            if split == "equal rates":
                share = min(0.5, (1.0 - rate) / discordance)
            else:
                share = 2 / 3 if discordance * 2 / 3 <= 1.0 - rate else 1 / 3
            coverage.append(_simulated_coverage(rate, discordance, share, rng))
    assert min(coverage) >= 0.93, coverage
    assert np.mean(coverage) <= 0.98, coverage


def test_holm_matches_hand_computation():
    assert holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert holm([0.2, 0.001, 0.5, 0.02]) == pytest.approx([0.4, 0.004, 0.5, 0.06])
    assert holm([0.7]) == [0.7]
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        holm([0.1, 1.5])
    with pytest.raises(ValueError, match="non-empty"):
        holm([])


def test_cluster_bootstrap_of_correlated_episodes_is_wider_than_frames():
    rng = np.random.default_rng(0)
    level = rng.normal(size=20)  # 20 episodes, 30 frames each, frames share their episode's level
    values = np.repeat(level, 30) + 0.1 * rng.normal(size=600)
    episodes = np.repeat(np.arange(20), 30)
    by_episode = cluster_bootstrap(values, episodes, n_boot=2000)
    by_frame = cluster_bootstrap(values, None, n_boot=2000)
    assert by_episode.point == pytest.approx(values.mean()) == by_frame.point
    assert (by_episode.clusters, by_frame.clusters) == (20, 600)
    assert by_episode.high - by_episode.low > 3 * (by_frame.high - by_frame.low)
    assert cluster_bootstrap(values, np.arange(600), n_boot=2000) == by_frame
    grouped = episode_means_interval([values[episodes == e] for e in range(20)] + [[]], n_boot=2000)
    assert grouped == by_episode
    assert episode_means_interval([[], []]) is None
    with pytest.raises(ValueError, match="one episode per value"):
        cluster_bootstrap(values, episodes[:-1])


def test_paired_mean_difference_and_two_sample_bootstrap():
    a = np.arange(10.0)
    change = paired_mean_difference(a, a + 0.5, clusters=np.repeat(np.arange(5), 2), n_boot=500)
    assert (change.point, change.low, change.high, change.clusters) == (0.5, 0.5, 0.5, 5)
    gap = two_sample_bootstrap(a, np.arange(10), a + 3.0, np.arange(10), n_boot=2000)
    assert gap.point == pytest.approx(3.0) and gap.low < 3.0 < gap.high
    with pytest.raises(ValueError, match="one length"):
        paired_mean_difference([1.0], [1.0, 2.0])


def test_hierarchical_bootstrap_holds_seed_noise():
    rng = np.random.default_rng(1)
    offsets = np.array([-0.3, 0.0, 0.3, 0.1, -0.1])  # training seeds that differ
    by_seed = [np.clip(np.round(o + rng.normal(0.1, 0.5, size=80)), -1, 1) for o in offsets]
    nested = hierarchical_bootstrap(by_seed, n_boot=4000)
    pooled = cluster_bootstrap(np.concatenate(by_seed), None, n_boot=4000)
    assert nested.point == pytest.approx(np.mean([v.mean() for v in by_seed]))
    assert (nested.n, nested.clusters) == (400, 5)
    assert nested.high - nested.low > 1.5 * (pooled.high - pooled.low)
    assert hierarchical_bootstrap(by_seed, n_boot=4000) == nested
    same = [np.full(10, 0.5)] * 3
    assert hierarchical_bootstrap(same, n_boot=100).to_dict()["mean"] == 0.5
    with pytest.raises(ValueError, match="at least one training seed"):
        hierarchical_bootstrap([])


def test_the_hierarchical_p_value_agrees_with_its_interval_and_is_one_without_any_difference():
    rng = np.random.default_rng(2)
    for shift in (0.0, 0.05, 0.1, 0.2, 0.4):
        by_seed = [np.clip(np.round(shift + rng.normal(0.0, 0.6, size=60)), -1, 1) for _ in range(4)]
        interval, p = hierarchical_bootstrap(by_seed, n_boot=4000, seed=3), hierarchical_p(by_seed, 4000, seed=3)
        excludes = interval.low > 0 or interval.high < 0
        assert 0.0 <= p <= 1.0 and (p < 0.05) == excludes, (shift, p, interval)
    assert hierarchical_p([np.zeros(20)] * 3, n_boot=500) == 1.0
    assert hierarchical_p([np.ones(20)] * 3, n_boot=500) == 0.0
    with pytest.raises(ValueError, match="at least one training seed"):
        hierarchical_p([])


def test_variance_decomposition_matches_hand_computation():
    # seeds [0, 2] and [4, 6]: MSW = 2, MSB = 2 * (1 - 3)^2 * 2 / 1 = 16, n0 = 2 -> seed variance 7
    share = variance_decomposition([np.array([0.0, 2.0]), np.array([4.0, 6.0])])
    assert (share.seed_variance, share.episode_variance) == pytest.approx((7.0, 2.0))
    assert share.seed_share == pytest.approx(7.0 / 9.0)
    flat = variance_decomposition([np.array([0.0, 1.0]), np.array([1.0, 0.0])])
    assert flat.seed_variance == 0.0 and flat.seed_share == 0.0  # clipped at 0
    with pytest.raises(ValueError, match=">= 2 seeds"):
        variance_decomposition([np.array([1.0, 2.0])])


def _brute_power(n: int, discordance: float, difference: float) -> float:
    """The exact test's power by summing over every table (scipy.stats.binomtest per table)."""
    share = (1.0 + difference / discordance) / 2.0
    total = 0.0
    for m in range(n + 1):
        for c in range(m + 1):
            p = binomtest(c, m, 0.5).pvalue if m else 1.0
            if p <= 0.05:
                total += binom.pmf(m, n, discordance) * binom.pmf(c, m, share)
    return total


def test_paired_power_equals_brute_force_and_inverts():
    assert paired_power(30, 0.3, 0.2) == pytest.approx(_brute_power(30, 0.3, 0.2), rel=1e-9)
    assert paired_power(30, 0.3, -0.2) == pytest.approx(_brute_power(30, 0.3, 0.2), rel=1e-9)
    mde = paired_mde(80, 0.15)
    assert paired_power(80, 0.15, mde) >= 0.8 > paired_power(80, 0.15, 0.98 * mde)
    assert paired_mde(10, 0.05) == float("inf")  # even every discordant pair one way is rarely enough
    n = required_starts(0.1, 0.2)
    assert paired_power(n, 0.2, 0.1) >= 0.8 > paired_power(n - 1, 0.2, 0.1)
    with pytest.raises(ValueError, match="discordance"):
        paired_mde(80, 0.0)
    with pytest.raises(ValueError, match="mde must be"):
        required_starts(0.3, 0.2)


def test_cluster_indices_draw_whole_episodes_of_any_key():
    keys = [("a", 0), ("a", 0), ("b", 1), ("a", 2)]
    for index in cluster_indices(keys, 50, seed=3):
        assert len(index) == sum(2 if keys[i] == ("a", 0) else 1 for i in index if i != 1)
        assert all(index[j + 1] == 1 for j in np.flatnonzero(index == 0))  # episode ("a", 0) comes whole
    assert cluster_bootstrap([1.0, 1.0, 5.0, 3.0], keys, n_boot=200).clusters == 3
    basic = resampled_interval(2.0, [2.5, 3.0, 3.5], n=4, clusters=3, basic=True)
    assert (basic.low, basic.high) == pytest.approx((4.0 - 3.475, 4.0 - 2.525))
    assert resampled_interval(2.0, [2.5, 3.0, 3.5], n=4, clusters=3).low == pytest.approx(2.525)


def test_error_bars_are_the_distances_to_the_bounds_and_never_negative():
    intervals = [{"mean": 0.5, "low": 0.25, "high": 1.0}, {"mean": 0.1, "low": 0.1 + 1e-17, "high": 0.1}]
    bars = error_bars(intervals)
    assert bars.shape == (2, 2)
    assert bars[:, 0].tolist() == [0.25, 0.5]
    assert (bars[:, 1] >= 0).all()
