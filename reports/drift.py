"""The report's representation-drift section: ``probes/drift.json`` and ``probes/drift.png`` as blocks.

:func:`drift_section` appends to a :class:`reports.blocks.Report` the way the sections of
:mod:`reports.build` do: a heading, a one-line reading computed from the numbers
(:func:`probes.drift_table.reading_line`), one table per category (a row per representation: cosine,
L1 and relative L1 of the clean -> perturbed change, the robot+objects activation mass clean and
perturbed, the imagination error from clean and perturbed features with the copy-current
baseline; for language a row per held-out phrasing), each with its own reading
(:func:`category_reading`), the figure, and the provenance under each.
A result that is not on disk is listed as missing with the command that makes it; a malformed
one stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import interval_text
from probes.drift_plan import LABELS
from probes.drift_table import reading_line
from reports.blocks import Heading, Missing, Paragraph, Report, TableBlock, excludes_zero, made_by
from reports.inputs import figure, load_probe, probe_figure, reading

HEADERS = [
    "representation",
    "cosine [95%]",
    "L1",
    "relative L1",
    "robot+objects mass: clean -> perturbed",
    "mass change [95%]",
    "imagination L1: clean -> perturbed",
    "imagination change [95%]",
    "copy-current L1: clean / perturbed",
]
LANGUAGE_HEADERS = ["task", "training instruction", "held-out phrasing", "text-token cosine"]


def _imagination_cells(row: dict[str, Any] | None, reason: str | None) -> list[str]:
    if row is None:
        return ["n/a" if reason else "-"] * 3
    return [
        f"{row['clean']['mean']:.4f} -> {row['perturbed']['mean']:.4f}",
        interval_text(row["change"], 4, sign=True),
        f"{row['copy_current_clean']['mean']:.4f} / {row['copy_current_perturbed']['mean']:.4f}",
    ]


def _representation_row(category: dict[str, Any], key: str) -> list[str]:
    drift, mass = category["representations"][key], category["localisation"][key]
    reason = category["not_applicable"].get("imagination")
    return [
        LABELS[key],
        interval_text(drift["cosine"], 4),
        f"{drift['l1']['mean']:.4g}",
        f"{drift['relative_l1']['mean']:.4f}",
        f"{100 * mass['clean']['mean']:.1f} -> {100 * mass['perturbed']['mean']:.1f} "
        f"(area {100 * mass['area_clean']:.1f} -> {100 * mass['area_perturbed']:.1f})",
        interval_text({k: 100 * mass["change"][k] for k in ("mean", "low", "high")}, digits=2, sign=True),
        *_imagination_cells(category["imagination"].get(key), reason),
    ]


def _caption(category: dict[str, Any], data: dict[str, Any]) -> str:
    na = "; ".join(f"{what}: {why}" for what, why in category["not_applicable"].items())
    return (
        f"{category['description']} ({category['kind']}). "
        f"Measured on {category['measured_on']}. "
        + (f"Not applicable -- {na}. " if na else "")
        + "Mass and area in percent, change in points; imagination: mean |W(I, a_t:t+H) - E(clean o_t+H)| "
        "from the clean and the perturbed I; intervals: paired percentile bootstrap over episodes. "
        + made_by(data["provenance"], f"n = {category['samples']} samples")
    )


def _cosine_clause(category: dict[str, Any]) -> str:
    """Each representation's clean -> perturbed cosine, and each c_t against the raw features as far as the
    intervals allow (disjoint: it moves less / more; overlapping: not distinguishable at the category's n)."""
    reps = category["representations"]
    cosines = [f"{LABELS[k]} {interval_text(v['cosine'], 4)}" for k, v in reps.items()]
    line = "cosine clean vs perturbed: " + ", ".join(cosines)
    raw = reps.get("raw", {}).get("cosine")
    if raw is None:
        return line
    verdicts = []
    for key, stats in reps.items():
        if key != "raw":
            cos = stats["cosine"]
            verdict = (
                "moves less"
                if cos["low"] > raw["high"]
                else "moves more"
                if cos["high"] < raw["low"]
                else f"not distinguishable at n = {cos['n']}"
            )
            verdicts.append(f"{LABELS[key]} {verdict}")
    return line + (f" (against the raw features, by their intervals: {', '.join(verdicts)})" if verdicts else "")


def _change_clause(what: str, rows: dict[str, dict[str, Any]], scale: float, digits: int) -> str:
    """Which representations' ``change`` interval excludes 0 (with the values), and which do not."""
    changes = {key: {k: scale * row["change"][k] for k in ("mean", "low", "high")} for key, row in rows.items()}
    clear = [f"{LABELS[k]} {interval_text(c, digits, sign=True)}" for k, c in changes.items() if excludes_zero(c)]
    rest = [LABELS[k] for k, c in changes.items() if not excludes_zero(c)]
    if not clear:
        return f"no {what} change excludes 0"
    return f"{what} change excludes 0 for {', '.join(clear)}" + (f" (not for {', '.join(rest)})" if rest else "")


def _language_reading(text: dict[str, Any]) -> str:
    lowest = min(text["variants"], key=lambda v: v["cosine"])
    level, every = text["cosine"], text["cosine_all"]
    return (
        f"text-token cosine to the training instruction {interval_text(level, 4)} over the {level['n']} phrasings "
        f"of this level ({interval_text(every, 4)} over all {every['n']}); lowest: {lowest['variant']!r} for "
        f"{lowest['task']}, {lowest['cosine']:.4f}."
    )


def category_reading(category: dict[str, Any]) -> str:
    """One line from a category table's rows: the drift of each representation (and each c_t against the raw
    features), where the robot+objects mass and the imagination error change; for language, the text drift."""
    if category["text"] is not None:
        return f"{category['perturbation']}: " + _language_reading(category["text"])
    if not category["representations"]:
        return f"{category['perturbation']}: no representation measured."
    parts = [_cosine_clause(category), _change_clause("robot+objects mass (points)", category["localisation"], 100, 2)]
    if category["imagination"]:
        parts.append(_change_clause("imagination L1", category["imagination"], 1, 4))
    return f"{category['perturbation']}: " + "; ".join(parts) + "."


def category_table(category: dict[str, Any], data: dict[str, Any]) -> TableBlock:
    """One category: a row per representation (image categories) or per held-out phrasing (language)."""
    if category["text"] is not None:
        text = category["text"]
        rows = [
            [v["task"], v["training"], v["variant"] + (" (this level)" if v["at_level"] else ""), f"{v['cosine']:.4f}"]
            for v in text["variants"]
        ]
        rows.append(["mean", "", f"{text['cosine']['n']} phrasings of this level", interval_text(text["cosine"], 4)])
        every = interval_text(text["cosine_all"], 4)
        rows.append(["mean", "", f"all {text['cosine_all']['n']} held-out phrasings", every])
        caption = f"Text encoder {text['encoder']}, tokens pooled by {text['pooling']}. " + _caption(category, data)
        return TableBlock(LANGUAGE_HEADERS, rows, caption, category_reading(category))
    rows = [_representation_row(category, key) for key in category["representations"]]
    return TableBlock(HEADERS, rows, _caption(category, data), category_reading(category))


def _drift_blocks(report: Report, data: dict[str, Any], command: str) -> None:
    picture = probe_figure(report.run, data, "drift")
    report.add(Paragraph(f"Reading: {reading_line(data['categories'])}"))
    for category in data["categories"]:
        report.add(category_table(category, data))
    if data["missing_checkpoints"]:
        report.add(Paragraph(f"Not measured (checkpoint missing): {', '.join(data['missing_checkpoints'])}."))
    frames = data["frames"]
    figure(
        report,
        picture,
        f"Drift per category at level {data['level']}: 1 - cosine (top) and relative L1 (bottom) of the raw "
        "features, Stage 1 and Stage 2 c_t (and the text tokens under language), with 95% bootstrap intervals. "
        f"Frames: {frames['source']}. " + made_by(data["provenance"], f"{frames['frames']} frames"),
        command,
    )


def drift_section(report: Report) -> None:
    """Append the representation-drift section (or a missing entry) to ``report``."""
    report.add(Heading("Representation drift under perturbations"))
    command = f"eva-lab probe drift --run {report.run.root}"
    data = load_probe(report.run, "drift")
    if data is None:
        report.add(Missing("drift probe (and its figure)", command))
        return
    with reading([report.run.probe_result("drift")], "drift probe result", command):
        _drift_blocks(report, data, command)
