"""Training and loading the diagnostic decoder.

Two decoders can serve a run (:func:`decoders.cache.find_decoder` picks one):

* **the cached decoder** of the run's encoder key (:func:`decoders.sessions.train_cached_decoder`,
  ``eva-lab decoder train``): trained once on frames rendered from many Meta-World tasks and starts,
  in sessions that extend it and resume when interrupted (:mod:`decoders.sessions`), then reused by
  every run with that key.
* **the run's own** (:func:`train_decoder`, ``eva-lab decoder train --own``, or any run without
  cache access): fitted on the run's demonstration frames, every tenth demonstration held out, into
  ``checkpoints/decoder.safetensors`` (:attr:`eva_lab.run.RunDir.decoder`). With fewer than ten
  demonstrations it is scored on the run's held-out set (``RUN/heldout/``) instead; without one its
  scores are on its training frames and stored as ``training_frames``, never as ``held_out``
  (:func:`decoders.measure.scored_frames`).

Both use :func:`decoders.fit.fit` (AdamW on :func:`decoders.model.reconstruction_loss`, tqdm progress with an
ETA) and :func:`decoders.measure.evaluate_decoder` (L1 and torchmetrics SSIM, data_range 1.0, per view).
Library functions return a :class:`DecoderTraining` and print nothing; ``eva-lab decoder train``
(:mod:`decoders.cli`) prints it. :func:`open_decoder` and :func:`load_decoder` give a run the decoder it uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from decoders.cache import DecoderChoice, DecoderKey, find_decoder, record_decoder
from decoders.fit import FitPlan, fit
from decoders.frames import FrameSet
from decoders.measure import HOLDOUT_EVERY, evaluate_decoder, load_frames, scored_frames
from decoders.model import ARCHITECTURE, DEFAULT_DEPTH, DEFAULT_WIDTH, FeatureDecoder, check_depth
from eva_lab.config import EvaConfig, VisionConfig
from eva_lab.model.checkpoint import load_checkpoint, save_checkpoint, valid_sidecar
from eva_lab.run import RunDir
from eva_lab.validate import finite_number, flag, non_negative_int, positive_int

LOSS = "L1 + L1 of image gradients + ssim_weight x (1 - SSIM)"


@dataclass(frozen=True)
class DecoderTraining:
    """The result of :func:`train_decoder` or :func:`decoders.sessions.train_cached_decoder`: the checkpoint and
    its sidecar metadata."""

    path: Path
    metadata: dict[str, Any]
    trained: bool
    """False when an existing decoder satisfied the request and was reused."""
    source: str = "run"
    """``"run"`` (the run's own) or ``"cache"`` (the cached decoder of a key)."""
    run_held_out: dict[str, Any] | None = None
    """The decoder measured on the run's held-out set (cached decoder, when a run with one was given)."""
    rendered: dict[str, Any] = field(default_factory=dict)
    """Frames of this call (cached decoder): per split, frames and shards held, shards rendered now."""

    @property
    def held_out(self) -> dict[str, Any] | None:
        """L1 and SSIM on frames the decoder never trained on; None when the run had none to hold out
        (then ``metadata["training_frames"]`` holds the same scores on its training frames, labelled so)."""
        return self.metadata.get("held_out")


def check_common(batch_size: int, lr: float, ssim_weight: float, bf16: bool | None, seed: int) -> None:
    positive_int("batch_size", batch_size)
    finite_number("lr", lr, low=0.0, strict=True)
    finite_number("ssim_weight", ssim_weight, low=0.0)
    if bf16 is not None:
        flag("bf16", bf16)
    non_negative_int("seed", seed)


def _frames_for(rundir: RunDir, config: EvaConfig, batch_size: int, seed: int) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames; ``ValueError`` if there are none or fewer than one batch."""
    train_set, held_out = load_frames(rundir, config, HOLDOUT_EVERY, seed=seed)
    if len(train_set) == 0:
        raise ValueError(
            f"no demonstration frames found in {rundir.demos}; run `eva-lab collect` and `eva-lab encode` first"
        )
    check_batch(batch_size, len(train_set), str(rundir.demos))
    return train_set, held_out


def check_batch(batch_size: int, frames: int, where: str) -> None:
    if batch_size > frames:
        raise ValueError(f"batch_size must be at most the {frames} training frames of {where}, got {batch_size}")


def train_decoder(
    run: Path,
    steps: int | None = 1500,
    minutes: float | None = None,
    batch_size: int = 16,
    lr: float = 1e-3,
    width: int = DEFAULT_WIDTH,
    depth: int = DEFAULT_DEPTH,
    ssim_weight: float = 1.0,
    bf16: bool | None = None,
    seed: int = 0,
    force: bool = False,
    if_missing: bool = False,
    progress: bool = True,
) -> DecoderTraining:
    """Fit the run's own D on its demo frames and save it to ``checkpoints/decoder.safetensors``; prints nothing.

    Trains ``steps`` steps and/or for ``minutes`` (whichever ends first; at least one of them). A valid
    checkpoint is reused unless ``force`` when it was trained for the same ``steps``, or whenever
    ``if_missing``. ``bf16`` None means the run's ``train.bf16``.
    """
    if steps is None and minutes is None:
        raise ValueError("train_decoder needs steps, minutes or both; got neither")
    if steps is not None:
        positive_int("steps", steps)
    if minutes is not None:
        finite_number("minutes", minutes, low=0.0, strict=True)
    positive_int("width", width)
    check_depth(depth)
    check_common(batch_size, lr, ssim_weight, bf16, seed)
    flag("force", force)
    flag("if_missing", if_missing)
    rundir = RunDir(run)
    existing = None if force else valid_sidecar(rundir.decoder)
    if existing is not None and (if_missing or existing.get("metadata", {}).get("steps") == steps):
        return DecoderTraining(rundir.decoder, existing["metadata"], trained=False)
    config = rundir.config()
    FeatureDecoder.plan(config, width)
    bf16 = config.train.bf16 if bf16 is None else bf16
    torch.manual_seed(seed)
    train_set, held_out = _frames_for(rundir, config, batch_size, seed)
    decoder = FeatureDecoder(config, width=width, depth=depth)
    plan = FitPlan(steps, None if minutes is None else minutes * 60.0, batch_size, lr, ssim_weight, bf16, seed)
    state = fit(decoder, train_set, plan, progress=progress)
    scored, frames = scored_frames(rundir, config, held_out, train_set)
    metadata = {
        **architecture(width, depth),
        "key": DecoderKey.of(config).to_dict(),
        "steps": state.step,
        "batch_size": batch_size,
        "bf16": bf16,
        "train_frames": len(train_set),
        "held_out_frames": len(held_out),
        scored: evaluate_decoder(decoder, frames, config.vision.views),
        "final_loss": state.loss,
        "seconds": state.elapsed,
        "loss": LOSS,
        "ssim_weight": ssim_weight,
    }
    save_checkpoint(rundir.decoder, decoder, config, metadata)
    return DecoderTraining(rundir.decoder, metadata, trained=True)


def architecture(width: int, depth: int) -> dict[str, Any]:
    return {"architecture": ARCHITECTURE, "width": width, "depth": depth}


def build_decoder(vision: VisionConfig, metadata: dict[str, Any], path: Path) -> FeatureDecoder:
    """A decoder shaped as the checkpoint ``path`` records (``metadata``), with its weights loaded, in eval mode."""
    architecture = metadata.get("architecture", ARCHITECTURE)
    if architecture != ARCHITECTURE:
        raise ValueError(
            f"decoder {path} has the architecture {architecture!r}, this version builds {ARCHITECTURE!r}; "
            "train it again (`eva-lab decoder train ...`)"
        )
    decoder = FeatureDecoder(
        vision, width=metadata.get("width", DEFAULT_WIDTH), depth=metadata.get("depth", DEFAULT_DEPTH)
    )
    try:
        load_checkpoint(path, decoder)
    except ValueError as err:
        raise ValueError(
            f"{err} -- it was made by an older decoder: delete {path} and its .json (a run then uses the cached "
            "decoder of its encoder) or train it again (`eva-lab decoder train ...`)"
        ) from None
    return decoder.eval()


@dataclass(frozen=True)
class LoadedDecoder:
    """A loaded decoder and the record of which one it is (:class:`decoders.cache.DecoderChoice`)."""

    decoder: FeatureDecoder
    choice: DecoderChoice


def open_decoder(run: Path, cache_dir: Path | None = None) -> LoadedDecoder | None:
    """The decoder run ``run`` uses (its own, else the cached one of its key), loaded, and recorded in
    ``RUN/decoder.json``; None when there is neither. See :func:`decoders.cache.find_decoder`."""
    choice = find_decoder(run, cache_dir)
    if choice is None:
        return None
    decoder = build_decoder(RunDir(run).config().vision, choice.metadata, choice.path)
    record_decoder(run, choice)
    return LoadedDecoder(decoder, choice)


def load_decoder(run: Path, cache_dir: Path | None = None) -> FeatureDecoder | None:
    """The decoder run ``run`` uses (:func:`open_decoder`), or ``None`` when it has none."""
    loaded = open_decoder(run, cache_dir)
    return None if loaded is None else loaded.decoder
