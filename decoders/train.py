"""Training and loading the diagnostic decoder on a run's demonstration frames.

Frames are split by demonstration (every tenth demo is held out) so the reported validation
numbers measure how well D inverts the encoder on frames it never saw -- the same situation
as decoding features of evaluation frames or imagined futures.

:func:`train_decoder` is the library function (it returns a :class:`DecoderTraining` and
prints nothing); ``eva-lab decoder train`` (:mod:`decoders.cli`) prints its result. The
checkpoint is ``checkpoints/decoder.safetensors`` (:attr:`eva_lab.run.RunDir.decoder`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from decoders.model import FeatureDecoder, images_to_tensor, reconstruction_loss
from eva_lab.config import EvaConfig
from eva_lab.model.checkpoint import load_checkpoint, save_checkpoint, valid_sidecar
from eva_lab.run import RunDir
from eva_lab.validate import finite_number, flag, non_negative_int, positive_int

HOLDOUT_EVERY = 10
"""Every HOLDOUT_EVERY-th demonstration (``i % 10 == 9``) is held out from the decoder's training."""


@dataclass
class FrameSet:
    """Features (F, N, d_v) float16 and images (F, views, 3, R, R) uint8 of a set of frames."""

    features: torch.Tensor
    images: torch.Tensor

    def __len__(self) -> int:
        return self.features.shape[0]

    def batch(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.features[index].float(), self.images[index].float() / 255.0


def load_frames(
    run: RunDir, config: EvaConfig, holdout_every: int = HOLDOUT_EVERY, max_frames: int = 20000, seed: int = 0
) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames of the run (features from the cache, images from demos.h5)."""
    from eva_lab.data.demos import DemoFile
    from eva_lab.encoders.cache import FeatureCache

    cache = FeatureCache.open(run.root, config.vision.encoder, config.vision.resolution, config.text.encoder)
    parts: dict[bool, tuple[list, list]] = {False: ([], []), True: ([], [])}
    with DemoFile(run.demos) as demos:
        for i, key in enumerate(demos.keys()):
            demo = demos.read(key, images=True, views=config.vision.views)
            images = images_to_tensor(demo.images, config.vision.views, config.vision.resolution)
            held_out = holdout_every > 0 and i % holdout_every == holdout_every - 1
            parts[held_out][0].append(torch.from_numpy(np.asarray(cache.vision(key))))
            parts[held_out][1].append((images * 255).round().to(torch.uint8))
    generator = torch.Generator().manual_seed(seed)
    sets = []
    for held_out in (False, True):
        feats, imgs = parts[held_out]
        if not feats:
            sets.append(FrameSet(torch.empty(0), torch.empty(0)))
            continue
        features, images = torch.cat(feats), torch.cat(imgs)
        if len(features) > max_frames:
            keep = torch.randperm(len(features), generator=generator)[:max_frames]
            features, images = features[keep], images[keep]
        sets.append(FrameSet(features, images))
    return sets[0], sets[1]


@torch.no_grad()
def evaluate_decoder(decoder: FeatureDecoder, frames: FrameSet, batch_size: int = 64) -> dict[str, float]:
    """Mean L1 and SSIM (torchmetrics, data_range=1.0) of D(features) against the true images."""
    from torchmetrics.functional.image import structural_similarity_index_measure as ssim

    decoder.eval()
    l1, s, count = 0.0, 0.0, 0
    for start in range(0, len(frames), batch_size):
        feats, target = frames.batch(torch.arange(start, min(start + batch_size, len(frames))))
        pred = decoder(feats)
        flat_pred, flat_target = pred.flatten(0, 1), target.flatten(0, 1)
        n = feats.shape[0]
        l1 += float((flat_pred - flat_target).abs().mean()) * n
        s += float(ssim(flat_pred, flat_target, data_range=1.0)) * n
        count += n
    return {"l1": l1 / max(count, 1), "ssim": s / max(count, 1), "frames": count}


@dataclass(frozen=True)
class DecoderTraining:
    """The result of :func:`train_decoder`: the checkpoint and the metadata stored in its sidecar."""

    path: Path
    metadata: dict[str, Any]
    trained: bool
    """False when a checkpoint trained for the same number of steps was reused."""

    @property
    def held_out(self) -> dict[str, float]:
        """Mean L1 and SSIM on the held-out frames (on the training frames if none is held out)."""
        return self.metadata["held_out"]


def _warmup_cosine(step: int, warmup: int, steps: int) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, then a cosine decay to 0 at ``steps``."""
    return min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps))


def _fit(
    decoder: FeatureDecoder, frames: FrameSet, steps: int, batch_size: int, lr: float, bf16: bool, seed: int
) -> torch.Tensor:
    """AdamW on :func:`reconstruction_loss` over random batches of ``frames``; the last batch's loss."""
    optimizer = torch.optim.AdamW(decoder.parameters(), lr=lr, weight_decay=1e-4)
    schedule = partial(_warmup_cosine, warmup=max(1, steps // 20), steps=steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    generator = torch.Generator().manual_seed(seed)
    progress = tqdm(range(steps), desc="decoder", unit="step")
    for _ in progress:
        decoder.train()
        index = torch.randint(len(frames), (batch_size,), generator=generator)
        feats, target = frames.batch(index)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = decoder(feats)
        loss = reconstruction_loss(pred.float(), target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        progress.set_postfix(loss=f"{loss.item():.4f}")
    return loss


def _check_arguments(
    steps: int, batch_size: int, lr: float, width: int, bf16: bool | None, seed: int, force: bool
) -> None:
    """Every argument of :func:`train_decoder`, before any file is read."""
    for name, value in (("steps", steps), ("batch_size", batch_size), ("width", width)):
        positive_int(name, value)
    finite_number("lr", lr, low=0.0, strict=True)
    if bf16 is not None:
        flag("bf16", bf16)
    non_negative_int("seed", seed)
    flag("force", force)


def _frames_for(rundir: RunDir, config: EvaConfig, batch_size: int, seed: int) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames; ``ValueError`` if there are none or fewer than one batch."""
    train_set, held_out = load_frames(rundir, config, seed=seed)
    if len(train_set) == 0:
        raise ValueError(
            f"no demonstration frames found in {rundir.demos}; run `eva-lab collect` and `eva-lab encode` first"
        )
    if batch_size > len(train_set):
        raise ValueError(
            f"batch_size must be at most the {len(train_set)} training frames of {rundir.demos}, got {batch_size}"
        )
    return train_set, held_out


def train_decoder(
    run: Path,
    steps: int = 1500,
    batch_size: int = 32,
    lr: float = 1e-3,
    width: int = 64,
    bf16: bool | None = None,
    seed: int = 0,
    force: bool = False,
) -> DecoderTraining:
    """Fit D on the run's demo frames and save it to ``checkpoints/decoder.safetensors``; prints nothing.

    A valid checkpoint trained for the same number of ``steps`` is reused unless ``force``.
    ``bf16`` None means the run's ``train.bf16``.
    """
    _check_arguments(steps, batch_size, lr, width, bf16, seed, force)
    rundir = RunDir(run)
    existing = None if force else valid_sidecar(rundir.decoder)
    if existing is not None and existing.get("metadata", {}).get("steps") == steps:
        return DecoderTraining(rundir.decoder, existing["metadata"], trained=False)
    config = rundir.config()
    FeatureDecoder.plan(config, width)
    bf16 = config.train.bf16 if bf16 is None else bf16
    torch.manual_seed(seed)
    train_set, held_out = _frames_for(rundir, config, batch_size, seed)
    decoder = FeatureDecoder(config, width=width)
    start = time.perf_counter()
    loss = _fit(decoder, train_set, steps, batch_size, lr, bf16, seed)
    metrics = evaluate_decoder(decoder, held_out if len(held_out) else train_set)
    metadata = {
        "steps": steps,
        "width": width,
        "batch_size": batch_size,
        "bf16": bf16,
        "train_frames": len(train_set),
        "held_out_frames": len(held_out),
        "held_out": metrics,
        "final_loss": float(loss.detach()),
        "seconds": time.perf_counter() - start,
        "loss": "L1 + L1 of image gradients",
    }
    save_checkpoint(rundir.decoder, decoder, config, metadata)
    return DecoderTraining(rundir.decoder, metadata, trained=True)


def load_decoder(run: Path) -> FeatureDecoder | None:
    """The run's trained decoder, or ``None`` when none has been trained (or its checkpoint is incomplete)."""
    rundir = RunDir(run)
    sidecar = valid_sidecar(rundir.decoder)
    if sidecar is None:
        return None
    decoder = FeatureDecoder(rundir.config(), width=sidecar.get("metadata", {}).get("width", 64))
    load_checkpoint(rundir.decoder, decoder)
    return decoder.eval()
