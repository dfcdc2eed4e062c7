"""Training and loading the diagnostic decoder.

Two decoders can serve a run (:func:`decoders.cache.find_decoder` picks one):

* **the cached decoder** of the run's encoder key (:func:`train_cached_decoder`, ``eva-lab decoder
  train``): trained once on frames rendered from many Meta-World tasks and starts
  (:mod:`decoders.frames`), measured on the decoder's own held-out seeds and, when a run is given,
  on that run's held-out set (``RUN/heldout/``, which is never decoder training data), then reused by
  every run with that key. A later call extends it: more steps (``steps`` is the total the decoder
  should have; ``minutes`` alone trains that long more) and, when it trains, more frames. Each call
  that trains is one session: warm-up then cosine decay of the learning rate over the session's
  steps or its training budget (``minutes``: training seconds only, rendering frames and measuring
  the decoder come on top; ``render_minutes`` bounds the rendering), whichever ends first, from the
  saved weights (a warm restart; the optimizer starts afresh). Steps, training and rendering seconds
  add up over the sessions. An interrupted session resumes from its last save
  (``decoder.resume.safetensors``, written every minute: weights and optimizer state).
* **the run's own** (:func:`train_decoder`, ``eva-lab decoder train --own``, or any run without
  cache access): fitted on the run's demonstration frames, every tenth demonstration held out, into
  ``checkpoints/decoder.safetensors`` (:attr:`eva_lab.run.RunDir.decoder`). With fewer than ten
  demonstrations it is scored on the run's held-out set (``RUN/heldout/``) instead; without one its
  scores are on its training frames and stored as ``training_frames``, never as ``held_out``
  (:func:`scored_frames`).

Both use :func:`fit` (AdamW on :func:`decoders.model.reconstruction_loss`, tqdm progress with an
ETA) and :func:`evaluate_decoder` (L1 and torchmetrics SSIM, data_range 1.0, per view). Library
functions return a :class:`DecoderTraining` and print nothing; ``eva-lab decoder train``
(:mod:`decoders.cli`) prints it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from decoders.cache import (
    CacheEntry,
    DecoderChoice,
    DecoderKey,
    cache_root,
    cached_choice,
    find_decoder,
    record_decoder,
    shortfall,
    writable,
)
from decoders.frames import FrameSet, FrameSettings, RenderResult, ensure_frames, load_frame_set
from decoders.model import (
    ARCHITECTURE,
    DEFAULT_DEPTH,
    DEFAULT_WIDTH,
    FeatureDecoder,
    check_depth,
    images_to_tensor,
    reconstruction_loss,
)
from eva_lab.config import EvaConfig, VisionConfig
from eva_lab.model.checkpoint import (
    flatten_optimizer_state,
    load_checkpoint,
    load_state_dict,
    remove_checkpoint,
    restore_optimizer_state,
    save_checkpoint,
    save_state_dict,
    valid_sidecar,
)
from eva_lab.run import RunDir
from eva_lab.validate import finite_number, flag, non_negative_int, positive_int

HOLDOUT_EVERY = 10
"""Every HOLDOUT_EVERY-th demonstration (``i % 10 == 9``) is held out from the run's own decoder's training."""

DEFAULT_STEPS = 4000
"""Total steps of the cached decoder when neither ``steps`` nor ``minutes`` is given."""

DEFAULT_FRAMES = 4500
"""Training frames of the cached decoder (with :class:`FrameSettings` defaults: three episodes of each of the
50 Meta-World tasks)."""

MIN_FRAMES = 500
"""Training frames rendered even when a ``render_minutes`` bound has run out (fewer when fewer are asked for)."""

SAVE_EVERY_S = 60.0
"""Seconds between saves of an unfinished cached training (what an interrupted one resumes from)."""

LOSS = "L1 + L1 of image gradients + ssim_weight x (1 - SSIM)"


class CacheUnavailable(ValueError):
    """The decoder cache is switched off or cannot be written (the run then trains its own)."""


def load_frames(
    run: RunDir, config: EvaConfig, holdout_every: int = HOLDOUT_EVERY, max_frames: int = 20000, seed: int = 0
) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames of the run (features from the cache, images from demos.h5)."""
    from eva_lab.data.demos import DemoFile
    from eva_lab.encoders.cache import FeatureCache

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


@dataclass(frozen=True)
class FitPlan:
    """One training session: at most ``steps`` steps and at most ``seconds`` of wall time (None: no bound)."""

    steps: int | None
    seconds: float | None
    batch_size: int
    lr: float
    ssim_weight: float
    bf16: bool
    seed: int

    def __post_init__(self) -> None:
        if self.steps is None and self.seconds is None:
            raise ValueError("a decoder training session needs a step bound, a time bound, or both")

    def progress(self, step: int, elapsed: float) -> float:
        """How far through the session (0 to 1): by steps or by time, whichever is further."""
        by_steps = step / self.steps if self.steps else 0.0
        by_time = elapsed / self.seconds if self.seconds else 0.0
        return min(1.0, max(by_steps, by_time))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class FitState:
    """Where a session is: steps taken, training seconds spent, the last loss."""

    step: int = 0
    elapsed: float = 0.0
    loss: float = math.nan


def lr_factor(progress: float, warmup: float = 0.05) -> float:
    """Learning-rate factor at ``progress`` (0 to 1): linear warm-up over ``warmup``, then cosine decay to 0 at 1."""
    return min(1.0, (progress + 1e-3) / warmup) * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))


def _estimated_total(plan: FitPlan, state: FitState) -> int | None:
    """The session's steps when it ends (for the progress bar's ETA): its step bound, or what the time allows."""
    if plan.seconds is None or state.step == 0:
        return plan.steps
    by_time = int(state.step * plan.seconds / max(state.elapsed, 1e-9))
    return min(plan.steps, by_time) if plan.steps else by_time


def fit(
    decoder: FeatureDecoder,
    frames: FrameSet,
    plan: FitPlan,
    state: FitState | None = None,
    optimizer_state: tuple[dict[str, torch.Tensor], dict[str, Any]] | None = None,
    save: Callable[[FitState, torch.optim.Optimizer], None] | None = None,
    progress: bool = True,
) -> FitState:
    """AdamW on :func:`reconstruction_loss` over random batches of ``frames`` until the plan's steps or seconds end.

    ``state`` and ``optimizer_state`` continue an interrupted session; ``save(state, optimizer)`` is
    called every :data:`SAVE_EVERY_S` seconds. Batches come from a generator seeded by (seed, step).
    """
    state = state or FitState()
    optimizer = torch.optim.AdamW(decoder.parameters(), lr=plan.lr, weight_decay=1e-4)
    if optimizer_state is not None:
        restore_optimizer_state(optimizer, *optimizer_state)
    generator = torch.Generator().manual_seed(plan.seed * 1_000_003 + state.step)
    last_save = time.monotonic()
    total = _estimated_total(plan, state)
    bar = tqdm(total=total, initial=state.step, desc="decoder", unit="step", disable=not progress)
    while plan.progress(state.step, state.elapsed) < 1.0:
        start = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = plan.lr * lr_factor(plan.progress(state.step, state.elapsed))
        decoder.train()
        feats, target = frames.batch(torch.randint(len(frames), (plan.batch_size,), generator=generator))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=plan.bf16):
            pred = decoder(feats)
        loss = reconstruction_loss(pred.float(), target, ssim_weight=plan.ssim_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        state.step, state.elapsed, state.loss = state.step + 1, state.elapsed + time.perf_counter() - start, loss.item()
        bar.total = _estimated_total(plan, state)
        bar.set_postfix(loss=f"{state.loss:.4f}")
        bar.update(1)
        if save is not None and time.monotonic() - last_save >= SAVE_EVERY_S:
            save(state, optimizer)
            last_save = time.monotonic()
    bar.close()
    return state


@dataclass(frozen=True)
class DecoderTraining:
    """The result of :func:`train_decoder` or :func:`train_cached_decoder`: the checkpoint and its sidecar metadata."""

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


def _check_common(batch_size: int, lr: float, ssim_weight: float, bf16: bool | None, seed: int) -> None:
    positive_int("batch_size", batch_size)
    finite_number("lr", lr, low=0.0, strict=True)
    finite_number("ssim_weight", ssim_weight, low=0.0)
    if bf16 is not None:
        flag("bf16", bf16)
    non_negative_int("seed", seed)


def _frames_for(rundir: RunDir, config: EvaConfig, batch_size: int, seed: int) -> tuple[FrameSet, FrameSet]:
    """Training and held-out frames; ``ValueError`` if there are none or fewer than one batch."""
    train_set, held_out = load_frames(rundir, config, seed=seed)
    if len(train_set) == 0:
        raise ValueError(
            f"no demonstration frames found in {rundir.demos}; run `eva-lab collect` and `eva-lab encode` first"
        )
    _check_batch(batch_size, len(train_set), str(rundir.demos))
    return train_set, held_out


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


def _check_batch(batch_size: int, frames: int, where: str) -> None:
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
    _check_common(batch_size, lr, ssim_weight, bf16, seed)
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
        **_architecture(width, depth),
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


def _architecture(width: int, depth: int) -> dict[str, Any]:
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


# -- the cached decoder -----------------------------------------------------------------------------
@dataclass(frozen=True)
class CachedRequest:
    """What a call of :func:`train_cached_decoder` asks for (an unfinished session resumes only for the same)."""

    steps: int | None
    minutes: float | None
    frames: int
    batch_size: int
    lr: float
    width: int
    depth: int
    ssim_weight: float
    bf16: bool
    seed: int
    render_minutes: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _key_vision(key: DecoderKey, config: EvaConfig | None) -> VisionConfig:
    """The key's full vision settings: the run's, or (no run) the encoder's patch grid and width at that resolution."""
    if config is not None:
        return config.vision
    from eva_lab.encoders.registry import vision_encoder

    encoder = vision_encoder(key.encoder)
    return VisionConfig(
        encoder=key.encoder,
        views=key.views,
        resolution=key.resolution,
        patches_per_view=encoder.patches_per_view(key.resolution),
        feature_dim=encoder.feature_dim,
    )


def usable_cache(cache_dir: Path | None) -> Path:
    """The cache root, or :class:`CacheUnavailable` when it is switched off or cannot be written."""
    from decoders.cache import CACHE_ENV

    root = cache_root(cache_dir)
    if root is None:
        raise CacheUnavailable(f"the decoder cache is switched off ({CACHE_ENV}); train the run's own with --own")
    if not writable(root):
        raise CacheUnavailable(
            f"the decoder cache {root} cannot be written; pass --decoder-cache DIR, set {CACHE_ENV}, "
            "or train the run's own with --own"
        )
    return root


def _resume_session(
    entry: CacheEntry, request: CachedRequest, base: str | None
) -> tuple[dict[str, Any], dict[str, torch.Tensor]] | None:
    """The unfinished session's metadata and tensors when one exists for this very request, else None.

    ``base`` is the tensor hash of the cached decoder now (None: none yet); a session that started from
    another one (it finished and was saved, but its state was not removed) is stale and dropped.
    """
    if valid_sidecar(entry.resume) is None:
        return None
    tensors, metadata = load_state_dict(entry.resume)
    if metadata.get("base_decoder") != base:
        remove_checkpoint(entry.resume)
        return None
    if metadata.get("request") != request.to_dict():
        raise ValueError(
            f"{entry.resume} holds an unfinished training asked with {metadata.get('request')}, not "
            f"{request.to_dict()}; rerun it with the same flags to finish it, or pass --restart to drop it "
            "(and the cached decoder)"
        )
    return metadata, tensors


def _session_plan(request: CachedRequest, done: int, seconds: float | None) -> FitPlan:
    """The session that takes the decoder from ``done`` steps to the request's total (and/or fills ``seconds``)."""
    steps = None if request.steps is None else request.steps - done
    return FitPlan(steps, seconds, request.batch_size, request.lr, request.ssim_weight, request.bf16, request.seed)


def _split(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def _run_held_out(run: Path | None, config: EvaConfig | None, decoder: FeatureDecoder) -> dict[str, Any] | None:
    """The decoder measured on the run's held-out set (``RUN/heldout/``), or None when the run has none encoded."""
    if run is None or config is None:
        return None
    heldout = RunDir(run).heldout
    try:
        frames, _ = load_frames(heldout, config, holdout_every=0)
    except FileNotFoundError:
        return None
    return {"frames_from": str(heldout.root), **evaluate_decoder(decoder, frames, config.vision.views)}


@dataclass(frozen=True)
class DecoderTarget:
    """Who the cached decoder is for: the key, its vision settings, and the run (if one was given)."""

    key: DecoderKey
    vision: VisionConfig
    run: Path | None
    config: EvaConfig | None


def resolve_target(run: Path | None, key: DecoderKey | None) -> DecoderTarget:
    """The key of ``run`` (checked against ``key`` when both are given), or ``key`` itself, with its vision settings."""
    if run is None and key is None:
        raise ValueError("train_cached_decoder needs a run (its key) or a DecoderKey")
    config = RunDir(run).config() if run is not None else None
    found = DecoderKey.of(config) if config is not None else key
    if key is not None and found != key:
        raise ValueError(f"the run {run} has the decoder key {found.to_dict()}, not {key.to_dict()}")
    return DecoderTarget(found, _key_vision(found, config), run, config)


def train_cached_decoder(
    run: Path | None = None,
    key: DecoderKey | None = None,
    cache_dir: Path | None = None,
    steps: int | None = None,
    frames: int = DEFAULT_FRAMES,
    minutes: float | None = None,
    batch_size: int = 16,
    lr: float = 1e-3,
    width: int | None = None,
    depth: int | None = None,
    ssim_weight: float = 1.0,
    bf16: bool = False,
    seed: int = 0,
    if_missing: bool = False,
    restart: bool = False,
    settings: FrameSettings | None = None,
    progress: bool = True,
    render_minutes: float | None = None,
) -> DecoderTraining:
    """Train or extend the cached decoder of ``run``'s key (or of ``key``); prints nothing but tqdm bars.

    Reused without training when it exists and ``if_missing`` is set (and it reaches
    :data:`decoders.cache.TARGET_SSIM`; one below it is trained on), or it has at least ``steps`` steps.
    Otherwise renders the held-out frames and training frames up to ``frames`` (training frames stop
    after ``render_minutes`` of rendering, once :data:`MIN_FRAMES` are there), trains one session up to
    ``steps`` total steps and/or for ``minutes`` of training (rendering and measuring not counted), then
    measures it and saves it. ``width``/``depth`` shape a new
    decoder (None: the existing one's, else the defaults); ``restart`` drops the cached decoder and any
    unfinished session first (rendered frames are kept). Raises :class:`CacheUnavailable` when the
    cache is off or read-only. With a run, the run records the decoder (``RUN/decoder.json``).
    """
    steps = DEFAULT_STEPS if steps is None and minutes is None else steps
    if steps is not None:
        positive_int("steps", steps)
    positive_int("frames", frames)
    for name, value in (("minutes", minutes), ("render_minutes", render_minutes)):
        if value is not None:
            finite_number(name, value, low=0.0, strict=True)
    _check_common(batch_size, lr, ssim_weight, bf16, seed)
    for name, value in (("if_missing", if_missing), ("restart", restart)):
        flag(name, value)
    target = resolve_target(run, key)
    _check_shape(target.vision, width, depth, batch_size, frames)  # before the cache is touched
    entry = CacheEntry(usable_cache(cache_dir), target.key)
    if restart:
        remove_checkpoint(entry.decoder)
        remove_checkpoint(entry.resume)
    existing = cached_choice(entry, run)
    if existing is not None and _satisfies(existing, if_missing, steps):
        return _reused(existing, target)
    width = width if width is not None else existing.metadata["width"] if existing else DEFAULT_WIDTH
    depth = depth if depth is not None else existing.metadata["depth"] if existing else DEFAULT_DEPTH
    FeatureDecoder.plan(target.vision, width)
    check_depth(depth)
    if existing is not None and (existing.metadata["width"], existing.metadata["depth"]) != (width, depth):
        raise ValueError(
            f"the cached decoder {entry.decoder} has width {existing.metadata['width']} and depth "
            f"{existing.metadata['depth']}, not {width} and {depth}; pass --restart to train a new one"
        )
    request = CachedRequest(
        steps, minutes, frames, batch_size, lr, width, depth, ssim_weight, bf16, seed, render_minutes
    )
    return _train_session(entry, target, request, existing, settings or FrameSettings(), progress)


def _satisfies(existing: DecoderChoice, if_missing: bool, steps: int | None) -> bool:
    """Whether the cached decoder answers the request as it is: ``if_missing`` and at the target, or at ``steps``."""
    if if_missing and shortfall(existing.metadata) is None:
        return True
    return steps is not None and existing.metadata["steps"] >= steps


def _check_shape(vision: VisionConfig, width: int | None, depth: int | None, batch_size: int, frames: int) -> None:
    """The decoder shape asked for can be built, and a batch fits in the frames asked for."""
    if width is not None:
        FeatureDecoder.plan(vision, width)
    if depth is not None:
        check_depth(depth)
    if batch_size > frames:
        raise ValueError(
            f"batch_size must be at most the {frames} training frames asked for (--frames), got {batch_size}"
        )


def _reused(existing: DecoderChoice, target: DecoderTarget) -> DecoderTraining:
    if target.run is not None:
        record_decoder(target.run, existing)
    return DecoderTraining(existing.path, existing.metadata, trained=False, source="cache")


def render_frames(
    entry: CacheEntry,
    target: DecoderTarget,
    settings: FrameSettings,
    frames: int,
    deadline: float | None = None,
    progress: bool = True,
) -> dict[str, RenderResult]:
    """The entry's held-out frames (one episode per task) and training frames up to ``frames`` (or ``deadline``,
    once :data:`MIN_FRAMES` are there): :func:`decoders.frames.ensure_frames`."""
    entry.write_key()
    key, minimum = target.key.to_dict(), min(frames, MIN_FRAMES)
    return ensure_frames(entry.frames, target.vision, settings, frames, deadline, key, progress, minimum)


def _train_session(
    entry: CacheEntry,
    target: DecoderTarget,
    request: CachedRequest,
    existing: DecoderChoice | None,
    settings: FrameSettings,
    progress: bool,
) -> DecoderTraining:
    """Render what is missing, train (or resume) one session, measure and save the cached decoder.

    The session's time bound is ``request.minutes`` of training alone: the seconds spent rendering
    before it (and measuring after it) are recorded apart (``render_seconds``) and never taken from it."""
    rendering = time.monotonic()
    deadline = None if request.render_minutes is None else rendering + 60.0 * request.render_minutes
    rendered = render_frames(entry, target, settings, request.frames, deadline, progress)
    render_seconds = time.monotonic() - rendering
    train_set = load_frame_set(entry.frames, "train", limit=request.frames)
    _check_batch(request.batch_size, len(train_set), str(entry.frames))
    decoder = FeatureDecoder(target.vision, width=request.width, depth=request.depth)
    if existing is not None:
        load_checkpoint(existing.path, decoder)
    done = existing.metadata["steps"] if existing is not None else 0
    base = existing.tensors_sha256 if existing is not None else None
    resumed = _resume_session(entry, request, base)
    state, optimizer_state = FitState(), None
    if resumed is not None:
        metadata, tensors = resumed
        decoder.load_state_dict(_split(tensors, "model."))
        optimizer_state = (_split(tensors, "adam."), metadata["optimizer"])
        state = FitState(metadata["step"], metadata["elapsed"])
        done = metadata["base_steps"]
        render_seconds += metadata.get("render_seconds", 0.0)  # what the interrupted call spent rendering
    plan = _session_plan(request, done, None if request.minutes is None else 60.0 * request.minutes)

    def save(now: FitState, optimizer: torch.optim.Optimizer) -> None:
        tensors, meta = flatten_optimizer_state(optimizer)
        model = {f"model.{k}": v for k, v in decoder.state_dict().items()}
        adam = {f"adam.{k}": v for k, v in tensors.items()}
        info = {"request": request.to_dict(), "base_decoder": base, "base_steps": done}
        info.update(step=now.step, elapsed=now.elapsed, render_seconds=render_seconds)
        save_state_dict(entry.resume, {**model, **adam}, {**info, "optimizer": meta})

    state = fit(decoder, train_set, plan, state, optimizer_state, save, progress)
    eval_set = load_frame_set(entry.frames, "eval")
    metadata = _cached_metadata(existing, request, done, (state, render_seconds), len(train_set), settings, target.key)
    metadata["held_out"] = evaluate_decoder(decoder, eval_set, target.vision.views)
    save_checkpoint(entry.decoder, decoder, EvaConfig(name="decoder", vision=target.vision), metadata)
    remove_checkpoint(entry.resume)
    choice = cached_choice(entry, target.run)
    run_held_out = _run_held_out(target.run, target.config, decoder)
    if target.run is not None:
        record_decoder(target.run, choice)
    return DecoderTraining(
        entry.decoder,
        metadata,
        trained=True,
        source="cache",
        run_held_out=run_held_out,
        rendered={split: asdict(result) for split, result in rendered.items()},
    )


def _cached_metadata(
    existing: DecoderChoice | None,
    request: CachedRequest,
    done: int,
    spent: tuple[FitState, float],
    train_frames: int,
    settings: FrameSettings,
    key: DecoderKey,
) -> dict[str, Any]:
    """The sidecar metadata after a session: totals over every session, and each session's own record.

    ``spent`` is the session's training state and its seconds of rendering frames: ``seconds`` counts
    training only, ``render_seconds`` rendering (counted apart from the training budget)."""
    state, render_seconds = spent
    before = existing.metadata if existing is not None else {}
    session = {
        "steps": state.step,
        "seconds": state.elapsed,
        "render_seconds": render_seconds,
        "train_frames": train_frames,
        "final_loss": state.loss,
        "request": request.to_dict(),
    }
    return {
        **_architecture(request.width, request.depth),
        "key": key.to_dict(),
        "steps": done + state.step,
        "seconds": before.get("seconds", 0.0) + state.elapsed,
        "render_seconds": before.get("render_seconds", 0.0) + render_seconds,
        "train_frames": train_frames,
        "batch_size": request.batch_size,
        "loss": LOSS,
        "ssim_weight": request.ssim_weight,
        "frame_settings": settings.to_dict(),
        "sessions": [*before.get("sessions", []), session],
    }
