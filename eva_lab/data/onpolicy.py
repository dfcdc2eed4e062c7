"""On-policy correction data: a checkpoint's closed-loop episodes, labelled by the scripted expert.

Beyond the paper: Stage 3 learns from Stage 2 proposals on demonstration frames, but in closed loop
the robot reaches states no demonstration contains. Meta-World's scripted experts can label any
state, so ``eva-lab collect --run RUN --on-policy stage3`` rolls the run's checkpoint out and records
the expert's chunk at every state it decides in.

The mixture (DAgger's rule, drawn per decision of the one decision loop) is
:mod:`eva_lab.data.onpolicy_mixing`; the checked request :mod:`eva_lab.data.onpolicy_plan`; rolling the
episodes out, in this process or in workers, :mod:`eva_lab.data.onpolicy_pool`.

Seeds: episode i of a task starts from ``onpolicy_seed(seed + i)``, in ``[ONPOLICY_SEED_OFFSET,
HELDOUT_SEED_OFFSET)``: inside the training range, disjoint from the training demonstrations, the
held-out set and every evaluation start (test and validation). Every episode is kept, failures too:
the states where the policy fails are the ones a refiner must learn to correct, so nothing is retried.

Storage: ``RUN/onpolicy/demos.h5`` (:attr:`eva_lab.run.RunDir.onpolicy`) in the demonstration layout
(:mod:`eva_lab.data.demos`), as ``collect`` stores demonstrations: T frames and T actions, frame t the
observation (both views at the run's resolution, MuJoCo state, ee_pos) that a_t was chosen from,
``actions`` the actions actually executed (clipped), so (o_t, a_t, o_{t+1}) are real transitions, and
``dones`` True on the last step; the observation after the last action is not stored. The episode's
:class:`~eva_lab.data.labels.DecisionLabels` hold each decision's frame t, the expert's chunk there
and whether it was executed; ``success`` says whether the mixed rollout succeeded. File attributes:
``source="on-policy"``, the checkpoint and its tensor hash, beta, seed, K, the time limit and the
resolution; resuming under other values is refused. Each finished episode is committed at once
(:class:`~eva_lab.data.demos.DemoWriter`, per (task, seed)) and merged when the collection ends, so an
interrupted collection resumes and ends with the episodes of an uninterrupted one. ``eva-lab encode``
then encodes the folder (``RUN/onpolicy/features/``) and :func:`eva_lab.data.episodes.load_episodes`
reads it with its labels.

:func:`collect_onpolicy` is the library function (it writes ``RUN/onpolicy/collect.json`` and returns
the :class:`OnPolicySummary`, printing nothing); ``eva-lab collect --on-policy`` is the command over it.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from eva_lab.data.demos import Demo, DemoFile, DemoWriter
from eva_lab.data.onpolicy_plan import SOURCE, check_numbers, plan_onpolicy
from eva_lab.data.onpolicy_pool import roll_all
from eva_lab.envs.base import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET, onpolicy_seed
from eva_lab.run import RunDir, atomic_write_json
from eva_lab.stats.rates import SuccessRate


# -- the summary -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class OnPolicyTask:
    """What ``RUN/onpolicy/demos.h5`` holds for one task (this call and earlier ones).

    ``success`` is the mixed rollouts' success (n, rate, Wilson interval; a mixture of policy and
    expert, not the policy's own success rate); ``expert_fraction`` the share of decisions that executed
    the expert's chunk; ``seconds`` this call's rollout wall time for the task.
    """

    episodes: int
    success: dict[str, Any]
    decisions: int
    expert_decisions: int
    expert_fraction: float
    steps: int
    seconds: float


@dataclass(frozen=True)
class OnPolicySummary:
    """The result of :func:`collect_onpolicy`; :meth:`to_dict` is the content of ``RUN/onpolicy/collect.json``."""

    per_task: dict[str, OnPolicyTask]
    episodes: int
    successes: int
    decisions: int
    expert_fraction: float
    steps: int
    source: str
    checkpoint: str
    checkpoint_sha256: str | None
    checkpoint_step: int | None
    mode: str
    beta: float
    execute: int
    max_steps: int | None
    episodes_per_task: int
    seed: int
    seeds: str
    workers: int
    new_episodes: int
    wall_seconds: float
    file_size_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _task_summary(demos: list[Demo], seconds: float) -> OnPolicyTask:
    decisions = sum(len(demo.labels) for demo in demos)
    expert = sum(int(demo.labels.executed_expert.sum()) for demo in demos)
    return OnPolicyTask(
        episodes=len(demos),
        success=SuccessRate.of([demo.success for demo in demos]).to_dict(),
        decisions=decisions,
        expert_decisions=expert,
        expert_fraction=round(expert / decisions, 4),
        steps=sum(demo.length for demo in demos),
        seconds=round(seconds, 2),
    )


def _stored(path: Path, tasks: list[str]) -> dict[str, list[Demo]]:
    """The stored episodes of each task (without images)."""
    stored: dict[str, list[Demo]] = {task: [] for task in tasks}
    with DemoFile(path) as demos:
        for key in demos.keys():
            demo = demos.read(key, images=False)
            stored.setdefault(demo.task, []).append(demo)
    return stored


def _seeds_text(seed: int) -> str:
    return (
        f"on-policy: episode i of each task starts from onpolicy_seed(seed + i) = {ONPOLICY_SEED_OFFSET} + {seed} + i, "
        f"in [{ONPOLICY_SEED_OFFSET}, {HELDOUT_SEED_OFFSET}): disjoint from the training demonstrations "
        f"[0, {ONPOLICY_SEED_OFFSET}), the held-out set [{HELDOUT_SEED_OFFSET}, {EVAL_SEED_OFFSET}) and the "
        f"evaluation starts ({EVAL_SEED_OFFSET} and above)"
    )


def collect_onpolicy(
    run: Path,
    checkpoint: str,
    episodes_per_task: int = 20,
    beta: float = 0.5,
    seed: int = 0,
    max_steps: int | None = None,
    execute: int = 8,
    workers: int = 1,
    progress: bool = True,
) -> OnPolicySummary:
    """Roll out ``checkpoint`` of ``run`` with DAgger's mixture into ``RUN/onpolicy/`` (module docstring); resumable.

    Every argument is checked before any file is written. Episode i of every task of the run's
    demonstrations starts from ``onpolicy_seed(seed + i)``, i < ``episodes_per_task``; those already
    stored are kept. ``beta`` is the probability that a decision executes the expert's chunk, ``execute``
    K, ``max_steps`` the time limit (None: the task's own), ``workers`` parallel processes. Writes
    ``RUN/onpolicy/demos.h5`` and ``collect.json``; returns the summary of everything stored; prints nothing.
    """
    check_numbers(episodes_per_task, beta, seed, max_steps, execute, workers)
    plan = plan_onpolicy(Path(run), checkpoint, episodes_per_task, beta, seed, max_steps, execute)
    target = RunDir(run).onpolicy
    writer = DemoWriter(target.demos, attrs=plan.attrs)  # reads (and checks) what is there, creates nothing
    wanted = [(task, onpolicy_seed(seed + i)) for task in plan.tasks for i in range(episodes_per_task)]
    jobs = [job for job in wanted if job not in writer.done]
    started = time.perf_counter()
    seconds = roll_all(jobs, plan.spec, workers, writer, progress)
    # Only a collection that ran to its end merges; an interrupted one leaves its episodes in demos.h5.parts/.
    path = writer.close()
    stored = _stored(path, plan.tasks)
    per_task = {task: _task_summary(demos, seconds.get(task, 0.0)) for task, demos in stored.items()}
    decisions = sum(p.decisions for p in per_task.values())
    summary = OnPolicySummary(
        per_task=per_task,
        episodes=sum(p.episodes for p in per_task.values()),
        successes=sum(p.success["successes"] for p in per_task.values()),
        decisions=decisions,
        expert_fraction=round(sum(p.expert_decisions for p in per_task.values()) / decisions, 4),
        steps=sum(p.steps for p in per_task.values()),
        source=SOURCE,
        checkpoint=plan.spec.checkpoint,
        checkpoint_sha256=plan.sidecar.get("tensors_sha256"),
        checkpoint_step=plan.sidecar.get("metadata", {}).get("step"),
        mode=plan.spec.settings.mode,
        beta=float(beta),
        execute=execute,
        max_steps=max_steps,
        episodes_per_task=episodes_per_task,
        seed=seed,
        seeds=_seeds_text(seed),
        workers=workers,
        new_episodes=len(jobs),
        wall_seconds=round(time.perf_counter() - started, 2),
        file_size_bytes=path.stat().st_size,
    )
    atomic_write_json(target.collect_summary, summary.to_dict())
    return summary
