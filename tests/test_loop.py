"""The decision loop: K clipped actions per decision, one loop for eval and the dashboard, lazy encoding."""

from __future__ import annotations

import dataclasses
import functools
import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from eva_lab.envs import Observation, eval_seed  # noqa: E402
from eva_lab.eval.rollout import RolloutSettings, run_episode  # noqa: E402
from eva_lab.loop import DecisionLoop, DecisionSettings, decision_noise  # noqa: E402
from tests.test_eval import ACTION_DIM, HORIZON, FakeAgent, FakeEnv  # noqa: E402


class StatefulEnv(FakeEnv):
    """A :class:`FakeEnv` that can also be observed without stepping and report its state."""

    @property
    def ee_pos(self) -> np.ndarray:
        return np.array([self.progress, 0.0, 0.0])

    def get_state(self) -> np.ndarray:
        return np.array([float(self.t), self.progress])

    def observe(self) -> Observation:
        self.observed += 1
        return self._obs()


class EncodingAgent(FakeAgent):
    """A :class:`FakeAgent` that counts encodings and records the encoding each decision was given."""

    def __init__(self) -> None:
        super().__init__()
        self.encoded_frames: list[int] = []
        self.given: list[object] = []

    def encode_observation(self, observation):
        self.encoded_frames.append(int(observation.state[0]))
        return SimpleNamespace(features=torch.full((2, 3), float(observation.state[0])), ms=0.5)

    def decide(self, observation, instruction, mode, steps, rounds, noise, refine=False, encoded=None, future=None):
        self.given.append(encoded)
        return super().decide(observation, instruction, mode, steps, rounds, noise)


@pytest.fixture(scope="module")
def tiny_agent(tmp_path_factory):
    from dashboards.bench import random_run
    from eva_lab.agent import EvaAgent

    return EvaAgent.from_run(random_run(tmp_path_factory.mktemp("loop") / "tiny", "tiny"))


def recording_env_factory(log: list, max_steps: int):
    """``make_env`` (its ``perturbation`` included) whose environments append every applied action to ``log``."""
    from eva_lab.envs import make_env

    def factory(task, resolution=64, **options):
        env = make_env(task, resolution=resolution, max_steps=max_steps, **options)
        step = env.step

        def logged_step(action, observe=True):
            log.append(np.array(action))
            return step(action, observe=observe)

        env.step = logged_step
        return env

    return factory


# -- receding-horizon execution ---------------------------------------------------------------
def test_loop_executes_exactly_k_clipped_actions_between_decisions():
    env, agent = FakeEnv("a", goal=1e9, max_steps=11), FakeAgent()
    loop = DecisionLoop(agent, env, DecisionSettings(mode="proposal", execute=4))
    loop.reset(7)
    first = loop.step()
    assert (first.t, first.index, len(first.executed), loop.t) == (0, 0, 4, 4)
    np.testing.assert_array_equal(first.executed, np.clip(3.0 * first.noise[0].numpy()[:4], -1.0, 1.0))
    np.testing.assert_array_equal(np.array(env.actions), first.executed)
    torch.testing.assert_close(first.noise, decision_noise("a", 7, 0, HORIZON, ACTION_DIM), rtol=0, atol=0)
    loop.settings = DecisionSettings(mode="proposal", execute=2)  # settings may change between decisions
    second = loop.step()
    assert (second.t, len(second.executed), [t for t, _, _ in agent.calls]) == (4, 2, [0, 4])
    third = loop.step()
    fourth = loop.step()
    assert [(e.t, len(e.executed)) for e in (third, fourth)] == [(6, 2), (8, 2)]
    last = loop.step()  # one step left before the limit of 11: the prefix is cut to 1
    assert (last.t, len(last.executed), loop.t, loop.finished) == (10, 1, 11, True)
    assert len(env.actions) == 11 and np.abs(np.array(env.actions)).max() <= 1.0
    with pytest.raises(RuntimeError, match="ended"):
        loop.step()


def test_loop_stops_at_success_and_refuses_bad_settings():
    env = FakeEnv("a", goal=0.0)
    loop = DecisionLoop(FakeAgent(), env, DecisionSettings(execute=8))
    with pytest.raises(RuntimeError, match="reset"):
        loop.step()
    loop.reset(0)
    while not loop.finished:
        event = loop.step()
    assert loop.success and event.success and loop.t == len(env.actions) < 8
    with pytest.raises(ValueError, match="exceeds the chunk horizon"):
        DecisionLoop(FakeAgent(), env, DecisionSettings(execute=HORIZON + 1))
    with pytest.raises(ValueError, match="refine=True"):
        DecisionSettings(mode="proposal", rounds=2)
    assert DecisionSettings(mode="proposal", rounds=2, refine=True).refines
    with pytest.raises(ValueError, match="refine must be true or false"):
        DecisionSettings(refine=1)
    with pytest.raises(ValueError, match="settings must be a DecisionSettings, got dict"):
        DecisionLoop(FakeAgent(), env, {"execute": 4})
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        loop.reset(-1)
    assert env.seeds == [0]  # the environment never saw the bad seed


def test_rollout_settings_are_the_loops_settings_plus_the_split():
    loop_fields = [f.name for f in dataclasses.fields(DecisionSettings)]
    assert issubclass(RolloutSettings, DecisionSettings)
    assert [f.name for f in dataclasses.fields(RolloutSettings)] == [*loop_fields, "split", "trace"]


def test_run_episode_equals_stepping_the_loop_by_hand():
    settings = RolloutSettings(mode="refined", execute=3, trace=True)
    env_a, agent_a = FakeEnv("a", goal=2.5, max_steps=30), FakeAgent()
    result = run_episode(agent_a, env_a, 4, settings)
    env_b, agent_b = FakeEnv("a", goal=2.5, max_steps=30), FakeAgent()
    loop = DecisionLoop(agent_b, env_b, settings)
    loop.reset(eval_seed(4))
    events = []
    while not loop.finished:
        events.append(loop.step())
    assert (result.success, result.steps, result.decisions) == (loop.success, loop.t, len(events))
    assert [d["executed"] for d in result.trace] == [e.executed.tolist() for e in events]
    assert [d["t"] for d in result.trace] == [e.t for e in events]
    np.testing.assert_array_equal(np.array(env_a.actions), np.array(env_b.actions))
    assert env_a.observed == env_b.observed == len(events)  # rendered only where a decision reads the images


def test_render_every_step_and_kept_states_do_not_change_the_episode():
    plain, watched = StatefulEnv("a", goal=1e9, max_steps=10), StatefulEnv("a", goal=1e9, max_steps=10)
    runs = []
    for env, options in ((plain, {}), (watched, {"render_every_step": True, "keep_states": True})):
        loop = DecisionLoop(FakeAgent(), env, DecisionSettings(execute=4), **options)
        loop.reset(1)
        runs.append([loop.step() for _ in range(3)])
    np.testing.assert_array_equal(np.array(plain.actions), np.array(watched.actions))
    assert [len(e.observations) for e in runs[0]] == [1, 1, 1]
    assert [len(e.observations) for e in runs[1]] == [4, 4, 2]
    assert all(f.state is None for e in runs[0] for f in e.frames)  # nothing kept unless asked


def test_kept_states_describe_the_unrendered_frames():
    env = StatefulEnv("a", goal=1e9, max_steps=10)
    loop = DecisionLoop(FakeAgent(), env, DecisionSettings(execute=4), keep_states=True)
    loop.reset(1)
    event = loop.step()
    assert [f.observation is None for f in event.frames] == [True, True, True, False]
    assert [float(f.state[0]) for f in event.frames[:3]] == [1.0, 2.0, 3.0]


def test_an_episode_goes_on_in_another_env_with_its_time_and_noise():
    first, second = StatefulEnv("a", goal=1e9, max_steps=12), StatefulEnv("a", goal=1e9, max_steps=12)
    agent = FakeAgent()
    loop = DecisionLoop(agent, first, DecisionSettings(mode="proposal", execute=4))
    with pytest.raises(RuntimeError, match="reset"):
        loop.use_env(second)
    loop.reset(5)
    loop.step()
    second.t, second.progress = first.t, first.progress  # the same state, seen through another env
    given = Observation(images={}, ee_pos=np.zeros(3), state=np.array([4.0]))
    loop.use_env(second, given)
    assert loop.current_observation() is given and second.observed == 0
    event = loop.step()
    assert (event.t, event.index, event.observation is given, loop.t) == (4, 1, True, 8)
    torch.testing.assert_close(event.noise, decision_noise("a", 5, 1, HORIZON, ACTION_DIM), rtol=0, atol=0)
    assert len(first.actions) == 4 and len(second.actions) == 4  # the prefix ran in the new env
    loop.step()
    assert loop.finished and first.seeds == [5] and second.seeds == []


# -- one cached encoding per frame -------------------------------------------------------------
def test_the_current_encoding_is_computed_once_per_frame_and_reused_by_the_next_decision():
    env, agent = StatefulEnv("a", goal=1e9, max_steps=12), EncodingAgent()
    loop = DecisionLoop(agent, env, DecisionSettings(execute=4))
    loop.reset(0)
    first = loop.current_encoding()
    assert loop.current_encoding() is first and agent.encoded_frames == [0]
    loop.step()
    assert agent.given == [first]  # the decision did not encode o_0 again
    after = loop.current_encoding()
    loop.current_encoding()
    assert agent.encoded_frames == [0, 4] and float(after.features[0, 0]) == 4.0
    loop.step()
    assert agent.given[-1] is after
    loop.step()
    assert agent.given[-1] is None  # nobody asked for o_8's encoding: the agent encodes it itself


def test_eval_never_encodes_outside_the_decision():
    agent = EncodingAgent()
    run_episode(agent, StatefulEnv("a", goal=1e9, max_steps=16), 0, RolloutSettings(execute=4))
    assert agent.encoded_frames == [] and agent.given == [None] * 4


def test_a_frame_that_ended_the_episode_mid_prefix_is_rendered_when_asked_for():
    env = StatefulEnv("a", goal=0.5, max_steps=20)
    agent = SimpleNamespace(
        horizon=HORIZON,
        action_dim=ACTION_DIM,
        decide=lambda *a, **k: SimpleNamespace(actions=np.full((HORIZON, ACTION_DIM), 0.3), timings_ms={}),
    )
    loop = DecisionLoop(agent, env, DecisionSettings(execute=8))
    loop.reset(0)
    event = loop.step()
    assert event.success and len(event.executed) == 2 and event.frames[-1].observation is None
    observed = env.observed
    assert float(loop.current_observation().state[0]) == 2.0 and env.observed == observed + 1
    loop.current_observation()
    assert env.observed == observed + 1


# -- with the real agent ----------------------------------------------------------------------
def test_the_dashboards_live_episode_is_the_evaluation_episode(tiny_agent):
    from dashboards.session import Session

    eval_actions, live_actions = [], []
    settings = RolloutSettings(mode="refined", execute=3, trace=True)
    with recording_env_factory(eval_actions, max_steps=10)("reach-v3") as env:
        result = run_episode(tiny_agent, env, 2, settings)
    session = Session(
        tiny_agent,
        "reach-v3",
        seed=eval_seed(2),
        settings=DecisionSettings(mode="refined", execute=3),
        env_factory=recording_env_factory(live_actions, max_steps=10),
        query_oracle=False,  # the oracle's branch steps would be recorded too (tests/test_dashboard.py covers them)
    )
    try:
        while not session.ended:
            session.step()
        frames = session.live.frames
        assert (frames[-1].step, any(f.success for f in frames)) == (result.steps, result.success)
        assert len(session.live.decisions) == result.decisions
        assert [d.executed_steps for d in session.live.decisions] == [len(d["executed"]) for d in result.trace]
    finally:
        session.close()
    assert len(eval_actions) == len(live_actions) == result.steps
    np.testing.assert_array_equal(np.array(eval_actions), np.array(live_actions))


@pytest.mark.parametrize("perturbation", ["light:1", "robot:1"])
def test_the_dashboards_live_episode_under_a_perturbation_is_the_perturbed_evaluation_episode(tiny_agent, perturbation):
    from dashboards.session import Session
    from eva_lab.envs.perturb import Perturbation

    runs: dict[str, list] = {"eval": [], "clean": [], "live": []}
    settings = RolloutSettings(mode="refined", execute=3, trace=True)
    with recording_env_factory(runs["eval"], max_steps=10)("reach-v3", perturbation=perturbation) as env:
        result = run_episode(tiny_agent, env, 1, settings)  # what `eva-lab eval --perturb` runs
    with recording_env_factory(runs["clean"], max_steps=10)("reach-v3") as env:
        run_episode(tiny_agent, env, 1, settings)
    session = Session(
        tiny_agent,
        "reach-v3",
        seed=eval_seed(1),
        settings=DecisionSettings(mode="refined", execute=3),
        env_factory=recording_env_factory(runs["live"], max_steps=10),
        perturbation=Perturbation.parse(perturbation),
        query_oracle=False,  # the oracle's branch steps would be recorded too
    )
    try:
        while not session.ended:
            session.step()
        assert session.live.frames[-1].step == result.steps and len(session.live.decisions) == result.decisions
    finally:
        session.close()
    np.testing.assert_array_equal(np.array(runs["eval"]), np.array(runs["live"]))
    assert not np.array_equal(np.array(runs["eval"]), np.array(runs["clean"]))  # the perturbation mattered


def test_a_proposal_decision_with_refine_executes_the_proposal_and_carries_the_refined_chunk(tiny_agent):
    from eva_lab.envs import make_env

    with make_env("reach-v3", resolution=64, max_steps=8) as env:
        loop = DecisionLoop(tiny_agent, env, DecisionSettings(mode="proposal", execute=4, refine=True, rounds=2))
        observation = loop.reset(eval_seed(0))
        event = loop.step()
    decision = event.decision
    assert decision.refined_actions is not None and decision.decision.mode == "proposal"
    np.testing.assert_array_equal(decision.actions, decision.proposal_actions)
    low, high = env.action_bounds
    np.testing.assert_array_equal(event.executed, np.clip(decision.proposal_actions[:4], low, high))
    refined = tiny_agent.decide(
        observation,
        env.instruction,
        mode="refined",
        rounds=2,
        noise=decision_noise(env.task, eval_seed(0), 0, tiny_agent.horizon, tiny_agent.action_dim),
    )
    np.testing.assert_array_equal(decision.refined_actions, refined.actions)
    np.testing.assert_array_equal(decision.proposal_actions, refined.proposal_actions)
    assert not np.array_equal(decision.refined_actions, decision.proposal_actions)


def test_the_dashboard_encodes_each_frame_once(tiny_agent, monkeypatch):
    from dashboards.session import Session
    from eva_lab.envs import make_env

    calls = []
    original = tiny_agent.encode
    monkeypatch.setattr(
        tiny_agent, "encode", lambda observations: calls.append(len(observations)) or original(observations)
    )
    session = Session(
        tiny_agent,
        "reach-v3",
        seed=3,
        settings=DecisionSettings(execute=4),
        env_factory=functools.partial(make_env, max_steps=40),
        query_oracle=False,  # an oracle query encodes its own frame
    )
    try:
        for _ in range(3):
            session.step()
    finally:
        session.close()
    assert calls == [1] * 4  # o_0, o_4, o_8, o_12: each decision's input is the previous one's observed frame
