"""Collection in seconds: the real ``collect_demos`` (seed plan, rollout, failed attempts replaced by
the next seed, the stored demonstrations and the summary) with a stand-in environment and expert in
place of Meta-World, whose episodes succeed or fail by their seed."""

from __future__ import annotations

import numpy as np
import pytest

import eva_lab.data.collect as collect_module
from eva_lab.data.demos import DemoFile
from eva_lab.envs import Observation, Step, demo_seed

STEPS_TO_SUCCESS, MAX_STEPS, SETTLE = 3, 6, 1


def fails(seed: int) -> bool:
    """The starts the stand-in expert never solves."""
    return seed % 3 == 0


class SeedEnv:
    """Solved after ``STEPS_TO_SUCCESS`` steps unless :func:`fails` says so; then it runs to its limit."""

    views = ("agentview", "eye_in_hand")
    max_steps = MAX_STEPS

    def __init__(self, task: str, resolution: int) -> None:
        self.task, self.instruction, self.resolution, self.seed, self.t = task, "reach the goal", resolution, 0, 0
        self.action_bounds = (-np.ones(4, np.float32), np.ones(4, np.float32))

    def observation(self) -> Observation:
        image = np.full((self.resolution, self.resolution, 3), self.t, np.uint8)
        return Observation(images=dict.fromkeys(self.views, image), ee_pos=np.full(3, self.t), state=np.zeros(2))

    def reset(self, seed: int) -> Observation:
        self.seed, self.t = seed, 0
        return self.observation()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        self.t += 1
        success = self.t >= STEPS_TO_SUCCESS and not fails(self.seed)
        return Step(self.observation(), success, self.t >= MAX_STEPS)

    def close(self) -> None:
        pass


@pytest.fixture
def stand_in_collect(monkeypatch):
    """``collect_demos`` with :class:`SeedEnv` and a constant expert in place of Meta-World's."""
    monkeypatch.setattr(collect_module, "MetaWorldEnv", SeedEnv)
    monkeypatch.setattr(collect_module, "expert", lambda task: lambda env: np.full(4, 0.5, np.float32))
    return collect_module.collect_demos


def test_failed_starts_are_replaced_by_the_next_seed_and_successes_stored(stand_in_collect, tmp_path):
    summary = stand_in_collect(
        tmp_path / "run", tasks=("reach-v3",), episodes_per_task=3, resolution=8, settle_steps=SETTLE
    )
    attempts = [demo_seed(i) for i in range(10)]
    kept = [seed for seed in attempts if not fails(seed)][:3]
    tried = attempts[: attempts.index(kept[-1]) + 1]
    with DemoFile(tmp_path / "run" / "demos.h5") as demos:
        stored = sorted(demos, key=lambda d: d.seed)
        assert [d.seed for d in stored] == kept
        for demo in stored:
            assert demo.success and demo.length == STEPS_TO_SUCCESS + SETTLE
            assert demo.images["agentview"].shape == (demo.length, 8, 8, 3)
            np.testing.assert_array_equal(demo.images["eye_in_hand"][:, 0, 0, 0], np.arange(demo.length))
            np.testing.assert_array_equal(demo.actions, np.full((demo.length, 4), 0.5, np.float32))
    task = summary.per_task["reach-v3"]
    assert (task.episodes, task.failures, task.attempts) == (3, len(tried) - 3, len(tried))
    assert summary.complete and summary.episodes == 3
    assert summary.expert_success_rate == pytest.approx(3 / len(tried), abs=1e-4)
