"""Closed-loop evaluation: receding-horizon execution, paired seeds and noise, workers, the eval file."""

from __future__ import annotations

import functools
import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.envs import EVAL_SEED_OFFSET, ONPOLICY_SEED_OFFSET, VALIDATION_SEED_OFFSET, Observation, Step, demo_seed  # noqa: E402
from eva_lab.eval.rollout import RolloutSettings, decision_noise, episode_plan, run_episode, run_episodes  # noqa: E402
from eva_lab.loop import DecisionSettings  # noqa: E402

# Spawned worker processes import this module to unpickle the fakes below, so the heavy
# imports (model, encoders, transformers, Meta-World) happen inside the tests that need them.

HORIZON, ACTION_DIM = 8, 4
VIEWS = ("agentview", "eye_in_hand")


# -- fakes (module level, so spawned worker processes can unpickle them) ----------------------
class FakeEnv:
    """Succeeds once the executed x-actions sum past ``goal``; records every reset and step."""

    def __init__(self, task: str, goal: float = 2.0, max_steps: int = 24):
        self.task, self.instruction, self.max_steps, self.goal = task, f"solve {task}", max_steps, goal
        self.action_bounds = (-np.ones(ACTION_DIM, np.float32), np.ones(ACTION_DIM, np.float32))
        self.seeds, self.actions, self.t, self.progress, self.closed, self.observed = [], [], 0, 0.0, False, 0

    def _obs(self) -> Observation:
        return Observation(images={}, ee_pos=np.zeros(3), state=np.array([float(self.t)]))

    def reset(self, seed: int) -> Observation:
        self.seeds.append(seed)
        self.t, self.progress = 0, 0.0
        return self._obs()

    def step(self, action: np.ndarray, observe: bool = True) -> Step:
        self.t += 1
        self.actions.append(np.array(action))
        self.progress += float(action[0])
        self.observed += int(observe)
        return Step(self._obs() if observe else None, self.progress > self.goal, self.t >= self.max_steps)

    def close(self) -> None:
        self.closed = True


class FakeAgent:
    """Returns 3 x the given noise (so clipping shows), halved in refined mode; records each call."""

    horizon, action_dim = HORIZON, ACTION_DIM

    def __init__(self) -> None:
        self.calls: list[tuple[int, torch.Tensor, str]] = []

    def decide(self, observation, instruction, mode, steps, rounds, noise, refine=False, encoded=None, future=None):
        self.calls.append((int(observation.state[0]), noise.clone(), mode))
        chunk = 3.0 * noise[0].numpy() * (0.5 if mode == "refined" else 1.0)
        return SimpleNamespace(actions=chunk, timings_ms={"total": 1.0})


def episode_outcomes(results):
    return [(r.task, r.episode, r.seed, r.success, r.steps, r.decisions) for r in results]


# -- receding-horizon execution ---------------------------------------------------------------
def test_executes_exactly_k_clipped_actions_between_decisions():
    env, agent = FakeEnv("a", goal=1e9, max_steps=20), FakeAgent()
    result = run_episode(agent, env, 0, RolloutSettings(mode="proposal", execute=8, trace=True))
    assert [t for t, _, _ in agent.calls] == [0, 8, 16]  # re-plans after every K = 8 steps
    assert (result.steps, result.decisions, result.success) == (20, 3, False)
    assert [len(d["executed"]) for d in result.trace] == [8, 8, 4]  # the last prefix is cut by the limit
    for j, (_, noise, _) in enumerate(agent.calls):
        expected = np.clip(3.0 * noise[0].numpy(), -1.0, 1.0)
        n = len(result.trace[j]["executed"])
        np.testing.assert_allclose(np.array(env.actions[8 * j : 8 * j + n]), expected[:n], rtol=1e-6)
    assert np.abs(np.array(env.actions)).max() <= 1.0 and len(result.latency_ms) == 3
    assert result.phase_ms == {"total": [1.0, 1.0, 1.0]}  # the agent's own per-phase timings, per decision
    assert env.observed == 3  # images are rendered only where the next decision reads them


def test_episode_stops_at_success_and_respects_max_steps_override():
    env, agent = FakeEnv("a", goal=-1e9), FakeAgent()  # any first step succeeds
    result = run_episode(agent, env, 3, RolloutSettings(execute=4))
    assert (result.success, result.steps, result.decisions, result.seed) == (True, 1, 1, EVAL_SEED_OFFSET + 3)
    env, agent = FakeEnv("a", goal=1e9, max_steps=100), FakeAgent()
    result = run_episode(agent, env, 0, RolloutSettings(execute=4, max_steps=10))
    assert (result.steps, result.decisions) == (10, 3)
    with pytest.raises(ValueError, match="exceeds the chunk horizon"):
        run_episode(FakeAgent(), FakeEnv("a"), 0, RolloutSettings(execute=HORIZON + 1))


def test_settings_are_validated():
    with pytest.raises(ValueError, match="mode must be one of"):
        RolloutSettings(mode="imagined")
    with pytest.raises(ValueError, match="execute must be a positive integer"):
        RolloutSettings(execute=0)
    with pytest.raises(ValueError, match="split must be one of"):
        RolloutSettings(split="train")
    env, agent = FakeEnv("a"), FakeAgent()
    with pytest.raises(ValueError, match="settings must be a RolloutSettings"):
        run_episode(agent, env, 0, DecisionSettings(execute=4))  # a loop's settings have no split
    with pytest.raises(ValueError, match="settings must be a RolloutSettings"):
        run_episodes([("a", 0)], {"execute": 4}, FakeAgent, FakeEnv, progress=False)
    assert env.seeds == [] and agent.calls == []


# -- pairing and held-out seeds ---------------------------------------------------------------
def test_both_modes_see_the_same_held_out_starts_and_the_same_noise():
    runs = {}
    for mode in ("proposal", "refined"):
        agent, envs = FakeAgent(), {}

        def env_factory(task, envs=envs):
            envs[task] = FakeEnv(task, goal=1e9, max_steps=16)
            return envs[task]

        results = run_episodes(
            episode_plan(["a", "b"], 3),
            RolloutSettings(mode=mode, execute=8),
            lambda agent=agent: agent,
            env_factory,
            progress=False,
        )
        runs[mode] = (agent.calls, {t: e.seeds for t, e in envs.items()}, results)
        assert all(env.closed for env in envs.values())
    (calls_p, seeds_p, res_p), (calls_r, seeds_r, res_r) = runs["proposal"], runs["refined"]
    assert seeds_p == seeds_r == {t: [EVAL_SEED_OFFSET + i for i in range(3)] for t in ("a", "b")}
    assert len(calls_p) == len(calls_r) == 2 * 3 * 2
    for (t_p, noise_p, _), (t_r, noise_r, _) in zip(calls_p, calls_r):
        assert t_p == t_r and torch.equal(noise_p, noise_r)
    distinct = {tuple(noise.flatten().tolist()) for _, noise, _ in calls_p}
    assert len(distinct) == len(calls_p)  # a fresh draw per (task, episode, decision)
    assert torch.equal(calls_p[0][1], decision_noise("a", EVAL_SEED_OFFSET, 0, HORIZON, ACTION_DIM))
    assert [r.seed for r in res_p] == [r.seed for r in res_r]


def test_evaluation_seeds_are_disjoint_from_demonstration_seeds():
    env, agent = FakeEnv("a", goal=1e9, max_steps=8), FakeAgent()
    seeds = {run_episode(agent, env, i, RolloutSettings()).seed for i in range(50)}
    assert min(seeds) == EVAL_SEED_OFFSET
    assert max(demo_seed(i) for i in (0, 1, ONPOLICY_SEED_OFFSET - 1)) < min(seeds)
    with pytest.raises(ValueError):
        demo_seed(EVAL_SEED_OFFSET)  # the demonstration range ends where evaluation starts


def test_validation_split_uses_its_own_starts_and_noise():
    agent = FakeAgent()
    results = {
        split: run_episode(agent, FakeEnv("a", goal=1e9, max_steps=8), 2, RolloutSettings(split=split))
        for split in ("test", "validation")
    }
    assert (results["test"].seed, results["validation"].seed) == (EVAL_SEED_OFFSET + 2, VALIDATION_SEED_OFFSET + 2)
    (_, noise_test, _), (_, noise_val, _) = agent.calls
    assert torch.equal(noise_val, decision_noise("a", VALIDATION_SEED_OFFSET + 2, 0, HORIZON, ACTION_DIM))
    assert not torch.equal(noise_test, noise_val)


@pytest.mark.slow  # spawns a pool of worker processes
def test_two_workers_give_the_same_episodes_as_one():
    settings = RolloutSettings(mode="proposal", execute=4, trace=True)
    env_factory = functools.partial(FakeEnv, goal=1.5, max_steps=24)
    plan = episode_plan(["a", "b"], 4)
    one = run_episodes(plan, settings, FakeAgent, env_factory, workers=1, progress=False)
    reported = []
    two = run_episodes(plan, settings, FakeAgent, env_factory, workers=2, on_result=reported.append, progress=False)
    assert episode_outcomes(one) == episode_outcomes(two)
    assert [[d["executed"] for d in r.trace] for r in one] == [[d["executed"] for d in r.trace] for r in two]
    assert len({r.success for r in one}) == 2  # the fake task is solved on some starts and not others
    assert sorted(episode_outcomes(reported)) == sorted(episode_outcomes(two))  # each reported as it finished
