"""The report's blocks and the text of their cells and readings (paper Sec. 4.3 / App. A tables).

A report is a :class:`Report`: a run and a list of blocks (headings, paragraphs, tables, figures,
videos, missing entries) that :mod:`reports.render` writes as Markdown and HTML. The helpers below
turn stored numbers into cell text (percent, Wilson interval, paired difference with its exact
McNemar p) and into the phrases of the one-line readings every table ends with (a paired
difference is called "not distinguishable at n = ..." exactly when its test does not reject).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eva_lab.run import RunDir
from eva_lab.stats.formatting import p_text
from eva_lab.stats.paired import distinguishable, verdict_text
from eva_lab.stats.power import paired_mde
from probes.common import short_commit


@dataclass
class Heading:
    text: str
    level: int = 2


@dataclass
class Paragraph:
    text: str


@dataclass
class TableBlock:
    """A table, its caption (what was measured, n, seeds, commit) and its one-line reading.

    ``reading`` is computed from the table's own numbers (never hand-written prose) and rendered
    right after the table as "Reading: ..."; every table of a report has one.
    """

    headers: list[str]
    rows: list[list[str]]
    caption: str
    reading: str = ""


@dataclass
class FigureBlock:
    path: Path
    caption: str


@dataclass
class VideoBlock:
    """An mp4 in the run, shown by its poster PNG; both stay files beside the report (``reports.watch``).

    ``mime`` is the MIME type (with its codecs) the page announces, so a browser that cannot play it says so."""

    path: Path
    poster: Path
    caption: str
    mime: str = "video/mp4"

    @property
    def files(self) -> tuple[Path, Path]:
        return self.path, self.poster


@dataclass
class Missing:
    what: str
    command: str


Block = Heading | Paragraph | TableBlock | FigureBlock | VideoBlock | Missing


@dataclass
class Report:
    run: RunDir
    blocks: list[Block] = field(default_factory=list)
    missing: list[Missing] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        for block in blocks:
            self.blocks.append(block)
            if isinstance(block, Missing):
                self.missing.append(block)


# -- formatting ----------------------------------------------------------------------------
def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def rate_cell(rate: dict[str, Any]) -> str:
    """``62.5 (5/8) [30.6, 86.3]``: percent, count and 95% Wilson interval."""
    return f"{pct(rate['rate'])} ({rate['successes']}/{rate['n']}) [{pct(rate['low'])}, {pct(rate['high'])}]"


def paired_cell(paired: dict[str, Any], p_holm: float | None = None) -> str:
    """``+12.5 [-10.0, +35.0], p=0.625``: paired difference in points, its interval and the exact McNemar p;
    with ``p_holm`` (one comparison of a family) the Holm-adjusted p beside it: ``p=0.012, Holm 0.048``."""
    difference, low, high = (100 * paired[key] for key in ("difference", "low", "high"))
    holm_text = "" if p_holm is None else f", Holm {p_holm:.3g}"
    return f"{difference:+.1f} [{low:+.1f}, {high:+.1f}], p={paired['mcnemar_p']:.3g}{holm_text}"


def number(x: float | None, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


# -- readings: one line per table, computed from its numbers -----------------------------------
def excludes_zero(paired: dict[str, Any]) -> bool:
    """Whether a bootstrap interval ``[low, high]`` of a continuous difference leaves out 0 (touching 0 does not)."""
    return paired["low"] > 0 or paired["high"] < 0


def mde_text(pairs: Sequence[dict[str, Any]]) -> str:
    """The smallest difference the table's exact McNemar tests detect with 80% power at their n and the
    discordance they observed (pooled over ``pairs``; :func:`eva_lab.stats.power.paired_mde`)."""
    n = min(p["n"] for p in pairs)
    discordance = sum(p["only_a"] + p["only_b"] for p in pairs) / sum(p["n"] for p in pairs)
    where = f"n = {n}, discordance {discordance:.2f}"
    if discordance == 0:
        return f"Power: no discordant pair ({where}), so the difference detectable with 80% power is unknown."
    mde = paired_mde(n, discordance)
    if math.isinf(mde):
        return f"Power: at {where} not even every discordant pair one way is detected with 80% power."
    return f"Smallest difference detectable with 80% power (exact McNemar, {where}): {100 * mde:.1f} points."


def found(paired: dict[str, Any], p_holm: float | None) -> bool:
    """A paired success difference is a finding: its exact p, Holm-adjusted in a family, is below 0.05
    (:func:`eva_lab.stats.paired.distinguishable`)."""
    return distinguishable(paired, p_holm)


def n_text(counts: Sequence[int]) -> str:
    """``n = 20``, ``n = 20 each`` or ``n = 19-20``: the sample size(s) a verdict was reached at."""
    low, high = min(counts), max(counts)
    return f"n = {low}-{high}" if low != high else f"n = {low}" + (" each" if len(counts) > 1 else "")


def points_text(paired: dict[str, Any], p_label: str = "p", p_holm: float | None = None) -> str:
    """``+12.5 points [-10.0, +35.0], p = 0.63``: a paired difference in points, its interval and McNemar p
    (``, Holm p = 0.9`` beside it for one comparison of a family)."""
    d, low, high = (100 * paired[key] for key in ("difference", "low", "high"))
    holm_text = "" if p_holm is None else f", Holm p = {p_text(p_holm)}"
    return f"{d:+.1f} points [{low:+.1f}, {high:+.1f}], {p_label} = {p_text(paired['mcnemar_p'])}{holm_text}"


def versus_text(paired: dict[str, Any], against: str, p_holm: float | None = None, family: int = 1) -> str:
    """``-5.0 points [-12.5, +2.5] against X, not distinguishable at n = 80 (p = 0.34, exact McNemar)``.

    The verdict follows the exact test, Holm-adjusted over a ``family`` of comparisons
    (:func:`eva_lab.stats.paired.verdict_text`); the interval covers 0 exactly when the unadjusted test does not reject.
    """
    d, low, high = (100 * paired[key] for key in ("difference", "low", "high"))
    return f"{d:+.1f} points [{low:+.1f}, {high:+.1f}] against {against}, {verdict_text(paired, p_holm, family)}"


def made_by(p: dict[str, Any], samples: str, seeds: str | None = None) -> str:
    """The provenance line under every table and figure."""
    seed = seeds if seeds is not None else ("none (deterministic)" if p.get("seed") is None else str(p["seed"]))
    return (
        f"run {p.get('run', '?')} | preset {p.get('config', '?')} | encoder {p.get('vision_encoder', '?')} | "
        f"seeds {seed} | {samples} | commit {short_commit(p.get('commit'))}"
    )
