"""The report's on-policy section: ``probes/onpolicy.json`` as four tables with their readings.

:func:`onpolicy_section` appends a heading, the study's work time against its budgets, and the tables
:mod:`probes.onpolicy` stored (numbers only, :mod:`probes.onpolicy_tables`), each formatted here with
a one-line reading computed from its numbers:

(a) success and mean refinement size of the Stage 2 proposal, the offline Stage 3, the control (Stage 3
    fine-tuned on its own data) and Stage 3 fine-tuned with on-policy data, on the test starts (and the
    validation starts), each paired with Stage 3, the proposal and the control (exact McNemar p and its
    Holm adjustment over the column, interval of :func:`eva_lab.stats.paired.paired_difference_bounds`;
    ``eva_lab.eval.compare``);
(b) the exposure gap (visited - demonstration, :mod:`probes.exposure`) of the offline and the
    on-policy refiner;
(c) the refiner fine-tuned on imagined (the control), true or mixed futures x the future it reads at
    test time;
(d) the world model on visited states: imagination error against copy-current, moved / still, and
    the refiner's gain, with Stage 2's world model and with the on-policy one on exactly the same
    states, and their paired difference; then the refiner fine-tuned with the
    on-policy world model; each with its closed-loop success.

Every variant is a fine-tune of the paper's checkpoints (``probes.onpolicy_plan.FINETUNE_FRACTION``); the
control isolates what the variant's data or future did from what the extra steps did.

Without the study the section says "not run: eva-lab probe onpolicy --run RUN" (an optional study
beyond the paper, so not among the report's missing results: ``make demo && make study`` still leaves
none); a table whose part has not finished is listed as missing with the command that finishes it; a
malformed result stops the report with one line naming the file.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import interval_text
from eva_lab.stats.multiplicity import holm_family
from eva_lab.stats.paired import PAIRED
from probes.exposure_tables import MOTIONS, stated
from probes.onpolicy_plan import BUDGETS_S
from probes.onpolicy_tables import PART_OF_TABLE
from reports.blocks import (
    Heading,
    Missing,
    Paragraph,
    Report,
    TableBlock,
    made_by,
    mde_text,
    paired_cell,
    rate_cell,
    versus_text,
)
from reports.inputs import load_probe, reading

TITLE = "The refiner's training distribution: on-policy data, grounded futures, the world model on visited states"

TITLES = {
    "success": "(a) Stage 3 fine-tuned with on-policy correction data: success and refinement size (paired starts)",
    "exposure": "(b) Exposure gap of the offline and the on-policy refiner",
    "grid": "(c) Training future x test-time future",
    "world_model": "(d) The world model on visited states, before and after learning from them",
}
"""Each table's title, by its name in ``probes/onpolicy.json``."""

SEEDS = (
    "test split: episode i from EVAL_SEED_OFFSET + i (validation: VALIDATION_SEED_OFFSET + i), the same flow noise "
    "per decision in every row; on-policy round from demonstration-range seeds"
)


# -- small formatting -------------------------------------------------------------------------------
def _size(value: dict[str, Any] | None) -> str:
    """A mean refinement size with its interval; ``-`` without refinements (the proposal)."""
    return "-" if not value or value.get("mean") is None else interval_text(value)


REFERENCES = ("stage3", "proposal", "control")
"""The closed-loop references every row is paired with (``cell["vs"][name]``)."""


def _families(cells: list[dict[str, Any]]) -> dict[str, dict[int, float | None]]:
    """Per reference, the Holm-adjusted p of each cell compared with it (by position; a column is a family)."""
    out: dict[str, dict[int, float | None]] = {}
    for name in REFERENCES:
        present = [i for i, cell in enumerate(cells) if cell["vs"].get(name) is not None]
        out[name] = dict(zip(present, holm_family([cells[i]["vs"][name] for i in present])))
    return out


def _versus(cell: dict[str, Any], name: str, p_holm: float | None = None) -> str:
    paired = cell["vs"].get(name)
    return "reference" if paired is None else paired_cell(paired, p_holm)


def _points(paired: dict[str, Any] | None, against: str, p_holm: float | None = None, family: int = 1) -> str:
    """``+5.0 points [-2.5, +12.5] against X, not distinguishable at n = 80 (exact McNemar p = 0.34)``
    (:func:`reports.blocks.versus_text`); the p Holm-adjusted over a ``family`` when given."""
    if paired is None:
        return f"the same evaluation as {against}"
    return versus_text(paired, against, p_holm, family)


def _column_points(cells: list[dict[str, Any]], i: int, name: str, against: str) -> str:
    """:func:`_points` of cell ``i`` against reference ``name``, its p adjusted over that column of ``cells``."""
    family = _families(cells)[name]
    return _points(cells[i]["vs"].get(name), against, family.get(i), len(family))


def _rate(success: dict[str, Any]) -> str:
    return f"{100 * success['rate']:.1f}% (n = {success['n']})"


# -- (a) success --------------------------------------------------------------------------------------
def success_rows(table: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per row: success, paired vs Stage 3, the proposal and the control, and refinement size, for each split."""
    headers = ["row"]
    for split in table["splits"]:
        headers += [f"{split}: success", f"{split}: vs Stage 3", f"{split}: vs proposal", f"{split}: vs control",
                    f"{split}: refinement"]  # fmt: skip
    rows = [[row["label"]] for row in table["rows"]]
    for split in table["splits"]:
        cells = [row[split] for row in table["rows"]]
        families = _families(cells)
        for i, cell in enumerate(cells):
            versus = [_versus(cell, name, families[name].get(i)) for name in REFERENCES]
            rows[i] += [rate_cell(cell["success"]), *versus, _size(cell["refinement"])]
    return headers, rows


def success_reading(table: dict[str, Any]) -> str:
    """What the on-policy data did to success and refinement size, per split, with intervals."""
    offline, control, onpolicy = table["rows"][1:4]
    parts = []
    for split in table["splits"]:
        cell, cells = onpolicy[split], [row[split] for row in table["rows"]]
        parts.append(
            f"On the {split} starts Stage 3 fine-tuned with on-policy data solves {_rate(cell['success'])}: "
            f"{_column_points(cells, 3, 'control', 'the control fine-tuned on its own data')}, "
            f"{_column_points(cells, 3, 'stage3', 'the offline Stage 3')} and "
            f"{_column_points(cells, 3, 'proposal', 'the Stage 2 proposal')}; its mean refinement size is "
            f"{_size(cell['refinement'])} against {_size(offline[split]['refinement'])} offline and "
            f"{_size(control[split]['refinement'])} for the control."
        )
    return " ".join(parts)


# -- (b) exposure ---------------------------------------------------------------------------------------
EXPOSURE_HEADERS = ["refiner", "visited states (decisions)", "refined L1 demonstrations", "refined L1 visited",
                    "refined L1 gap", "gain demonstrations", "gain visited", "gain gap"]  # fmt: skip


def exposure_rows(table: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per refiner: the refined chunk's masked L1 and the refinement gain on both sources, and their gaps."""
    rows = []
    for row in table["rows"]:
        demo, visited, gap = row["demonstration"], row["visited"], row["gap"]
        rows.append(
            [
                row["label"],
                f"{visited['states']} ({row['scale']['decisions']})",
                interval_text(demo["refined_l1"], 4),
                interval_text(visited["refined_l1"], 4),
                interval_text(gap["refined_l1"], 4, sign=True),
                interval_text(demo["gain"], 4, sign=True),
                interval_text(visited["gain"], 4, sign=True),
                interval_text(gap["gain"], 4, sign=True),
            ]
        )
    return EXPOSURE_HEADERS, rows


def exposure_reading(table: dict[str, Any]) -> str:
    """The refined chunk's exposure gap and the visited gain of each refiner."""
    offline, onpolicy = table["rows"]
    return (
        stated(offline["gap"]["refined_l1"], "The offline refiner's exposure gap (visited - demonstration refined "
               "masked L1)", 4, sign=True)
        + "; "
        + stated(onpolicy["gap"]["refined_l1"], "with on-policy data it", 4, sign=True)
        + f". On visited states the refinement gain is {interval_text(offline['visited']['gain'], 4, sign=True)} "
        f"offline and {interval_text(onpolicy['visited']['gain'], 4, sign=True)} with on-policy data."
    )  # fmt: skip


# -- (c) train future x test future --------------------------------------------------------------------
def grid_rows(table: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per training future: each test-time future's success, paired vs Stage 3 and the control imagining, and
    oracle vs imagined."""
    headers = [
        "refiner fine-tuned on",
        "imagined: success",
        "imagined: vs Stage 3",
        "imagined: vs control",
        "imagined: refinement",
        "oracle: success",
        "oracle: vs control",
        "oracle: vs imagined (same refiner)",
        "oracle: refinement",
    ]
    rows = []
    for row in table["rows"]:
        imagined, oracle = row["cells"]["imagined"], row["cells"]["oracle"]
        rows.append(
            [
                f"{row['label']} futures",
                rate_cell(imagined["success"]),
                _versus(imagined, "stage3"),
                _versus(imagined, "control"),
                _size(imagined["refinement"]),
                rate_cell(oracle["success"]),
                _versus(oracle, "control"),
                _versus(oracle, "imagined"),
                _size(oracle["refinement"]),
            ]
        )
    return headers, rows


def cost_text(cost: dict[str, Any] | None) -> str:
    """The grounded futures' cost (``eva_lab.train.grounded``: computed once per frame and proposal sample)."""
    if not cost:
        return "The grounded futures' cost was not recorded."
    phases = ", ".join(f"{phase} {seconds:.0f} s" for phase, seconds in cost["seconds_by_phase"].items())
    per_future = cost["seconds_per_future"]
    each = "" if per_future is None else f", {1000 * per_future:.1f} ms per future"
    return (
        f"Grounded futures: {cost['futures']} ({cost['frames']} frames x {cost['samples']} proposal sample(s)) in "
        f"{cost['seconds']:.0f} s ({phases}{each}) on {cost['machine']}, computed once and cached."
    )


def grid_reading(table: dict[str, Any]) -> str:
    """Each grounded refiner against the control (both imagining at test time), and what the oracle future does."""
    parts = []
    for row in table["rows"][1:]:
        imagined, oracle = row["cells"]["imagined"], row["cells"]["oracle"]
        parts.append(
            f"Fine-tuned on {row['label']} futures, imagining at test time: {_rate(imagined['success'])}, "
            f"{_points(imagined['vs'].get('control'), 'the control')}; with the oracle future: "
            f"{_rate(oracle['success'])}, {_points(oracle['vs'].get('imagined'), 'imagining')}."
        )
    control = table["rows"][0]["cells"]["oracle"]
    parts.append(
        f"The control (imagined futures) with the oracle future: {_points(control['vs'].get('imagined'), 'imagining')}."
    )
    return " ".join(parts) + " " + cost_text(table.get("cost"))


# -- (d) the world model --------------------------------------------------------------------------------
QUANTITY_LABELS = (
    ("imagination_error", "imagination error"),
    ("copy_error", "copy-current"),
    ("gain", "refinement gain"),
)
"""Table (d)'s per-half quantities and their column names."""


def _half(visited: dict[str, Any], motion: str, quantity: str, sign: bool) -> str:
    half = visited["motion"][motion]
    return "-" if half is None else interval_text(half[quantity], 4, sign=sign)


def world_model_rows(table: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per row: visited states moved / still, imagination error, copy-current and gain per half, the gain over all
    visited states, and closed-loop success paired with the proposal and Stage 3 (the difference row: the swap's
    paired difference against Stage 3)."""
    headers = ["world model", "visited moved / still"]
    headers += [f"{label} {m}" for m in MOTIONS for _, label in QUANTITY_LABELS]
    headers += ["refinement gain (all visited)", "success", "vs proposal", "vs Stage 3", "vs control"]
    rows, families = [], _families([row["success"] for row in table["rows"] if row["kind"] != "difference"])
    evaluated = 0
    for row in table["rows"]:
        visited, difference = row["visited"], row["kind"] == "difference"
        counts = " / ".join(str((visited["motion"][m] or {}).get("states", 0)) for m in MOTIONS)
        cells = [_half(visited, m, q, difference or q == "gain") for m in MOTIONS for q, _ in QUANTITY_LABELS]
        if difference:
            closed_loop = ["-", "-", paired_cell(row["paired_success"]), "-"]
        else:
            success = row["success"]
            closed_loop = [
                rate_cell(success["success"]),
                *(_versus(success, n, families[n].get(evaluated)) for n in ("proposal", "stage3", "control")),
            ]
            evaluated += 1
        rows.append([row["label"], counts, *cells, interval_text(visited["gain"], 4, sign=True), *closed_loop])
    return headers, rows


def world_model_reading(table: dict[str, Any]) -> str:
    """The paired change of the imagination error (all, still, moved) and of the gain, then the closed loop."""
    before, after, difference, retrained = table["rows"]
    own, new, change = before["visited"], after["visited"], difference["visited"]
    first = (
        f"On the same {own['states']} visited states ({own['episodes']} episodes) the on-policy world model's "
        f"imagination error is {interval_text(new['imagination_error'], 4)} against "
        f"{interval_text(own['imagination_error'], 4)} with Stage 2's (copy-current "
        f"{interval_text(own['copy_error'], 4)}): "
        + stated(change["imagination_error"], "the paired change", 4, sign=True)
    )
    halves = [
        f"on {m} states " + stated(change["motion"][m]["imagination_error"], "the change", 4, sign=True)
        + f" (copy-current {interval_text(own['motion'][m]['copy_error'], 4)})"
        for m in ("still", "moved")
        if change["motion"][m] is not None
    ]  # fmt: skip
    gain = stated(change["gain"], "the refinement gain's paired change", 4, sign=True)
    closed = (
        f"In closed loop, imagining with it: {_points(difference['paired_success'], 'Stage 3')}; the refiner "
        f"fine-tuned with it: {_points(retrained['success']['vs'].get('control'), 'the control')} and "
        f"{_points(retrained['success']['vs'].get('proposal'), 'the proposal')}."
    )
    return "; ".join([first, *halves]) + f". {gain[0].upper()}{gain[1:]}. {closed}"


# -- the section ----------------------------------------------------------------------------------------
FORMATTERS = {
    "success": (success_rows, success_reading),
    "exposure": (exposure_rows, exposure_reading),
    "grid": (grid_rows, grid_reading),
    "world_model": (world_model_rows, world_model_reading),
}


def _samples(name: str, table: dict[str, Any], evaluation: dict[str, Any]) -> str:
    per_task = f"{evaluation['episodes_per_task']} starts per task, K={evaluation['execute']}"
    if name in ("exposure", "world_model"):
        scale = table["scale"] if name == "world_model" else table["rows"][0]["scale"]
        moved = f"; moved: >= {100 * scale['moved_threshold_m']:.1f} cm" if name == "world_model" else ""
        return f"{per_task}; up to {scale['visited']} visited states and {scale['frames']} frames{moved}"
    return per_task


def budget_text(data: dict[str, Any]) -> str:
    """The study's work seconds per budget (:data:`probes.onpolicy_plan.BUDGETS_S`), and whether each was met."""

    def clock(seconds: float) -> str:
        return f"{seconds / 60:.1f} min"

    parts = []
    for name in (n for n in BUDGETS_S if n in data["budgets"]):  # the budgets' order (the JSON's keys are sorted)
        budget = data["budgets"][name]
        verdict = "within" if budget["within"] else "over"
        unknown = (
            f"; {budget['work_unknown']} unit(s) done before the study, not timed" if budget["work_unknown"] else ""
        )
        unfinished = "" if budget["complete"] else "; not finished"
        parts.append(
            f"{name}: {clock(budget['work_s'])} of {clock(budget['budget_s'])} ({verdict}{unknown}{unfinished})"
        )
    return "Budgets (this machine): " + "; ".join(parts) + "."


NOTES = {
    "success": "vs X: paired difference in points [95% interval: " + PAIRED + "], exact McNemar p, Holm-adjusted "
    "p over the column's comparisons beside it (verdicts use the adjusted p). "
    "Refinement size: ||a_refined - a_proposal||_2 per decision (normalised), 95% bootstrap over episodes.",
    "exposure": "Masked L1 to the scripted expert's chunk in normalised action units; gain = proposal - refined L1; "
    "95% bootstrap over episodes, the gap resampling each source independently.",
    "grid": "oracle = the proposal's true consequence from a branch of the simulator, read at test time.",
    "world_model": "Imagination error = feature MSE of the proposal's t+H imagination against its true consequence; "
    "moved = the hand moved at least the threshold over the chunk. The first three rows are paired: the offline "
    "Stage 3's visited states decided again with the on-policy world model imagining (the same proposal bit for bit), "
    "difference per state, 95% bootstrap over episodes; the retrained refiner's row is on the states it visits itself. "
    "Success: closed-loop evaluations on the paired test starts.",
}
"""What each table's caption says about its quantities."""


def _power(name: str, table: dict[str, Any]) -> str:
    """The success table's detectable difference (:func:`reports.blocks.mde_text`) over its paired comparisons."""
    if name != "success":
        return ""
    cells = [row[split] for row in table["rows"] for split in table["splits"]]
    pairs = [cell["vs"][ref] for cell in cells for ref in REFERENCES if cell["vs"].get(ref) is not None]
    return mde_text(pairs) + " " if pairs else ""


def _table(name: str, table: dict[str, Any], data: dict[str, Any]) -> TableBlock:
    rows_of, reading_of = FORMATTERS[name]
    headers, rows = rows_of(table)
    samples = _samples(name, table, data["evaluation"])
    caption = f"{TITLES[name]}. {NOTES[name]} " + _power(name, table) + made_by(data["provenance"], samples, SEEDS)
    return TableBlock(headers, rows, caption, reading_of(table))


def onpolicy_section(report: Report) -> None:
    """Append the on-policy section (or its "not run" entry) to ``report``."""
    report.add(Heading(TITLE))
    command = f"eva-lab probe onpolicy --run {report.run.root}"
    data = load_probe(report.run, "onpolicy")
    if data is None:  # an optional study beyond the paper: not listed among the missing results
        report.add(Paragraph(f"not run: {command}"))
        return
    with reading([report.run.probe_result("onpolicy")], "on-policy study result", command):
        report.add(Paragraph(budget_text(data)))
        for name in TITLES:
            table = data["tables"].get(name)
            if table is None:
                part = PART_OF_TABLE[name]
                report.add(
                    Missing(f"on-policy study table {name!r} (part {part} not finished)", f"{command} --parts {part}")
                )
            else:
                report.add(_table(name, table, data))
