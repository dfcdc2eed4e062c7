"""Bad inputs of ``eva-lab replicate`` and ``eva-lab plan``: every case fails before anything is trained or evaluated.

The settings (stage, seeds, compared variants, scale flags), a run that is missing or lacks a main
checkpoint, and a plan without a paired evaluation to measure the discordance from or with a target
that is not a positive difference.
"""

from __future__ import annotations

from pathlib import Path

from tests.bad_inputs import Case, Paths

SCALE = ("--episodes-per-task", "1", "--execute", "8", "--max-steps", "1", "--workers", "1")


def _replicate(p: Paths, *extra: str, run: Path | None = None) -> list[str]:
    return ["replicate", "--run", str(run or p.run), *SCALE, *extra]


def _without_stage2(p: Paths) -> list[str]:
    run = p.copy()
    for path in (run / "checkpoints").glob("stage2.*"):
        path.unlink()
    return _replicate(p, run=run)


CASES = [
    Case("replicate-stage-one", names=("stage", "(2, 3)", "got 1"), argv=lambda p: _replicate(p, "--stage", "1")),
    Case("replicate-seeds-zero", names=("seeds", "got 0"), argv=lambda p: _replicate(p, "--seeds", "0")),
    Case(
        "replicate-variant-with-a-seed",
        names=("'seed-2'", "must not name a seed"),
        argv=lambda p: _replicate(p, "--variants", "seed-2"),
    ),
    Case(
        "replicate-variant-unknown",
        names=("'bogus'", "Stage 3 variant token"),
        argv=lambda p: _replicate(p, "--variants", "bogus"),
    ),
    Case(
        "replicate-episodes-zero",
        names=("episodes_per_task", "got 0"),
        argv=lambda p: _replicate(p, "--episodes-per-task", "0"),
    ),
    Case(
        "replicate-run-missing",
        names=lambda p: (str(p.tmp / "nowhere"), "does not exist"),
        argv=lambda p: _replicate(p, run=p.tmp / "nowhere"),
    ),
    Case(
        "replicate-main-checkpoint-missing",
        names=lambda p: (str(p.tmp / "run" / "checkpoints" / "stage2.safetensors"), "eva-lab train", "--stage 2"),
        argv=_without_stage2,
    ),
    Case("plan-mde-zero", names=("mde", "got 0.0"), argv=lambda p: ["plan", "--run", str(p.run), "--mde", "0"]),
    Case(
        "plan-max-seeds-zero",
        names=("max_seeds", "got 0"),
        argv=lambda p: ["plan", "--run", str(p.run), "--max-seeds", "0"],
    ),
    Case(
        "plan-no-paired-evaluation",
        names=("no paired evaluation of stage3", "eva-lab demo"),
        argv=lambda p: ["plan", "--run", str(p.copy())],
    ),
]
