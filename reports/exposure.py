"""The report's exposure-gap section: ``probes/exposure.json`` as tables with their readings.

:func:`exposure_section` appends to a :class:`reports.blocks.Report` the way :mod:`reports.drift`
does: a heading, then

* the exposure table (per task and overall: demonstration frames, visited states and the gap
  visited - demonstration of the proposal's and the refined chunk's masked L1 to the expert, the
  refinement gain, the imagination error and copy-current's; :func:`probes.exposure_tables.exposure_rows`)
  with its reading (:func:`probes.exposure_tables.exposure_reading`);
* the same quantities split by whether the hand moved over the chunk
  (:func:`probes.exposure_tables.motion_rows`, :func:`probes.exposure_tables.motion_reading`);
* when the probe ran with ``--imagine-with``, the paired world-model comparison on the same states
  (:func:`probes.exposure_tables.paired_rows`, :func:`probes.exposure_tables.paired_reading`),

each with the provenance under it. A result that is not on disk is listed as missing with the
command that makes it; a malformed one stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from probes.exposure_tables import (
    exposure_reading,
    exposure_rows,
    motion_reading,
    motion_rows,
    paired_reading,
    paired_rows,
)
from reports.blocks import Heading, Missing, Report, TableBlock, made_by
from reports.inputs import load_probe, reading

TITLE = "Exposure gap: demonstrations against the states the policy visits"


def _made_by(data: dict[str, Any]) -> str:
    return made_by(data["provenance"], "n in the table", data["settings"]["seeds"])


def _caption(data: dict[str, Any]) -> str:
    s = data["settings"]
    visits = f"{len(data['episodes'])} closed-loop episodes ({s['mode']}, S={s['steps']}, K={s['execute']})"
    return (
        f"Demonstration frames: {s['demonstrations']}, up to {s['frames']} frames, target the demonstration's next H "
        f"actions (masked at the episode end). Visited states: {s['visited']} of the {s['decisions']} decisions of "
        f"{visits}, target Meta-World's scripted expert from each state. Masked L1 in normalised action units; "
        "gain = proposal - refined L1; imagination error = feature MSE of the proposal's t+H imagination against "
        "its true consequence, copy-current = the current features against it. Intervals: 95% bootstrap over "
        "episodes (the gap resamples each source independently). " + _made_by(data)
    )


def _motion_caption(data: dict[str, Any]) -> str:
    threshold = 100 * data["settings"]["moved_threshold_m"]
    return (
        f"The exposure table's states split by the hand's displacement ||ee(o_t+H) - ee(o_t)|| over the proposal's "
        f"true chunk: moved at {threshold:.1f} cm or more, still below (a blocked or barely commanded hand). "
        "Intervals: 95% bootstrap over episodes. " + _made_by(data)
    )


def _paired_caption(data: dict[str, Any]) -> str:
    other = data["paired"]["imagine_with"]
    return (
        f"The same states decided again with {other}'s world model imagining: the same proposal bit for bit (same "
        "policy, c_t and flow noise), a new imagination and the refiner's chunk from it; target, true future and "
        "copy-current are the states' own. difference = paired per state (other - own), 95% bootstrap over "
        "episodes. " + _made_by(data)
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
        tables = [(exposure_rows, exposure_reading, _caption), (motion_rows, motion_reading, _motion_caption)]
        if data.get("paired") is not None:
            tables.append((paired_rows, paired_reading, _paired_caption))
        for rows_of, reading_of, caption_of in tables:
            headers, rows = rows_of(data)
            report.add(TableBlock(headers, rows, caption_of(data), reading_of(data)))
