"""The report's exposure-gap section: ``probes/exposure.json`` as a table with its reading.

:func:`exposure_section` appends to a :class:`reports.build.Report` the way :mod:`reports.drift`
does: a heading, then one table (per task and overall: demonstration frames, visited states and
the gap visited - demonstration of the proposal's and the refined chunk's masked L1 to the expert,
the refinement gain, the imagination error and copy-current's; :func:`probes.exposure.exposure_rows`)
with its reading (:func:`probes.exposure.exposure_reading`) and the provenance under it. A result
that is not on disk is listed as missing with the command that makes it; a malformed one stops the
report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from probes.exposure import exposure_reading, exposure_rows
from reports.build import Heading, Missing, Report, TableBlock, load_probe, made_by, reading

TITLE = "Exposure gap: demonstrations against the states the policy visits"


def _caption(data: dict[str, Any]) -> str:
    s = data["settings"]
    visits = f"{len(data['episodes'])} closed-loop episodes ({s['mode']}, S={s['steps']}, K={s['execute']})"
    return (
        f"Demonstration frames: {s['demonstrations']}, up to {s['frames']} frames, target the demonstration's next H "
        f"actions (masked at the episode end). Visited states: {s['visited']} of the {s['decisions']} decisions of "
        f"{visits}, target Meta-World's scripted expert from each state. Masked L1 in normalised action units; "
        "gain = proposal - refined L1; imagination error = feature MSE of the proposal's t+H imagination against "
        "its true consequence, copy-current = the current features against it. Intervals: 95% bootstrap over "
        "episodes (the gap resamples each source independently). "
        + made_by(data["provenance"], "n in the table", s["seeds"])
    )


def exposure_section(report: Report) -> None:
    """Append the exposure-gap section (or a missing entry) to ``report``."""
    report.add(Heading(TITLE))
    command = f"eva-lab probe exposure --run {report.run.root}"
    data = load_probe(report.run, "exposure")
    if data is None:
        report.add(Missing("exposure gap probe", command))
        return
    with reading([report.run.probe_result("exposure")], "exposure probe result", command):
        headers, rows = exposure_rows(data)
        report.add(TableBlock(headers, rows, _caption(data), exposure_reading(data)))
