"""Steering c_t along a probe direction (probes/steering.py): exact offsets, zero steering, recovered directions."""

from __future__ import annotations

import numpy as np
import torch

from eva_lab.config import preset
from eva_lab.model.eva import Eva
from probes.decisions import DecisionBatch
from probes.steering import dose_slope, first_actions, fit_direction, steering_offset

CONFIG = preset("tiny")


def _batch(eva: Eva) -> DecisionBatch:
    g = torch.Generator().manual_seed(1)
    features = torch.randn(2, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim, generator=g)
    text, mask = torch.randn(2, 5, CONFIG.text.dim, generator=g), torch.ones(2, 5, dtype=torch.bool)
    noise = torch.randn(2, CONFIG.action.horizon, CONFIG.action.dim, generator=g)
    d = eva.act(features, text, mask, noise=noise, imagine=True)
    return DecisionBatch(features, text, mask, noise, d.c_t, d.proposal_future, d.proposal, np.array([0, 0]))


def test_steering_by_zero_changes_nothing_and_a_nonzero_offset_moves_both_chunks():
    torch.manual_seed(0)
    eva = Eva(CONFIG).eval()
    batch = _batch(eva)
    clean = eva.act(batch.features, batch.text, batch.mask, noise=batch.noise)
    proposal, refined = first_actions(eva, batch, torch.zeros(batch.c_t.shape[1:]))
    assert torch.equal(proposal, clean.proposal[:, 0]) and torch.equal(refined, clean.refined[:, 0])
    # (a random offset: LayerNorm would remove one constant across a token's channels)
    moved = first_actions(eva, batch, torch.randn(batch.c_t.shape[1:], generator=torch.Generator().manual_seed(3)))
    assert not torch.equal(moved[0], proposal) and not torch.equal(moved[1], refined)


def test_the_offset_moves_the_probe_reading_by_exactly_the_shift():
    rng = np.random.default_rng(0)
    weights = rng.normal(size=(50, 3))
    shift = np.array([2.0, 0.0, -1.0])
    offset = steering_offset(weights, shift)
    np.testing.assert_allclose(weights.T @ offset, shift, atol=1e-10)
    # least norm: no part of the offset lies outside the span of the probe's weights
    residual = offset - weights @ np.linalg.lstsq(weights, offset, rcond=None)[0]
    assert np.linalg.norm(residual) < 1e-10


def test_a_probe_fitted_on_a_linear_signal_reads_its_direction():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(40, 3))
    x = rng.normal(size=(120, 40))
    y = x @ truth
    weights, alpha = fit_direction(x, y, np.repeat(np.arange(6), 20))
    assert alpha <= 1.0
    offset = steering_offset(weights, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(offset @ truth, [1.0, 0.0, 0.0], atol=0.05)


def test_the_dose_slope_is_the_least_squares_slope_with_an_interval_over_episodes():
    doses = np.tile([-2.0, -1.0, 1.0, 2.0], 6)
    episodes = np.repeat(np.arange(6), 4)
    responses = 0.3 * doses + np.random.default_rng(2).normal(scale=0.01, size=doses.size)
    slope = dose_slope(doses, responses, episodes, seed=0)
    assert abs(slope["mean"] - 0.3) < 0.01 and slope["low"] < slope["mean"] < slope["high"]
    assert slope["clusters"] == 6
