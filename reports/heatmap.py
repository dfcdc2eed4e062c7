"""The report's spatial-activation section: patch-norm mass on the robot and task objects (paper Figure 3).

One row per representation of ``probes/heatmap.json``: the share of activation mass on the robot
and objects against the share of area they cover (lift = mass / area, 1 = chance), and the heatmap
grid. The probe stores means only, so the reading ranks values and states no verdict.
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
    pct,
)
from reports.inputs import _probe_command, figure, load_probe, probe_figure, reading

HEATMAP_HEADERS = [
    "representation",
    "robot+objects mass",
    "area (chance)",
    "lift",
    "robot mass / area",
    "objects mass / area",
    "top-10% precision",
]


def _lift(overall: dict[str, float]) -> float:
    """Robot+objects activation mass over the area they cover (1 = a uniform map, i.e. chance)."""
    area = overall["interaction_area"]
    return overall["interaction_mass"] / area if area > 0 else float("nan")


def _heatmap_row(rep: dict[str, Any]) -> list[str]:
    o = rep["overall"]
    return [
        rep["label"],
        pct(o["interaction_mass"]),
        pct(o["interaction_area"]),
        f"{_lift(o):.2f}",
        f"{pct(o['robot_mass'])} / {pct(o['robot_area'])}",
        f"{pct(o['objects_mass'])} / {pct(o['objects_area'])}",
        pct(o["interaction_top10_precision"]),
    ]


def _heatmap_caption(data: dict[str, Any]) -> str:
    frames, pixel_diff = data["frames"], data["render_check"]["mean_abs_pixel_diff_max"]
    return (
        "Share of activation mass s_p = ||z_p|| on the robot and task objects (MuJoCo segmentation of the "
        "same frame) in percent, against the share of image area they cover (a uniform map's score); "
        "lift = mass / area. Top-10%: mean robot+object coverage of the 10% most active patches. "
        f"Re-render check: mean |pixel difference| to the stored frames <= {pixel_diff:.2f}/255. "
        f"Frames: {frames['source']}. "
        + made_by(data["provenance"], f"n = {data['settings']['images']} images ({frames['frames']} frames)")
    )


def heatmap_reading(data: dict[str, Any]) -> str:
    """The representations ranked by robot+objects lift against chance (1.00), as values: the probe stores
    means only (no interval), so the line states no verdict on their differences."""
    ranked = sorted(data["representations"], key=lambda rep: -_lift(rep["overall"]))
    first, o = ranked[0], ranked[0]["overall"]
    others = ", ".join(f"{rep['label']} {_lift(rep['overall']):.2f}" for rep in ranked[1:])
    return (
        f"highest robot+objects lift: {first['label']} {_lift(o):.2f} ({pct(o['interaction_mass'])}% of the "
        f"activation mass on {pct(o['interaction_area'])}% of the area)"
        + (f", then {others}" if others else "")
        + f"; chance (a uniform map) is 1.00; means over {data['settings']['images']} images with no interval "
        "stored, so these are values, not a verdict on the differences."
    )


def heatmap_section(report: Report) -> None:
    report.add(Heading("Spatial activation of the current representation"))
    data = load_probe(report.run, "heatmap")
    command = _probe_command(report.run, "heatmap")
    if data is None:
        report.add(Missing("heatmap probe (and the heatmap grid)", command))
        return
    with reading([report.run.probe_result("heatmap")], "heatmap probe result", command):
        rows = [_heatmap_row(rep) for rep in data["representations"]]
        report.add(TableBlock(HEATMAP_HEADERS, rows, _heatmap_caption(data), heatmap_reading(data)))
        if data["missing_checkpoints"]:
            report.add(Paragraph(f"Not shown (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))
        figure(
            report,
            probe_figure(report.run, data, "heatmap"),
            "Patch-norm heatmaps (paper Figure 3), each map normalised on its own; the second column marks robot "
            "(red) and task objects (blue). "
            + made_by(data["provenance"], f"{data['frames']['frames']} frames measured"),
            command,
        )
