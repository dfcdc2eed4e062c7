"""The decoder's SSIM (``decoders.model.ssim``) against scikit-image's ``structural_similarity``, the reference.

Both use the Gaussian window of Wang et al. (11 taps, sigma 1.5, population covariance, K1 = 0.01,
K2 = 0.03, data range 1). They differ only at the border: the project pads by reflection and
averages every pixel, scikit-image averages the map without its 5-pixel border. On images whose
outer 10 pixels are one grey in both, every border pixel's window sees that grey alone, so the
project's map is 1 there and both means follow from the same interior.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from decoders.model import SSIM_WINDOW, ssim

SIZE, FRAME = 40, 2 * (SSIM_WINDOW // 2)


def framed_pair(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two ``(SIZE, SIZE, 3)`` float64 images in [0, 1]: random interiors (the second a noisy copy), one grey frame."""
    rng = np.random.default_rng(seed)
    a, b = np.full((2, SIZE, SIZE, 3), 0.5)
    inner = slice(FRAME, SIZE - FRAME)
    a[inner, inner] = rng.uniform(0, 1, (SIZE - 2 * FRAME, SIZE - 2 * FRAME, 3))
    b[inner, inner] = np.clip(a[inner, inner] + rng.normal(0, 0.2, a[inner, inner].shape), 0, 1)
    return a, b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ssim_matches_scikit_image_structural_similarity(seed):
    a, b = framed_pair(seed)
    reference = structural_similarity(
        a, b, channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    as_tensor = lambda x: torch.from_numpy(x).permute(2, 0, 1)[None]  # noqa: E731
    ours = float(ssim(as_tensor(a), as_tensor(b))[0])
    pad = SSIM_WINDOW // 2
    cropped = (SIZE - 2 * pad) ** 2
    expected = (reference * cropped + (SIZE * SIZE - cropped)) / (SIZE * SIZE)
    assert ours == pytest.approx(expected, abs=1e-6)  # the blur weights are float32
    assert reference < 0.9  # the interiors differ, so the comparison is not of two ones
