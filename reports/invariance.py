"""The report's action-invariance section: how c_t changes under other action inputs (paper Sec. 4.3).

One row per checkpoint and action comparison of ``probes/invariance.json`` (element-wise
differences and cosines of c_t from identical images); the reading says which checkpoints are
bitwise action-invariant and, for the others, the largest difference.
"""

from __future__ import annotations

from typing import Any

from reports.blocks import (
    Heading,
    Missing,
    Paragraph,
    Report,
    TableBlock,
    made_by,
)
from reports.inputs import _probe_command, load_probe, reading

INVARIANCE_HEADERS = [
    "checkpoint",
    "action comparison",
    "mean abs diff",
    "max abs diff",
    "cosine (mean)",
    "cosine (min)",
    "frames differing",
]


def invariance_section(report: Report) -> None:
    report.add(Heading("Action invariance of c_t"))
    data, command = load_probe(report.run, "invariance"), _probe_command(report.run, "invariance")
    if data is None:
        report.add(Missing("invariance probe", command))
        return
    with reading([report.run.probe_result("invariance")], "invariance probe result", command):
        _invariance_blocks(report, data)


def _invariance_blocks(report: Report, data: dict[str, Any]) -> None:
    rows = [
        [
            ck["checkpoint"],
            f"expert vs {c['comparison']}",
            f"{c['mean_abs_diff']:.3g}",
            f"{c['max_abs_diff']:.3g}",
            f"{c['cosine_mean']:.6f}",
            f"{c['cosine_min']:.6f}",
            f"{c['differing_frames']}/{c['frames']}",
        ]
        for ck in data["checkpoints"]
        for c in ck["comparisons"]
    ]
    frames = data["frames"]
    caption = (
        "Element-wise differences of c_t from identical images under different action inputs "
        f"(joint forward pass). Frames: {frames['source']}. "
        + made_by(data["provenance"], f"n = {frames['frames']} frames")
    )
    report.add(TableBlock(INVARIANCE_HEADERS, rows, caption, invariance_reading(data)))
    if data["missing_checkpoints"]:
        report.add(Paragraph(f"Not measured (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))


def invariance_reading(data: dict[str, Any]) -> str:
    """Which checkpoints' c_t is bitwise action-invariant, and for the others the largest max-abs-diff."""
    invariant, varying = [], []
    for ck in data["checkpoints"]:
        worst = max(ck["comparisons"], key=lambda c: c["max_abs_diff"])
        if all(c["differing_frames"] == 0 for c in ck["comparisons"]):
            invariant.append(ck["checkpoint"])
        else:
            varying.append(
                f"{ck['checkpoint']} (max abs diff {worst['max_abs_diff']:.3g} under {worst['comparison']} chunks, "
                f"{worst['differing_frames']}/{worst['frames']} frames differ)"
            )
    compared = ", ".join(dict.fromkeys(c["comparison"] for ck in data["checkpoints"] for c in ck["comparisons"]))
    parts = []
    if invariant:
        parts.append(
            f"c_t is bitwise action-invariant in {', '.join(invariant)}: no frame of {data['frames']['frames']} "
            f"changes under expert vs {compared} chunks"
        )
    if varying:
        parts.append(f"c_t changes with the action input in {', '.join(varying)}")
    return "; ".join(parts) + "." if parts else "no checkpoint was measured."
