"""The encoder registry: frozen vision and text encoders by name (paper Sec. 3.3 and 3.4).

Config files name encoders (``VisionConfig.encoder``, ``TextConfig.encoder``); this module
turns a name into a frozen module. Keyword arguments go to the builder (a checkpoint folder
``path=...`` for ``dinov3`` and ``t5``, ``seed=...`` for ``dinov3-random``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from eva_lab.encoders import text, vision

VISION_ENCODERS: dict[str, Callable[..., vision.VisionEncoder]] = {
    "dinov3": vision.build_dinov3,
    "efficientnet-lite0": vision.build_efficientnet_lite0,
    "dinov3-random": vision.build_dinov3_random,
}

TEXT_ENCODERS: dict[str, Callable[..., text.TextEncoder]] = {
    "minilm": text.build_minilm,
    "t5": text.build_t5,
}


def _lookup(table: dict[str, Callable], kind: str, name: str) -> Callable:
    try:
        return table[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown {kind} encoder {name!r}; expected one of {sorted(table)}") from None


def check_name(kind: str, name: Any) -> str:
    """``name`` if a ``kind`` ("vision" or "text") encoder is registered under it; else a ``ValueError`` listing them.

    Names come from flags and from ``config.json``; checking them here, before any path is built
    from them or any folder created, keeps a bad name (``../../x``) from touching the disk.
    """
    _lookup(VISION_ENCODERS if kind == "vision" else TEXT_ENCODERS, kind, name)
    return name


def vision_encoder(name: str, **kwargs: Any) -> vision.VisionEncoder:
    """The frozen vision encoder registered as ``name``."""
    return _lookup(VISION_ENCODERS, "vision", name)(**kwargs)


def text_encoder(name: str, **kwargs: Any) -> text.TextEncoder:
    """The frozen text encoder registered as ``name``."""
    return _lookup(TEXT_ENCODERS, "text", name)(**kwargs)


def available_encoders() -> dict[str, dict[str, str]]:
    """``{"vision": {name: summary}, "text": {name: summary}}``; summaries are the builders' first doc lines."""
    return {
        kind: {name: (builder.__doc__ or "").strip().splitlines()[0] for name, builder in table.items()}
        for kind, table in (("vision", VISION_ENCODERS), ("text", TEXT_ENCODERS))
    }
