"""Bad inputs of the offline Verify-step probes: interventions and consequence sensitivity.

Every case fails before the agent loads or a simulator starts.
"""

from __future__ import annotations

import pytest

from tests.bad_inputs import Case, Paths

FAST = (pytest.mark.timeout(60),)


def _interventions(paths: Paths, **options):
    from probes.interventions import measure_interventions

    return measure_interventions(paths.run, progress=False, **options)


def _consequence(paths: Paths, **options):
    from probes.consequence import measure_consequence

    return measure_consequence(paths.run, progress=False, **options)


CASES = [
    Case(
        "interventions-max-frames-zero",
        names=("max_frames", "0"),
        call=lambda p: _interventions(p, max_frames=0),
        marks=FAST,
    ),
    Case("interventions-seed-negative", names=("seed", "-1"), call=lambda p: _interventions(p, seed=-1), marks=FAST),
    Case(
        "interventions-checkpoint-path",
        names=("checkpoint", "../stage3"),
        call=lambda p: _interventions(p, checkpoint="../stage3"),
        marks=FAST,
    ),
    Case(
        "consequence-candidates-three",
        names=("candidates", "3", ">= 4"),
        call=lambda p: _consequence(p, candidates=3),
        marks=FAST,
    ),
    Case("consequence-points-zero", names=("points", "0"), call=lambda p: _consequence(p, points=0), marks=FAST),
    Case(
        "consequence-states-not-points",
        names=("states", "StatePoint"),
        call=lambda p: _consequence(p, states=[("reach-v3", 0)]),
        marks=FAST,
    ),
]
