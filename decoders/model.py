"""The diagnostic decoder D: frozen patch features -> images (analysis only, never in the policy).

The paper renders imagined futures "by the same diagnostic decoder" (Sec. 4.3, Fig. 4); D inverts
the frozen encoder, and is then applied to any features of the same shape -- true ones (the
"ceiling" of the fidelity table) or ones the world model imagined. It depends only on the encoder,
its resolution and its views, so one decoder serves every run with that encoder
(:mod:`decoders.cache`).

D reads the features only: no skip connection from any image. Each view's patch tokens are
reshaped to their square grid and decoded by a convolutional stack shared across views (a learned
view embedding tells the views apart), so the decoder never mixes information between views. The
stack, sharp enough to read: a 1x1 stem to ``width`` channels, ``depth`` residual
blocks at the patch grid (where computing is cheap and each token's content is unfolded), then one
upsampling block per doubling of the side (nearest x2, 3x3 convolution, GroupNorm, GELU; channels
halved each time, at least 8), each but the last followed by a residual block, and a 3x3
convolution to RGB. It runs in channels-last memory order, which oneDNN's CPU convolutions run
about 1.5x faster.

The loss (:func:`reconstruction_loss`) is pixel L1 plus L1 of image gradients plus ``1 - SSIM``:
:func:`ssim` is torchmetrics' SSIM (Gaussian window 11, sigma 1.5, reflect padding, data_range 1)
computed exactly but with the separable blur as two matrix products, several times cheaper on a
CPU than torchmetrics' grouped convolution, and differentiable.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import nn

from eva_lab.config import EvaConfig, VisionConfig
from eva_lab.validate import check_tensor, non_negative_int, positive_int

MAX_WIDTH = 1024
"""Widest stem the decoder accepts: one 3x3 convolution of that width already has 9.4 M parameters."""

MAX_DEPTH = 16
"""Most residual blocks at the patch grid."""

DEFAULT_WIDTH = 128
DEFAULT_DEPTH = 2
ARCHITECTURE = "residual-v2"
"""Recorded in every decoder sidecar; a checkpoint of another architecture is refused when loaded."""

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def channel_plan(width: int, upsamplings: int) -> list[int]:
    """Channels after the stem and after each upsampling block (halved, at least 8); checked for GroupNorm.

    Each block normalises with ``min(8, channels)`` groups, so every channel count must be below 8 or a
    multiple of 8; a width that breaks this is refused with the widths that work.
    """
    positive_int("decoder width", width)
    if width > MAX_WIDTH:
        raise ValueError(f"decoder width must be at most {MAX_WIDTH} (MAX_WIDTH), got {width}")
    channels = [width]
    for _ in range(upsamplings):
        channels.append(max(channels[-1] // 2, 8))
    if any(c % min(8, c) for c in channels):
        raise ValueError(
            f"decoder width={width} gives channels {channels} (the stem's, then halved by each of {upsamplings} "
            "upsampling block(s)); each must be below 8 or a multiple of 8 (GroupNorm with up to 8 groups): "
            "use a power of two such as 16, 32, 64 or 128"
        )
    return channels


def check_depth(depth: int) -> int:
    """Residual blocks at the patch grid: an integer from 0 to :data:`MAX_DEPTH`."""
    non_negative_int("decoder depth", depth)
    if depth > MAX_DEPTH:
        raise ValueError(f"decoder depth must be at most {MAX_DEPTH} (MAX_DEPTH), got {depth}")
    return depth


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, channels), channels)


class ResBlock(nn.Module):
    """``x + conv(GELU(GN(conv(GELU(GN(x))))))`` at constant channels and resolution (pre-activation)."""

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(
            _norm(channels),
            nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            _norm(channels),
            nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class UpBlock(nn.Sequential):
    """Nearest x2, 3x3 convolution to ``channels_out``, GroupNorm, GELU, and ``blocks`` residual blocks."""

    def __init__(self, channels_in: int, channels_out: int, blocks: int):
        super().__init__(
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Conv2d(channels_in, channels_out, 3, padding=1),
            _norm(channels_out),
            nn.GELU(),
            *(ResBlock(channels_out) for _ in range(blocks)),
        )


def vision_of(config: EvaConfig | VisionConfig) -> VisionConfig:
    """The vision settings of a run configuration (or the settings themselves)."""
    if isinstance(config, EvaConfig):
        return config.vision
    if isinstance(config, VisionConfig):
        return config
    raise ValueError(f"config must be an EvaConfig or a VisionConfig, got {type(config).__name__}")


class FeatureDecoder(nn.Module):
    """``forward(features (B, N, d_v)) -> images (B, views, 3, R, R)`` in [0, 1]."""

    def __init__(self, config: EvaConfig | VisionConfig, width: int = DEFAULT_WIDTH, depth: int = DEFAULT_DEPTH):
        super().__init__()
        vision = vision_of(config)
        plan = self.plan(vision, width)  # before any parameter is allocated
        check_depth(depth)
        grid = vision.grid_size
        self.views, self.grid, self.resolution = len(vision.views), grid, vision.resolution
        self.num_tokens, self.feature_dim = vision.num_tokens, vision.feature_dim
        self.width, self.depth = width, depth
        self.view_embedding = nn.Parameter(torch.zeros(self.views, width, 1, 1))
        self.stem = nn.Conv2d(vision.feature_dim, width, 1)
        self.body = nn.Sequential(*(ResBlock(width) for _ in range(depth)))
        last = len(plan) - 2
        self.up = nn.Sequential(
            *(UpBlock(c_in, c_out, 0 if i == last else 1) for i, (c_in, c_out) in enumerate(zip(plan, plan[1:])))
        )
        self.to_rgb = nn.Conv2d(plan[-1], 3, 3, padding=1)
        self.to(memory_format=torch.channels_last)

    @staticmethod
    def plan(config: EvaConfig | VisionConfig, width: int) -> list[int]:
        """The channel plan (:func:`channel_plan`) of a decoder of ``width`` for ``config``; ValueError if none fits."""
        vision = vision_of(config)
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
        x = x.contiguous(memory_format=torch.channels_last)
        h = self.stem(x).reshape(b, self.views, -1, self.grid, self.grid) + self.view_embedding
        h = h.reshape(b * self.views, -1, self.grid, self.grid).contiguous(memory_format=torch.channels_last)
        images = torch.sigmoid(self.to_rgb(self.up(self.body(h))))
        return images.reshape(b, self.views, 3, self.resolution, self.resolution)


def _dx(images: torch.Tensor) -> torch.Tensor:
    """Horizontal differences of neighbouring pixels (the last axis)."""
    return images[..., :, 1:] - images[..., :, :-1]


def _dy(images: torch.Tensor) -> torch.Tensor:
    """Vertical differences of neighbouring pixels (the second-to-last axis)."""
    return images[..., 1:, :] - images[..., :-1, :]


@lru_cache(maxsize=8)
def _blur_matrix(size: int) -> torch.Tensor:
    """``(size, size)`` matrix M with ``x @ M`` = the Gaussian blur of rows of ``x`` under reflect padding.

    Column i holds the window centred on pixel i, each tap folded back onto the pixel that reflect
    padding copies it from -- exactly torchmetrics' pad-then-convolve, as one matrix product.
    """
    if size <= SSIM_WINDOW // 2:
        raise ValueError(f"SSIM needs images larger than {SSIM_WINDOW // 2} px on each side, got {size}")
    taps = torch.arange(SSIM_WINDOW, dtype=torch.float64) - SSIM_WINDOW // 2
    kernel = torch.exp(-((taps / SSIM_SIGMA) ** 2) / 2)
    kernel /= kernel.sum()
    matrix = torch.zeros(size, size, dtype=torch.float64)
    for i in range(size):
        for k, weight in zip(taps.long().tolist(), kernel.tolist()):
            j = abs(i + k)
            j = 2 * (size - 1) - j if j >= size else j
            matrix[j, i] += weight
    return matrix.float()


def ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM (data_range 1.0) of every image of ``(..., C, H, W)`` batches: shape ``(...)``; differentiable.

    The same numbers as ``torchmetrics.functional.image.structural_similarity_index_measure(pred,
    target, data_range=1.0, reduction="none")`` (Gaussian window 11, sigma 1.5, reflect padding, the
    map averaged over channels and pixels), with the separable blur done as ``M_h^T x M_w``.
    """
    if pred.shape != target.shape or pred.dim() < 3:
        raise ValueError(f"ssim needs two (..., C, H, W) batches of one shape, got {pred.shape} and {target.shape}")
    rows = _blur_matrix(pred.shape[-2]).to(pred)
    cols = _blur_matrix(pred.shape[-1]).to(pred)
    stacked = torch.stack([pred, target, pred * pred, target * target, pred * target])
    mu_p, mu_t, pp, tt, pt = rows.T @ stacked @ cols
    mu_pp, mu_tt, mu_pt = mu_p * mu_p, mu_t * mu_t, mu_p * mu_t
    var_p, var_t = (pp - mu_pp).clamp(min=0.0), (tt - mu_tt).clamp(min=0.0)
    numerator = (2 * mu_pt + SSIM_C1) * (2 * (pt - mu_pt) + SSIM_C2)
    index = numerator / ((mu_pp + mu_tt + SSIM_C1) * (var_p + var_t + SSIM_C2))
    return index.flatten(-3).mean(-1)


def reconstruction_loss(
    pred: torch.Tensor, target: torch.Tensor, gradient_weight: float = 1.0, ssim_weight: float = 0.0
) -> torch.Tensor:
    """L1 on pixels, plus ``gradient_weight`` x L1 on image gradients, plus ``ssim_weight`` x (1 - mean SSIM).

    The gradient term keeps edges (the gripper, object boundaries) from washing out, which plain L1
    tends to do; the SSIM term optimises the very number the fidelity table reports.
    """
    loss = (pred - target).abs().mean()
    if gradient_weight:
        grad = (_dx(pred) - _dx(target)).abs().mean() + (_dy(pred) - _dy(target)).abs().mean()
        loss = loss + gradient_weight * grad
    if ssim_weight:
        loss = loss + ssim_weight * (1.0 - ssim(pred, target).mean())
    return loss


def images_to_tensor(images: dict[str, torch.Tensor] | list, views: tuple[str, ...], resolution: int) -> torch.Tensor:
    """uint8 ``{view: (B, H, W, 3)}`` -> float (B, views, 3, R, R) in [0, 1], resized to R if needed."""
    stacked = []
    for view in views:
        x = torch.as_tensor(images[view]).permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-1] != resolution or x.shape[-2] != resolution:
            # torch, not OpenCV: the resize of eva_lab.encoders.vision.resize_square, on tensor batches
            x = F.interpolate(x, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False)
        stacked.append(x)
    return torch.stack(stacked, dim=1)


def tensor_to_images(images: torch.Tensor, views: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """(B, views, 3, R, R) in [0, 1] -> uint8 ``{view: (B, R, R, 3)}`` numpy arrays."""
    out = (images.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()
    return {view: out[:, i] for i, view in enumerate(views)}
