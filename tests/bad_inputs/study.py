"""Bad inputs of ``eva-lab study``: every case fails before anything is trained or evaluated.

The settings (tables, training fraction, budget, repeats, training seeds, scale flags), the limits that follow from
the run (K against the horizon H = 8 of the tiny run, workers against a cell's episodes), a run
that is missing, lacks a main checkpoint or has no demo evaluation to take the scale from, and a
broken ``probes/study.json``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.bad_inputs import Case, Paths

SCALE = {
    "--tables": "representation",
    "--episodes-per-task": "1",
    "--execute": "8",
    "--max-steps": "1",
    "--workers": "1",
}


def _study(p: Paths, *extra: str, run: Path | None = None, scale: bool = True) -> list[str]:
    """``eva-lab study`` on one table at the smallest scale; ``extra`` flags replace those of the scale."""
    flags = {k: v for k, v in SCALE.items() if scale or k == "--tables"}
    for flag in extra[::2]:
        flags.pop(flag, None)
    return ["study", "--run", str(run or p.run), *[x for kv in flags.items() for x in kv], *extra]


def _without_stage3(p: Paths) -> list[str]:
    run = p.copy()
    for path in (run / "checkpoints").glob("stage3.*"):
        path.unlink()
    return _study(p, run=run)


def _without_scale(p: Paths) -> list[str]:
    """A copy with no evaluation and no ``demo.json``, and no scale flags."""
    run = p.copy()
    shutil.rmtree(run / "eval", ignore_errors=True)
    (run / "demo.json").unlink(missing_ok=True)
    return _study(p, run=run, scale=False)


def _broken_record(p: Paths) -> list[str]:
    run = p.copy()
    (run / "probes").mkdir(exist_ok=True)
    (run / "probes" / "study.json").write_text('{"format": "eva-lab/probe/v1", "units": [')
    return _study(p, run=run)


def _tables_a_string(p: Paths) -> None:
    from probes.study import StudySettings

    StudySettings(tables="steps")


CASES = [
    Case("study-unknown-table", names=("'bogus'", "branches"), argv=lambda p: _study(p, "--tables", "bogus")),
    Case(
        "study-table-twice",
        names=("each table once", "steps"),
        argv=lambda p: [*_study(p, "--tables", "steps"), "steps"],
    ),
    Case(
        "study-fraction-zero",
        names=("training_fraction", "(0, 1]", "got 0.0"),
        argv=lambda p: _study(p, "--training-fraction", "0"),
    ),
    Case(
        "study-fraction-above-one",
        names=("training_fraction", "(0, 1]", "got 1.5"),
        argv=lambda p: _study(p, "--training-fraction", "1.5"),
    ),
    Case("study-budget-zero", names=("budget_minutes", "got 0.0"), argv=lambda p: _study(p, "--budget-minutes", "0")),
    Case("study-unknown-probe", names=("probes must be", "'heatmap'"), argv=lambda p: _study(p, "--probes", "heatmap")),
    Case(
        "study-timing-repeats-zero",
        names=("timing_repeats", "got 0"),
        argv=lambda p: _study(p, "--timing-repeats", "0"),
    ),
    Case(
        "study-episodes-zero",
        names=("episodes_per_task", "got 0"),
        argv=lambda p: _study(p, "--episodes-per-task", "0"),
    ),
    Case("study-execute-above-horizon", names=("K=99", "H=8"), argv=lambda p: _study(p, "--execute", "99")),
    Case(
        "study-workers-above-episodes",
        names=("workers must be at most the 1 episode", "got 3"),
        argv=lambda p: _study(p, "--workers", "3"),
    ),
    Case("study-seeds-zero", names=("seeds", "from 1 to 100", "got 0"), argv=lambda p: _study(p, "--seeds", "0")),
    Case("study-device-bogus", names=("'bogus'", "torch device"), argv=lambda p: _study(p, "--device", "bogus")),
    Case(
        "study-run-missing",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        argv=lambda p: _study(p, run=p.tmp / "nowhere"),
    ),
    Case(
        "study-main-checkpoint-missing",
        names=lambda p: (str(p.tmp / "run" / "checkpoints" / "stage3.safetensors"), "eva-lab train", "--stage 3"),
        argv=_without_stage3,
    ),
    Case(
        "study-no-demo-evaluation",
        names=("no demo evaluation", "--episodes-per-task", "--execute", "--max-steps", "eva-lab demo"),
        argv=_without_scale,
    ),
    Case(
        "study-record-broken",
        names=lambda p: (str(p.tmp / "run" / "probes" / "study.json"), "eva-lab study"),
        argv=_broken_record,
    ),
    Case("study-api-tables-a-string", names=("tables", "'steps'"), call=_tables_a_string),
]
