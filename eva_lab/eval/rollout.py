"""Closed-loop rollouts with receding-horizon execution (paper Sec. 3.6, Alg. 2).

Each decision produces an H-step chunk; the first K actions (clipped to the environment's
action bounds) are executed, the next observation o_{t+K} is taken and the agent decides
again, until the task succeeds or the episode reaches its time limit. K = 1 is step-wise
closed-loop control; K = H executes whole chunks.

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

import hashlib
import itertools
import math
import multiprocessing
import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.envs import SPLITS, Env, Observation, eval_seed

MODES = ("proposal", "refined")


class Agent(Protocol):
    """What a rollout needs from a policy (:class:`eva_lab.agent.EvaAgent` is one)."""

    @property
    def horizon(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def decide(
        self,
        observation: Observation,
        instruction: str,
        mode: str,
        steps: int | None,
        rounds: int,
        noise: torch.Tensor | None,
    ) -> Any:
        """A decision whose ``.actions`` is the raw ``(H, d_a)`` chunk and ``.timings_ms`` its phases."""


@dataclass(frozen=True)
class RolloutSettings:
    """Everything that changes a rollout's outcome besides the agent and the start.

    ``execute`` is K, the executed prefix of each chunk; ``steps`` the Euler steps S (None: the
    model's own); ``max_steps`` overrides the environment's time limit; ``split`` picks the
    seeded starts (``test`` or ``validation``, :func:`eva_lab.envs.eval_seed`); ``trace`` keeps a
    per-decision record (time step, latency, executed actions) in each :class:`EpisodeResult`.
    """

    mode: str = "refined"
    execute: int = 8
    steps: int | None = None
    rounds: int = 1
    max_steps: int | None = None
    split: str = "test"
    trace: bool = False

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        for name in ("execute", "rounds"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.steps is not None and (
            isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0
        ):
            raise ValueError(f"steps must be None (the model's own) or an integer >= 0, got {self.steps!r}")
        if self.max_steps is not None and (
            isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1
        ):
            raise ValueError(
                f"max_steps must be None (the environment's limit) or a positive integer, got {self.max_steps!r}"
            )
        if self.rounds > 1 and self.mode != "refined":
            raise ValueError(f"rounds={self.rounds} imagine-refine rounds need mode='refined', got mode={self.mode!r}")


@dataclass
class EpisodeResult:
    """One evaluated episode.

    ``latency_ms`` holds every decision's wall time (encode + model), ``phase_ms`` every
    decision's time per phase as the agent reports it (``encode``, ``current``, ``proposal``,
    ...); ``wall_s`` runs from the reset to the last step.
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

    @property
    def median_latency_ms(self) -> float:
        return statistics.median(self.latency_ms) if self.latency_ms else math.nan

    def to_dict(self) -> dict:
        data = asdict(self)
        data["latency_ms"] = [round(ms, 3) for ms in self.latency_ms]
        data["phase_ms"] = {phase: [round(ms, 3) for ms in values] for phase, values in self.phase_ms.items()}
        data["median_latency_ms"] = round(self.median_latency_ms, 3)
        if self.trace is None:
            del data["trace"]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> EpisodeResult:
        """The inverse of :meth:`to_dict` (derived fields dropped)."""
        return cls(**{k: v for k, v in data.items() if k != "median_latency_ms"})


@dataclass
class DecisionEvent:
    """What an in-process observer sees after each executed prefix (the dashboard's feed).

    ``observation`` is o_t the decision was made from; ``executed`` the k <= K clipped raw
    actions actually applied and ``observations`` o_{t+1}, ..., o_{t+k}. Compare an imagination
    with ``observations[-1]`` only for the chunk truncated to k (docs/architecture.md, "Horizon of an
    imagination").
    """

    task: str
    seed: int
    index: int
    t: int
    observation: Observation
    decision: Any
    noise: torch.Tensor
    executed: np.ndarray
    observations: list[Observation]
    success: bool


Observer = Callable[[DecisionEvent], None]


def noise_seed(task: str, seed: int, decision: int) -> int:
    """The generator seed of decision ``decision`` of the episode of ``task`` started from ``seed``.

    A stable hash (not Python's salted ``hash``), so every process and every mode agrees.
    """
    digest = hashlib.sha256(f"{task}|{seed}|{decision}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


def decision_noise(task: str, seed: int, decision: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The flow's initial sample x_1 ~ N(0, I) for one decision, ``(1, H, d_a)`` float32."""
    generator = torch.Generator().manual_seed(noise_seed(task, seed, decision))
    return torch.randn((1, horizon, action_dim), generator=generator)


@contextmanager
def single_thread() -> Iterator[None]:
    """One torch intra-op thread inside the block (results then match the worker processes')."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def run_episode(
    agent: Agent, env: Env, index: int, settings: RolloutSettings, observer: Observer | None = None
) -> EpisodeResult:
    """Episode ``index`` of ``env.task``: decide, execute the first K actions, re-plan, until done."""
    if settings.execute > agent.horizon:
        raise ValueError(
            f"execute K={settings.execute} exceeds the chunk horizon H={agent.horizon}; expected 1 <= K <= H"
        )
    seed = eval_seed(index, settings.split)
    limit = settings.max_steps if settings.max_steps is not None else env.max_steps
    low, high = env.action_bounds
    start = time.perf_counter()
    observation = env.reset(seed)
    t, success, done = 0, False, False
    latencies: list[float] = []
    phases: dict[str, list[float]] = {}
    trace: list[dict] | None = [] if settings.trace else None
    while not (success or done) and t < limit:
        noise = decision_noise(env.task, seed, len(latencies), agent.horizon, agent.action_dim)
        tic = time.perf_counter()
        decision = agent.decide(
            observation, env.instruction, mode=settings.mode, steps=settings.steps, rounds=settings.rounds, noise=noise
        )
        latencies.append((time.perf_counter() - tic) * 1000.0)
        for phase, ms in decision.timings_ms.items():
            phases.setdefault(phase, []).append(float(ms))
        chunk = np.clip(np.asarray(decision.actions)[: settings.execute], low, high)
        decided_at, decided_from, observed = t, observation, []
        for i, action in enumerate(chunk):
            # Render only where the next decision reads the images (an observer sees every frame).
            last = i == len(chunk) - 1 or t + 1 >= limit
            step = env.step(action, observe=observer is not None or last)
            success, done = step.success, step.done
            t += 1
            if step.observation is not None:
                observation = step.observation
                observed.append(observation)
            if success or done or t >= limit:
                break
        executed = chunk[: t - decided_at]
        if trace is not None:
            trace.append(
                {
                    "t": decided_at,
                    "latency_ms": round(latencies[-1], 3),
                    "executed": executed.tolist(),
                    "success": bool(success),
                }
            )
        if observer is not None:
            observer(
                DecisionEvent(
                    env.task,
                    seed,
                    len(latencies) - 1,
                    decided_at,
                    decided_from,
                    decision,
                    noise,
                    executed,
                    observed,
                    bool(success),
                )
            )
    return EpisodeResult(
        task=env.task,
        episode=index,
        seed=seed,
        success=bool(success),
        steps=t,
        decisions=len(latencies),
        latency_ms=latencies,
        phase_ms=phases,
        wall_s=time.perf_counter() - start,
        trace=trace,
    )


def task_episodes(
    agent: Agent,
    env_factory: Callable[[str], Env],
    task: str,
    indices: Sequence[int],
    settings: RolloutSettings,
    observer: Observer | None = None,
) -> Iterator[EpisodeResult]:
    """Episodes ``indices`` of ``task``, yielded one by one from one environment closed afterwards."""
    env = env_factory(task)
    try:
        for index in indices:
            yield run_episode(agent, env, index, settings, observer)
    finally:
        env.close()


_WORKER: dict[str, Any] = {}


def _init_worker(
    agent_factory: Callable[[], Agent], env_factory: Callable[[str], Env], settings: RolloutSettings
) -> None:
    torch.set_num_threads(1)
    _WORKER.update(agent=agent_factory(), env_factory=env_factory, settings=settings)


def _worker_job(task: str, indices: Sequence[int]) -> list[EpisodeResult]:
    return list(task_episodes(_WORKER["agent"], _WORKER["env_factory"], task, indices, _WORKER["settings"]))


def episode_plan(tasks: Sequence[str], episodes_per_task: int) -> list[tuple[str, int]]:
    """``(task, i)`` for episodes ``i = 0 .. episodes_per_task - 1`` of every task, task-major."""
    if not tasks:
        raise ValueError("tasks must name at least one task to evaluate")
    if isinstance(episodes_per_task, bool) or not isinstance(episodes_per_task, int) or episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be a positive integer, got {episodes_per_task!r}")
    return [(task, index) for task in tasks for index in range(episodes_per_task)]


def _chunks(plan: Sequence[tuple[str, int]], workers: int) -> list[tuple[str, list[int]]]:
    """Runs of the same task, each split into up to ``workers`` contiguous chunks (one env per chunk)."""
    chunks = []
    for task, group in itertools.groupby(plan, key=lambda item: item[0]):
        indices = [index for _, index in group]
        size = max(1, math.ceil(len(indices) / workers))
        chunks += [(task, indices[lo : lo + size]) for lo in range(0, len(indices), size)]
    return chunks


def run_episodes(
    plan: Sequence[tuple[str, int]],
    settings: RolloutSettings,
    agent_factory: Callable[[], Agent],
    env_factory: Callable[[str], Env],
    workers: int = 1,
    observer: Observer | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Run the ``(task, episode index)`` pairs of ``plan`` (see :func:`episode_plan`), in plan order.

    ``agent_factory()`` builds the agent and ``env_factory(task)`` an environment; with
    ``workers > 1`` both must be picklable (e.g. ``functools.partial``) and run in each of the
    ``workers`` spawned processes. ``on_result`` is called in this process as episodes finish
    (to save partial work); ``observer`` sees every decision and needs ``workers == 1``.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if observer is not None and workers > 1:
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
            with single_thread():
                agent = agent_factory()
                for position, (task, indices) in enumerate(chunks):
                    for result in task_episodes(agent, env_factory, task, indices, settings, observer):
                        record(position, [result])
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(
                workers, mp_context=context, initializer=_init_worker, initargs=(agent_factory, env_factory, settings)
            ) as pool:
                futures = {
                    pool.submit(_worker_job, task, indices): position for position, (task, indices) in enumerate(chunks)
                }
                for future in as_completed(futures):
                    record(futures[future], future.result())
    return [result for position in range(len(chunks)) for result in finished.get(position, [])]
