"""Per-channel standardisation of the frozen encoder's features.

The paper's DINOv3 features are layer-normalised and of unit scale; other encoders' are not
(EfficientNet-Lite0's stride-16 activations average ~6 with a per-channel spread of a few
units). The world model therefore standardises its input I_c and predicts in standardised
units, mapping back with the same statistics, so I_f_hat stays in the encoder's feature space
(paper Sec. 3.3: "maps the final future-query tokens back to the frozen feature space") while
every layer trains at unit scale. Without it a small CPU run spends its whole budget moving the
prediction's offset and stays worse than predicting the dataset mean. The statistics are
buffers: they travel with every checkpoint and are fitted once, on the Stage 1 training data.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class FeatureNorm(nn.Module):
    """``normalize(x) = (x - mean) / std`` per feature channel; identity until :meth:`fit`."""

    def __init__(self, dim: int, min_std: float = 1e-3):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, features: Iterable[torch.Tensor]) -> FeatureNorm:
        """Channel statistics over every frame and token of ``features`` (tensors ``(..., d_v)``)."""
        total = torch.zeros(self.mean.numel(), dtype=torch.float64)
        squares = torch.zeros_like(total)
        count = 0
        for x in features:
            flat = x.reshape(-1, x.shape[-1]).to(torch.float64)
            if flat.shape[1] != total.numel():
                raise ValueError(f"features have {flat.shape[1]} channels; expected {total.numel()}")
            total += flat.sum(0)
            squares += (flat * flat).sum(0)
            count += flat.shape[0]
        if count == 0:
            raise ValueError("cannot fit feature statistics on no frames")
        mean = total / count
        std = (squares / count - mean * mean).clamp_min(0).sqrt().clamp_min(self.min_std)
        self.mean.copy_(mean.to(self.mean.dtype))
        self.std.copy_(std.to(self.std.dtype))
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def unnormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean
