"""Stand-ins for Meta-World and the agent that keep a test of the real pipeline in the fast tier.

:class:`StandInEnv` has the :class:`eva_lab.envs.base.Env` interface the decision loop, the
evaluation and the collection use, with tiny frames that show the step count, and a success rule
the test chooses; :class:`SignAgent` acts a constant chunk whose sign shows the mode it was asked for.
"""

from __future__ import annotations

from collections.abc import Callable
from types import SimpleNamespace

import numpy as np

from eva_lab.envs import Observation, Step

ACTION_DIM = 4
VIEWS = ("agentview", "eye_in_hand")

SuccessRule = Callable[[int, int, np.ndarray], bool]
"""``(start seed, steps taken, last action) -> success``."""


class StandInEnv:
    """An episode of ``max_steps`` steps whose success is ``solved(seed, t, action)``; frame t is filled with t."""

    views = VIEWS

    def __init__(self, task: str, solved: SuccessRule, resolution: int = 8, max_steps: int = 8) -> None:
        self.task, self.instruction, self.solved = task, f"solve {task}", solved
        self.resolution, self.max_steps, self.seed, self.t = resolution, max_steps, 0, 0
        self.action_bounds = (-np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32))

    @property
    def ee_pos(self) -> np.ndarray:
        return np.full(3, float(self.t))

    def get_state(self) -> np.ndarray:
        return np.array([float(self.seed), float(self.t)])

    def observe(self) -> Observation:
        image = np.full((self.resolution, self.resolution, 3), self.t % 256, np.uint8)
        return Observation(images=dict.fromkeys(self.views, image), ee_pos=self.ee_pos, state=self.get_state())

    def reset(self, seed: int) -> Observation:
        self.seed, self.t = seed, 0
        return self.observe()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        self.t += 1
        success = self.solved(self.seed, self.t, np.asarray(action))
        return Step(self.observe() if observe else None, success, self.t >= self.max_steps)

    def close(self) -> None:
        pass


class SignAgent:
    """Acts the constant chunk +``size`` in refined mode and -``size`` otherwise."""

    horizon, action_dim = 8, ACTION_DIM

    def __init__(self, size: float = 1.0) -> None:
        self.size = size

    def decide(self, observation, instruction, mode, steps, rounds, noise, refine=False, encoded=None, future=None):
        sign = 1.0 if mode == "refined" else -1.0
        chunk = np.full((self.horizon, ACTION_DIM), sign * self.size, np.float32)
        return SimpleNamespace(actions=chunk, timings_ms={"total": 1.0})
