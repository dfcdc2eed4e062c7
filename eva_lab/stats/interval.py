"""The level of every verdict and the interval every estimate carries (docs/architecture.md, "Statistics").

:data:`ALPHA` is the family-wise level every verdict uses; :func:`check_confidence` refuses a confidence
outside (0, 1) and :func:`z_value` is its two-sided normal quantile (``statistics.NormalDist``);
:class:`Interval` is a point estimate with its interval, as the resampling functions return it and
result files store it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from statistics import NormalDist

from eva_lab.validate import is_number

ALPHA = 0.05
"""The level every verdict uses (family-wise, after Holm adjustment)."""


def check_confidence(confidence: float) -> float:
    """``confidence`` as a float; ``ValueError`` unless it is a number in (0, 1)."""
    if not (is_number(confidence) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    return float(confidence)


def z_value(confidence: float) -> float:
    """The two-sided standard normal quantile of ``confidence`` (1.96 at 0.95)."""
    return NormalDist().inv_cdf(0.5 + check_confidence(confidence) / 2.0)


@dataclass(frozen=True)
class Interval:
    """A point estimate with its interval [low, high]: ``n`` values, ``clusters`` resampled units
    (episodes or training seeds; None for a closed-form interval), the ``method`` and ``confidence``.

    :meth:`to_dict` stores the point as ``mean`` (the key every result file reads).
    """

    point: float
    low: float
    high: float
    n: int
    method: str
    clusters: int | None = None
    confidence: float = 0.95

    def to_dict(self) -> dict:
        out = asdict(self)
        return {"mean": out.pop("point"), **out}
