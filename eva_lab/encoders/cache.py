"""``eva-lab encode``: a run's demonstrations into its feature cache (:mod:`eva_lab.encoders.feature_cache`),
with the encoders and settings of its configuration, checked before any file is read or written.

:func:`encode_run` (explicit settings) and :func:`encode_features` (the run's configuration)
are the library functions; they return the opened :class:`FeatureCache` and print nothing.
:func:`encode_features` also encodes the run's held-out set (``RUN/heldout/demos.h5``, which
no model trains on) into ``RUN/heldout/features/`` and its on-policy correction data
(``RUN/onpolicy/demos.h5``) into ``RUN/onpolicy/features/``, in the same layout, with
``encode_run``; :func:`heldout_features` and :func:`onpolicy_features` open them.
:func:`encode` is the ``eva-lab encode`` command over :func:`encode_features`
(docs/architecture.md, "Encoders and data" and "Commands and entry points").
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from eva_lab.encoders.cache_write import encode_text, encode_vision
from eva_lab.encoders.feature_cache import FeatureCache
from eva_lab.run import RunDir
from eva_lab.validate import device as check_device
from eva_lab.validate import optional_positive_int, positive_int

if TYPE_CHECKING:
    from eva_lab.config import EvaConfig

DEFAULT_VIEWS = ("agentview", "eye_in_hand")


def _demo_index(demos) -> tuple[dict[str, int], list[str]]:
    """Frame count and instruction of every demo, in file order."""
    keys = list(demos.keys())
    if not keys:
        raise ValueError(f"{demos.path} holds no demonstrations; collect some first (`eva-lab collect`)")
    infos = {key: demos.read(key, images=False) for key in keys}
    return {key: int(info.length) for key, info in infos.items()}, [infos[key].instruction for key in keys]


def _check_settings(
    views: Sequence[str], resolution: int | None, batch_size: int, max_tokens: int, device: str
) -> None:
    """Every encode setting, before any file is read or written."""
    if isinstance(views, str) or not views or len(set(views)) != len(views):
        raise ValueError(f"views must name at least one camera view, each once, got {views!r}")
    optional_positive_int("resolution", resolution, "the stored images' size")
    positive_int("batch_size", batch_size)
    positive_int("max_tokens", max_tokens)
    check_device("device", device)


def _check_views(demos, key: str, views: Sequence[str]) -> None:
    """``ValueError`` unless the demonstrations store every view asked for."""
    available = demos.views(key)
    missing = [view for view in views if view not in available]
    if missing:
        raise ValueError(
            f"{demos.path} stores no {missing} images (its demos have views {available}); "
            "expected the views of the run's config"
        )


def encode_run(
    run_dir: str | os.PathLike,
    vision_encoder: str = "efficientnet-lite0",
    text_encoder: str = "minilm",
    resolution: int | None = None,
    views: Sequence[str] = DEFAULT_VIEWS,
    batch_size: int = 64,
    max_tokens: int = 32,
    device: str = "cpu",
    text_kwargs: Mapping[str, Any] | None = None,
    progress: bool = True,
    **encoder_kwargs: Any,
) -> FeatureCache:
    """Encode the run's ``demos.h5`` into the feature cache (skipping valid parts) and open it.

    ``resolution`` defaults to the stored images' height; views are resized to a square of
    that side before encoding. ``encoder_kwargs`` go to the vision encoder's builder (e.g.
    ``path=`` for ``dinov3``), ``text_kwargs`` to the text encoder's.
    """
    from eva_lab.data.demos import DemoFile
    from eva_lab.encoders.registry import check_name

    check_name("vision", vision_encoder)  # before any path is built from the names
    check_name("text", text_encoder)
    _check_settings(views, resolution, batch_size, max_tokens, device)
    run = RunDir(run_dir)
    if not run.demos.is_file():
        raise FileNotFoundError(
            f"{run.demos} does not exist; collect demonstrations first (`eva-lab collect --run {run.root}`)"
        )
    with DemoFile(run.demos) as demos:
        lengths, instructions = _demo_index(demos)
        _check_views(demos, next(iter(lengths)), views)
        if resolution is None:
            resolution = int(demos.read_images(next(iter(lengths)), views[0], slice(0, 1)).shape[1])
        final = run.vision_features(vision_encoder, resolution)
        encode_vision(
            demos, lengths, final, vision_encoder, resolution, views, batch_size, device, encoder_kwargs, progress
        )
    text_path = run.text_features(text_encoder)
    encode_text(instructions, text_path, text_encoder, max_tokens, batch_size, device, text_kwargs or {}, progress)
    return FeatureCache.open(run.root, vision_encoder, resolution, text_encoder)


def _check_against_config(
    config: EvaConfig, cache: FeatureCache, vision_name: str, text_name: str, config_path: Path
) -> None:
    """``ValueError`` if the features' shapes disagree with the run's configuration (for its own encoders)."""
    expected = {
        "patches_per_view": (vision_name == config.vision.encoder, config.vision.patches_per_view),
        "feature_dim": (vision_name == config.vision.encoder, config.vision.feature_dim),
        "text_dim": (text_name == config.text.encoder, config.text.dim),
    }
    for name, (applies, want) in expected.items():
        if applies and cache.meta[name] != want:
            raise ValueError(
                f"{config_path} expects {name}={want} but the {cache.meta['encoder']}/{cache.meta['text_encoder']} "
                f"features have {name}={cache.meta[name]}; fix the config"
            )


def _encoder_names(
    rundir: RunDir, config: EvaConfig | None, encoder: str | None, text_encoder: str | None
) -> tuple[str, str]:
    """The vision and text encoder names (flag, else ``config.json``, else the defaults), checked in the registry."""
    from eva_lab.encoders.registry import check_name

    names = {
        "vision": encoder or (config.vision.encoder if config is not None else "efficientnet-lite0"),
        "text": text_encoder or (config.text.encoder if config is not None else "minilm"),
    }
    for kind, flag_value in (("vision", encoder), ("text", text_encoder)):
        try:
            check_name(kind, names[kind])
        except ValueError as err:
            from_config = config is not None and flag_value is None
            raise ValueError(f"{err} ({kind}.encoder in {rundir.config_path})" if from_config else str(err)) from None
    return names["vision"], names["text"]


def encode_features(
    run: str | os.PathLike,
    encoder: str | None = None,
    text_encoder: str | None = None,
    batch_size: int = 64,
    device: str = "cpu",
) -> FeatureCache:
    """Encode a run's demonstrations with the settings of its ``config.json`` and open the cache; prints nothing.

    Without a configuration: the stored image size, agentview + eye_in_hand, 32 tokens,
    efficientnet-lite0 and minilm. The arguments are those of :func:`encode`. The held-out set
    ``RUN/heldout/demos.h5`` and the on-policy data ``RUN/onpolicy/demos.h5``, when collected, are
    encoded with the same settings into ``RUN/heldout/features/`` and ``RUN/onpolicy/features/`` (same
    format, skipped when valid, resumed when interrupted; opened by :func:`heldout_features` and
    :func:`onpolicy_features`). Returns the training demonstrations' cache.
    """
    rundir = RunDir(run)
    config = rundir.config() if rundir.has_config() else None
    settings: dict[str, Any] = {}
    if config is not None:
        settings = {
            "resolution": config.vision.resolution,
            "views": config.vision.views,
            "max_tokens": config.text.max_tokens,
        }
    vision_name, text_name = _encoder_names(rundir, config, encoder, text_encoder)
    names = {"vision_encoder": vision_name, "text_encoder": text_name, "batch_size": batch_size, "device": device}
    cache = encode_run(rundir.root, **names, **settings)
    if config is not None:
        _check_against_config(config, cache, vision_name, text_name, rundir.config_path)
    for subset in (rundir.heldout, rundir.onpolicy):
        if subset.demos.is_file():
            # The held-out and on-policy sets get the very settings of the training cache (its resolution
            # included, even without a config), so every reader sees them through one encoder.
            encode_run(subset.root, **names, **{**settings, "resolution": cache.meta["resolution"]})
    return cache


def _subset_features(run: str | os.PathLike, subset: RunDir, what: str, cache: FeatureCache) -> FeatureCache | None:
    """The cache of the run-shaped ``subset`` folder with the encoders of the run's ``cache``, or None.

    None when ``subset`` holds no ``demos.h5``; ``FileNotFoundError`` naming ``what`` when it has one
    that is not encoded yet.
    """
    if not subset.demos.is_file():
        return None
    meta = cache.meta
    try:
        return FeatureCache.open(subset.root, meta["encoder"], meta["resolution"], meta["text_encoder"])
    except FileNotFoundError:
        raise FileNotFoundError(
            f"the {what} {subset.demos} have no {meta['encoder']} features at "
            f"{meta['resolution']} px; run `eva-lab encode --run {run}`"
        ) from None


def heldout_features(run: str | os.PathLike, cache: FeatureCache) -> FeatureCache | None:
    """The held-out set's cache (``RUN/heldout/features/``) with the encoders of the run's ``cache``, or None.

    None when the run has no held-out demonstrations (``RUN/heldout/demos.h5``); ``FileNotFoundError``
    when it has them but they are not encoded yet.
    """
    return _subset_features(run, RunDir(run).heldout, "held-out demonstrations", cache)


def onpolicy_features(run: str | os.PathLike, cache: FeatureCache) -> FeatureCache | None:
    """The on-policy data's cache (``RUN/onpolicy/features/``) with the encoders of the run's ``cache``.

    None when the run has no on-policy episodes (``RUN/onpolicy/demos.h5``); ``FileNotFoundError``
    when it has them but they are not encoded yet.
    """
    return _subset_features(run, RunDir(run).onpolicy, "on-policy episodes", cache)


def encode(
    run: Path,
    encoder: str | None = None,
    text_encoder: str | None = None,
    batch_size: int = 64,
    device: str = "cpu",
) -> int:
    """Encode a run's demonstrations with the frozen vision and text encoders (the feature cache).

    Writes runs/NAME/features/{encoder}-{resolution}px/vision.h5 and
    runs/NAME/features/text-{text_encoder}.h5; skips what is already valid and resumes an
    interrupted encode. Resolution, views and max tokens come from the run's config.json when
    it exists (else: the stored image size, agentview + eye_in_hand, 32 tokens). When the run
    has a held-out set (runs/NAME/heldout/demos.h5, from `eva-lab collect --held-out`), it is
    encoded the same way into runs/NAME/heldout/features/; so is its on-policy correction data
    (runs/NAME/onpolicy/demos.h5, from `eva-lab collect --on-policy`) into runs/NAME/onpolicy/features/.

    Args:
        run: The run directory holding demos.h5.
        encoder: Vision encoder (efficientnet-lite0, dinov3, dinov3-random); default: config's or efficientnet-lite0.
        text_encoder: Text encoder (minilm, t5); default: the config's, else minilm.
        batch_size: Frames (and instructions) per forward pass.
        device: Torch device to encode on (cpu, cuda, ...).
    """
    cache = encode_features(run, encoder, text_encoder, batch_size, device)
    tokens = f"{cache.meta['num_tokens']} x {cache.meta['feature_dim']} tokens per frame"
    print(f"features: {cache.vision_path} ({len(cache.demo_keys())} demos, {tokens})")
    for what, subset in (("held-out", heldout_features(run, cache)), ("on-policy", onpolicy_features(run, cache))):
        if subset is not None:
            print(f"{what} features: {subset.vision_path} ({len(subset.demo_keys())} demos, {tokens})")
    return 0
