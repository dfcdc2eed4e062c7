"""Simulator states a probe can return to: a stored frame or a visited state, and one environment per task.

A :class:`StatePoint` names a MuJoCo state of an episode (a held-out demonstration's frame, or a
state the policy visited in closed loop) with the seed that episode started from. Meta-World's
task bookkeeping (goal, object start) is set by ``reset(seed)``; the physics by ``set_state``, so
:meth:`Simulators.at` resets the task's environment to the point's seed first and then restores
the state: stepping on from there continues that episode exactly (``eva_lab.futures.true_consequence``
branches it, so the same environment serves many points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eva_lab.envs import Env, make_env
from eva_lab.envs.base import check_resolution


@dataclass(frozen=True, eq=False)
class StatePoint:
    """One simulator state: ``state`` (``Env.get_state``) at step ``t`` of an episode of ``task`` started from ``seed``.

    ``source`` says where it came from (``"held-out demonstration"`` or ``"rollout"``) and ``key``
    which episode (a demonstration key, or ``task#episode`` of a rollout).
    """

    task: str
    seed: int
    t: int
    state: np.ndarray
    source: str
    key: str


class Simulators:
    """One environment per task at ``resolution`` px, reset to a point's seed and set to its state on request.

    Use as a context manager (or call :meth:`close`): the environments hold offscreen renderers.
    """

    def __init__(self, resolution: int) -> None:
        self.resolution = check_resolution("resolution", resolution)
        self._envs: dict[str, Env] = {}
        self._seeds: dict[str, int] = {}

    def at(self, point: StatePoint) -> Env:
        """The environment of ``point.task`` in ``point``'s state (reset to its seed when that changed)."""
        if not isinstance(point, StatePoint):
            raise ValueError(f"expected a probes.simulate.StatePoint, got {type(point).__name__}")
        env = self._envs.get(point.task)
        if env is None:
            env = self._envs[point.task] = make_env(point.task, resolution=self.resolution)
        if self._seeds.get(point.task) != point.seed:
            env.reset(point.seed)
            self._seeds[point.task] = point.seed
        env.set_state(point.state)
        return env

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._seeds.clear()

    def __enter__(self) -> Simulators:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
