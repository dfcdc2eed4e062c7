"""Multiplicity: a family of comparisons against one reference (docs/architecture.md, "Statistics").

Multiplicity (:func:`holm`): every table of two or more comparisons against one reference is a
family; its p-values are Holm-adjusted (step-down, strong family-wise error control). SciPy has only
the Benjamini-Hochberg rate (``scipy.stats.false_discovery_control``), so Holm is written by hand.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjusted p-values, in the input order (strong family-wise error control).

    Sorted ascending, the i-th smallest (i from 0) becomes max over j <= i of min(1, (m - j) p_(j)).
    [0.01, 0.04, 0.03] gives [0.03, 0.06, 0.06].
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(f"holm needs a non-empty 1-D list of p-values, got shape {p.shape}")
    if not np.all((p >= 0.0) & (p <= 1.0)):
        raise ValueError(f"p-values must lie in [0, 1], got {p.tolist()}")
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (p.size - np.arange(p.size)) * p[order])
    adjusted = np.empty_like(p)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted.tolist()


def holm_family(pairs: Sequence[dict]) -> list[float | None]:
    """Holm-adjusted exact p of each paired comparison (``PairedComparison.to_dict()``) of a family;
    None for a family of one (nothing to adjust)."""
    return holm([p["mcnemar_p"] for p in pairs]) if len(pairs) > 1 else [None] * len(pairs)
