"""How the dashboard lays out images and colours, shared by its tabs.

Camera and imagination images go to the browser as JPEG at :data:`CAMERA_JPEG_QUALITY`; the
difference images, whose grey levels are read, stay PNG. Small camera images are enlarged by a
whole factor (nearest neighbour) to about :data:`DISPLAY_SIZE` pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from dashboards.episodes import COLORS

DISPLAY_SIZE = 256
CAMERA_JPEG_QUALITY = 90
"""Camera and imagination images go to the browser as JPEG at this quality: encoding one costs
about a twentieth of a PNG's, which was the largest part of the redraw; the difference images,
whose grey levels are read, stay PNG."""


def image_row(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images of one height side by side with a white gap."""
    height = images[0].shape[0]
    spacer = np.full((height, gap, 3), 255, np.uint8)
    parts = [part for image in images for part in (image, spacer)][:-1]
    return np.concatenate(parts, axis=1)


def image_column(images: list[np.ndarray], gap: int = 2) -> np.ndarray:
    """Images of one width stacked top to bottom with a white gap."""
    return np.swapaxes(image_row([np.swapaxes(image, 0, 1) for image in images], gap), 0, 1)


def enlarge(image: np.ndarray, size: int = DISPLAY_SIZE) -> np.ndarray:
    """Nearest-neighbour upscaling by a whole factor so a small camera image shows at about ``size`` px."""
    factor = max(1, size // max(image.shape[:2]))
    if factor == 1:
        return image
    return cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)


def css_rgb(name: str) -> str:
    """The colour of ``name`` (a chunk or the path, :data:`dashboards.episodes.COLORS`) for a plot's stroke."""
    return "rgb({}, {}, {})".format(*COLORS[name])
