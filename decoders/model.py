"""The diagnostic decoder D: frozen patch features -> images (analysis only, never in the policy).

The paper renders imagined futures "by the same diagnostic decoder" (Sec. 4.3, Fig. 4); D is
trained on the run's demonstration frames to invert the frozen encoder, and then applied to
any features of the same shape -- true ones (the "ceiling" of the fidelity table) or ones the
world model imagined. Each view's patch tokens are reshaped to their square grid and
upsampled by a small convolutional stack shared across views (a learned view embedding tells
the views apart), so the decoder never mixes information between views.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from eva_lab.config import EvaConfig
from eva_lab.validate import check_tensor, positive_int

MAX_WIDTH = 1024
"""Widest stem the decoder accepts: one 3x3 convolution of that width already has 9.4 M parameters."""


def channel_plan(width: int, upsamplings: int) -> list[int]:
    """Channels after the stem and after each upsampling block (halved, at least 8); checked for GroupNorm.

    Each block normalises with ``min(8, channels)`` groups, so every block's channel count must be a
    multiple of 8; a width that breaks this is refused with the widths that work.
    """
    positive_int("decoder width", width)
    if width > MAX_WIDTH:
        raise ValueError(f"decoder width must be at most {MAX_WIDTH} (MAX_WIDTH), got {width}")
    channels = [width]
    for _ in range(upsamplings):
        channels.append(max(channels[-1] // 2, 8))
    if any(c % 8 for c in channels[1:]):
        raise ValueError(
            f"decoder width={width} halves to channels {channels[1:]} over {upsamplings} upsampling block(s); "
            "each must be a multiple of 8 (GroupNorm with 8 groups): use a power of two >= 8 such as 16, 32 or 64"
        )
    return channels


class UpBlock(nn.Sequential):
    def __init__(self, channels_in: int, channels_out: int):
        super().__init__(
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Conv2d(channels_in, channels_out, 3, padding=1),
            nn.GroupNorm(min(8, channels_out), channels_out),
            nn.GELU(),
        )


class FeatureDecoder(nn.Module):
    """``forward(features (B, N, d_v)) -> images (B, views, 3, R, R)`` in [0, 1]."""

    def __init__(self, config: EvaConfig, width: int = 128):
        super().__init__()
        vision = config.vision
        plan = self.plan(config, width)  # before any parameter is allocated
        grid = vision.grid_size
        self.views, self.grid, self.resolution = len(vision.views), grid, vision.resolution
        self.num_tokens, self.feature_dim = vision.num_tokens, vision.feature_dim
        self.view_embedding = nn.Parameter(torch.zeros(self.views, width, 1, 1))
        self.stem = nn.Sequential(
            nn.Conv2d(vision.feature_dim, width, 1), nn.GELU(), nn.Conv2d(width, width, 3, padding=1), nn.GELU()
        )
        self.up = nn.Sequential(*(UpBlock(c_in, c_out) for c_in, c_out in zip(plan, plan[1:])))
        self.to_rgb = nn.Conv2d(plan[-1], 3, 3, padding=1)

    @staticmethod
    def plan(config: EvaConfig, width: int) -> list[int]:
        """The channel plan (:func:`channel_plan`) of a decoder of ``width`` for ``config``; ValueError if none fits."""
        vision = config.vision
        grid = vision.grid_size
        if grid == 0:
            raise ValueError(
                "the decoder needs square patch grids; "
                f"vision.patches_per_view={vision.patches_per_view} is not a square"
            )
        ratio = vision.resolution / grid
        if ratio < 1 or not float(ratio).is_integer() or not math.log2(ratio).is_integer():
            raise ValueError(
                f"vision.resolution / grid = {vision.resolution}/{grid} must be a power of two for the decoder"
            )
        return channel_plan(width, int(math.log2(ratio)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        check_tensor("features", features, ("B", self.num_tokens, self.feature_dim))
        b = features.shape[0]
        x = features.reshape(b, self.views, self.grid, self.grid, self.feature_dim).permute(0, 1, 4, 2, 3)
        x = x.reshape(b * self.views, self.feature_dim, self.grid, self.grid)
        h = self.stem(x).reshape(b, self.views, -1, self.grid, self.grid) + self.view_embedding
        h = self.up(h.reshape(b * self.views, -1, self.grid, self.grid))
        images = torch.sigmoid(self.to_rgb(h))
        return images.reshape(b, self.views, 3, self.resolution, self.resolution)


def _dx(images: torch.Tensor) -> torch.Tensor:
    """Horizontal differences of neighbouring pixels (the last axis)."""
    return images[..., :, 1:] - images[..., :, :-1]


def _dy(images: torch.Tensor) -> torch.Tensor:
    """Vertical differences of neighbouring pixels (the second-to-last axis)."""
    return images[..., 1:, :] - images[..., :-1, :]


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, gradient_weight: float = 1.0) -> torch.Tensor:
    """L1 on pixels plus L1 on horizontal and vertical image gradients.

    The gradient term keeps edges (the gripper, object boundaries) from washing out, which
    plain L1 tends to do; it is much cheaper on a CPU than an SSIM loss and correlates with it.
    """
    l1 = (pred - target).abs().mean()
    grad = (_dx(pred) - _dx(target)).abs().mean() + (_dy(pred) - _dy(target)).abs().mean()
    return l1 + gradient_weight * grad


def images_to_tensor(images: dict[str, torch.Tensor] | list, views: tuple[str, ...], resolution: int) -> torch.Tensor:
    """uint8 ``{view: (B, H, W, 3)}`` -> float (B, views, 3, R, R) in [0, 1], resized to R if needed."""
    stacked = []
    for view in views:
        x = torch.as_tensor(images[view]).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-1] != resolution or x.shape[-2] != resolution:
            x = F.interpolate(x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False)
        stacked.append(x)
    return torch.stack(stacked, dim=1)


def tensor_to_images(images: torch.Tensor, views: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """(B, views, 3, R, R) in [0, 1] -> uint8 ``{view: (B, R, R, 3)}`` numpy arrays."""
    out = (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()
    return {view: out[:, i] for i, view in enumerate(views)}
