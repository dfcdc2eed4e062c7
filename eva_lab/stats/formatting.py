"""How a statistic is written in a table, a reading or a figure (docs/architecture.md, "Statistics").

:func:`interval_text` (``mean [low, high]``), :func:`significant_text` (three significant digits),
:func:`p_text` (two) and :func:`error_bars` (matplotlib's ``yerr``), all by hand.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def p_text(p: float) -> str:
    """``0.0074``, ``0.049``, ``< 0.0001``: a p-value to two significant digits."""
    return "< 0.0001" if p < 1e-4 else f"{p:.2g}"


def significant_text(stats: dict) -> str:
    """``-0.650 [-0.700, -0.600]``: a signed mean and its interval, to 3 significant digits of the largest."""
    values = [stats[key] for key in ("mean", "low", "high")]
    largest = max(abs(v) for v in values)
    decimals = 2 if largest == 0 else max(0, 2 - math.floor(math.log10(largest)))
    mean, low, high = (f"{v:+.{decimals}f}" for v in values)
    return f"{mean} [{low}, {high}]"


def error_bars(intervals: Sequence[dict]) -> np.ndarray:
    """Matplotlib's ``yerr`` for interval dicts (``mean``, ``low``, ``high``): shape (2, n), the distances
    below and above each mean, clipped at 0 (with one episode every resample equals the mean up to rounding)."""
    below = [i["mean"] - i["low"] for i in intervals]
    above = [i["high"] - i["mean"] for i in intervals]
    return np.clip(np.array([below, above], dtype=np.float64).reshape(2, -1), 0.0, None)


def interval_text(stats: dict | None, digits: int = 3, sign: bool = False, missing: str = "—") -> str:
    """``0.123 [0.100, 0.150]`` from a dict with ``mean``, ``low``, ``high``; ``missing`` for None or no mean."""
    if not stats or stats.get("mean") is None:
        return missing
    spec = f"{'+' if sign else ''}.{digits}f"
    return f"{stats['mean']:{spec}} [{stats['low']:{spec}}, {stats['high']:{spec}}]"
