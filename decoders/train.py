"""Training and loading the diagnostic decoder on a run's demonstration frames.

Frames are split by demonstration (every tenth demo is held out) so the reported validation
numbers measure how well D inverts the encoder on frames it never saw -- the same situation
as decoding features of evaluation frames or imagined futures.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from decoders.model import FeatureDecoder, images_to_tensor, reconstruction_loss
from eva_lab.config import EvaConfig
from eva_lab.run import RunDir

CHECKPOINT_NAME = "decoder"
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


def train_decoder(
    run: Path,
    steps: int = 1500,
    batch_size: int = 32,
    lr: float = 1e-3,
    width: int = 64,
    bf16: bool | None = None,
    seed: int = 0,
    force: bool = False,
) -> dict:
    """Fit D on the run's demo frames and save ``checkpoints/decoder.safetensors`` (bf16 None: the run's ``train.bf16``)."""
    from eva_lab.model.checkpoint import is_valid_checkpoint, read_sidecar, save_checkpoint

    rundir = RunDir(run)
    path = rundir.checkpoint(CHECKPOINT_NAME)
    if not force and is_valid_checkpoint(path) and read_sidecar(path).get("metadata", {}).get("steps") == steps:
        return read_sidecar(path)["metadata"]
    config = rundir.config()
    bf16 = config.train.bf16 if bf16 is None else bf16
    torch.manual_seed(seed)
    train_set, held_out = load_frames(rundir, config, seed=seed)
    if len(train_set) == 0:
        raise ValueError(
            f"no demonstration frames found in {rundir.demos}; run `eva-lab collect` and `eva-lab encode` first"
        )
    decoder = FeatureDecoder(config, width=width)
    optimizer = torch.optim.AdamW(decoder.parameters(), lr=lr, weight_decay=1e-4)
    warmup = max(1, steps // 20)
    schedule = lambda step: min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    generator = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    progress = tqdm(range(steps), desc="decoder", unit="step")
    for _ in progress:
        decoder.train()
        index = torch.randint(len(train_set), (batch_size,), generator=generator)
        feats, target = train_set.batch(index)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = decoder(feats)
        loss = reconstruction_loss(pred.float(), target)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        progress.set_postfix(loss=f"{loss.item():.4f}")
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
    save_checkpoint(path, decoder, config, metadata)
    return metadata


def load_decoder(run: Path) -> FeatureDecoder | None:
    """The run's trained decoder, or ``None`` when none has been trained."""
    from eva_lab.model.checkpoint import is_valid_checkpoint, load_checkpoint, read_sidecar

    rundir = RunDir(run)
    path = rundir.checkpoint(CHECKPOINT_NAME)
    if not is_valid_checkpoint(path):
        return None
    width = read_sidecar(path).get("metadata", {}).get("width", 64)
    decoder = FeatureDecoder(rundir.config(), width=width)
    load_checkpoint(path, decoder)
    return decoder.eval()
