"""Patch-norm activation maps: s_p = ||z_p||_2 per patch token (paper Sec. 4.3, "Spatial activation").

The one implementation of the heatmap: the heatmap probe, its report figure and the dashboard's
camera overlay all call these functions, so they draw the same map of the same quantity.

``tokens`` are the N = views x patches tokens of one observation (encoder features I_c or the
world model's c_t), view-major and row-major within a view, as the encoders emit them. Norms
are computed in float64. For drawing, each view's map is min-max normalised on its own (so two
views, or two kinds of tokens with different scales, stay readable side by side), bilinearly
upsampled to the image and coloured through OpenCV (``cv2.resize``, ``cv2.applyColorMap``) and
blended over it; measurements use the raw norms.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

COLORMAPS = {"inferno": cv2.COLORMAP_INFERNO, "magma": cv2.COLORMAP_MAGMA, "viridis": cv2.COLORMAP_VIRIDIS}
"""The colour maps a map can be drawn with (OpenCV's tables of matplotlib's maps, 256 levels)."""


def patch_activation(tokens: torch.Tensor | np.ndarray, views: int, grid: int) -> np.ndarray:
    """``(N, d)`` tokens -> ``(views, grid, grid)`` float64 L2 norms s_p (view-major, row-major)."""
    tokens = torch.as_tensor(tokens)
    if tokens.ndim != 2 or tokens.shape[0] != views * grid * grid:
        raise ValueError(
            f"tokens must have shape ({views * grid * grid}, d) for {views} views of {grid}x{grid} patches, "
            f"got {tuple(tokens.shape)}"
        )
    return tokens.double().norm(dim=-1).reshape(views, grid, grid).numpy()


def normalised(scores: np.ndarray) -> np.ndarray:
    """Min-max normalise one map to [0, 1] (a constant map becomes zeros)."""
    low, span = scores.min(), scores.max() - scores.min()
    return (scores - low) / span if span > 0 else np.zeros_like(scores)


def upsample(scores: np.ndarray, height: int, width: int | None = None) -> np.ndarray:
    """A ``(g, g)`` map bilinearly upsampled to ``(height, width)`` (square when ``width`` is None).

    OpenCV's ``INTER_LINEAR``: half-pixel centres and the edge repeated, torch's bilinear with ``align_corners=False``.
    """
    size = (height if width is None else width, height)
    return cv2.resize(np.ascontiguousarray(scores, dtype=np.float32), size, interpolation=cv2.INTER_LINEAR)


def overlay(image: np.ndarray, scores: np.ndarray, alpha: float = 0.5, cmap: str = "inferno") -> np.ndarray:
    """``image`` (uint8 ``(H, W, 3)``) with the normalised, upsampled map of ``scores`` ``(g, g)`` blended over it.

    Returns float64 RGB in [0, 1] (matplotlib's ``imshow`` input); ``alpha`` is the map's weight.
    """
    if cmap not in COLORMAPS:
        raise ValueError(f"cmap must be one of {sorted(COLORMAPS)}, got {cmap!r}")
    height, width = image.shape[:2]
    levels = np.round(np.clip(upsample(normalised(scores), height, width), 0, 1) * 255).astype(np.uint8)
    heat = cv2.applyColorMap(levels, COLORMAPS[cmap])[..., ::-1] / 255.0  # OpenCV's colours are BGR
    return np.clip((1 - alpha) * image / 255.0 + alpha * heat, 0, 1)


def heatmap_images(
    images: dict[str, np.ndarray],
    tokens: torch.Tensor | np.ndarray,
    views: tuple[str, ...],
    grid: int,
    alpha: float = 0.5,
) -> dict[str, np.ndarray]:
    """``{view: uint8 image with its patch-norm map overlaid}``, views in token order (the dashboard's overlay)."""
    scores = patch_activation(tokens, len(views), grid)
    return {
        view: np.round(overlay(images[view], scores[i], alpha) * 255.0).astype(np.uint8) for i, view in enumerate(views)
    }
