"""Writing the feature cache's two files (layout: :mod:`eva_lab.encoders.feature_cache`), resumably.

Encoding writes the work file ``vision.h5.partial``
(:func:`~eva_lab.encoders.feature_cache.partial_path`) and renames it to ``vision.h5`` only when
every demo is done, so a present ``vision.h5`` is always complete. Each demo's dataset gets a
``complete`` attribute after its last frame is written: an interrupted encode resumes from the
partial file, keeps finished demos and redoes only the unfinished one. A valid cache is reused (the
step skips); one written with other settings is rebuilt. The text file is small and is rewritten
whole through the project's atomic write (:func:`eva_lab.run.atomic_path`).

The frozen encoders' outputs are computed once per run (paper Sec. 3.3: I_c = E_v(o_t); Sec. 3.4:
frozen instruction tokens); :func:`encode_vision` and :func:`encode_text` are what the ``eva-lab
encode`` step (:mod:`eva_lab.encoders.cache`) calls.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
from tqdm.auto import tqdm

from eva_lab.encoders.feature_cache import file_attrs, instruction_key, partial_path, stored_demo_keys
from eva_lab.run import atomic_path

if TYPE_CHECKING:
    from eva_lab.encoders.vision import VisionEncoder

log = logging.getLogger(__name__)

FRAME_CHUNK = 16


def _kwargs_json(kwargs: Mapping[str, Any]) -> str:
    return json.dumps(dict(kwargs), sort_keys=True, default=str)


def _matches(stored: Mapping[str, Any], wanted: Mapping[str, Any]) -> bool:
    return all(stored.get(name) == value for name, value in wanted.items())


def _stored_attrs(path: Path) -> dict[str, Any] | None:
    """The file attributes of the cache file ``path``, or None (with a warning) if it is damaged.

    ``encode`` is the step that writes the caches, so it rebuilds a damaged one instead of refusing.
    """
    try:
        with h5py.File(path, "r") as f:
            return file_attrs(f)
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
        if not _matches(file_attrs(f), wanted) or stored_demo_keys(f) != list(lengths) or "data" not in f:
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
