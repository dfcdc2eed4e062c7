"""Bad inputs of the representation-drift probe, its report section and the perturbation flags of the
dashboard, the recorder and the session.

Every probe case fails before anything is rendered or written (arguments, names, limits that
follow from the run: H and its evaluation frames); a broken drift result stops the report with one
line naming the file; a bad ``--perturb`` is refused before the agent loads.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eva_lab.run import RunDir
from probes.common import FORMAT as PROBE_FORMAT
from tests.bad_inputs import Case, Paths

FAST = (pytest.mark.timeout(120),)


def _probe(paths: Paths, run: Path | None = None, **options):
    from probes.drift import run_probe

    return run_probe(run or paths.run, **options)


def _section(paths: Paths, data: dict | str):
    """The report's drift section over a private copy whose ``probes/drift.json`` holds ``data``."""
    from reports.blocks import Report
    from reports.drift import drift_section

    run = paths.copy()
    result = RunDir(run).probe_result("drift")
    result.parent.mkdir(parents=True, exist_ok=True)
    result.write_text(data if isinstance(data, str) else json.dumps(data))
    drift_section(Report(RunDir(run)))


def _drift_json(paths: Paths) -> str:
    return str(paths.tmp / "run" / "probes" / "drift.json")


def _check_request(paths: Paths, **options):
    from dashboards.session import check_request

    return check_request(paths.run, **options)


HEADER = {"format": PROBE_FORMAT, "probe": "drift"}

CASES = [
    Case(
        "drift-category-unknown",
        names=("category", "'fog'", "camera"),
        call=lambda p: _probe(p, categories=("light", "fog")),
        marks=FAST,
    ),
    Case("drift-categories-empty", names=("categories", "()"), call=lambda p: _probe(p, categories=()), marks=FAST),
    Case(
        "drift-categories-a-string",
        names=("categories", "'light'"),
        call=lambda p: _probe(p, categories="light"),
        marks=FAST,
    ),
    Case(
        "drift-categories-repeated",
        names=("'light'", "more than once"),
        call=lambda p: _probe(p, categories=("light", "noise", "light")),
        marks=FAST,
    ),
    Case("drift-level-four", names=("level", "4", "(1, 2, 3)"), call=lambda p: _probe(p, level=4), marks=FAST),
    Case("drift-level-bool", names=("level", "True"), call=lambda p: _probe(p, level=True), marks=FAST),
    Case("drift-frames-zero", names=("frames", "got 0"), call=lambda p: _probe(p, frames=0), marks=FAST),
    Case(
        "drift-frames-over-available",
        names=("frames", "at most the", "H=8", "10000"),
        call=lambda p: _probe(p, frames=10_000),
        marks=FAST,
    ),
    Case("drift-seed-negative", names=("seed", "-1"), call=lambda p: _probe(p, seed=-1), marks=FAST),
    Case("drift-stage-separator", names=("stage1", "'a/b'"), call=lambda p: _probe(p, stage1="a/b"), marks=FAST),
    Case(
        "drift-run-missing",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        call=lambda p: _probe(p, run=p.tmp / "nowhere"),
        marks=FAST,
    ),
    Case(
        "drift-report-garbage",
        names=lambda p: (_drift_json(p), "eva-lab probe drift"),
        call=lambda p: _section(p, '{"format": "eva-lab/probe/v1", "pro'),
        marks=FAST,
    ),
    Case(
        "drift-report-field-missing",
        names=lambda p: (_drift_json(p), "not a complete drift probe result", "eva-lab probe drift"),
        call=lambda p: _section(p, {**HEADER, "figure": "drift.png"}),
        marks=FAST,
    ),
    Case(
        "drift-report-figure-escapes",
        names=lambda p: (_drift_json(p), "'../../x.png'", "PNG"),
        call=lambda p: _section(p, {**HEADER, "figure": "../../x.png", "categories": [], "frames": {}}),
        marks=FAST,
    ),
    Case(
        "drift-cli-level-zero",
        names=("level", "got 0"),
        argv=lambda p: ["probe", "drift", "--run", str(p.run), "--level", "0"],
        marks=FAST,
    ),
    Case(
        "drift-cli-category-unknown",
        names=("'fog'", "category"),
        argv=lambda p: ["probe", "drift", "--run", str(p.run), "--categories", "light", "fog"],
        marks=FAST,
    ),
    Case(
        "drift-record-perturb-unknown",
        names=("'fog'", "perturbation category"),
        argv=lambda p: ["record", "--run", str(p.run), "--out", str(p.tmp / "x.rrd"), "--perturb", "fog"],
        marks=FAST,
    ),
    Case(
        "drift-record-perturb-malformed",
        names=("'light:x'", "CATEGORY[:LEVEL]"),
        argv=lambda p: ["record", "--run", str(p.run), "--out", str(p.tmp / "x.rrd"), "--perturb", "light:x"],
        marks=FAST,
    ),
    Case(
        "drift-dashboard-perturb-level",
        names=("perturbation level", "9"),
        argv=lambda p: ["dashboard", "--run", str(p.run), "--port", "0", "--perturb", "light:9"],
        marks=FAST,
    ),
    Case(
        "drift-session-perturbation-type",
        names=("perturbation", "3"),
        call=lambda p: _check_request(p, perturbation=3),
    ),
]
