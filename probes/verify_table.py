"""The Verify step's closed-loop table: its rows and its one-line reading, from the stored part.

Below both :mod:`probes.verify` (which measures the part) and :mod:`probes.verify_parts` (which
gives the report every part's table), so neither imports the other for it.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import interval_text
from eva_lab.stats.multiplicity import holm_family
from eva_lab.stats.paired import distinguishable

PROPOSAL = "proposal"
"""The closed-loop row of the executed proposal (Stage 2), the reference of every future."""


def closed_loop_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Table of the closed-loop part: success, paired change against imagined, refinement size and change."""
    headers = ["refiner reads", "success (95% CI)", "n", "vs imagined (points, 95% CI)", "McNemar p (Holm)",
               "refinement ||a_ref - a_prop||", "change vs default"]  # fmt: skip
    rows, adjusted = [], _family(data)
    for row in data["rows"]:
        rate, paired = row["success"], row.get("vs_imagined")
        holm_text = "" if adjusted.get(row["future"]) is None else f" ({adjusted[row['future']]:.3g})"
        label = "proposal (Stage 2, executed)" if row["future"] == PROPOSAL else row["future"]
        rows.append(
            [
                label,
                f"{rate['rate']:.1%} [{rate['low']:.1%}, {rate['high']:.1%}]",
                str(rate["n"]),
                "-" if paired is None else _points(paired),
                "-" if paired is None else f"{paired['mcnemar_p']:.3g}{holm_text}",
                "-" if row["future"] == PROPOSAL else interval_text(row["refinement"], missing="not recorded"),
                interval_text(row["change"], missing="-") if row["future"] not in (PROPOSAL, "imagined") else "-",
            ]
        )
    return headers, rows


def closed_loop_reading(data: dict[str, Any]) -> str:
    """One sentence from the closed-loop rows: which future changes success and how far the refinement moves."""
    rows, adjusted = {row["future"]: row for row in data["rows"]}, _family(data)
    imagined = rows["imagined"]["success"]
    parts = []
    for future, row in rows.items():
        paired = row.get("vs_imagined")
        if future not in adjusted:
            continue
        verdict = (
            f"{_points(paired)} points"
            if distinguishable(paired, adjusted[future])
            else f"not distinguishable at n = {paired['n']}"
        )
        change = row["change"]["mean"]
        parts.append(f"{future} {verdict}" + ("" if change is None else f" (chunk moves {change:.2f})"))
    family = f" (exact p, Holm-adjusted over {len(adjusted)} comparisons)" if len(adjusted) > 1 else ""
    head = f"With the imagined future Stage 3 solves {imagined['rate']:.1%} (n = {imagined['n']}); against it{family}, "
    return head + "; ".join(parts) + "." if parts else head.split("; against it")[0] + "."


def _family(data: dict[str, Any]) -> dict[str, float | None]:
    """Each future compared with the imagined one (a family): its Holm-adjusted exact p, by future."""
    compared = [r for r in data["rows"] if r["future"] not in (PROPOSAL, "imagined") and r.get("vs_imagined")]
    return dict(zip((r["future"] for r in compared), holm_family([r["vs_imagined"] for r in compared])))


def _points(paired: dict[str, Any]) -> str:
    d, low, high = (100 * paired[key] for key in ("difference", "low", "high"))
    return f"{d:+.1f} [{low:+.1f}, {high:+.1f}]"
