"""Gradient attributions of the refined chunk (probes/gradients.py, captum)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eva_lab.config import preset
from eva_lab.model.eva import Eva
from probes.gradients import attribute, baseline_inputs, group_shares, patch_maps

CONFIG = preset("tiny")
B = 2


@pytest.fixture(scope="module")
def decision():
    torch.manual_seed(0)
    eva = Eva(CONFIG).eval()
    g = torch.Generator().manual_seed(1)
    features = torch.randn(B, CONFIG.vision.num_tokens, CONFIG.vision.feature_dim, generator=g)
    text = torch.randn(B, 5, CONFIG.text.dim, generator=g)
    d = eva.act(features, text, torch.ones(B, 5, dtype=torch.bool), imagine=True, generator=g)
    return eva.refiner, d.c_t, d.proposal_future, d.proposal


def test_integrated_gradients_sum_to_the_output_change(decision):
    refiner, c_t, future, proposal = decision
    ig = attribute(refiner, c_t, future, proposal, steps=16)
    base = baseline_inputs(refiner, c_t, future, proposal)
    with torch.no_grad():
        moved = refiner(c_t, future, proposal) - refiner(base["current"], base["future"], base["proposal"])
    np.testing.assert_allclose(ig.output_change, moved.flatten(1).norm(dim=1).double().numpy(), rtol=1e-5)
    total = sum(t.sum(axis=1) for t in ig.tokens.values())
    np.testing.assert_allclose(total, ig.output_change, rtol=0.02)
    assert (ig.completeness_error < 0.02 * ig.output_change).all()


def test_an_input_at_its_baseline_gets_no_integrated_gradient(decision):
    refiner, c_t, future, proposal = decision
    at_baseline = baseline_inputs(refiner, c_t, future, proposal)["future"]
    ig = attribute(refiner, c_t, at_baseline, proposal, steps=8)
    assert np.abs(ig.tokens["future"]).max() < 1e-6 < np.abs(ig.tokens["current"]).max()


def test_saliency_shares_and_patch_maps(decision):
    refiner, c_t, future, proposal = decision
    saliency = attribute(refiner, c_t, future, proposal, method="saliency")
    shares = group_shares(saliency)
    assert set(shares) == {"current", "future", "proposal"}
    np.testing.assert_allclose(sum(shares.values()), np.ones(B))
    assert all((t >= 0).all() for t in saliency.tokens.values())
    views, grid = len(CONFIG.vision.views), int(CONFIG.vision.patches_per_view**0.5)
    maps = patch_maps(saliency, "future", views, grid)
    assert maps.shape == (B, views, grid, grid)
    np.testing.assert_array_equal(maps.reshape(B, -1), saliency.tokens["future"])
    with pytest.raises(ValueError, match="method"):
        attribute(refiner, c_t, future, proposal, method="occlusion")
