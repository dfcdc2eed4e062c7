"""``eva-lab decoder ...`` subcommands (contributed through the eva_lab.commands entry point)."""

from __future__ import annotations

import json
from pathlib import Path

from decoders.cache import DecoderKey, shortfall
from decoders.frames import FrameSettings
from decoders.sessions import DEFAULT_FRAMES, CacheUnavailable, train_cached_decoder
from decoders.train import DecoderTraining, train_decoder
from eva_lab.envs.base import VIEWS

OWN_STEPS = 1500
"""Steps of a run's own decoder when neither --train-steps nor --minutes is given."""


def _key(run: Path | None, encoder: str | None, resolution: int, views: tuple[str, ...]) -> DecoderKey | None:
    """The key named by the flags (None when the run's key is meant); ``ValueError`` when neither is given."""
    if run is None and encoder is None:
        raise ValueError("name the decoder: --run RUN (its encoder, resolution and views) or --encoder NAME")
    if run is not None and encoder is not None:
        raise ValueError("give either --run or --encoder (with --resolution and --views), not both")
    return None if encoder is None else DecoderKey(encoder, resolution, tuple(views))


def _summary(result: DecoderTraining, note: str = "") -> str:
    record = {
        "decoder": str(result.path),
        "source": result.source,
        "trained": result.trained,
        "steps": result.metadata.get("steps"),
    }
    if result.held_out is None:
        record["training_frames"] = result.metadata["training_frames"]  # nothing held out: not a held-out figure
    else:
        record["held_out"] = result.held_out
    if result.run_held_out is not None:
        record["run_held_out"] = result.run_held_out
    if result.rendered:
        record["rendered"] = result.rendered
    below = shortfall(result.metadata) if result.source == "cache" else None
    if below is not None:
        record["below_target"] = below
    if note:
        record["note"] = note
    return json.dumps(record)


def train(
    run: Path | None = None,
    encoder: str | None = None,
    resolution: int = 128,
    views: tuple[str, ...] = VIEWS,
    train_steps: int | None = None,
    minutes: float | None = None,
    render_minutes: float | None = None,
    frames: int = DEFAULT_FRAMES,
    batch_size: int = 16,
    lr: float = 1e-3,
    width: int | None = None,
    depth: int | None = None,
    ssim_weight: float = 1.0,
    bf16: bool | None = None,
    suite: str = "mt50",
    if_missing: bool = False,
    restart: bool = False,
    own: bool = False,
    force: bool = False,
    decoder_cache: Path | None = None,
) -> int:
    """Train or extend the diagnostic decoder D (features -> images) of an encoder, shared by every run.

    The decoder is cached per vision encoder, resolution and views (--decoder-cache DIR, else
    $EVA_LAB_DECODER_CACHE, else ~/.cache/eva-lab/decoders; EVA_LAB_DECODER_CACHE=off switches it
    off) and trained on frames rendered from many Meta-World tasks (seeds 300000-399999, apart from
    every run's held-out and evaluation seeds). A later call extends it: --train-steps is the total it
    should have (reused when it has them), --minutes alone trains that much longer (training time only:
    rendering its frames, bounded by --render-minutes, and measuring it come on top). With
    the flag --if-missing, a decoder at its target held-out SSIM is reused and one below it trained on.
    Prints the held-out L1 and SSIM (data_range=1.0, per view), and with --run also on the run's held-out
    set, which is never decoder training data. Without cache
    access, or with --own, the run trains its own on its demonstrations
    (checkpoints/decoder.safetensors), reused when trained for the same steps.

    Args:
        run: Run whose encoder key the decoder is for (and whose held-out set it is measured on).
        encoder: Or name the key directly: vision encoder (with --resolution and --views).
        resolution: Image side of the key when --encoder is given.
        views: Views of the key when --encoder is given.
        train_steps: Total training steps (default: 4000 for the cached decoder, 1500 for a run's own, unless
            --minutes).
        minutes: Training minutes of this call (rendering and measuring not included).
        render_minutes: At most this long rendering new training frames (at least 500 are rendered; the rest
            of --frames in later calls); default: all of --frames.
        frames: Training frames to render (more are added when a later call asks for more).
        batch_size: Frames per step.
        lr: Peak learning rate of the session (warm-up, then cosine decay).
        width: Stem channels of a new decoder (default 128; an existing one keeps its own).
        depth: Residual blocks at the patch grid of a new decoder (default 2).
        ssim_weight: Weight of the (1 - SSIM) term of the loss (0: L1 and gradient L1 only).
        bf16: bfloat16 autocast (default: off; for --own the run's train.bf16).
        suite: Meta-World tasks the frames are rendered from (mt50, mt10, mt-easy); fixed at the first render.
        if_missing: Reuse a cached decoder at its target held-out SSIM as it is; train one below it on (for
            --minutes more), or a new one when there is none (a run's own: reuse any).
        restart: Drop the cached decoder and any unfinished training first (rendered frames are kept).
        own: Train the run's own decoder on its demonstrations instead of the cached one.
        force: With --own: retrain even when a checkpoint for the same steps exists.
        decoder_cache: Cache root (overrides $EVA_LAB_DECODER_CACHE).
    """
    key = _key(run, encoder, resolution, views)
    if own:
        if run is None:
            raise ValueError("--own trains a run's own decoder; give --run RUN")
        result = _own(run, train_steps, minutes, batch_size, lr, width, depth, ssim_weight, bf16, force, if_missing)
        print(_summary(result))
        return 0
    try:
        result = train_cached_decoder(
            run,
            key,
            decoder_cache,
            train_steps,
            frames,
            minutes,
            batch_size,
            lr,
            width,
            depth,
            ssim_weight,
            bool(bf16),
            if_missing=if_missing,
            restart=restart,
            settings=FrameSettings(suite=suite),
            render_minutes=render_minutes,
        )
    except CacheUnavailable as err:
        if run is None:
            raise
        result = _own(run, train_steps, minutes, batch_size, lr, width, depth, ssim_weight, bf16, force, if_missing)
        print(_summary(result, note=f"{err}: trained the run's own decoder"))
        return 0
    print(_summary(result))
    return 0


def _own(
    run: Path,
    steps: int | None,
    minutes: float | None,
    batch_size: int,
    lr: float,
    width: int | None,
    depth: int | None,
    ssim_weight: float,
    bf16: bool | None,
    force: bool,
    if_missing: bool,
) -> DecoderTraining:
    """The run's own decoder (:func:`decoders.train.train_decoder`) with the command's flags."""
    from decoders.model import DEFAULT_DEPTH, DEFAULT_WIDTH

    return train_decoder(
        run,
        steps=OWN_STEPS if steps is None and minutes is None else steps,
        minutes=minutes,
        batch_size=batch_size,
        lr=lr,
        width=DEFAULT_WIDTH if width is None else width,
        depth=DEFAULT_DEPTH if depth is None else depth,
        ssim_weight=ssim_weight,
        bf16=bf16,
        force=force,
        if_missing=if_missing,
    )


def curve(
    run: Path | None = None,
    encoder: str | None = None,
    resolution: int = 128,
    views: tuple[str, ...] = VIEWS,
    widths: tuple[int, ...] = (64, 128, 256),
    train_steps: tuple[int, ...] = (100, 200, 400),
    frames: int = DEFAULT_FRAMES,
    batch_size: int = 16,
    depth: int | None = None,
    ssim_weight: float = 1.0,
    suite: str = "mt50",
    out: Path | None = None,
    decoder_cache: Path | None = None,
) -> int:
    """Held-out ceiling SSIM per view of short decoders against width and steps (JSON + PNG).

    Trains one fresh decoder per (width, steps) on the cached decoder's training frames (rendered
    first if missing) and measures it on the decoder's own held-out frames; finished points are kept
    in the curve folder, so an interrupted curve resumes. Writes curve.json and curve.png to --out
    (default: the cache entry's curve/ folder).

    Args:
        run: Run whose encoder key the curve is for.
        encoder: Or name the key directly: vision encoder (with --resolution and --views).
        resolution: Image side of the key when --encoder is given.
        views: Views of the key when --encoder is given.
        widths: Decoder widths to train.
        train_steps: Training steps to train each width for (one decoder per value).
        frames: Training frames to render and train on.
        batch_size: Frames per step.
        depth: Residual blocks at the patch grid (default 2).
        ssim_weight: Weight of the (1 - SSIM) term of the loss.
        suite: Meta-World tasks the frames are rendered from (fixed at the first render).
        out: Folder for curve.json and curve.png.
        decoder_cache: Cache root (overrides $EVA_LAB_DECODER_CACHE).
    """
    from decoders.curve import CurveRequest, run_curve

    request = CurveRequest(
        widths=tuple(widths),
        steps=tuple(train_steps),
        frames=frames,
        batch_size=batch_size,
        depth=depth,
        ssim_weight=ssim_weight,
    )
    result = run_curve(run, _key(run, encoder, resolution, views), request, decoder_cache, FrameSettings(suite), out)
    print(json.dumps({"curve": str(result.json_path), "figure": str(result.figure_path), "points": result.points}))
    return 0


COMMANDS = {"train": train, "curve": curve}
