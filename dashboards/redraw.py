"""Redraw only what changed: the last value sent to each handle, and what one redraw draws.

Every property the dashboard sets on a viser handle (an image, a plot's data, a text, a scene
node's points) goes through :meth:`Sent.set`: a value equal to the one last sent to that handle
is not sent again, so an image is not encoded again, a plot's arrays are not serialised again
and a scene node is not rebuilt when nothing in it changed between two redraws (a gain slider,
an overlay switch or a replay step leaves most of the screen as it was). Equality is exact:
arrays by shape, dtype and every element, containers element by element.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dashboards.episodes import DecisionRecord, Episode, Frame
from dashboards.futures import DecodedDecision


def same(a: Any, b: Any) -> bool:
    """Whether ``a`` and ``b`` are equal exactly (arrays: shape, dtype and elements; containers: item by item)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and a.dtype == b.dtype
            and bool(np.array_equal(a, b))
        )
    if isinstance(a, (tuple, list)) or isinstance(b, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) or isinstance(b, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def snapshot(value: Any) -> Any:
    """A copy of ``value``'s arrays (the caller may reuse its buffers after sending them)."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, (tuple, list)):
        return type(value)(snapshot(item) for item in value)
    if isinstance(value, dict):
        return {key: snapshot(item) for key, item in value.items()}
    return value


class Sent:
    """The last value sent per (handle, property) or per named scene node; ``sent`` and ``skipped`` count them."""

    def __init__(self) -> None:
        self._last: dict[tuple[int, str], tuple[object, Any]] = {}
        self.sent = 0
        self.skipped = 0

    def changed(self, owner: object, prop: str, value: Any) -> bool:
        """Whether ``value`` differs from the last one recorded for ``owner.prop``; records it when it does."""
        key = (id(owner), prop)
        last = self._last.get(key)
        if last is not None and last[0] is owner and same(last[1], value):
            self.skipped += 1
            return False
        self._last[key] = (owner, snapshot(value))
        self.sent += 1
        return True

    def set(self, handle: object, prop: str, value: Any) -> bool:
        """``handle.prop = value`` unless that is what was last sent; returns whether it was sent."""
        if not self.changed(handle, prop, value):
            return False
        setattr(handle, prop, value)
        return True

    def forget(self, owner: object, prop: str) -> None:
        """Drop what was recorded for ``owner.prop`` (it was removed or changed elsewhere): the next one is sent."""
        self._last.pop((id(owner), prop), None)


@dataclass(frozen=True)
class Screen:
    """What one redraw shows: the episode on screen, its frame, the decision in force, its decoded images."""

    episode: Episode
    frame: Frame
    record: DecisionRecord | None
    decoded: DecodedDecision | None

    @property
    def imagined(self) -> dict[str, dict[str, np.ndarray]]:
        """The decoded imaginations per chunk (empty without a decoder or a decision)."""
        return self.decoded.imagined if self.decoded is not None else {}
