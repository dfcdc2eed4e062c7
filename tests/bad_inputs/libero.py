"""Bad inputs of LIBERO's collection and demo (``eva-lab collect --suite libero-object``, ``eva-lab demo --suite``):
a task outside the suite, a suite without an expert, a perturbation that is not a start's, more init states than
a task has. Each is refused before anything is written; skipped without the optional extra."""

from __future__ import annotations

import pytest

from eva_lab.envs import libero_env
from tests.bad_inputs import Case

NEEDS_LIBERO = (pytest.mark.skipif(not libero_env.available(), reason="LIBERO is not installed"),)


def _collect(run: str, *flags: str, suite: str = "libero-object") -> list[str]:
    """``eva-lab collect --suite SUITE`` of one episode per task into ``run`` with ``flags``."""
    return ["collect", "--run", run, "--suite", suite, "--episodes-per-task", "1", *flags]


CASES: list[Case] = [
    Case(
        "collect-libero-task-id-outside-the-suite",
        names=("LIBERO task id 12", "libero_object (10 tasks)"),
        argv=lambda p: _collect(str(p.tmp / "new"), "--tasks", "12"),
        marks=NEEDS_LIBERO,
    ),
    Case(
        "collect-libero-suite-without-an-expert",
        names=("'libero-goal'", "libero-object"),
        argv=lambda p: _collect(str(p.tmp / "new"), "--tasks", "0", suite="libero-goal"),
        marks=NEEDS_LIBERO,
    ),
    Case(
        "collect-libero-with-a-visual-perturbation",
        names=("perturb='camera:2'", "not the start", "eval --perturb"),
        argv=lambda p: _collect(str(p.tmp / "new"), "--tasks", "0", "--perturb", "camera:2"),
        marks=NEEDS_LIBERO,
    ),
    Case(
        "collect-libero-past-its-fifty-init-states",
        names=("seed=49", "init states up to 51", "each task has 50", "--perturb robot:1"),
        argv=lambda p: [*_collect(str(p.tmp / "new"), "--tasks", "0", "--seed", "49"), "--episodes-per-task", "3"],
        marks=NEEDS_LIBERO,
    ),
    Case(
        "demo-on-an-unknown-suite",
        names=("unknown demo suite 'mt10'", "libero-object"),
        argv=lambda p: ["demo", "--run", str(p.tmp / "new"), "--suite", "mt10"],
        marks=NEEDS_LIBERO,
    ),
]
