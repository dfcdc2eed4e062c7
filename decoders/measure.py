"""Measuring a decoder: L1 and SSIM on frames it never trained on, and the run frames it is measured on.

:func:`evaluate_decoder` scores D(features) against the true images (L1 and torchmetrics SSIM,
data_range 1.0, per view); :func:`load_frames` gives a run's training and held-out frames (every
:data:`HOLDOUT_EVERY`-th demonstration held out); :func:`scored_frames` says where the run's own decoder
is scored and :func:`score_on_run` measures any decoder on the run's held-out set (``RUN/heldout/``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from decoders.frames import FrameSet
from decoders.model import FeatureDecoder, images_to_tensor
from eva_lab.config import EvaConfig
from eva_lab.run import RunDir

HOLDOUT_EVERY = 10
"""Every HOLDOUT_EVERY-th demonstration (``i % 10 == 9``) is held out from the run's own decoder's training."""


def load_frames(
    run: RunDir, config: EvaConfig, holdout_every: int = HOLDOUT_EVERY, max_frames: int = 20000, seed: int = 0
) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames of the run (features from the cache, images from demos.h5)."""
    from eva_lab.data.demos import DemoFile
    from eva_lab.encoders.feature_cache import FeatureCache

    cache = FeatureCache.open(run.root, config.vision.encoder, config.vision.resolution, config.text.encoder)
    parts: dict[bool, list[FrameSet]] = {False: [], True: []}
    with DemoFile(run.demos) as demos:
        for i, key in enumerate(demos.keys()):
            demo = demos.read(key, images=True, views=config.vision.views)
            images = images_to_tensor(demo.images, config.vision.views, config.vision.resolution)
            held_out = holdout_every > 0 and i % holdout_every == holdout_every - 1
            features = torch.from_numpy(np.asarray(cache.vision(key)))
            parts[held_out].append(FrameSet(features, (images * 255).round().to(torch.uint8)))
    generator = torch.Generator().manual_seed(seed)
    sets = []
    for held_out in (False, True):
        frames = FrameSet.join(parts[held_out])
        if len(frames) > max_frames:
            keep = torch.randperm(len(frames), generator=generator)[:max_frames]
            frames = FrameSet(frames.features[keep], frames.images[keep])
        sets.append(frames)
    return sets[0], sets[1]


@torch.no_grad()
def evaluate_decoder(
    decoder: FeatureDecoder, frames: FrameSet, views: tuple[str, ...], batch_size: int = 64
) -> dict[str, Any]:
    """Mean L1 and SSIM (torchmetrics, data_range=1.0) of D(features) against the true images, overall and per view."""
    from torchmetrics.functional.image import structural_similarity_index_measure as ssim

    decoder.eval()
    l1, per_image = 0.0, []
    for start in range(0, len(frames), batch_size):
        feats, target = frames.batch(torch.arange(start, min(start + batch_size, len(frames))))
        pred = decoder(feats)
        l1 += float((pred - target).abs().mean()) * feats.shape[0]
        values = ssim(pred.flatten(0, 1), target.flatten(0, 1), data_range=1.0, reduction="none")
        per_image.append(values.reshape(feats.shape[0], -1))
    count = len(frames)
    scores = torch.cat(per_image) if per_image else torch.zeros(0, len(views))
    per_view = {view: float(scores[:, v].mean()) if count else 0.0 for v, view in enumerate(views)}
    return {
        "l1": l1 / max(count, 1),
        "ssim": float(scores.mean()) if count else 0.0,
        "ssim_per_view": per_view,
        "frames": count,
    }


def scored_frames(rundir: RunDir, config: EvaConfig, held_out: FrameSet, train_set: FrameSet) -> tuple[str, FrameSet]:
    """Where the run's own decoder is scored, and under which metadata key: its held-out demonstrations
    (every HOLDOUT_EVERY-th), else the run's held-out set (``RUN/heldout/``, encoded; never decoder training
    data), both ``held_out``; else its training frames, under ``training_frames`` (not a held-out figure)."""
    if len(held_out):
        return "held_out", held_out
    heldout = rundir.heldout
    if heldout.vision_features(config.vision.encoder, config.vision.resolution).is_file():
        frames, _ = load_frames(heldout, config, holdout_every=0)
        if len(frames):
            return "held_out", frames
    return "training_frames", train_set


def score_on_run(run: Path | None, config: EvaConfig | None, decoder: FeatureDecoder) -> dict[str, Any] | None:
    """The decoder measured on the run's held-out set (``RUN/heldout/``), or None when the run has none encoded."""
    if run is None or config is None:
        return None
    heldout = RunDir(run).heldout
    try:
        frames, _ = load_frames(heldout, config, holdout_every=0)
    except FileNotFoundError:
        return None
    return {"frames_from": str(heldout.root), **evaluate_decoder(decoder, frames, config.vision.views)}
