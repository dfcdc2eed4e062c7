"""Patch-norm heatmaps: s_p = ||z_p||_2 per patch token, drawn over each camera image.

``tokens`` are the N = views x patches tokens of one observation (encoder features I_c or the
world model's c_t), view-major and row-major within a view, as the encoders emit them. Each
view's map is normalised to [0, 1] on its own, so two views (or two kinds of tokens) with
different scales stay readable side by side.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps


def patch_norms(tokens: np.ndarray, views: int, grid: int) -> np.ndarray:
    """``(N, d)`` tokens -> ``(views, grid, grid)`` L2 norms, each view min-max normalised to [0, 1]."""
    tokens = np.asarray(tokens, dtype=np.float32)
    if tokens.ndim != 2 or tokens.shape[0] != views * grid * grid:
        raise ValueError(
            f"tokens must have shape ({views * grid * grid}, d) for {views} views of {grid}x{grid} patches, got {tokens.shape}"
        )
    norms = np.linalg.norm(tokens, axis=-1).reshape(views, grid, grid)
    low = norms.min(axis=(1, 2), keepdims=True)
    span = norms.max(axis=(1, 2), keepdims=True) - low
    return np.where(span > 0, (norms - low) / np.where(span > 0, span, 1.0), 0.0)


def overlay(image: np.ndarray, heat: np.ndarray, alpha: float = 0.5, cmap: str = "inferno") -> np.ndarray:
    """Blend a ``(g, g)`` map in [0, 1], upsampled (nearest) to the image, over a uint8 ``(H, W, 3)`` image."""
    height, width = image.shape[:2]
    rows = np.arange(height) * heat.shape[0] // height
    cols = np.arange(width) * heat.shape[1] // width
    colours = colormaps[cmap](heat[rows[:, None], cols[None, :]])[..., :3] * 255.0
    return np.clip((1 - alpha) * image.astype(np.float32) + alpha * colours, 0, 255).astype(np.uint8)


def heatmap_images(
    images: dict[str, np.ndarray], tokens: np.ndarray, views: tuple[str, ...], grid: int, alpha: float = 0.5
) -> dict[str, np.ndarray]:
    """``{view: image with its patch-norm map overlaid}`` for the views in token order."""
    maps = patch_norms(tokens, len(views), grid)
    return {view: overlay(images[view], maps[i], alpha) for i, view in enumerate(views)}
