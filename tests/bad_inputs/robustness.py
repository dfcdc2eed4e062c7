"""Bad inputs of the robustness commands: ``eval --perturb`` and ``probe robustness``.

Every case fails before any rollout: the perturbation spec, the categories and levels, the
scale flags, and the limits that follow from the run (K against the horizon H = 8 of the tiny
run, the workers against a cell's episodes); a broken ``probes/robustness.json`` is named with
the command that remakes it.
"""

from __future__ import annotations

import json
from pathlib import Path

from eva_lab.eval.evaluate import EvalRequest
from probes.common import FORMAT as PROBE_FORMAT
from tests.bad_inputs import Case, Paths

QUICK = ["--episodes-per-task", "1", "--max-steps", "1"]


def _eval(p: Paths, *extra: str) -> list[str]:
    return ["eval", "--run", str(p.run), *QUICK, *extra]


def _probe(p: Paths, *extra: str, run: Path | None = None) -> list[str]:
    return ["probe", "robustness", "--run", str(run or p.run), *QUICK, *extra]


def _categories_a_string(p: Paths) -> None:
    from probes.robustness import RobustnessSettings

    RobustnessSettings(categories="camera")


def _broken_result(p: Paths) -> list[str]:
    """A copy of the run whose ``probes/robustness.json`` lacks its rows."""
    run = p.copy()
    (run / "probes").mkdir(exist_ok=True)
    (run / "probes" / "robustness.json").write_text(json.dumps({"format": PROBE_FORMAT, "probe": "robustness"}))
    return ["report", "--run", str(run)]


CASES = [
    # -- eval --perturb -----------------------------------------------------------------------
    Case(
        "robust-eval-perturb-bogus",
        names=("perturbation category", "'bogus'", "camera"),
        argv=lambda p: _eval(p, "--perturb", "bogus"),
    ),
    Case(
        "robust-eval-perturb-level-4",
        names=("perturbation level", "got 4", "(1, 2, 3)"),
        argv=lambda p: _eval(p, "--perturb", "camera:4"),
    ),
    Case(
        "robust-eval-perturb-level-0",
        names=("perturbation level", "got 0"),
        argv=lambda p: _eval(p, "--perturb", "light:0"),
    ),
    Case(
        "robust-eval-perturb-malformed",
        names=("CATEGORY[:LEVEL]", "'camera:two'"),
        argv=lambda p: _eval(p, "--perturb", "camera:two"),
    ),
    Case(
        "robust-eval-perturb-api-not-a-string",
        names=("perturbation", "got 2"),
        call=lambda p: EvalRequest(perturbation=2),
    ),
    # -- probe robustness -----------------------------------------------------------------------
    Case(
        "robust-probe-unknown-category",
        names=("category", "'weather'", "camera"),
        argv=lambda p: _probe(p, "--categories", "camera", "weather"),
    ),
    Case(
        "robust-probe-category-twice",
        names=("each category once", "camera"),
        argv=lambda p: _probe(p, "--categories", "camera", "noise", "camera"),
    ),
    Case("robust-probe-level-4", names=("level", "got 4", "(1, 2, 3)"), argv=lambda p: _probe(p, "--level", "4")),
    Case("robust-probe-level-0", names=("level", "got 0"), argv=lambda p: _probe(p, "--level", "0")),
    Case(
        "robust-probe-episodes-zero",
        names=("episodes_per_task", "got 0"),
        argv=lambda p: ["probe", "robustness", "--run", str(p.run), "--episodes-per-task", "0"],
    ),
    Case("robust-probe-execute-zero", names=("execute", "got 0"), argv=lambda p: _probe(p, "--execute", "0")),
    Case("robust-probe-execute-above-horizon", names=("K=99", "H=8"), argv=lambda p: _probe(p, "--execute", "99")),
    Case(
        "robust-probe-max-steps-zero",
        names=("max_steps", "got 0"),
        argv=lambda p: ["probe", "robustness", "--run", str(p.run), "--max-steps", "0"],
    ),
    Case("robust-probe-workers-zero", names=("workers", "got 0"), argv=lambda p: _probe(p, "--workers", "0")),
    Case(
        "robust-probe-workers-above-episodes",
        names=("workers must be at most the 1 episode", "got 3"),
        argv=lambda p: _probe(p, "--workers", "3"),
    ),
    Case("robust-probe-device-bogus", names=("'bogus'", "torch device"), argv=lambda p: _probe(p, "--device", "bogus")),
    Case(
        "robust-probe-run-missing",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        argv=lambda p: _probe(p, run=p.tmp / "nowhere"),
    ),
    Case(
        "robust-probe-api-categories-a-string",
        names=("categories", "'camera'"),
        call=_categories_a_string,
    ),
    Case(
        "robust-report-result-incomplete",
        names=lambda p: (str(p.tmp / "run" / "probes" / "robustness.json"), "eva-lab probe robustness"),
        argv=_broken_result,
    ),
]
