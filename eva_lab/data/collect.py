"""``eva-lab collect``: expert demonstrations from Meta-World's scripted policies.

Each episode starts from a seeded fresh start, is driven by the task's scripted expert
(optionally with clipped Gaussian action noise) and is kept from the first observation until
``settle_steps`` steps after the task first succeeds. An attempt that never succeeds within
the task's time limit is dropped, recorded as a failure, and replaced by the next seed.

Seeds: task ``t``'s attempts use demonstration seeds ``demo_seed(seed + k)`` for
k = 0, 1, ... in order (always the smallest untried one), so the kept set is the same for any
number of workers and stays in the demonstration range ``[0, ONPOLICY_SEED_OFFSET)``, below the
on-policy, held-out and evaluation ranges. At most ``MAX_ATTEMPTS_FACTOR * episodes_per_task``
attempts are made per task.

Held-out set (``held_out=True``, ``eva-lab collect --held-out``): the same collection with seeds
``heldout_seed(seed + k)`` in ``[HELDOUT_SEED_OFFSET, EVAL_SEED_OFFSET)`` into the run-shaped
folder ``RUN/heldout/`` (:attr:`eva_lab.run.RunDir.heldout`: its own ``demos.h5`` and
``collect.json``). No training step reads that folder, so fidelity, invariance and heatmaps
measure frames that no model (world model, policy, refiner, decoder) trained on, from starts
that are no evaluation start either (docs/architecture.md, "Data splits"). The two
sets share one image resolution, since the probes encode both with the run's encoder.

On-policy correction data (``eva-lab collect --on-policy CHECKPOINT``): a checkpoint's own
closed-loop episodes, mixed with the scripted expert and labelled by it at every decision, into
``RUN/onpolicy/`` from on-policy seeds; :mod:`eva_lab.data.onpolicy` does the work.

One set per folder: a ``demos.h5`` holds the tasks and settings it was collected with (file
attributes, ``tasks`` among them), and a collection with other tasks or settings into it is refused,
naming both, before anything is written (collect them into a new run directory). Every stored
episode is read before the first attempt, so a damaged file is refused before anything is added.
``collect.json`` describes everything stored; its ``calls`` keep the work of every call (the earlier
ones read back from the previous ``collect.json``), ``this_call`` the latest.

Resume: every finished attempt is committed at once to ``demos.h5.parts/``; only a collection
that runs to its end merges them into ``demos.h5`` (in (task, seed) order), so a killed or failed
collection publishes nothing a later step would accept, and rerunning it ends with the same
``demos.h5``, byte for byte in every episode, as an uninterrupted run. Every number is checked
before any file is created.

:func:`collect_demos` is the library function (it returns a :class:`CollectSummary` and prints
nothing); :func:`collect` is the ``eva-lab collect`` command over it, which writes the summary
to ``collect.json`` and prints one line (docs/architecture.md, "Commands and entry points").
"""

from __future__ import annotations

import os
import time
import zlib
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from eva_lab.data.demos import Demo, DemoFile, DemoWriter
from eva_lab.data.workers import InlineExecutor, check_workers, init_rollout_worker, process_pool
from eva_lab.envs.base import (
    DEMO_SEED_OFFSET,
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    ONPOLICY_SEED_OFFSET,
    Env,
    check_resolution,
    demo_seed,
    heldout_seed,
)
from eva_lab.envs.make import check_perturbation, make_env
from eva_lab.envs.metaworld_env import MetaWorldEnv, canonical_task, expert, suite_tasks
from eva_lab.envs.perturb import PHYSICAL, as_perturbation, perturbed
from eva_lab.run import RunDir, atomic_write_json, read_json
from eva_lab.validate import flag, is_number, non_negative_int, positive_int

MAX_ATTEMPTS_FACTOR = 3
"""Attempts per task are capped at this multiple of ``episodes_per_task``."""

Policy = Callable[[Env], np.ndarray]
"""A scripted expert: the next action for the environment's current state."""


@dataclass
class Attempt:
    """One expert rollout: the episode (kept only if successful), its wall and CPU time.

    CPU time is the rollout process's own (all its threads, the rasteriser's included), so
    steps per CPU-minute measure per-core speed even on a machine shared with other work.
    """

    demo: Demo
    seconds: float
    cpu_seconds: float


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
    """Every task has ``episodes_per_task`` episodes."""
    settings: dict[str, Any]
    suite: str | None
    episodes_per_task: int
    workers: int
    seeds: str
    this_call: CallStats
    calls: list[dict[str, Any]]
    """The ``this_call`` of every call into this set, oldest first (this one last)."""
    file_size_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def rollout(env: Env, policy: Policy, seed: int, action_noise: float = 0.0, settle_steps: int = 5) -> Demo:
    """Roll ``policy`` out from start ``seed`` until ``settle_steps`` after the first success.

    Noise is drawn from a generator seeded by (seed, task), so an attempt is reproducible.
    The recorded action is the one executed (after noise and clipping to the action bounds).
    """
    obs = env.reset(seed)
    rng = np.random.default_rng([seed, zlib.crc32(env.task.encode())])
    low, high = env.action_bounds
    frames: dict[str, list[np.ndarray]] = {view: [] for view in env.views}
    actions, ee_pos, states = [], [], []
    first_success: int | None = None
    for t in range(env.max_steps):
        action = policy(env)
        if action_noise > 0:
            action = np.clip(action + rng.normal(0.0, action_noise, size=action.shape), low, high).astype(np.float32)
        for view in env.views:
            frames[view].append(obs.images[view])
        actions.append(action)
        ee_pos.append(obs.ee_pos)
        states.append(obs.state)
        obs, success, done = env.step(action)
        if success and first_success is None:
            first_success = t
        if done or (first_success is not None and t - first_success >= settle_steps):
            break
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    return Demo(
        key="",
        actions=np.asarray(actions, dtype=np.float32),
        images={view: np.stack(frames[view]) for view in env.views},
        ee_pos=np.asarray(ee_pos),
        states=np.asarray(states),
        dones=dones,
        task=env.task,
        instruction=env.instruction,
        seed=seed,
        success=first_success is not None,
    )


_WORKER_ENV: list[tuple[tuple[str, int, str], Env, Policy]] = []
"""The worker process's current environment and expert (one task at a time), by (task, resolution, perturbation)."""


def _release_env() -> None:
    while _WORKER_ENV:
        _WORKER_ENV.pop()[1].close()


def _expert_for(task: str) -> Policy:
    """The task's scripted expert: Meta-World's own, or the pick-and-place expert of LIBERO-Object."""
    if task.startswith("libero:"):
        from eva_lab.envs.libero_expert import expert_for

        return expert_for(task)
    return expert(task)


def _env_for(task: str, resolution: int, perturbation: str) -> Env:
    """The task's environment under ``perturbation`` ('' for none): LIBERO's, or Meta-World's."""
    if task.startswith("libero:"):
        return make_env(task, resolution, perturbation or None)
    return perturbed(MetaWorldEnv(task, resolution=resolution), as_perturbation(perturbation))


def _attempt(
    task: str, seed: int, resolution: int, action_noise: float, settle_steps: int, perturbation: str = ""
) -> Attempt:
    """One rollout in this process, reusing the environment while the task (and its perturbation) stays the same."""
    key = (task, resolution, perturbation)
    if not _WORKER_ENV or _WORKER_ENV[0][0] != key:
        _release_env()
        _WORKER_ENV.append((key, _env_for(task, resolution, perturbation), _expert_for(task)))
    _, env, policy = _WORKER_ENV[0]
    start, cpu_start = time.perf_counter(), time.process_time()
    demo = rollout(env, policy, seed, action_noise, settle_steps)
    return Attempt(demo, time.perf_counter() - start, time.process_time() - cpu_start)


def _check_args(
    episodes_per_task: int,
    resolution: int,
    action_noise: float,
    settle_steps: int,
    workers: int,
    seed: int,
    held_out: bool,
) -> None:
    """Every number before any work: counts, the image size the renderer supports, workers per core, seeds."""
    positive_int("episodes_per_task", episodes_per_task)
    check_resolution("resolution", resolution)
    check_workers(workers)
    non_negative_int("settle_steps", settle_steps)
    non_negative_int("seed", seed)
    if not (is_number(action_noise) and 0 <= action_noise < 1):
        raise ValueError(f"action_noise must be a standard deviation in [0, 1), got {action_noise!r}")
    _check_seed_room(seed, episodes_per_task, held_out)


def _check_seed_room(seed: int, episodes_per_task: int, held_out: bool) -> None:
    """The attempt budget's seed indices must stay inside the set's own seed range."""
    budget = MAX_ATTEMPTS_FACTOR * episodes_per_task
    if held_out:
        what, first, end = "held-out", HELDOUT_SEED_OFFSET, EVAL_SEED_OFFSET
        limit = f"the evaluation seeds start at EVAL_SEED_OFFSET={EVAL_SEED_OFFSET}"
    else:
        what, first, end = "demonstration", DEMO_SEED_OFFSET, ONPOLICY_SEED_OFFSET
        limit = (
            f"the on-policy seeds start at ONPOLICY_SEED_OFFSET={ONPOLICY_SEED_OFFSET} (the held-out seeds start "
            f"at HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET} and the evaluation seeds at "
            f"EVAL_SEED_OFFSET={EVAL_SEED_OFFSET})"
        )
    if first + seed + budget > end:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs {what} seeds up to "
            f"{first + seed + budget} ({MAX_ATTEMPTS_FACTOR} attempts per episode), but {limit}; "
            "use fewer episodes or a smaller seed"
        )


class _SeedPlan:
    """The seeds each task tries, in order: ``seed_of(seed + k)`` for k = 0, 1, ... (see the module docstring)."""

    def __init__(
        self, names: list[str], writer: DemoWriter, seed: int, budget: int, seed_of: Callable[[int], int]
    ) -> None:
        self.seed, self.budget, self.seed_of = seed, budget, seed_of
        self.tried = {task: {s for t, s in writer.done | writer.failed if t == task} for task in names}
        self.next_index = {task: 0 for task in names}

    def fresh(self, task: str) -> int | None:
        """The smallest untried seed of ``task``, or None once its attempt budget is spent."""
        if len(self.tried[task]) >= self.budget:
            return None
        while self.seed_of(self.seed + self.next_index[task]) in self.tried[task]:
            self.next_index[task] += 1
        chosen = self.seed_of(self.seed + self.next_index[task])
        self.tried[task].add(chosen)
        return chosen


def _first_attempts(
    plan: _SeedPlan, writer: DemoWriter, names: list[str], episodes_per_task: int
) -> deque[tuple[str, int]]:
    """(task, seed) of the attempts still missing, task by task."""
    kept = {task: sum(1 for t, _ in writer.done if t == task) for task in names}
    queue: deque[tuple[str, int]] = deque()
    for task in names:
        for _ in range(max(0, episodes_per_task - kept[task])):
            chosen = plan.fresh(task)
            if chosen is not None:
                queue.append((task, chosen))
    return queue


@dataclass
class _Tally:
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


def _run_attempts(
    queue: deque[tuple[str, int]],
    plan: _SeedPlan,
    writer: DemoWriter,
    workers: int,
    options: tuple[int, float, int, str],
) -> _Tally:
    """Roll out every queued attempt (``options``: resolution, action noise, settle steps, perturbation).

    A successful episode is committed to ``writer`` at once; a failed one is recorded and
    replaced by the task's next fresh seed, ahead of the rest of the queue.
    """
    tally = _Tally()
    with _pool(workers) as pool, tqdm(total=len(queue), desc="collect", unit="demo") as bar:
        in_flight: dict[Future, tuple[str, int]] = {}
        while queue or in_flight:
            while queue and len(in_flight) < 2 * workers - (workers == 1):
                task, chosen = queue.popleft()
                in_flight[pool.submit(_attempt, task, chosen, *options)] = (task, chosen)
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


def _task_names(suite: str, tasks: tuple[str, ...]) -> list[str]:
    """The canonical names of ``tasks`` (each once), or the tasks of ``suite`` when none is given.

    With a LIBERO suite (``libero-object``) a task is its id or name in the suite (``0``, or
    ``libero:libero_object/0``); one set holds the tasks of one simulator (one action size)."""
    libero = suite.startswith("libero")
    if not tasks:
        return _libero_env().suite_tasks(suite) if libero else suite_tasks(suite)
    names = [_canonical(task, suite) for task in tasks]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ValueError(f"tasks names {repeated} more than once (given: {list(tasks)}); expected each task once")
    if len({name.startswith("libero:") for name in names}) > 1:
        raise ValueError(f"tasks {list(tasks)} mix LIBERO and Meta-World tasks; collect each into its own run")
    return names


def _libero_env() -> Any:
    """The LIBERO backend module (imported only for LIBERO tasks)."""
    from eva_lab.envs import libero_env

    return libero_env


def _canonical(task: str, suite: str) -> str:
    """A Meta-World task's ``-v3`` name, or a LIBERO task's ``libero:<suite>/<name>`` (ids resolved in ``suite``)."""
    if task.startswith("libero:"):
        return _libero_env().canonical_task(task)
    if suite.startswith("libero"):
        libero = _libero_env()
        if suite not in libero.SUITES:
            raise ValueError(f"unknown LIBERO suite {suite!r}; expected one of {sorted(libero.SUITES)}")
        return libero.canonical_task(f"libero:{libero.SUITES[suite]}/{task}")
    return canonical_task(task)


def _seed_budget(names: list[str], seed: int, episodes_per_task: int, perturbation: str) -> int:
    """Attempts per task: ``MAX_ATTEMPTS_FACTOR * episodes_per_task``, and on LIBERO's fixed starts (no
    perturbation) no more than the init states from ``seed`` on, so no start is tried twice."""
    budget = MAX_ATTEMPTS_FACTOR * episodes_per_task
    if perturbation or not names[0].startswith("libero:"):
        return budget
    starts = _libero_env().INIT_STATES
    if seed + episodes_per_task > starts:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs LIBERO init states up to "
            f"{seed + episodes_per_task - 1}, but each task has {starts} (0 to {starts - 1}); use fewer episodes or "
            "a smaller seed, or --perturb robot:1 for fresh perturbed starts"
        )
    return min(budget, starts - seed)


def collect_demos(
    run: Path,
    suite: str = "mt10",
    episodes_per_task: int = 10,
    resolution: int = 128,
    action_noise: float = 0.0,
    settle_steps: int = 5,
    workers: int = 1,
    seed: int = 0,
    tasks: tuple[str, ...] = (),
    held_out: bool = False,
    perturb: str = "",
) -> CollectSummary:
    """Collect scripted-expert demonstrations into the run's ``demos.h5`` (resumable); prints nothing.

    With ``held_out`` the episodes go to the held-out set ``RUN/heldout/demos.h5`` from held-out
    seeds (module docstring). The arguments are those of :func:`collect`. Returns the summary over
    everything stored (this call and earlier ones) plus this call's work (``this_call``).
    """
    flag("held_out", held_out)
    _check_args(episodes_per_task, resolution, action_noise, settle_steps, workers, seed, held_out)
    names = _task_names(suite, tasks)
    perturbation = _checked_perturbation(perturb, names)
    budget = _seed_budget(names, seed, episodes_per_task, perturbation)
    rundir = RunDir(run)
    target = rundir.heldout if held_out else rundir
    settings = _settings(names, resolution, action_noise, settle_steps, seed, held_out, perturbation)
    writer = DemoWriter(target.demos, attrs=settings)  # reads (and checks) what is there, creates nothing
    _check_same_resolution(rundir, resolution, held_out)
    _check_same_tasks(target.demos, names, writer.failed)
    plan = _SeedPlan(names, writer, seed, budget, heldout_seed if held_out else demo_seed)
    queue = _first_attempts(plan, writer, names, episodes_per_task)
    started = time.perf_counter()
    options = (resolution, float(action_noise), settle_steps, perturbation)
    try:
        tally = _run_attempts(queue, plan, writer, workers, options)
    finally:
        if workers == 1:
            _release_env()
    # Only a collection that ran to its end merges; an interrupted one leaves its episodes in demos.h5.parts/
    # (resumed by the next call), so demos.h5 never holds the output of a failed step.
    path = writer.close()
    per_task = _per_task(path, names, writer.failed)
    wall = time.perf_counter() - started
    return CollectSummary(
        per_task=per_task,
        **_totals(per_task, episodes_per_task),
        settings=settings,
        suite=suite if not tasks else None,
        episodes_per_task=episodes_per_task,
        workers=workers,
        seeds=_seeds_text(seed, held_out) + (_libero_starts(perturbation) if settings["env"] == "libero" else ""),
        this_call=(this_call := _call_stats(tally, wall)),
        calls=[*_earlier_calls(target.collect_summary), asdict(this_call)],
        file_size_bytes=path.stat().st_size,
    )


def _checked_perturbation(perturb: str, names: list[str]) -> str:
    """``perturb`` as ``CATEGORY:LEVEL[@SEED]`` ('' for none): a start perturbation every task's simulator supports."""
    spec = as_perturbation(perturb)
    if spec is None:
        return ""
    if spec.kind != "physical":
        raise ValueError(
            f"perturb={perturb!r} changes the {spec.kind} input, not the start; collect --perturb takes a start "
            f"perturbation ({', '.join(PHYSICAL)}); the others are for eval --perturb"
        )
    for name in names:
        check_perturbation(name, spec)
    return str(spec)


def _settings(
    names: list[str],
    resolution: int,
    action_noise: float,
    settle_steps: int,
    seed: int,
    held_out: bool,
    perturbation: str,
) -> dict[str, Any]:
    """The set's settings (``demos.h5`` attributes); a perturbation is named only when there is one."""
    env = "libero" if names[0].startswith("libero:") else "metaworld"
    settings: dict[str, Any] = {"env": env, "resolution": resolution, "action_noise": float(action_noise)}
    settings.update(settle_steps=settle_steps, seed=seed, split="heldout" if held_out else "train")
    settings["tasks"] = ",".join(sorted(names))
    if perturbation:
        settings["perturbation"] = perturbation
    return settings


def _libero_starts(perturbation: str) -> str:
    """What a LIBERO seed starts from (appended to the summary's ``seeds``)."""
    if perturbation:
        return (
            f"; LIBERO: seed s starts from the benchmark's init state s % {_libero_env().INIT_STATES} under "
            f"{perturbation} drawn for s, so every seed is a fresh start, none an evaluation start"
        )
    return (
        f"; LIBERO: seed s starts from the benchmark's init state s % {_libero_env().INIT_STATES}, as the evaluation "
        "does (its k-th episode is init state k): evaluate with fewer episodes per task than --seed to keep "
        "its starts out of this set"
    )


def _seeds_text(seed: int, held_out: bool) -> str:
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


def _check_same_resolution(rundir: RunDir, resolution: int, held_out: bool) -> None:
    """``ValueError`` unless the run's other demonstration set (if collected) has images of ``resolution`` px.

    The probes encode held-out frames with the encoder and resolution the models trained with, so the
    held-out set and the training demonstrations are rendered alike.
    """
    other = rundir.demos if held_out else rundir.heldout.demos
    if not other.is_file():
        return
    with DemoFile(other) as demos:
        stored = demos.attrs.get("resolution")
    if stored is not None and stored != resolution:
        this, that = ("held-out set", "training demonstrations") if held_out else ("training set", "held-out set")
        raise ValueError(
            f"resolution={resolution} but the {that} in {other} were collected at {stored} px; "
            f"collect the {this} at --resolution {stored}"
        )


def _stored_tasks(path: Path) -> set[str]:
    """The tasks of every episode stored in ``path`` (none if absent), every episode read, so a damaged
    file is refused here (``ValueError`` naming it and how to rebuild it)."""
    if not path.is_file():
        return set()
    with DemoFile(path) as demos:
        return {demos.read(key, images=False).task for key in demos.keys()}


def _check_same_tasks(path: Path, names: list[str], failed: set[tuple[str, int]]) -> None:
    """``ValueError`` unless ``path`` is absent, empty or was collected for exactly the tasks ``names``: those of
    its episodes and of its failed attempts (a task whose expert never succeeded has only those)."""
    stored = _stored_tasks(path)
    stored |= {task for task, _ in failed} if stored else set()
    if stored and stored != set(names):
        raise ValueError(
            f"{path} holds the tasks {sorted(stored)}, not {sorted(names)}; collect into it with --tasks "
            f"{' '.join(sorted(stored))} (more --episodes-per-task adds episodes), or collect other tasks "
            "into a new run directory"
        )


def _earlier_calls(path: Path) -> list[dict[str, Any]]:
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


def _per_task(path: Path, names: list[str], failed: set[tuple[str, int]]) -> dict[str, TaskSummary]:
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


def _totals(per_task: dict[str, TaskSummary], episodes_per_task: int) -> dict[str, Any]:
    """Episodes, steps, expert success rate and completeness over all tasks."""
    attempts = sum(p.attempts for p in per_task.values())
    episodes = sum(p.episodes for p in per_task.values())
    return {
        "episodes": episodes,
        "steps": sum(p.steps for p in per_task.values()),
        "expert_success_rate": round(episodes / attempts, 4) if attempts else None,
        "complete": all(p.episodes >= episodes_per_task for p in per_task.values()),
    }


def _call_stats(tally: _Tally, wall: float) -> CallStats:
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


DEMO_EPISODES_PER_TASK = 10
"""``eva-lab collect``'s default number of demonstrations per task."""

ONPOLICY_EPISODES_PER_TASK = 20
"""``eva-lab collect --on-policy``'s default number of on-policy episodes per task."""

_DEMO_DEFAULTS = {
    "suite": "mt10",
    "resolution": 128,
    "action_noise": 0.0,
    "settle_steps": 5,
    "tasks": (),
    "held_out": False,
    "perturb": "",
}
"""The demonstration-only flags of ``collect`` and their defaults (an on-policy collection takes none of them)."""

_ONPOLICY_DEFAULTS = {"beta": 0.5, "execute": 8, "max_steps": None}
"""The on-policy-only flags of ``collect`` and their defaults."""


def _check_flags(on_policy: str, given: dict[str, Any]) -> None:
    """``ValueError`` naming the flags given for the other kind of collection (demonstrations vs on-policy)."""
    foreign = _DEMO_DEFAULTS if on_policy else _ONPOLICY_DEFAULTS
    changed = sorted(name for name, default in foreign.items() if given[name] != default)
    if not changed:
        return
    flags = ", ".join("--" + name.replace("_", "-") for name in changed)
    one = len(changed) == 1
    if on_policy:
        raise ValueError(
            f"{flags} {'does' if one else 'do'} not apply to --on-policy {on_policy}: an on-policy collection rolls "
            f"out the run's own tasks at the resolution of its demonstrations; drop {'it' if one else 'them'}"
        )
    raise ValueError(
        f"{flags} {'applies' if one else 'apply'} to on-policy collection only; add --on-policy CHECKPOINT or drop "
        f"{'it' if one else 'them'}"
    )


def collect(
    run: Path,
    suite: str = "mt10",
    episodes_per_task: int | None = None,
    resolution: int = 128,
    action_noise: float = 0.0,
    settle_steps: int = 5,
    workers: int = 1,
    seed: int = 0,
    tasks: tuple[str, ...] = (),
    held_out: bool = False,
    perturb: str = "",
    on_policy: str = "",
    beta: float = 0.5,
    execute: int = 8,
    max_steps: int | None = None,
) -> int:
    """Collect scripted-expert demonstrations into RUN/demos.h5, or on-policy correction data (resumable).

    Rolls out Meta-World's own scripted expert for every task of SUITE (or of TASKS, when
    given) from seeded fresh starts, keeping each episode until SETTLE_STEPS steps after its
    first success and retrying failed attempts with the next seed. Episodes are stored in the
    LIBERO/robomimic HDF5 layout with upright agentview and eye-in-hand images at RESOLUTION
    px, the MuJoCo state of every step and the task's instruction. An interrupted collection
    resumes where it stopped. Writes RUN/collect.json with per-task expert success rates,
    episode and step counts, steps per minute and the file size, and prints one line (episodes,
    steps, complete or not). Returns 0 when every task has EPISODES_PER_TASK episodes, 1
    otherwise. With --held-out the same goes to RUN/heldout/ (demos.h5 and collect.json) from
    held-out seeds (500000 and above, below the evaluation seeds): the set the probes measure on,
    which no training step reads; run `eva-lab encode` afterwards to encode it.

    With --suite libero-object (LIBERO, `make setup-libero`) the scripted pick-and-place expert
    collects from the benchmark's fixed init states (seed s is init state s % 50, as in evaluation,
    whose k-th episode is init state k, so collect with --seed above the evaluation's episodes per
    task); --tasks then takes task ids (0-9) or names. With --perturb CATEGORY[:LEVEL] every start
    is perturbed (LIBERO: robot, the hand's start moved; Meta-World: robot or layout), a fresh start
    per seed; as always only successful episodes are kept and collect.json gives the success rate.

    With --on-policy CHECKPOINT (e.g. stage3) the run's checkpoint acts instead, in
    closed loop on the run's own tasks from on-policy seeds (400000 and above, below the held-out
    seeds): at every decision the scripted expert labels the state with its chunk (computed on a
    copy of the simulator) and, with probability BETA (DAgger's mixing rule), its chunk is
    executed instead of the policy's. Every episode is kept, failures too, in RUN/onpolicy/
    (demos.h5 with the labels, collect.json); run `eva-lab encode` afterwards to encode it.

    Args:
        run: Run directory; demonstrations go to RUN/demos.h5 (RUN/heldout/demos.h5 with --held-out,
            RUN/onpolicy/demos.h5 with --on-policy).
        suite: Named task suite: mt10, mt-easy or mt50 (Meta-World), or libero-object (LIBERO).
        episodes_per_task: Successful episodes to keep per task (default 10); with --on-policy,
            episodes to roll out per task (default 20).
        resolution: Image side in pixels for both views (1 to 2048, MAX_RESOLUTION); the training and
            held-out sets of a run must share it.
        action_noise: Standard deviation of Gaussian noise added to expert actions (clipped to [-1, 1]).
        settle_steps: Steps recorded after the first success.
        workers: Parallel rollout processes (1 = in this process; at most the machine's CPU cores).
        seed: First seed index; seeds stay inside their range (training, on-policy or held-out).
        tasks: Explicit task names (overrides SUITE), e.g. reach-v3 drawer-close-v3; with a LIBERO
            suite, ids or names in it (0 3, or libero:libero_object/0).
        held_out: Collect the held-out demonstration set (RUN/heldout/) instead of the training one.
        perturb: A physical perturbation of every start, CATEGORY[:LEVEL][@SEED] (e.g. robot:1), or ''
            for the task's own starts.
        on_policy: Checkpoint of the run to roll out (stage3 executes its refined chunk, stage2 its
            proposal) for on-policy correction data in RUN/onpolicy/.
        beta: With --on-policy: the probability that a decision executes the expert's chunk (0: the
            pure policy; 1: the expert alone).
        execute: With --on-policy: K, the actions executed of each chunk before the next decision.
        max_steps: With --on-policy: the episodes' time limit (default: the task's own).
    """
    given = {"suite": suite, "resolution": resolution, "action_noise": action_noise, "settle_steps": settle_steps}
    given.update(tasks=tuple(tasks), held_out=held_out, perturb=perturb, beta=beta, execute=execute)
    given["max_steps"] = max_steps
    _check_flags(on_policy, given)
    if on_policy:
        return _collect_onpolicy(run, on_policy, episodes_per_task, beta, seed, max_steps, execute, workers)
    episodes = DEMO_EPISODES_PER_TASK if episodes_per_task is None else episodes_per_task
    summary = collect_demos(
        run, suite, episodes, resolution, action_noise, settle_steps, workers, seed, tasks, held_out, perturb
    )
    target = RunDir(run).heldout if held_out else RunDir(run)
    atomic_write_json(target.collect_summary, summary.to_dict())
    state = "complete" if summary.complete else f"incomplete: some task has fewer than {episodes} episodes"
    rate = summary.expert_success_rate
    expert_rate = f", expert succeeded in {rate:.0%} of attempts" if perturb and rate is not None else ""
    print(f"collect: {summary.episodes} episodes, {summary.steps} steps in {target.demos} ({state}{expert_rate})")
    return 0 if summary.complete else 1


def _collect_onpolicy(
    run: Path,
    checkpoint: str,
    episodes_per_task: int | None,
    beta: float,
    seed: int,
    max_steps: int | None,
    execute: int,
    workers: int,
) -> int:
    """``collect --on-policy``: :func:`eva_lab.data.onpolicy.collect_onpolicy` and its one line."""
    from eva_lab.data.onpolicy import collect_onpolicy  # here: the expert's rollout workers never load a policy

    episodes = ONPOLICY_EPISODES_PER_TASK if episodes_per_task is None else episodes_per_task
    summary = collect_onpolicy(run, checkpoint, episodes, beta, seed, max_steps, execute, workers)
    print(
        f"collect --on-policy {summary.checkpoint}: {summary.episodes} episodes ({summary.successes} succeeded), "
        f"{summary.decisions} decisions ({summary.expert_fraction:.0%} executed the expert, beta={summary.beta:g}), "
        f"{summary.steps} steps in {RunDir(run).onpolicy.demos}"
    )
    return 0
