"""The cached decoder's training sessions: what a call asks for, its budget, and resuming an interrupted one.

:func:`train_cached_decoder` (``eva-lab decoder train``) trains the cached decoder of a run's encoder
key once on frames rendered from many Meta-World tasks and starts (:mod:`decoders.frames`), measured on
the decoder's own held-out seeds and, when a run is given, on that run's held-out set (``RUN/heldout/``,
which is never decoder training data), then reused by every run with that key. A later call extends
it: more steps (``steps`` is the total the decoder should have; ``minutes`` alone trains that long
more) and, when it trains, more frames. Each call that trains is one session: warm-up then cosine
decay of the learning rate over the session's steps or its training budget (``minutes``: training
seconds only, rendering frames and measuring the decoder come on top; ``render_minutes`` bounds the
rendering), whichever ends first, from the saved weights (a warm restart; the optimizer starts
afresh). Steps, training and rendering seconds add up over the sessions. An interrupted session
resumes from its last save (``decoder.resume.safetensors``, written every minute: weights and
optimizer state).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from decoders.cache import (
    CacheEntry,
    DecoderChoice,
    DecoderKey,
    cache_root,
    cached_choice,
    record_decoder,
    shortfall,
    writable,
)
from decoders.fit import FitPlan, FitState, fit
from decoders.frames import FrameSettings, RenderResult, ensure_frames, load_frame_set
from decoders.measure import evaluate_decoder, score_on_run
from decoders.model import DEFAULT_DEPTH, DEFAULT_WIDTH, FeatureDecoder, check_depth
from decoders.train import LOSS, DecoderTraining, architecture, check_batch, check_common
from eva_lab.config import EvaConfig, VisionConfig
from eva_lab.model.checkpoint import (
    flatten_optimizer_state,
    load_checkpoint,
    load_state_dict,
    remove_checkpoint,
    save_checkpoint,
    save_state_dict,
    valid_sidecar,
)
from eva_lab.run import RunDir
from eva_lab.validate import finite_number, flag, positive_int

DEFAULT_STEPS = 4000
"""Total steps of the cached decoder when neither ``steps`` nor ``minutes`` is given."""

DEFAULT_FRAMES = 4500
"""Training frames of the cached decoder (with :class:`FrameSettings` defaults: three episodes of each of the
50 Meta-World tasks)."""

MIN_FRAMES = 500
"""Training frames rendered even when a ``render_minutes`` bound has run out (fewer when fewer are asked for)."""


class CacheUnavailable(ValueError):
    """The decoder cache is switched off or cannot be written (the run then trains its own)."""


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
    check_common(batch_size, lr, ssim_weight, bf16, seed)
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
    check_batch(request.batch_size, len(train_set), str(entry.frames))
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
    run_held_out = score_on_run(target.run, target.config, decoder)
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
        **architecture(request.width, request.depth),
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
