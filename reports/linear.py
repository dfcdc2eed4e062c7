"""The report's linear-probe section: ``probes/linear.json`` and ``probes/linear.png`` as blocks.

:func:`linear_section` appends to a :class:`reports.blocks.Report` the way :mod:`reports.drift`
does: a heading, the table of :func:`probes.linear_table.linear_rows` (a row per simulator quantity x
representation: R^2 and RMSE in the quantity's unit with bootstrap intervals over held-out
episodes, the paired R^2 difference against the raw features, the cross-validated alpha, the
counts) with its reading (:func:`probes.linear_table.linear_reading`), the scatter figure and the
provenance under each. A result that is not on disk is listed as missing with the command that
makes it; a malformed one stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from probes.linear_table import linear_reading, linear_rows
from reports.blocks import Heading, Missing, Paragraph, Report, TableBlock, made_by
from reports.inputs import figure, load_probe, probe_figure, reading


def _caption(data: dict[str, Any]) -> str:
    frames, settings = data["frames"], data["settings"]
    k = sorted({rep["components"] for rep in data["representations"].values()})
    return (
        f"Ridge probes fitted on {frames['train']['frames']} frames of {frames['train']['episodes']} "
        f"{frames['train']['source']} (alpha by {settings['folds_used']}-fold cross-validation over episodes), "
        f"scored on {frames['eval']['frames']} frames of {frames['eval']['episodes']} {frames['eval']['source']}. "
        f"Inputs: {settings['pooling']} (k = {'/'.join(map(str, k))}). Random floor: {settings['floor']}. "
        "R^2 pooled over a quantity's coordinates; R^2 within task: the same errors against the squares about each "
        "task's own held-out mean (what is known beyond which task it is; the floor, knowing no task, falls below 0); "
        "alpha at the grid's low end means the fit needed no shrinkage; RMSE = root mean squared Euclidean error "
        "in cm (the gripper opening: distance between the claws in cm); intervals: 95% percentile bootstrap over "
        "held-out episodes, differences paired. "
        + made_by(data["provenance"], f"n = {frames['eval']['episodes']} held-out episodes")
    )


def _linear_blocks(report: Report, data: dict[str, Any], command: str) -> None:
    headers, rows = linear_rows(data)
    report.add(TableBlock(headers, rows, _caption(data), linear_reading(data)))
    skipped = [q["label"] for q in data["quantities"].values() if not q["measured"]]
    if skipped:
        report.add(
            Paragraph(
                "Not measured (no held-out frame, or fewer than 2 training episodes, has it -- e.g. an object slot "
                f"no task fills): {', '.join(skipped)}."
            )
        )
    if data["missing_checkpoints"]:
        report.add(Paragraph(f"Not measured (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))
    figure(
        report,
        probe_figure(report.run, data, "linear"),
        "Predicted against true values on the held-out frames (one colour per coordinate; the line is y = x) for "
        "the raw features, Stage 2 c_t and the random floor. "
        + made_by(data["provenance"], f"{data['frames']['eval']['frames']} frames"),
        command,
    )


def linear_section(report: Report) -> None:
    """Append the linear-probe section (or a missing entry) to ``report``."""
    report.add(Heading("What does c_t know? Linear probes against simulator truth"))
    command = f"eva-lab probe linear --run {report.run.root}"
    data = load_probe(report.run, "linear")
    if data is None:
        report.add(Missing("linear probe (and its figure)", command))
        return
    with reading([report.run.probe_result("linear")], "linear probe result", command):
        _linear_blocks(report, data, command)
