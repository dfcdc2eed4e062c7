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

:class:`FeatureCache` reads both files; :mod:`eva_lab.encoders.cache_write` writes them and
:mod:`eva_lab.encoders.cache` is the ``eva-lab encode`` step that does so for a run.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from eva_lab.data.hdf5 import damaged, open_hdf5
from eva_lab.run import RunDir


def partial_path(final: Path) -> Path:
    """``vision.h5.partial``: the resumable work file that becomes the vision cache ``final`` when complete."""
    return final.with_name(final.name + ".partial")


def instruction_key(instruction: str) -> str:
    """HDF5-safe name for an instruction (instructions may contain ``/``)."""
    return hashlib.sha1(instruction.encode("utf-8")).hexdigest()


def _strings(values: Any) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in values]


def file_attrs(handle: h5py.File) -> dict[str, Any]:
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


def stored_demo_keys(handle: h5py.File) -> list[str]:
    return list(handle["demo_keys"].asstr()[()]) if "demo_keys" in handle else []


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
                vision_meta = file_attrs(f)
                self._demo_keys = stored_demo_keys(f)
        with (
            open_hdf5(self.text_path, "an instruction feature cache", rerun) as f,
            damaged(self.text_path, "its instructions", rerun),
        ):
            text_meta = file_attrs(f)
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
