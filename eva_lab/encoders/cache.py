"""The run's feature cache: frozen encoder outputs for every demonstration, computed once.

The frozen encoders never change during training (paper Sec. 3.3: I_c = E_v(o_t), patch
features of all views concatenated, N = views x patches; Sec. 3.4: frozen instruction tokens),
so their outputs are computed once per run and read back by every stage:

``runs/NAME/features/{vision_encoder}-{resolution}px/vision.h5``
    one float16 dataset ``data/{demo_key}`` of shape (T, N, d_v) per demonstration, views
    concatenated in config order; file attributes ``encoder``, ``resolution``, ``views``,
    ``patches_per_view``, ``feature_dim``, ``encoder_kwargs``; dataset ``demo_keys`` keeps the
    demos' order.
``runs/NAME/features/text-{text_encoder}.h5``
    per instruction ``instructions/{sha1}/tokens`` (L, d_t) float16 and ``.../mask`` (L,) bool,
    trimmed to the instruction's real tokens (at most ``max_tokens``); file attributes
    ``encoder``, ``dim``, ``max_tokens``, ``encoder_kwargs``.

Both paths come from :class:`eva_lab.run.RunDir` (``vision_features``, ``text_features``).
Encoding writes the work file ``vision.h5.partial`` (:func:`partial_path`) and renames it to
``vision.h5`` only when every demo is done, so a present ``vision.h5`` is always complete. Each
demo's dataset gets a ``complete`` attribute after its last frame is written: an interrupted
encode resumes from the partial file, keeps finished demos and redoes only the unfinished one.
A valid cache is reused (the step skips); one written with other settings is rebuilt. The text
file is small and is rewritten whole through the project's atomic write
(:func:`eva_lab.run.atomic_path`).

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

import hashlib
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
from tqdm.auto import tqdm

from eva_lab.data.hdf5 import damaged, open_hdf5
from eva_lab.run import RunDir, atomic_path
from eva_lab.validate import device as check_device
from eva_lab.validate import optional_positive_int, positive_int

if TYPE_CHECKING:
    from eva_lab.config import EvaConfig
    from eva_lab.encoders.vision import VisionEncoder

log = logging.getLogger(__name__)

DEFAULT_VIEWS = ("agentview", "eye_in_hand")
FRAME_CHUNK = 16


def partial_path(final: Path) -> Path:
    """``vision.h5.partial``: the resumable work file that becomes the vision cache ``final`` when complete."""
    return final.with_name(final.name + ".partial")


def instruction_key(instruction: str) -> str:
    """HDF5-safe name for an instruction (instructions may contain ``/``)."""
    return hashlib.sha1(instruction.encode("utf-8")).hexdigest()


def _kwargs_json(kwargs: Mapping[str, Any]) -> str:
    return json.dumps(dict(kwargs), sort_keys=True, default=str)


def _strings(values: Any) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in values]


def _attrs(handle: h5py.File) -> dict[str, Any]:
    """File attributes as plain Python values."""
    out: dict[str, Any] = {}
    for name, value in handle.attrs.items():
        if isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
            out[name] = tuple(_strings(value))
        elif isinstance(value, bytes):
            out[name] = value.decode()
        elif isinstance(value, np.generic):
            out[name] = value.item()
        else:
            out[name] = value
    return out


def _demo_keys(handle: h5py.File) -> list[str]:
    return list(handle["demo_keys"].asstr()[()]) if "demo_keys" in handle else []


def _matches(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> bool:
    return all(stored.get(name) == value for name, value in wanted.items())


class FeatureCache:
    """Read access to one run's cached vision and text features (see the module docstring).

    ``meta`` holds the vision file's settings (``encoder``, ``resolution``, ``views``,
    ``patches_per_view``, ``feature_dim``, ``num_tokens``) and the text file's
    (``text_encoder``, ``text_dim``, ``max_tokens``). Vision features are read per call, so
    the object holds no open HDF5 handle and is safe to pass to worker processes.
    """

    def __init__(self, vision_path: Path, text_path: Path, rerun: str = "delete it and rerun `eva-lab encode`") -> None:
        self.vision_path = Path(vision_path)
        self.text_path = Path(text_path)
        self._rerun = rerun
        """How to rebuild a damaged cache file (named in every error about one)."""
        with open_hdf5(self.vision_path, "a vision feature cache", rerun) as f:
            with damaged(self.vision_path, "its settings", rerun):
                vision_meta = _attrs(f)
                self._demo_keys = _demo_keys(f)
        with (
            open_hdf5(self.text_path, "an instruction feature cache", rerun) as f,
            damaged(self.text_path, "its instructions", rerun),
        ):
            text_meta = _attrs(f)
            self._text = {
                str(group.attrs["instruction"]): (group["tokens"][()], group["mask"][()].astype(bool))
                for group in f["instructions"].values()
            }
        with damaged(self.vision_path, "its settings", rerun):
            self.meta = self._meta(vision_meta, text_meta)

    @staticmethod
    def _meta(vision_meta: Mapping[str, Any], text_meta: Mapping[str, Any]) -> dict[str, Any]:
        return {
            "encoder": vision_meta["encoder"],
            "resolution": int(vision_meta["resolution"]),
            "views": tuple(vision_meta["views"]),
            "patches_per_view": int(vision_meta["patches_per_view"]),
            "feature_dim": int(vision_meta["feature_dim"]),
            "num_tokens": len(vision_meta["views"]) * int(vision_meta["patches_per_view"]),
            "text_encoder": text_meta["encoder"],
            "text_dim": int(text_meta["dim"]),
            "max_tokens": int(text_meta["max_tokens"]),
        }

    @classmethod
    def open(cls, run_dir: str | os.PathLike, vision_encoder: str, resolution: int, text_encoder: str) -> FeatureCache:
        """The cache of ``run_dir`` for these encoders; ``FileNotFoundError`` if not encoded yet."""
        vision_path = RunDir(run_dir).vision_features(vision_encoder, resolution)
        text_path = RunDir(run_dir).text_features(text_encoder)
        command = f"`eva-lab encode --run {run_dir} --encoder {vision_encoder} --text-encoder {text_encoder}`"
        if not vision_path.is_file():
            state = "was interrupted" if partial_path(vision_path).exists() else "has not been run"
            raise FileNotFoundError(
                f"no {vision_encoder} features at {resolution} px: {vision_path} is missing (encoding {state}); "
                f"run {command}"
            )
        if not text_path.is_file():
            raise FileNotFoundError(f"no {text_encoder} instruction features: {text_path} is missing; run {command}")
        return cls(vision_path, text_path, rerun=f"delete it and run {command}")

    def demo_keys(self) -> list[str]:
        """Keys of the encoded demos, in ``demos.h5`` order."""
        return list(self._demo_keys)

    def vision(self, demo_key: str) -> np.ndarray:
        """Patch features of one demo: ``(T, N, d_v)`` float16, views concatenated in ``meta["views"]`` order."""
        with open_hdf5(self.vision_path, "a vision feature cache", self._rerun) as f:
            with damaged(self.vision_path, f"the features of {demo_key!r}", self._rerun):
                dataset = f["data"].get(demo_key)
                if dataset is not None and dataset.attrs.get("complete", False):
                    return dataset[()]
        more = "..." if len(self._demo_keys) > 5 else ""
        raise ValueError(
            f"demo {demo_key!r} has no cached features in {self.vision_path} (encoded demos: "
            f"{self._demo_keys[:5]}{more}); demos.h5 changed after encoding -- run `eva-lab encode` again"
        )

    def text(self, instruction: str) -> tuple[np.ndarray, np.ndarray]:
        """Tokens ``(L, d_t)`` float16 and mask ``(L,)`` bool of one instruction."""
        try:
            return self._text[instruction]
        except KeyError:
            raise ValueError(
                f"instruction {instruction!r} is not in {self.text_path}; re-run `eva-lab encode` for this run"
            ) from None


def _stored_attrs(path: Path) -> dict[str, Any] | None:
    """The file attributes of the cache file ``path``, or None (with a warning) if it is damaged.

    ``encode`` is the step that writes the caches, so it rebuilds a damaged one instead of refusing.
    """
    try:
        with h5py.File(path, "r") as f:
            return _attrs(f)
    except OSError as err:
        log.warning("%s is not a readable HDF5 file (%s); rebuilding it", path, " ".join(str(err).split()))
        return None


def _prepare_partial(final: Path, wanted: Mapping[str, Any]) -> Path:
    """The ``.partial`` file to write into: resumed, or moved back from a reusable final file, or new."""
    partial = partial_path(final)
    if final.exists():
        stored = _stored_attrs(final)
        if stored is not None and _matches(stored, wanted):
            os.replace(final, partial)
        else:
            if stored is not None:
                log.warning("%s was written with other settings; rebuilding it", final)
            final.unlink()
            partial.unlink(missing_ok=True)
    if partial.exists():
        stored = _stored_attrs(partial)
        if stored is None or not _matches(stored, wanted):
            partial.unlink()
    return partial


def _vision_is_valid(final: Path, wanted: Mapping[str, Any], lengths: Mapping[str, int]) -> bool:
    if not final.is_file() or _stored_attrs(final) is None:
        return False
    with h5py.File(final, "r") as f:
        if not _matches(_attrs(f), wanted) or _demo_keys(f) != list(lengths) or "data" not in f:
            return False
        data = f["data"]
        return all(
            key in data and data[key].attrs.get("complete", False) and data[key].shape[0] == t
            for key, t in lengths.items()
        )


def _unfinished(data: h5py.Group, lengths: Mapping[str, int], frame_shape: tuple[int, int]) -> dict[str, int]:
    """Drop datasets of demos no longer wanted or not completely encoded; the demos left to encode."""
    for stale in [k for k in data if k not in lengths]:
        del data[stale]
    todo = {}
    for key, length in lengths.items():
        existing = data.get(key)
        if existing is not None and existing.attrs.get("complete", False) and existing.shape == (length, *frame_shape):
            continue
        if existing is not None:
            del data[key]
        todo[key] = length
    return todo


def _encode_demos(
    f: h5py.File,
    todo: Mapping[str, int],
    demos,
    encoder: VisionEncoder,
    views: Sequence[str],
    resolution: int,
    batch_size: int,
    bar: tqdm,
) -> None:
    """Encode the demos in ``todo`` into ``f["data"]``, marking each dataset ``complete`` when done."""
    from eva_lab.encoders.vision import encode_views

    data = f["data"]
    num_tokens, dim = len(views) * encoder.patches_per_view(resolution), encoder.feature_dim
    for key, length in todo.items():
        dataset = data.create_dataset(
            key, shape=(length, num_tokens, dim), dtype=np.float16, chunks=(min(length, FRAME_CHUNK), num_tokens, dim)
        )
        for start in range(0, length, batch_size):
            frames = slice(start, min(start + batch_size, length))
            images = {view: demos.read_images(key, view, frames) for view in views}
            dataset[frames] = (
                encode_views(encoder, images, views, batch_size=batch_size, resolution=resolution)
                .numpy()
                .astype(np.float16)
            )
            bar.update(frames.stop - frames.start)
        dataset.attrs["complete"] = True
        f.flush()


def encode_vision(
    demos,
    lengths: Mapping[str, int],
    final: Path,
    encoder_name: str,
    resolution: int,
    views: Sequence[str],
    batch_size: int,
    device: str,
    encoder_kwargs: Mapping[str, Any],
    progress: bool = True,
) -> None:
    """Write ``final`` (vision.h5) for the demos in ``lengths``, resuming any partial work."""
    from eva_lab.encoders.registry import vision_encoder

    wanted = {
        "encoder": encoder_name,
        "resolution": resolution,
        "views": tuple(views),
        "encoder_kwargs": _kwargs_json(encoder_kwargs),
    }
    if _vision_is_valid(final, wanted, lengths):
        return
    encoder = vision_encoder(encoder_name, **encoder_kwargs).to(device)
    patches, dim = encoder.patches_per_view(resolution), encoder.feature_dim
    final.parent.mkdir(parents=True, exist_ok=True)  # only once the encoder exists and accepts the resolution
    partial = _prepare_partial(final, wanted)
    with h5py.File(partial, "a") as f:
        for name, value in {**wanted, "patches_per_view": patches, "feature_dim": dim}.items():
            f.attrs[name] = list(value) if isinstance(value, tuple) else value
        todo = _unfinished(f.require_group("data"), lengths, (len(views) * patches, dim))
        desc = f"vision features ({encoder_name}, {resolution}px)"
        with tqdm(total=sum(todo.values()), desc=desc, unit="frame", disable=not progress) as bar:
            _encode_demos(f, todo, demos, encoder, views, resolution, batch_size, bar)
        if "demo_keys" in f:
            del f["demo_keys"]
        f.create_dataset("demo_keys", data=list(lengths), dtype=h5py.string_dtype())
    # The work file is complete: renaming it publishes the cache (a resumable file, not a temporary).
    os.replace(partial, final)


def _reusable_text(path: Path, wanted: Mapping[str, Any]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Tokens and masks already in the text cache ``path`` when it was written with ``wanted`` settings."""
    if not path.is_file():
        return {}
    stored = _stored_attrs(path)
    if stored is None or not _matches(stored, wanted):
        return {}
    with h5py.File(path, "r") as f:
        if "instructions" not in f:
            return {}
        return {str(g.attrs["instruction"]): (g["tokens"][()], g["mask"][()]) for g in f["instructions"].values()}


def _write_text(f: h5py.File, attrs: Mapping[str, Any], entries: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
    for name, value in attrs.items():
        f.attrs[name] = value
    group = f.create_group("instructions")
    for text, (tokens, mask) in entries.items():
        entry = group.create_group(instruction_key(text))
        entry.attrs["instruction"] = text
        entry.create_dataset("tokens", data=tokens.astype(np.float16))
        entry.create_dataset("mask", data=mask.astype(bool))


def encode_text(
    instructions: Sequence[str],
    path: Path,
    encoder_name: str,
    max_tokens: int,
    batch_size: int,
    device: str,
    encoder_kwargs: Mapping[str, Any],
    progress: bool = True,
) -> None:
    """Write ``path`` (text-{encoder}.h5) with tokens for every instruction; reuse valid entries."""
    from eva_lab.encoders.registry import text_encoder

    wanted = {"encoder": encoder_name, "max_tokens": max_tokens, "encoder_kwargs": _kwargs_json(encoder_kwargs)}
    entries = _reusable_text(path, wanted)
    missing = [text for text in dict.fromkeys(instructions) if text not in entries]
    if not missing and path.is_file():
        return
    encoder = text_encoder(encoder_name, **encoder_kwargs).to(device)
    desc = f"text features ({encoder_name})"
    for start in tqdm(range(0, len(missing), batch_size), desc=desc, unit="batch", disable=not progress):
        batch = missing[start : start + batch_size]
        tokens, mask = encoder.encode(batch, max_tokens)
        for text, row_tokens, row_mask in zip(batch, tokens.cpu().numpy(), mask.cpu().numpy()):
            length = int(row_mask.sum())
            entries[text] = (row_tokens[:length].astype(np.float16), row_mask[:length])
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        _write_text(f, {**wanted, "dim": encoder.dim}, entries)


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
