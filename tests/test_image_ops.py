"""The diagnostic images through OpenCV (``probes.patch_norm``) against their torch and matplotlib references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from matplotlib import colormaps

from probes.patch_norm import normalised, overlay, upsample


def test_upsample_is_torch_bilinear_without_corner_alignment():
    scores = np.random.default_rng(0).random((7, 7))
    reference = F.interpolate(torch.tensor(scores, dtype=torch.float32)[None, None], size=(64, 48), mode="bilinear")
    np.testing.assert_allclose(upsample(scores, 64, 48), reference[0, 0].numpy(), atol=1e-6)
    assert upsample(scores, 32).shape == (32, 32)


def test_overlay_colours_are_matplotlibs_map_blended_over_the_image():
    rng = np.random.default_rng(1)
    image, scores = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), rng.random((4, 4))
    heat = colormaps["inferno"](np.clip(upsample(normalised(scores), 16, 16), 0, 1))[..., :3]
    reference = np.clip(0.4 * image / 255.0 + 0.6 * heat, 0, 1)
    level = np.abs(np.diff(colormaps["inferno"](np.linspace(0, 1, 256))[:, :3], axis=0)).max()
    np.testing.assert_allclose(overlay(image, scores, alpha=0.6), reference, atol=0.6 * (level + 1 / 255))
    assert level < 0.02  # one of 256 levels apart at most: the same map


def test_overlay_refuses_an_unknown_colour_map():
    with pytest.raises(ValueError, match="cmap"):
        overlay(np.zeros((4, 4, 3), np.uint8), np.ones((2, 2)), cmap="rainbowish")
