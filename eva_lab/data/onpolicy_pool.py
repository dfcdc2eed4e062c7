"""Rolling on-policy episodes out: one agent per process, loaded once, and the environment of the current
task; in this process (one torch thread) or in spawned workers, each finished episode committed at once.

:func:`roll_all` is what :func:`eva_lab.data.onpolicy.collect_onpolicy` runs; each episode is
:func:`eva_lab.data.onpolicy_mixing.roll_episode` of the plan's :class:`~eva_lab.data.onpolicy_plan.RolloutSpec`.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context

import torch
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent
from eva_lab.data.demos import Demo, DemoWriter
from eva_lab.data.onpolicy_mixing import roll_episode
from eva_lab.data.onpolicy_plan import RolloutSpec
from eva_lab.data.workers import InlineExecutor, init_rollout_worker, process_pool
from eva_lab.envs.metaworld_env import MetaWorldEnv
from eva_lab.eval.rollout import single_thread


@dataclass
class _Rolled:
    """One finished episode and its wall seconds."""

    demo: Demo
    seconds: float


class _Roller:
    """One agent (loaded once) and the environment of the current task, rolling episodes one by one."""

    def __init__(self, spec: RolloutSpec) -> None:
        self.spec = spec
        self.agent = EvaAgent.from_run(spec.run, spec.checkpoint)
        self._env: MetaWorldEnv | None = None

    def _env_for(self, task: str) -> MetaWorldEnv:
        if self._env is None or self._env.task != task:
            self.close()
            self._env = MetaWorldEnv(task, resolution=self.spec.resolution, max_steps=self.spec.settings.max_steps)
        return self._env

    def roll(self, task: str, seed: int) -> _Rolled:
        start = time.perf_counter()
        demo = roll_episode(self.agent, self._env_for(task), seed, self.spec.settings, self.spec.beta)
        return _Rolled(demo, time.perf_counter() - start)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


_WORKER_ROLLER: list[_Roller] = []
"""A worker process's roller (built by :func:`_init_worker`)."""


def _init_worker(spec: RolloutSpec) -> None:
    init_rollout_worker()
    torch.set_num_threads(1)
    _WORKER_ROLLER.append(_Roller(spec))


def _roll_in_worker(task: str, seed: int) -> _Rolled:
    return _WORKER_ROLLER[0].roll(task, seed)


@contextmanager
def _rollers(spec: RolloutSpec, workers: int) -> Iterator[tuple[Executor, Callable[[str, int], _Rolled]]]:
    """An executor and the function it runs per episode: in this process (one torch thread) or in workers."""
    if workers == 1:
        with single_thread():
            roller = _Roller(spec)
            try:
                yield InlineExecutor(), roller.roll
            finally:
                roller.close()
        return
    context = get_context("spawn")
    with process_pool(workers, context, _init_worker, (spec,)) as pool:
        yield pool, _roll_in_worker


def roll_all(
    jobs: list[tuple[str, int]], spec: RolloutSpec, workers: int, writer: DemoWriter, progress: bool
) -> dict[str, float]:
    """Roll out every (task, seed) of ``jobs``, committing each episode as it finishes; rollout seconds per task."""
    seconds: dict[str, float] = {}
    if not jobs:
        return seconds
    queue = deque(jobs)
    with (
        _rollers(spec, workers) as (pool, roll),
        tqdm(total=len(jobs), desc="on-policy", unit="episode", disable=not progress) as bar,
    ):
        in_flight: dict[Future, str] = {}
        while queue or in_flight:
            while queue and len(in_flight) < 2 * workers - (workers == 1):
                task, seed = queue.popleft()
                in_flight[pool.submit(roll, task, seed)] = task
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                task = in_flight.pop(future)
                rolled = future.result()
                writer.add(rolled.demo)
                seconds[task] = seconds.get(task, 0.0) + rolled.seconds
                bar.update(1)
    return seconds
