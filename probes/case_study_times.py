"""The wall time of each step of docs/case-study.sh, with the processor and its load, as a generated block.

The script appends one tab-separated line per finished step to a steps file: the step's name, its start and
end (epoch seconds), the 1-minute load average at its start and at its end, and whether it began from stored
data (``stored``: a collection that found its demonstrations already on disk) or from nothing (``fresh``).
This command merges those lines into a record (``docs/case-study/steps.json``: each step's latest
measurement, with the commit and processor it ran on, so a rerun of some steps keeps the others'), and writes
the record as the document's generated block (:func:`probes.goal_probe_table.splice`): a table of the steps
and the script's budget, the sum of their latest times. ``python -m probes.case_study_times --help``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from eva_lab.json_file import read_json
from eva_lab.provenance import cpu_model, git_commit
from eva_lab.run import atomic_write_json

STARTS = ("fresh", "stored")
"""How a step began: from nothing, or on data a previous run stored (then its time is not a from-scratch time)."""


def read_steps(path: Path) -> list[dict[str, Any]]:
    """The steps file's lines as measurements: name, minutes, load at start and end, how the step began."""
    steps = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.split("\t")
        try:
            name, start, end, load_start, load_end, began = fields
            values = [float(v) for v in (start, end, load_start, load_end)]
        except ValueError:
            raise ValueError(
                f"{path}:{number}: {line!r} is not NAME, START, END, LOAD, LOAD, fresh|stored separated by tabs"
            ) from None
        if not name or began not in STARTS or values[1] < values[0]:
            raise ValueError(f"{path}:{number}: expected a name, END >= START and one of {STARTS}, got {line!r}")
        steps.append(
            {
                "name": name,
                "minutes": (values[1] - values[0]) / 60,
                "load": [values[2], values[3]],
                "began": began,
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(values[1])),
            }
        )
    return steps


def merged(
    record: dict[str, Any], steps: Sequence[dict[str, Any]], machine: dict[str, Any], order: Sequence[str] = ()
) -> dict[str, Any]:
    """``record`` with each of ``steps`` (and the ``machine`` it ran on) replacing that step's earlier measurement;
    the steps in ``order`` (the script's), any others after them in the order they first appeared in."""
    kept = {step["name"]: step for step in record.get("steps", [])}
    for step in steps:
        kept[step["name"]] = {**step, **machine}
    rank = {name: i for i, name in enumerate(order)}
    return {"steps": sorted(kept.values(), key=lambda step: rank.get(step["name"], len(rank)))}


def _short(commit: str) -> str:
    """A commit's first 12 digits, ``+dirty`` kept."""
    return commit[:12] + ("+dirty" if commit.endswith("+dirty") else "")


def times_text(record: dict[str, Any]) -> str:
    """The generated block: one row per step, then the budget (the sum of the latest times) and what it rests on."""
    rows = ["| step | wall time min | did | load (1 min) at start / end | processor | commit | finished |"]
    rows.append("|---|---|---|---|---|---|---|")
    for step in record["steps"]:
        began = "all its work" if step["began"] == "fresh" else "found its output stored"
        load = f"{step['load'][0]:.1f} / {step['load'][1]:.1f}"
        rows.append(
            f"| {step['name']} | {step['minutes']:.1f} | {began} | {load} | {step['processor']}, {step['cores']} "
            f"cores | `{_short(step['commit'])}` | {step['date']} |"
        )
    total = sum(step["minutes"] for step in record["steps"])
    stored = [step["name"] for step in record["steps"] if step["began"] == "stored"]
    basis = (
        "every step measured doing all its work"
        if not stored
        else "the steps that found their output stored (" + ", ".join(stored) + ") count only what was left"
    )
    loads = [value for step in record["steps"] for value in step["load"]]
    return "\n".join(
        [
            *rows,
            "",
            f"The script's budget: {total:.0f} min, the sum of the steps' latest wall times ({basis}); the load "
            f"averages ran from {min(loads):.1f} to {max(loads):.1f} on these cores, so every time is an upper "
            "bound for an idle machine.",
        ]
    )


def _arguments(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m probes.case_study_times",
        description="Merge the case study script's step times into its record and write them as a generated block.",
    )
    parser.add_argument("--steps", type=Path, required=True, help="tab-separated steps file the script appended to")
    parser.add_argument("--record", type=Path, required=True, help="JSON record of each step's latest measurement")
    parser.add_argument("--document", type=Path, required=True, help="Markdown file whose generated block to fill")
    parser.add_argument("--block", default="times", help="name of the document's generated block")
    parser.add_argument("--order", nargs="+", default=[], help="the script's steps in order (the rows' order)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Read the steps, merge them into ``--record`` and splice :func:`times_text` into ``--document``."""
    from probes.goal_probe_table import splice

    args = _arguments(argv)
    try:
        for path in (args.steps, args.document):
            if not path.is_file():
                raise ValueError(f"{path} does not exist; expected the steps file and the Markdown file to fill")
        steps = read_steps(args.steps)
        if not steps:
            raise ValueError(f"{args.steps} holds no step; expected one line per finished step")
        record = read_json(args.record, "step record") if args.record.is_file() else {}
        machine = {"processor": cpu_model(), "cores": os.cpu_count(), "commit": git_commit()}
        record = merged(record, steps, machine, args.order)
        splice(args.document, times_text(record), args.block)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    atomic_write_json(args.record, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
