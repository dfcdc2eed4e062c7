"""Closed-loop evaluation episodes with receding-horizon execution (paper Sec. 3.6, Alg. 2).

An episode is the decision loop (:class:`eva_lab.loop.DecisionLoop`, docs/architecture.md "The
decision loop") run from a held-out start until it finishes: each decision produces an H-step
chunk; the first K actions (clipped to the environment's action bounds) are executed, the next
observation o_{t+K} is taken and the agent decides again, until the task succeeds or the
episode reaches its time limit. K = 1 is step-wise closed-loop control; K = H executes whole
chunks.

Pairing (docs/architecture.md, "Measurement rules"). Episode i of task T starts from the held-out seed
``eval_seed(i, split)`` (never used by a demonstration; ``split`` is ``test`` for reported
results and ``validation`` for choosing settings), and the flow noise of decision j is drawn
from a generator seeded by :func:`noise_seed` (T, seed, j). A Stage 2 (``mode="proposal"``) and a
Stage 3 (``mode="refined"``) evaluation therefore see the same starts and, decision for
decision, the same initial noise; they differ only in what the model does with it.

Episodes can run in worker processes (``workers > 1``); each worker builds its own agent and
environments. Every episode, in a worker or in-process, runs with one torch thread, so
per-episode results do not depend on ``workers``.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.data.workers import init_rollout_worker, process_pool
from eva_lab.envs import SPLITS, Env, eval_seed
from eva_lab.futures import FutureReferences
from eva_lab.loop import (
    MODES,
    Agent,
    DecisionEvent,
    DecisionLoop,
    DecisionSettings,
    decision_noise,
    noise_seed,
)
from eva_lab.validate import choice, flag, non_negative_int, positive_int

__all__ = [
    "MODES",
    "Agent",
    "DecisionEvent",
    "EpisodeResult",
    "Observer",
    "RolloutSettings",
    "decision_noise",
    "episode_plan",
    "noise_seed",
    "run_episode",
    "run_episodes",
    "single_thread",
    "task_episodes",
]


@dataclass(frozen=True)
class RolloutSettings(DecisionSettings):
    """Everything that changes an evaluation's outcome besides the agent and the start.

    The decision loop's settings (:class:`eva_lab.loop.DecisionSettings`: ``mode``, ``execute``
    K, ``steps`` S, ``rounds``, ``max_steps``, ``refine``) plus ``split``, which picks the seeded
    starts (``test`` or ``validation``, :func:`eva_lab.envs.eval_seed`), and ``trace``, which keeps
    a per-decision record (time step, latency, executed actions) in each :class:`EpisodeResult`.
    """

    split: str = "test"
    trace: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        choice("split", self.split, SPLITS)
        flag("trace", self.trace)


def check_settings(settings: object) -> RolloutSettings:
    """``settings`` if it is a :class:`RolloutSettings` (a loop's bare ``DecisionSettings`` has no split)."""
    if not isinstance(settings, RolloutSettings):
        raise ValueError(f"settings must be a RolloutSettings (the loop's settings plus the split), got {settings!r}")
    return settings


@dataclass
class EpisodeResult:
    """One evaluated episode.

    ``latency_ms`` holds every decision's wall time (encode + model), ``phase_ms`` every
    decision's time per phase as the agent reports it (``encode``, ``current``, ``proposal``,
    ...); ``wall_s`` runs from the reset to the last step. ``refinement`` holds every decision's
    ||a_refined - a_proposal||_2 and ``change`` (under a substituted future, ``settings.future``)
    its ||a_refined - a_default||_2 against the refinement from the imagination, both in normalised
    action units (``eva_lab.futures.refinement_size``); empty when no refiner ran.
    """

    task: str
    episode: int
    seed: int
    success: bool
    steps: int
    decisions: int
    latency_ms: list[float]
    phase_ms: dict[str, list[float]]
    wall_s: float
    trace: list[dict] | None = None
    refinement: list[float] = field(default_factory=list)
    change: list[float] = field(default_factory=list)

    @property
    def median_latency_ms(self) -> float:
        return statistics.median(self.latency_ms) if self.latency_ms else math.nan

    def to_dict(self) -> dict:
        data = asdict(self)
        data["latency_ms"] = [round(ms, 3) for ms in self.latency_ms]
        data["phase_ms"] = {phase: [round(ms, 3) for ms in values] for phase, values in self.phase_ms.items()}
        data["refinement"] = [round(v, 5) for v in self.refinement]
        data["change"] = [round(v, 5) for v in self.change]
        data["median_latency_ms"] = round(self.median_latency_ms, 3)
        if self.trace is None:
            del data["trace"]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> EpisodeResult:
        """The inverse of :meth:`to_dict` (derived fields dropped)."""
        return cls(**{k: v for k, v in data.items() if k != "median_latency_ms"})


Observer = Callable[[DecisionEvent], None]


@contextmanager
def single_thread() -> Iterator[None]:
    """One torch intra-op thread inside the block (results then match the worker processes')."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass
class _EpisodeLog:
    """Latencies, per-phase timings and (optionally) the trace of one episode's decisions."""

    trace: list[dict] | None
    latencies: list[float] = field(default_factory=list)
    phases: dict[str, list[float]] = field(default_factory=dict)
    refinement: list[float] = field(default_factory=list)
    change: list[float] = field(default_factory=list)

    def add(self, event: DecisionEvent) -> None:
        self.latencies.append(event.latency_ms)
        size = getattr(event.decision, "refinement_size", None)
        change = getattr(event.decision, "substitution_change", None)
        if size is not None:
            self.refinement.append(size)
        if change is not None:
            self.change.append(change)
        for phase, ms in event.decision.timings_ms.items():
            self.phases.setdefault(phase, []).append(float(ms))
        if self.trace is not None:
            self.trace.append(
                {
                    "t": event.t,
                    "latency_ms": round(event.latency_ms, 3),
                    "executed": event.executed.tolist(),
                    "success": bool(event.success),
                }
            )


def frames_every(render_frames: bool | int | None, observer: Observer | None) -> int:
    """Steps between the frames an episode renders besides those its decisions read (0: none of them).

    ``render_frames``: True (every step, 1), False (0), an integer N >= 0 (step t with t % N == 0), or
    None (every step for an ``observer``, else none)."""
    if render_frames is None:
        return int(observer is not None)
    if isinstance(render_frames, (bool, np.bool_)):
        return int(render_frames)
    return non_negative_int("render_frames", render_frames)


def run_episode(
    agent: Agent,
    env: Env,
    index: int,
    settings: RolloutSettings,
    observer: Observer | None = None,
    references: FutureReferences | None = None,
    query_oracle: bool = False,
    render_frames: bool | int | None = None,
) -> EpisodeResult:
    """Episode ``index`` of ``env.task``: the decision loop from ``eval_seed(index, split)`` until it finishes.

    Images are rendered only where the next decision reads them, or on every step for an
    ``observer`` (which sees every :class:`DecisionEvent`) unless ``render_frames`` says otherwise
    (:func:`frames_every`: False for an observer that reads only the decision frames, N for every
    N-th step). ``references`` and ``query_oracle`` go
    to the :class:`~eva_lab.loop.DecisionLoop` (the ``mean``/``shuffled`` futures; every decision's
    true consequence for the observer).
    """
    check_settings(settings)
    loop = DecisionLoop(
        agent,
        env,
        settings,
        render_every_step=(every := frames_every(render_frames, observer)) > 0,
        render_stride=max(every, 1),
        references=references,
        query_oracle=query_oracle,
    )
    seed = eval_seed(index, settings.split)
    log = _EpisodeLog(trace=[] if settings.trace else None)
    start = time.perf_counter()
    loop.reset(seed)
    while not loop.finished:
        event = loop.step()
        log.add(event)
        if observer is not None:
            observer(event)
    return EpisodeResult(
        task=env.task,
        episode=index,
        seed=seed,
        success=bool(loop.success),
        steps=loop.t,
        decisions=len(log.latencies),
        latency_ms=log.latencies,
        phase_ms=log.phases,
        wall_s=time.perf_counter() - start,
        trace=log.trace,
        refinement=log.refinement,
        change=log.change,
    )


def task_episodes(
    agent: Agent,
    env_factory: Callable[[str], Env],
    task: str,
    indices: Sequence[int],
    settings: RolloutSettings,
    observer: Observer | None = None,
    references: FutureReferences | None = None,
    query_oracle: bool = False,
    render_frames: bool | int | None = None,
) -> Iterator[EpisodeResult]:
    """Episodes ``indices`` of ``task``, yielded one by one from one environment closed afterwards."""
    env = env_factory(task)
    try:
        for index in indices:
            yield run_episode(agent, env, index, settings, observer, references, query_oracle, render_frames)
    finally:
        env.close()


_WORKER: dict[str, Any] = {}


def _init_worker(
    agent_factory: Callable[[], Agent],
    env_factory: Callable[[str], Env],
    settings: RolloutSettings,
    references: FutureReferences | None,
) -> None:
    init_rollout_worker()
    torch.set_num_threads(1)
    _WORKER.update(agent=agent_factory(), env_factory=env_factory, settings=settings, references=references)


def _worker_job(task: str, indices: Sequence[int]) -> list[EpisodeResult]:
    worker = _WORKER
    return list(
        task_episodes(
            worker["agent"], worker["env_factory"], task, indices, worker["settings"], references=worker["references"]
        )
    )


def episode_plan(tasks: Sequence[str], episodes_per_task: int) -> list[tuple[str, int]]:
    """``(task, i)`` for episodes ``i = 0 .. episodes_per_task - 1`` of every task, task-major."""
    if not tasks:
        raise ValueError("tasks must name at least one task to evaluate")
    positive_int("episodes_per_task", episodes_per_task)
    return [(task, index) for task in tasks for index in range(episodes_per_task)]


def _chunks(plan: Sequence[tuple[str, int]], workers: int) -> list[tuple[str, list[int]]]:
    """Runs of the same task, each split into up to ``workers`` contiguous chunks (one env per chunk)."""
    chunks = []
    for task, group in itertools.groupby(plan, key=lambda item: item[0]):
        indices = [index for _, index in group]
        size = max(1, math.ceil(len(indices) / workers))
        chunks += [(task, indices[lo : lo + size]) for lo in range(0, len(indices), size)]
    return chunks


Record = Callable[[int, list[EpisodeResult]], None]
"""Receives the results of chunk ``position`` of the plan as they finish."""


def _run_in_process(
    chunks: list[tuple[str, list[int]]],
    settings: RolloutSettings,
    agent_factory: Callable[[], Agent],
    env_factory: Callable[[str], Env],
    observer: Observer | None,
    record: Record,
    references: FutureReferences | None,
    watch: tuple[bool, bool | int | None],
) -> None:
    with single_thread():
        agent = agent_factory()
        for position, (task, indices) in enumerate(chunks):
            episodes = task_episodes(agent, env_factory, task, indices, settings, observer, references, *watch)
            for result in episodes:
                record(position, [result])


def _run_in_workers(
    chunks: list[tuple[str, list[int]]],
    settings: RolloutSettings,
    agent_factory: Callable[[], Agent],
    env_factory: Callable[[str], Env],
    workers: int,
    record: Record,
    references: FutureReferences | None,
) -> None:
    context = multiprocessing.get_context("spawn")
    initargs = (agent_factory, env_factory, settings, references)
    with process_pool(workers, context, _init_worker, initargs) as pool:
        futures = {pool.submit(_worker_job, task, indices): position for position, (task, indices) in enumerate(chunks)}
        for future in as_completed(futures):
            record(futures[future], future.result())


def run_episodes(
    plan: Sequence[tuple[str, int]],
    settings: RolloutSettings,
    agent_factory: Callable[[], Agent],
    env_factory: Callable[[str], Env],
    workers: int = 1,
    observer: Observer | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
    progress: bool = True,
    references: FutureReferences | None = None,
    query_oracle: bool = False,
    render_frames: bool | int | None = None,
) -> list[EpisodeResult]:
    """Run the ``(task, episode index)`` pairs of ``plan`` (see :func:`episode_plan`), in plan order.

    ``agent_factory()`` builds the agent and ``env_factory(task)`` an environment; with
    ``workers > 1`` both must be picklable (e.g. ``functools.partial``) and run in each of the
    ``workers`` spawned processes. ``on_result`` is called in this process as episodes finish
    (to save partial work); ``observer`` sees every decision and needs ``workers == 1``, as does
    ``query_oracle`` (every decision's true consequence for the observer, :class:`~eva_lab.loop.DecisionLoop`);
    ``references`` are the ``mean``/``shuffled`` futures (``eva_lab.futures.reference_futures``);
    ``render_frames=False`` spares an observer that reads only decision frames the rendering of every step,
    ``render_frames=N`` renders every N-th (:func:`frames_every`).
    """
    check_settings(settings)
    positive_int("workers", workers)
    if (observer is not None or query_oracle) and workers > 1:
        raise ValueError(f"an observer sees decisions in this process only; use workers=1, not {workers}")
    if not plan:
        return []
    chunks = _chunks(plan, workers)
    finished: dict[int, list[EpisodeResult]] = {}
    label = f"eval {settings.mode}" + (f" ({workers} workers)" if workers > 1 else "")
    with tqdm(total=len(plan), desc=label, unit="episode", disable=not progress) as bar:

        def record(position: int, results: list[EpisodeResult]) -> None:
            finished.setdefault(position, []).extend(results)
            for result in results:
                if on_result is not None:
                    on_result(result)
                bar.update(1)

        if workers == 1:
            watch = (query_oracle, render_frames)
            _run_in_process(chunks, settings, agent_factory, env_factory, observer, record, references, watch)
        else:
            _run_in_workers(chunks, settings, agent_factory, env_factory, workers, record, references)
    return [result for position in range(len(chunks)) for result in finished.get(position, [])]
