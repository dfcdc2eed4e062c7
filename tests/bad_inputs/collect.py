"""Bad inputs of the held-out set: its collection (``eva-lab collect --held-out``: seed range, resolution)
and a probe on a held-out set that is not encoded; and collecting into a set that is already there (other
tasks, a damaged episode)."""

from __future__ import annotations

import shutil
from pathlib import Path

from tests.bad_inputs import Case, Paths


def _heldout(run: str, *flags: str) -> list[str]:
    """``eva-lab collect --held-out`` of one reach-v3 episode into ``run`` with ``flags``."""
    return ["collect", "--run", run, "--held-out", "--tasks", "reach-v3", "--episodes-per-task", "1", *flags]


CASES: list[Case] = [
    Case(
        "collect-held-out-seeds-reach-the-evaluation-range",
        names=("episodes_per_task=200000", "held-out seeds up to 1100000", "EVAL_SEED_OFFSET=1000000"),
        argv=lambda p: [*_heldout(str(p.tmp / "new")), "--episodes-per-task", "200000"],
    ),
    Case(
        "collect-held-out-at-another-resolution-than-the-training-demos",
        names=lambda p: ("resolution=32", str(p.tmp / "run" / "demos.h5"), "64 px", "--resolution 64"),
        argv=lambda p: _heldout(str(_without_heldout(p)), "--resolution", "32"),
    ),
    Case(
        "probe-on-a-held-out-set-that-is-not-encoded",
        names=lambda p: ("held-out demonstrations", f"eva-lab encode --run {p.tmp / 'run'}"),
        argv=lambda p: ["probe", "invariance", "--run", str(_without_heldout_features(p))],
    ),
    Case(
        "collect-other-tasks-into-a-set",
        names=lambda p: (str(p.tmp / "set" / "demos.h5"), "['reach-v3']", "['push-v3']", "--tasks reach-v3", "new run"),
        argv=lambda p: ["collect", "--run", str(_one_episode_set(p)), "--tasks", "push-v3", "--episodes-per-task", "1"],
    ),
    Case(
        "collect-into-a-set-with-a-damaged-episode",
        names=lambda p: (str(p.tmp / "set" / "demos.h5"), "demo 'demo_0'", f"eva-lab collect --run {p.tmp / 'set'}"),
        argv=lambda p: ["collect", "--run", str(_one_episode_set(p, damaged=True)), "--tasks", "reach-v3"],
    ),
    Case(
        "collect-held-out-flag-not-a-bool",
        names=("held_out", "got 'yes'"),
        call=lambda p: _collect_demos(p, held_out="yes"),
    ),
]


def _without_heldout(p: Paths) -> Path:
    """A private copy of the tiny run (64 px training demonstrations) without its held-out set."""
    run = p.copy()
    shutil.rmtree(run / "heldout")
    return run


def _without_heldout_features(p: Paths) -> Path:
    """A private copy of the tiny run whose held-out set was collected but never encoded."""
    run = p.copy()
    shutil.rmtree(run / "heldout" / "features")
    return run


def _collect_demos(p: Paths, **kwargs):
    from eva_lab.data.collect import collect_demos

    return collect_demos(p.tmp / "new", tasks=("reach-v3",), episodes_per_task=1, **kwargs)


def _one_episode_set(p: Paths, damaged: bool = False) -> Path:
    """A run folder whose ``demos.h5`` holds one synthetic reach-v3 episode (its actions deleted if ``damaged``)."""
    import h5py

    from eva_lab.data.demos import DemoWriter
    from tests.test_demos import make_demo

    run = p.tmp / "set"
    run.mkdir()
    with DemoWriter(run / "demos.h5") as writer:
        writer.add(make_demo(0))
    if damaged:
        with h5py.File(run / "demos.h5", "a") as f:
            del f["data/demo_0/actions"]
    return run
