"""The report's causal sections: activation patching, steering, gradient attributions, sanity checks.

:func:`causal_sections` appends four sections to a :class:`reports.blocks.Report`: activation
patching between pairs of decisions (``probes/patching.json``, :func:`probes.patching.patching_rows`),
steering c_t along linear probe directions (``probes/steering.json``, :func:`probes.steering.steering_rows`),
the gradient attributions of the refined chunk (``probes/gradients.json``: integrated gradients and saliency
shares per input group next to the refiner's attention shares, :func:`probes.gradients.gradient_rows`)
and the cascading randomisation checks of every map (``probes/sanity.json``,
:func:`probes.sanity.sanity_rows`), with a section of its own for the maps that do not change
when the model's weights are re-drawn. Each table carries its reading. ``eva-lab study`` measures
all four (unless ``--no-causal``); a result that is not on disk gets one line naming the study and
the probe's own command (a section the demo does not make, so not listed among the missing results).
"""

from __future__ import annotations

from typing import Any

from probes.gradients import gradient_reading, gradient_rows
from probes.patching import patching_reading, patching_rows
from probes.sanity import MAPS, SURVIVES, sanity_reading, sanity_rows
from probes.steering import steering_reading, steering_rows
from reports.blocks import Heading, Paragraph, Report, TableBlock, made_by
from reports.inputs import figure, load_probe, probe_figure, reading


def _opened(report: Report, probe: str, heading: str, what: str) -> tuple[dict[str, Any], str] | None:
    """The section's heading, then the probe's result and the command that makes it; None (with one line
    naming the command) when the result is not on disk."""
    report.add(Heading(heading))
    command = f"eva-lab probe {probe} --run {report.run.root}"
    data = load_probe(report.run, probe)
    if data is None:
        study = f"eva-lab study --run {report.run.root}"
        report.add(Paragraph(f"No {what} yet: `{study}` measures it with the other diagnostics, or run `{command}`."))
        return None
    return data, command


def _frames(data: dict[str, Any]) -> str:
    return f"n = {data['frames']['frames']} decisions at {data['frames']['source']} ({data['episodes']} episodes)"


def patching_section(report: Report) -> None:
    """Activation patching of every block output between pairs of decisions (or a line naming its command)."""
    opened = _opened(
        report, "patching", "Which component carries the difference? Activation patching", "activation patching"
    )
    if opened is None:
        return
    data, command = opened
    with reading([report.run.probe_result("patching")], "activation patching result", command):
        headers, rows = patching_rows(data)
        caption = (
            "Each block output (module, layer, branch; all tokens of the group) copied from the clean decision A "
            "into the corrupted decision B of the same flow noise; restored = <y_patched - y_B, y_A - y_B> / "
            "||y_A - y_B||^2 (1: A's output, 0: B's). Pairs: start = a held-out frame against the same frame of the "
            "next held-out episode; future = the same state with the current features read as the refiner's future "
            "instead of the imagination; object = the first frame of a held-out episode against the same start with "
            "the task object moved 5 cm (re-rendered and encoded alike); task = the same frame with the instruction "
            "of a held-out episode of another task. Intervals: 95% percentile bootstrap over A's episodes. "
            + made_by(data["provenance"], _frames(data))
        )
        report.add(TableBlock(headers, rows, caption, patching_reading(data)))
        figure(
            report,
            probe_figure(report.run, data, "patching"),
            "The refined chunk's restored fraction per layer and branch (the table's means). "
            + made_by(data["provenance"], _frames(data)),
            command,
        )


def steering_section(report: Report) -> None:
    """Steering c_t along linear probe directions (or a line naming its command)."""
    opened = _opened(
        report, "steering", "Does the policy use what the probes find? Steering c_t", "steering along probe directions"
    )
    if opened is None:
        return
    data, command = opened
    with reading([report.run.probe_result("steering")], "steering result", command):
        headers, rows = steering_rows(data)
        doses = ", ".join(f"{d:+g}" for d in data["settings"]["doses_cm"])
        caption = (
            f"Ridge probes in c_t's own space fitted on {data['train_frames']} training frames; c_t of each held-out "
            f"decision moved by the least-norm offset that shifts the probe's reading by {doses} cm along one axis "
            "(at world_model.current_out: the policy and the refiner read it). Slope: least squares through the origin "
            "of the first action's component along that axis (normalised action units) on the dose; random: a random "
            "direction of the same norm. Closed loop: the final end-effector shift in the simulator per cm of steered "
            "goal (evaluation starts, each episode steered at every decision). "
            "Intervals: 95% percentile bootstrap over episodes. " + made_by(data["provenance"], _frames(data))
        )
        report.add(TableBlock(headers, rows, caption, steering_reading(data)))


def gradients_section(report: Report) -> None:
    """Integrated gradients and saliency of the refined chunk per input group (or a line naming its command)."""
    opened = _opened(
        report, "gradients", "Which input moves the refined chunk? Gradient attributions", "gradient attributions"
    )
    if opened is None:
        return
    data, command = opened
    with reading([report.run.probe_result("gradients")], "gradient attribution result", command):
        headers, rows = gradient_rows(data)
        caption = (
            "Share of the absolute token attributions on each input group of the refiner, for F = the refined "
            "chunk's displacement from the baseline's chunk along the direction it moved (baseline: c_t = 0, the "
            f"world model's feature mean as future, the mean action as proposal; IG with {data['settings']['steps']} "
            "Gauss-Legendre steps). The attention row: the proposal queries' share in the last refiner layer of the "
            "same decisions. Intervals: 95% percentile bootstrap over episodes. "
            + made_by(data["provenance"], _frames(data))
        )
        report.add(TableBlock(headers, rows, caption, gradient_reading(data)))


def sanity_section(report: Report) -> None:
    """The cascading randomisation check of every map, and the flagged maps in a section of their own."""
    opened = _opened(
        report, "sanity", "Are the maps about the model? Cascading parameter randomisation", "map sanity checks"
    )
    if opened is None:
        return
    data, command = opened
    with reading([report.run.probe_result("sanity")], "sanity check result", command):
        headers, rows = sanity_rows(data)
        caption = (
            "Stage k re-draws the parameters of the top k modules a map reads (Gaussian with each tensor's mean and "
            "std), from the output down to the input projections; each frame's map is compared with the trained "
            "model's by Spearman rank correlation; the last row is the encoder-only control (the c_t map against the "
            "encoder features' own patch norms). Intervals: 95% percentile bootstrap over episodes. "
            + made_by(data["provenance"], _frames(data))
        )
        report.add(TableBlock(headers, rows, caption, sanity_reading(data)))
        _flagged(report, data)


def _flagged(report: Report, data: dict[str, Any]) -> None:
    report.add(Heading("Maps that do not change with the model", level=3))
    if not data["flagged"]:
        report.add(Paragraph("No map stayed correlated with the trained map once every module it reads was re-drawn."))
        return
    for name in data["flagged"]:
        last = data["checks"][name]["stages"][-1]["correlation"]
        report.add(
            Paragraph(
                f"{MAPS[name]}: rank correlation {last['mean']:.2f} [{last['low']:.2f}, {last['high']:.2f}] with the "
                f"trained map after re-drawing every module it reads (flag at >= {SURVIVES}); it describes the input "
                "more than the model, and its readings elsewhere in this report should be taken as such."
            )
        )


def causal_sections(report: Report) -> None:
    """Append the patching, steering, gradient-attribution and sanity-check sections to ``report``."""
    patching_section(report)
    steering_section(report)
    gradients_section(report)
    sanity_section(report)
