"""The fidelity probe's image and latent scores (:mod:`probes.fidelity`).

SSIM per image, the Frechet distance and KID of feature sets through torchmetrics (on features
computed once, by the offline encoder or Inception), whether real Inception FID can run offline,
the mean-pooled encoder features they are computed on, and the per-frame latent cosine and L1.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

INCEPTION_WEIGHTS = "weights-inception-2015-12-05-6726825d.pth"
"""torch-fidelity's Inception file name under ``torch.hub.get_dir()/checkpoints``."""
KID_SUBSETS = 100
KID_MAX_SUBSET = 1000


class _Precomputed(nn.Module):
    """Identity "feature extractor" so torchmetrics' FID / KID run on features computed once."""

    def __init__(self, num_features: int):
        super().__init__()
        self.num_features = num_features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return features


def inception_status() -> tuple[bool, str]:
    """Whether real Inception FID can run offline here, and why (not)."""
    from torchmetrics.utilities.imports import _TORCH_FIDELITY_AVAILABLE

    if not _TORCH_FIDELITY_AVAILABLE:
        return False, "torch-fidelity is not installed, so torchmetrics has no Inception network"
    weights = Path(torch.hub.get_dir()) / "checkpoints" / INCEPTION_WEIGHTS
    if not weights.is_file():
        return False, f"Inception weights are not on disk ({weights}); they are never downloaded"
    return True, f"Inception weights at {weights}"


def frechet_distance(real: torch.Tensor, fake: torch.Tensor) -> float:
    """Frechet distance between Gaussians fitted to two feature sets (torchmetrics' FID formula)."""
    from torchmetrics.image.fid import FrechetInceptionDistance

    metric = FrechetInceptionDistance(feature=_Precomputed(real.shape[1]))
    metric.update(real.double(), real=True)
    metric.update(fake.double(), real=False)
    return float(metric.compute())


def kernel_distance(real: torch.Tensor, fake: torch.Tensor, seed: int) -> tuple[float, float, int]:
    """KID (mean, std over subsets) and the subset size, at most the sample size."""
    from torchmetrics.image.kid import KernelInceptionDistance

    subset = min(KID_MAX_SUBSET, real.shape[0], fake.shape[0])
    with warnings.catch_warnings():
        # a few hundred rows here, so the buffer of extracted features stays small
        warnings.filterwarnings("ignore", message=".*will save all extracted features in buffer")
        metric = KernelInceptionDistance(feature=_Precomputed(real.shape[1]), subsets=KID_SUBSETS, subset_size=subset)
    metric.update(real.double(), real=True)
    metric.update(fake.double(), real=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mean, std = metric.compute()
    return float(mean), float(std), subset


def pooled_features(encoder: nn.Module, images: torch.Tensor) -> torch.Tensor:
    """Mean-pooled patch features ``(B * views, d_v)`` of ``(B, views, 3, R, R)`` images."""
    return encoder(images.flatten(0, 1).clamp(0, 1)).mean(dim=1)


def image_ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM (data_range=1.0) of every image: ``(B, views)``."""
    from torchmetrics.functional.image import structural_similarity_index_measure

    values = structural_similarity_index_measure(
        pred.flatten(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none"
    )
    return values.reshape(pred.shape[0], pred.shape[1])


def latent_scores(latent: torch.Tensor, future: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per frame ``(B,)``: the mean per-token cosine similarity and the mean |latent - future| (tokens, channels)."""
    return {
        "cosine": F.cosine_similarity(latent, future, dim=-1).mean(dim=1),
        "l1": (latent - future).abs().mean(dim=(1, 2)),
    }
