"""The exposure probe's tables and their readings, from ``probes/exposure.json``.

The exposure table (:func:`exposure_rows`, :func:`exposure_reading`), the moved / still split
(:func:`motion_rows`, :func:`motion_reading`) and, with ``--imagine-with``, the paired world-model
comparison (:func:`paired_rows`, :func:`paired_reading`). The command (:func:`probes.exposure.command`)
prints them; the report's section (:mod:`reports.exposure`) shows them; :func:`stated` words an
interval the way every reading here does.
"""

from __future__ import annotations

from typing import Any

from eva_lab.stats.formatting import interval_text
from probes.exposure_states import QUANTITIES, SOURCES
from probes.exposure_stats import MOTIONS

QUANTITY_HEADERS = [
    "proposal masked L1",
    "refined masked L1",
    "refinement gain",
    "imagination error",
    "copy-current error",
]
HEADERS = ["task", "source", "n states (episodes)", *QUANTITY_HEADERS]


def _count(part: dict[str, Any] | None) -> str:
    return "0 (0)" if part is None else f"{part['states']} ({part['episodes']})"


def exposure_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows: per task (then ``all``) demonstration, visited and the gap visited - demonstration."""
    rows = []
    for row in data["rows"]:
        for source in (*SOURCES, "gap"):
            part = row[source]
            first = part[QUANTITIES[0]]
            count = f"{first['n']} ({first['clusters']})"
            label = "gap (visited - demonstration)" if source == "gap" else source
            cells = [interval_text(part[q], 4, sign=source == "gap") for q in QUANTITIES]
            rows.append([row["task"], label, count, *cells])
    return HEADERS, rows


def _half_label(half: str, threshold: float) -> str:
    return f"moved (>= {100 * threshold:.1f} cm)" if half == "moved" else f"still (< {100 * threshold:.1f} cm)"


def motion_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the motion split: per task (then ``all``) and source, the moved and the still states."""
    threshold = data["settings"]["moved_threshold_m"]
    rows = []
    for row in data["rows"]:
        for source in SOURCES:
            for half in MOTIONS:
                part = row[source]["motion"][half]
                cells = [interval_text(None if part is None else part[q], 4) for q in QUANTITIES]
                rows.append([row["task"], source, _half_label(half, threshold), _count(part), *cells])
    return ["task", "source", "hand over the chunk", "n states (episodes)", *QUANTITY_HEADERS], rows


def _halves(summary: dict[str, Any]) -> dict[str, dict[str, Any] | None]:
    """A source's summary as ``all``, ``moved`` and ``still`` parts."""
    return {"all": summary} | {half: summary["motion"][half] for half in MOTIONS}


def paired_rows(data: dict) -> tuple[list[str], list[list[str]]]:
    """Headers and rows of the paired world-model comparison: per task, source and half (all / moved / still),
    the imagination error and the refinement gain with the checkpoint's own world model, with ``imagine_with``'s
    and their paired difference, and copy-current's error (the same states, so the same reference)."""
    other = data["paired"]["imagine_with"]
    threshold = data["settings"]["moved_threshold_m"]
    headers = ["task", "source", "states", "n states (episodes)"]
    for what in ("imagination error", "refinement gain"):
        headers += [f"{what}: own WM", f"{what}: {other} WM", f"{what}: difference"]
    headers.append("copy-current error")
    rows = []
    for row, paired in zip(data["rows"], data["paired"]["rows"]):
        for source in SOURCES:
            own = _halves(row[source])
            after, difference = (_halves(paired[source][name]) for name in ("after", "difference"))
            for half in ("all", *MOTIONS):
                label = "all" if half == "all" else _half_label(half, threshold)
                cells = [row["task"], source, label, _count(own[half])]
                for q in ("imagination_error", "gain"):
                    parts = (own[half], after[half], difference[half])
                    cells += [interval_text(None if p is None else p[q], 4, sign=i == 2) for i, p in enumerate(parts)]
                rows.append([*cells, interval_text(None if own[half] is None else own[half]["copy_error"], 4)])
    return headers, rows


def stated(stats: dict[str, Any], what: str, digits: int = 3, sign: bool = False) -> str:
    """``what`` is X [lo, hi]; "not distinguishable at n = ..." exactly when the interval contains 0."""
    text = interval_text(stats, digits, sign)
    if stats["low"] <= 0.0 <= stats["high"]:
        return f"{what} is not distinguishable at n = {stats['n']} states ({stats['clusters']} episodes; {text})"
    return f"{what} is {text}"


def exposure_reading(data: dict) -> str:
    """Two sentences from the ``all`` row: the refiner's gain on visited states against demonstrations, the gaps."""
    row = data["rows"][-1]
    visited, demo, gap = row["visited"], row["demonstration"], row["gap"]
    first = (
        f"On visited states the refiner's gain is {interval_text(visited['gain'], sign=True)} against "
        f"{interval_text(demo['gain'], sign=True)} on demonstrations; "
        + stated(gap["gain"], "the gap", sign=True)
        + "."
    )
    second = (
        " Visited minus demonstration: "
        + stated(gap["proposal_l1"], "the proposal's masked L1", sign=True)
        + "; "
        + stated(gap["imagination_error"], "the imagination error", 4, sign=True)
        + " (copy-current's "
        + stated(gap["copy_error"], "gap", 4, sign=True)
        + ")."
    )
    return first + second


def _errors(part: dict[str, Any]) -> str:
    return f"{interval_text(part['imagination_error'], 4)} (copy-current {interval_text(part['copy_error'], 4)})"


def motion_reading(data: dict) -> str:
    """One sentence per source from the ``all`` row: how many states moved, the imagination error per half."""
    row, threshold = data["rows"][-1], data["settings"]["moved_threshold_m"]
    sentences = []
    for source in SOURCES:
        motion = row[source]["motion"]
        moved = (motion["moved"] or {}).get("states", 0)
        halves = ("still", "moved")
        errors = [f"{_errors(motion[h])} on {h} states" for h in halves if motion[h] is not None]
        missing = "".join(f"; there is no {h} state" for h in halves if motion[h] is None)
        sentences.append(
            f"On {source} states the hand moved at least {100 * threshold:.1f} cm over the chunk in {moved} of "
            f"{row[source]['states']}; the imagination error is {' and '.join(errors)}{missing}."
        )
    return " ".join(sentences)


def paired_reading(data: dict) -> str:
    """From the ``all`` row's visited states: what imagining with ``imagine_with`` changes, overall and per half."""
    other = data["paired"]["imagine_with"]
    own, paired = data["rows"][-1]["visited"], data["paired"]["rows"][-1]["visited"]
    after, difference = (_halves(paired[name]) for name in ("after", "difference"))
    first = (
        f"On the same {own['states']} visited states ({own['episodes']} episodes), imagining with {other}'s world "
        f"model takes the imagination error from {interval_text(own['imagination_error'], 4)} to "
        f"{interval_text(after['all']['imagination_error'], 4)} (copy-current {interval_text(own['copy_error'], 4)}): "
        + stated(difference["all"]["imagination_error"], "the paired change", 4, sign=True)
        + "; "
        + stated(difference["all"]["gain"], "the refinement gain's change", 4, sign=True)
        + "."
    )
    halves = [
        f"on {half} states "
        + stated(difference[half]["imagination_error"], "the imagination error's change", 4, sign=True)
        for half in MOTIONS
        if difference[half] is not None
    ]
    return first + (" By motion: " + "; ".join(halves) + "." if halves else "")
