"""The report's Verify-step section: ``probes/verify.json`` and its figures as blocks.

:func:`verify_section` appends a heading and, for every part the probe stored, one table with its
reading (computed from its numbers by the part's own ``*_reading``) and the part's figure. A part
the probe did not run is listed as missing with the command that makes it; a malformed result
stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from eva_lab.validate import path_component
from probes import verify_parts
from probes.verify import PARTS
from reports.blocks import Heading, Missing, Paragraph, Report, TableBlock, made_by
from reports.inputs import figure, load_probe, reading

TITLES = {
    "closed_loop": "Closed loop: success with each future the refiner reads (paired test starts)",
    "interventions": "Offline interventions on the held-out demonstrations",
    "consequence": "Consequence sensitivity: does the world model tell chunks apart?",
    "distributions": "Imagination against reality on closed-loop decisions",
    "anatomy": "Anatomy of the failed episodes",
    "attribution": "Attention attribution",
}
"""Each table's title, by the part that stores it."""


def _table(part: str, data: dict[str, Any], provenance: dict[str, Any]) -> TableBlock:
    rows, reading_of, samples = verify_parts.table(part)
    headers, body = rows(data)
    caption = f"{TITLES[part]}. " + made_by(provenance, samples(data), seeds=verify_parts.seeds(part, data))
    return TableBlock(headers, body, caption, reading_of(data))


def _figures(report: Report, data: dict[str, Any], command: str) -> None:
    for name, file_name in data.get("figures", {}).items():
        stem = path_component("figure", str(file_name).removesuffix(".png"))
        caption = verify_parts.FIGURE_CAPTIONS.get(name, name) + " " + made_by(data["provenance"], "see the tables")
        figure(report, report.run.probe_figure(stem), caption, command)


def verify_section(report: Report) -> None:
    """Append the Verify-step section (or a missing entry) to ``report``."""
    report.add(Heading("The Verify step: does the refiner use what it imagines?"))
    command = f"eva-lab probe verify --run {report.run.root}"
    data = load_probe(report.run, "verify")
    if data is None:
        report.add(Missing("Verify-step probe (interventions, consequence sensitivity, attention, failures)", command))
        return
    with reading([report.run.probe_result("verify")], "verify probe result", command):
        report.add(Paragraph(verify_parts.INTRODUCTION))
        stored = data["parts"]
        for part in [*PARTS[:3], "anatomy", *PARTS[3:]]:
            if part in stored:
                report.add(_table(part, stored[part], data["provenance"]))
            else:
                runs_in = "distributions" if part == "anatomy" else part
                report.add(Missing(f"Verify-step part {part!r}", command + f" --parts {runs_in}"))
        _figures(report, data, command)
