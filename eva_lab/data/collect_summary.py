"""What ``collect.json`` says about a demonstration set: the per-task counts over everything stored, each
call's work (steps, seconds, speeds) and the formula of its seeds.

:class:`CollectSummary` is the result of :func:`eva_lab.data.collect.collect_demos`; its
:meth:`~CollectSummary.to_dict` is the content of ``collect.json``, whose ``calls`` keep every call's work.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eva_lab.data.collect_pool import Tally
from eva_lab.data.collect_request import libero_backend
from eva_lab.data.demos import DemoFile
from eva_lab.envs.base import DEMO_SEED_OFFSET, EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET
from eva_lab.run import read_json


@dataclass(frozen=True)
class TaskSummary:
    """What ``demos.h5`` holds for one task (this call and earlier ones)."""

    episodes: int
    failures: int
    attempts: int
    expert_success_rate: float | None
    steps: int
    mean_length: float | None


@dataclass(frozen=True)
class CallStats:
    """The work of one :func:`collect_demos` call: environment steps, seconds and speeds."""

    steps: int
    rollout_seconds: float
    rollout_cpu_seconds: float
    wall_seconds: float
    steps_per_min_per_core: float | None
    steps_per_min_per_worker_wall: float | None
    steps_per_min_wall: float | None
    cpu_count: int | None


@dataclass(frozen=True)
class CollectSummary:
    """The result of :func:`collect_demos`; :meth:`to_dict` is the content of ``collect.json``."""

    per_task: dict[str, TaskSummary]
    episodes: int
    steps: int
    expert_success_rate: float | None
    complete: bool
    """Every task has its wanted episodes: ``episodes_per_task``, or its own count in ``task_episodes``."""
    settings: dict[str, Any]
    suite: str | None
    episodes_per_task: int
    task_episodes: dict[str, int]
    """The tasks collected to another count than ``episodes_per_task`` (``collect --task-episodes``), and it."""
    workers: int
    seeds: str
    this_call: CallStats
    calls: list[dict[str, Any]]
    """The ``this_call`` of every call into this set, oldest first (this one last)."""
    file_size_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def libero_starts(perturbation: str) -> str:
    """What a LIBERO seed starts from (appended to the summary's ``seeds``)."""
    if perturbation.startswith("layout"):
        return (
            f"; LIBERO: seed s starts from init state s % {libero_backend().INIT_STATES} of a LIBERO-PRO position "
            f"variant drawn for s under {perturbation}, so two seeds {libero_backend().INIT_STATES} apart that draw "
            "the same variant share a start, as can a seed and an evaluation episode of the same init state: "
            f"keep s % {libero_backend().INIT_STATES} at or above the evaluation's episodes per task to keep its "
            "starts out of this set"
        )
    if perturbation:
        return (
            f"; LIBERO: seed s starts from the benchmark's init state s % {libero_backend().INIT_STATES} under "
            f"{perturbation} drawn for s, so every seed is a fresh start, none an evaluation start"
        )
    return (
        f"; LIBERO: seed s starts from the benchmark's init state s % {libero_backend().INIT_STATES}, as the "
        "evaluation does (its k-th episode is init state k): evaluate with fewer episodes per task than --seed to keep "
        "its starts out of this set"
    )


def seeds_text(seed: int, held_out: bool) -> str:
    """The summary's ``seeds``: the formula of this set's seeds and the ranges it stays clear of."""
    if held_out:
        return (
            f"held-out set: heldout_seed(seed + k) = {HELDOUT_SEED_OFFSET} + {seed} + k, in "
            f"[{HELDOUT_SEED_OFFSET}, {EVAL_SEED_OFFSET}): disjoint from the training demonstrations "
            f"[{DEMO_SEED_OFFSET}, {ONPOLICY_SEED_OFFSET}), the on-policy episodes [{ONPOLICY_SEED_OFFSET}, "
            f"{HELDOUT_SEED_OFFSET}) and the evaluation starts ({EVAL_SEED_OFFSET} and above)"
        )
    return (
        f"demo_seed(seed + k) = {DEMO_SEED_OFFSET} + {seed} + k, in [{DEMO_SEED_OFFSET}, {ONPOLICY_SEED_OFFSET}); "
        f"on-policy seeds start at {ONPOLICY_SEED_OFFSET}, held-out seeds at {HELDOUT_SEED_OFFSET}, evaluation "
        f"seeds at {EVAL_SEED_OFFSET}"
    )


def earlier_calls(path: Path) -> list[dict[str, Any]]:
    """The ``calls`` of the previous ``collect.json`` (its ``this_call`` for one written before calls were kept).

    A missing or unreadable file has none: ``collect.json`` is rewritten from ``demos.h5`` either way."""
    try:
        data = read_json(path, "collect summary")
    except (OSError, ValueError):
        return []
    if not isinstance(data, dict):
        return []
    calls = data.get("calls", [data["this_call"]] if isinstance(data.get("this_call"), dict) else [])
    return [call for call in calls if isinstance(call, dict)] if isinstance(calls, list) else []


def per_task_summary(path: Path, names: list[str], failed: set[tuple[str, int]]) -> dict[str, TaskSummary]:
    """Per-task counts over everything stored in ``path`` (this call and earlier ones)."""
    with DemoFile(path) as demos:
        lengths: dict[str, list[int]] = {task: [] for task in names}
        for key in demos.keys():
            demo = demos.read(key, images=False)
            lengths.setdefault(demo.task, []).append(demo.length)
    per_task: dict[str, TaskSummary] = {}
    for task in names:
        failures = sum(1 for t, _ in failed if t == task)
        kept = len(lengths[task])
        attempts = kept + failures
        per_task[task] = TaskSummary(
            episodes=kept,
            failures=failures,
            attempts=attempts,
            expert_success_rate=round(kept / attempts, 4) if attempts else None,
            steps=int(sum(lengths[task])),
            mean_length=round(float(np.mean(lengths[task])), 1) if kept else None,
        )
    return per_task


def totals(per_task: dict[str, TaskSummary], wanted: dict[str, int]) -> dict[str, Any]:
    """Episodes, steps, expert success rate and completeness (every task has its ``wanted`` episodes)."""
    attempts = sum(p.attempts for p in per_task.values())
    episodes = sum(p.episodes for p in per_task.values())
    return {
        "episodes": episodes,
        "steps": sum(p.steps for p in per_task.values()),
        "expert_success_rate": round(episodes / attempts, 4) if attempts else None,
        "complete": all(per_task[task].episodes >= count for task, count in wanted.items()),
    }


def call_stats(tally: Tally, wall: float) -> CallStats:
    steps, rollout, cpu = tally.steps, tally.rollout_seconds, tally.cpu_seconds
    return CallStats(
        steps=steps,
        rollout_seconds=round(rollout, 2),
        rollout_cpu_seconds=round(cpu, 2),
        wall_seconds=round(wall, 2),
        steps_per_min_per_core=round(60 * steps / cpu, 1) if cpu else None,
        steps_per_min_per_worker_wall=round(60 * steps / rollout, 1) if rollout else None,
        steps_per_min_wall=round(60 * steps / wall, 1) if steps else None,
        cpu_count=os.cpu_count(),
    )
