"""Imagined futures as images, through the diagnostic decoder the run uses.

The decoder (``decoders``: the run's own, else the one cached for its encoder; trained
by ``eva-lab decoder train``) maps features ``(B, N, d_v)`` to one image per view. It is optional:
without the package or without any decoder the dashboard and the recorder show no decoded futures.

The decoded futures of the proposal and of the refined chunk look alike (a refinement moves the
chunk a little), so :func:`amplified_difference` shows their difference around mid-grey,
multiplied by a gain. The same is done for the executed chunk's imagination against what was
observed: :func:`decode_decision` also decodes the features of the observed frame, so the two go
through the same decoder and its own blur cancels -- what is left is what the world model got wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eva_lab.validate import finite_number

NOT_TRAINED = "decoder not trained: run `eva-lab decoder train --run {run}` to see imagined futures as images"


def load_run_decoder(run: Path, decoder_cache: Path | None = None):
    """The decoder the run uses (its own, else the cached one of its encoder in ``decoder_cache``, default the
    user cache: :func:`decoders.cache.cache_root`), or None (package missing, none)."""
    try:
        from decoders import load_decoder
    except ImportError:
        return None
    return load_decoder(Path(run), decoder_cache)


def decoder_shortfall(run: Path, decoder_cache: Path | None = None) -> str | None:
    """One line naming the command that trains the run's decoder on when the cached decoder it uses is below its
    target (:func:`decoders.cache.run_shortfall`), else None (its own decoder, one at the target, or none)."""
    try:
        from decoders.cache import run_shortfall
    except ImportError:
        return None
    return run_shortfall(Path(run), decoder_cache)


def decode(decoder, features: dict[str, torch.Tensor], views: tuple[str, ...]) -> dict[str, dict[str, np.ndarray]]:
    """``{name: (N, d_v) features}`` -> ``{name: {view: uint8 (R, R, 3)}}`` in one decoder batch."""
    from decoders import tensor_to_images

    if not features:
        return {}
    names = list(features)
    with torch.no_grad():
        images = tensor_to_images(decoder(torch.stack([features[name].float() for name in names])), views)
    return {name: {view: images[view][i] for view in views} for i, name in enumerate(names)}


@dataclass(frozen=True)
class DecodedDecision:
    """One decision's decoded images: ``imagined[name][view]`` per chunk and, when the prefix's outcome was observed,
    ``observed[view]``, the observed frame's features through the same decoder (both uint8 ``(R, R, 3)``)."""

    imagined: dict[str, dict[str, np.ndarray]]
    observed: dict[str, np.ndarray] | None


def decode_decision(decoder, record, views: tuple[str, ...]) -> DecodedDecision:
    """The imagined futures of ``record`` (a :class:`dashboards.episodes.DecisionRecord`) and its observed frame,
    decoded in one batch."""
    features = dict(record.imagined)
    observed_key = "\0observed"  # no chunk is named so
    if record.observed is not None:
        features[observed_key] = record.observed
    decoded = decode(decoder, features, views)
    observed = decoded.pop(observed_key, None)
    return DecodedDecision(imagined=decoded, observed=observed)


@dataclass(frozen=True)
class AmplifiedDifference:
    """``image`` = clip(0.5 + gain * (b - a), 0, 1) of two decoded images ``(R, R, 3)`` in [0, 1]; ``max_abs`` =
    max |b - a| in the same units (what a gain of 1 / (2 max_abs) would stretch to the full range)."""

    image: np.ndarray
    max_abs: float

    def to_uint8(self) -> np.ndarray:
        """The image as uint8 for display (0.5 becomes 128)."""
        return np.round(self.image * 255.0).astype(np.uint8)


def amplified_difference(a: np.ndarray, b: np.ndarray, gain: float) -> AmplifiedDifference:
    """The difference ``b - a`` of two uint8 images of one shape, amplified by ``gain`` >= 0 around grey 0.5."""
    gain = finite_number("gain", gain, low=0.0)
    if np.shape(a) != np.shape(b):
        raise ValueError(f"images to compare must have one shape, got {np.shape(a)} and {np.shape(b)}")
    delta = (np.asarray(b, np.float64) - np.asarray(a, np.float64)) / 255.0
    image = np.clip(0.5 + gain * delta, 0.0, 1.0)
    return AmplifiedDifference(image=image, max_abs=float(np.abs(delta).max(initial=0.0)))
