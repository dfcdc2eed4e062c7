"""The checked request of an on-policy collection: its numbers, the run's checkpoint and tasks, the
rollout spec every (worker) process rolls by, and the attributes of ``RUN/onpolicy/demos.h5``.

Everything is checked before any file is written (``ValueError`` naming the value and what was expected);
:mod:`eva_lab.data.onpolicy` collects with the plan.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eva_lab.agent import policy_sidecar
from eva_lab.data.workers import check_workers
from eva_lab.envs.base import HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET
from eva_lab.envs.metaworld_env import TASKS
from eva_lab.eval.evaluate import checkpoint_name, demo_summary
from eva_lab.loop import DecisionSettings
from eva_lab.run import RunDir
from eva_lab.train.load import check_against_run
from eva_lab.validate import non_negative_int, optional_positive_int, positive_int, probability

SOURCE = "on-policy"
"""``source`` attribute of an on-policy ``demos.h5``."""

MODE_OF_STAGE = {2: "proposal", 3: "refined"}
"""The chunk a checkpoint of each stage executes: Stage 2 its proposal, Stage 3 its refinement."""


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a (worker) process needs to roll on-policy episodes; picklable."""

    run: Path
    checkpoint: str
    settings: DecisionSettings
    beta: float
    resolution: int


@dataclass(frozen=True)
class OnPolicyPlan:
    """A checked request: the rollout spec, the run's tasks, the checkpoint's sidecar and the file attributes."""

    spec: RolloutSpec
    tasks: list[str]
    sidecar: dict[str, Any]
    attrs: dict[str, Any]


def check_numbers(
    episodes_per_task: int, beta: float, seed: int, max_steps: int | None, execute: int, workers: int
) -> None:
    """Counts, the mixing probability, workers, and the on-policy seeds' room below the held-out seeds."""
    positive_int("episodes_per_task", episodes_per_task)
    probability("beta", beta)
    non_negative_int("seed", seed)
    optional_positive_int("max_steps", max_steps, "the task's own time limit")
    positive_int("execute", execute)
    check_workers(workers)
    room = HELDOUT_SEED_OFFSET - ONPOLICY_SEED_OFFSET
    if seed + episodes_per_task > room:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs on-policy seeds up to "
            f"{ONPOLICY_SEED_OFFSET + seed + episodes_per_task - 1}, but the held-out seeds start at "
            f"HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET}; use fewer episodes or a smaller seed"
        )


def _checkpoint(rundir: RunDir, checkpoint: str) -> tuple[str, dict[str, Any], int]:
    """The checkpoint's canonical name, verified sidecar (matching the run's config) and stage (2 or 3)."""
    name = checkpoint_name(checkpoint, "on_policy")
    sidecar = policy_sidecar(rundir.root, name)
    if rundir.has_config():
        check_against_run(rundir.checkpoint(name), sidecar, rundir.config())
    return name, sidecar, int(sidecar["metadata"]["stage"])


def _run_tasks(rundir: RunDir) -> tuple[list[str], int]:
    """The tasks of the run's demonstrations and their resolution; every task must have a scripted expert."""
    tasks, resolution, _ = demo_summary(rundir)
    if not tasks or resolution is None:
        raise ValueError(f"{rundir.demos} holds no demonstrations; collect them first (`eva-lab collect --run ...`)")
    unlabelled = [task for task in tasks if task not in TASKS]
    if unlabelled:
        raise ValueError(
            f"tasks {unlabelled} of {rundir.demos} have no scripted expert to label their states; on-policy "
            "collection needs Meta-World tasks"
        )
    return tasks, resolution


def plan_onpolicy(
    run: Path, checkpoint: str, episodes_per_task: int, beta: float, seed: int, max_steps: int | None, execute: int
) -> OnPolicyPlan:
    """Check the run, its demonstrations and the checkpoint (nothing is written); ``ValueError`` otherwise."""
    rundir = RunDir(run)
    if not rundir.root.is_dir():
        raise ValueError(
            f"run directory {rundir.root} does not exist; pass the --run folder that collect and train wrote"
        )
    if not rundir.demos.is_file():
        raise ValueError(
            f"{rundir.demos} does not exist: on-policy collection rolls out the run's own tasks; "
            f"collect demonstrations and train first (`eva-lab collect --run {rundir.root}`)"
        )
    name, sidecar, stage = _checkpoint(rundir, checkpoint)
    horizon = int(sidecar["config"]["action"]["horizon"])
    if execute > horizon:
        raise ValueError(f"execute K={execute} exceeds the chunk horizon H={horizon} of {name!r}; expected 1 <= K <= H")
    tasks, resolution = _run_tasks(rundir)
    settings = DecisionSettings(mode=MODE_OF_STAGE[stage], execute=execute, max_steps=max_steps)
    spec = RolloutSpec(rundir.root, name, settings, float(beta), resolution)
    attrs = {
        "source": SOURCE,
        "checkpoint": name,
        "checkpoint_sha256": str(sidecar.get("tensors_sha256", "")),
        "beta": float(beta),
        "seed": int(seed),
        "execute": int(execute),
        "max_steps": 0 if max_steps is None else int(max_steps),
        "resolution": resolution,
    }
    return OnPolicyPlan(spec, tasks, sidecar, attrs)
