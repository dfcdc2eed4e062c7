"""One attempt of the scripted expert: its rollout from a seeded start, and the environment a rollout
process keeps for it.

:func:`rollout` drives the task's scripted expert (Meta-World's own, or LIBERO-Object's pick-and-place
expert), optionally with clipped Gaussian action noise, and keeps the episode until ``settle_steps`` steps
after its first success: the expert demonstrations of the paper's problem formulation (Method, "Problem
Formulation": observation, instruction and the expert's action chunk). :func:`run_attempt` is what a
rollout process runs per attempt of ``eva-lab collect`` (:mod:`eva_lab.data.collect`), reusing its
environment while the task stays the same.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from eva_lab.data.demos import Demo
from eva_lab.envs.base import Env
from eva_lab.envs.make import make_env
from eva_lab.envs.metaworld_env import MetaWorldEnv, expert
from eva_lab.envs.perturb import as_perturbation, perturbed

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


def release_env() -> None:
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


def run_attempt(
    task: str, seed: int, resolution: int, action_noise: float, settle_steps: int, perturbation: str = ""
) -> Attempt:
    """One rollout in this process, reusing the environment while the task (and its perturbation) stays the same."""
    key = (task, resolution, perturbation)
    if not _WORKER_ENV or _WORKER_ENV[0][0] != key:
        release_env()
        _WORKER_ENV.append((key, _env_for(task, resolution, perturbation), _expert_for(task)))
    _, env, policy = _WORKER_ENV[0]
    start, cpu_start = time.perf_counter(), time.process_time()
    demo = rollout(env, policy, seed, action_noise, settle_steps)
    return Attempt(demo, time.perf_counter() - start, time.process_time() - cpu_start)
