"""The schedule of ``eva-lab collect``'s attempts: the seeds each task tries, and the worker pool that
rolls them out.

A task tries its seeds in order, always the smallest untried one, within its attempt budget
(:class:`SeedPlan`); :func:`run_attempts` keeps up to ``2 * workers`` attempts in flight, commits each
successful episode to the writer at once (the resume of :mod:`eva_lab.data.collect`) and replaces a
failed one by the task's next fresh seed.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import AbstractContextManager
from dataclasses import dataclass
from multiprocessing import get_context

from tqdm import tqdm

from eva_lab.data.demos import DemoWriter
from eva_lab.data.expert_rollout import Attempt, run_attempt
from eva_lab.data.workers import InlineExecutor, init_rollout_worker, process_pool


class SeedPlan:
    """The seeds each task tries, in order: ``seed_of(seed + k)`` for k = 0, 1, ... (see the module docstring)."""

    def __init__(
        self,
        names: list[str],
        writer: DemoWriter,
        seed: int,
        budget: Mapping[str, int],
        seed_of: Callable[[int], int],
    ) -> None:
        self.seed, self.budget, self.seed_of = seed, dict(budget), seed_of
        self.tried = {task: {s for t, s in writer.done | writer.failed if t == task} for task in names}
        self.next_index = {task: 0 for task in names}

    def fresh(self, task: str) -> int | None:
        """The smallest untried seed of ``task``, or None once its attempt budget is spent."""
        if len(self.tried[task]) >= self.budget[task]:
            return None
        while self.seed_of(self.seed + self.next_index[task]) in self.tried[task]:
            self.next_index[task] += 1
        chosen = self.seed_of(self.seed + self.next_index[task])
        self.tried[task].add(chosen)
        return chosen


def first_attempts(plan: SeedPlan, writer: DemoWriter, wanted: Mapping[str, int]) -> deque[tuple[str, int]]:
    """(task, seed) of the attempts still missing for ``wanted`` episodes of each task, task by task."""
    kept = {task: sum(1 for t, _ in writer.done if t == task) for task in wanted}
    queue: deque[tuple[str, int]] = deque()
    for task, count in wanted.items():
        for _ in range(max(0, count - kept[task])):
            chosen = plan.fresh(task)
            if chosen is not None:
                queue.append((task, chosen))
    return queue


@dataclass
class Tally:
    """Environment steps and rollout seconds (wall, CPU) of this call's attempts."""

    steps: int = 0
    rollout_seconds: float = 0.0
    cpu_seconds: float = 0.0

    def add(self, attempt: Attempt) -> None:
        self.steps += attempt.demo.length
        self.rollout_seconds += attempt.seconds
        self.cpu_seconds += attempt.cpu_seconds


def _pool(workers: int) -> AbstractContextManager[Executor]:
    if workers == 1:
        return InlineExecutor()
    return process_pool(workers, get_context("spawn"), init_rollout_worker)


def run_attempts(
    queue: deque[tuple[str, int]],
    plan: SeedPlan,
    writer: DemoWriter,
    workers: int,
    options: tuple[int, float, int, str],
) -> Tally:
    """Roll out every queued attempt (``options``: resolution, action noise, settle steps, perturbation).

    A successful episode is committed to ``writer`` at once; a failed one is recorded and
    replaced by the task's next fresh seed, ahead of the rest of the queue.
    """
    tally = Tally()
    with _pool(workers) as pool, tqdm(total=len(queue), desc="collect", unit="demo") as bar:
        in_flight: dict[Future, tuple[str, int]] = {}
        while queue or in_flight:
            while queue and len(in_flight) < 2 * workers - (workers == 1):
                task, chosen = queue.popleft()
                in_flight[pool.submit(run_attempt, task, chosen, *options)] = (task, chosen)
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                task, chosen = in_flight.pop(future)
                attempt = future.result()
                tally.add(attempt)
                if attempt.demo.success:
                    writer.add(attempt.demo)
                    bar.update(1)
                else:
                    writer.record_failure(task, chosen, attempt.demo.length)
                    retry = plan.fresh(task)
                    if retry is None:
                        bar.total -= 1
                    else:
                        queue.appendleft((task, retry))
                bar.set_postfix(steps_per_cpu_min=f"{60 * tally.steps / max(tally.cpu_seconds, 1e-9):.0f}", task=task)
    return tally
